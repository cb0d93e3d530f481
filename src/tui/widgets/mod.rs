//! One widget per panel. Each draws what it is given (a props struct or a view model) into a
//! buffer and changes nothing; none of them sees the app. A widget whose content may be
//! longer than its panel says how many rows it takes (`content_rows`) and how many its area
//! shows (`capacity`), so the app bounds scrolling by asking it.

pub mod attention;
pub mod browser;
pub mod camera;
/// The episode panel.
pub mod episode;
pub mod faith;
pub mod heatmap;
pub mod help;
pub mod keybar;
pub mod scrubber;
pub mod series;
/// The share plot.
pub mod shares;

pub mod util;
