//! The one font of every figure: DejaVu Sans, shipped in `assets/fonts/` with its licence and
//! compiled in, so no system font library or font file is needed at run time.

use std::sync::Once;

use plotters::style::FontStyle;

/// The family name figures ask for; plotters' default family, so its own labels use it too.
pub const FAMILY: &str = "sans-serif";

/// DejaVu Sans (see `assets/fonts/DejaVuSans.LICENSE`).
pub static DEJAVU_SANS: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

static REGISTER: Once = Once::new();

/// Registers the font with plotters, once per process. Without it, drawing text fails with an
/// error (never a panic).
pub fn ensure() {
    REGISTER.call_once(|| {
        for style in [FontStyle::Normal, FontStyle::Bold] {
            let _ = plotters::style::register_font(FAMILY, style, DEJAVU_SANS);
        }
    });
}
