//! One widget per panel. Each draws from `&App` into a frame's buffer and changes nothing.

pub mod attention;
pub mod browser;
pub mod camera;
pub mod heatmap;
pub mod help;
pub mod keybar;
pub mod meta;
pub mod modality;
pub mod series;
pub mod timeline;
pub mod util;
