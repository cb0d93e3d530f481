//! Writing a figure as PNG and/or SVG, and the directory it goes into.

use std::path::{Path, PathBuf};

use plotters::prelude::IntoDrawingArea;

use super::figure::Figure;
use super::{animation, font, ExportError, FigureFormat};

/// Draws a figure into a file per format: `<out>/<stem>.png` and/or `.svg`.
pub fn write_figure(
    fig: &impl Figure,
    out: &Path,
    stem: &str,
    format: FigureFormat,
) -> Result<Vec<PathBuf>, ExportError> {
    font::ensure();
    let mut written = Vec::new();
    let (w, h) = fig.size();
    if format.png() || !fig.has_svg() {
        let path = out.join(format!("{stem}.png"));
        let (w, h, buf) = animation::render_rgb(fig).map_err(|e| ExportError::Draw {
            path: path.clone(),
            message: e,
        })?;
        image::save_buffer_with_format(
            &path,
            &buf,
            w,
            h,
            image::ExtendedColorType::Rgb8,
            image::ImageFormat::Png,
        )
        .map_err(|e| ExportError::Write {
            path: path.clone(),
            message: e.to_string(),
        })?;
        written.push(path);
    }
    if format.svg() && fig.has_svg() {
        let path = out.join(format!("{stem}.svg"));
        let mut s = String::new();
        {
            let root =
                plotters::backend::SVGBackend::with_string(&mut s, (w, h)).into_drawing_area();
            let draw_err = |e: String| ExportError::Draw {
                path: path.clone(),
                message: e,
            };
            fig.draw(&root).map_err(|e| draw_err(e.to_string()))?;
            root.present().map_err(|e| draw_err(e.to_string()))?;
        }
        std::fs::write(&path, s).map_err(|e| ExportError::Write {
            path: path.clone(),
            message: e.to_string(),
        })?;
        written.push(path);
    }
    Ok(written)
}

pub(crate) fn create_dir(out: &Path) -> Result<(), ExportError> {
    std::fs::create_dir_all(out).map_err(|e| ExportError::Write {
        path: out.to_path_buf(),
        message: e.to_string(),
    })
}
