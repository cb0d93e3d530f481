//! One widget per panel. Each draws what it is given (a props struct or a view model) into a
//! buffer and changes nothing; none of them sees the app.

pub mod attention;
pub mod browser;
pub mod camera;
pub mod faith;
pub mod heatmap;
pub mod help;
pub mod keybar;
pub mod meta;
pub mod modality;
pub mod scrubber;
pub mod series;

pub mod util;
