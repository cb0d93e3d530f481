//! Relevancy laid over a camera frame: the patch tokens of a camera on its patch grid.
//!
//! One scaling rule, for the screen and the figures alike ([`OverlayScale::CameraMax`]): each
//! patch's relevancy over the largest of that camera's patches at that step, so the camera's
//! most relevant patch is the top of the scale whatever the other tokens hold. Colours are
//! blended over the frame at [`ALPHA`].

use ndarray::Array2;

use crate::analysis::Timeline;
use crate::episode::Episode;

/// How an overlay's values are scaled (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum OverlayScale {
    /// Each patch over the camera's largest patch at the step.
    CameraMax,
}

/// How much of the ramp's colour an overlaid pixel takes.
pub const ALPHA: f64 = 0.5;

/// The patch relevancy of one camera at one step.
#[derive(Debug, Clone, PartialEq)]
pub struct PatchOverlay {
    pub camera: String,
    pub step: usize,
    pub scale: OverlayScale,
    /// [rows, cols] of the patch grid, in [0, 1]; NaN where no token covers a patch.
    pub values: Array2<f64>,
}

/// Whether any token of the episode carries an image patch.
pub fn has_patches(ep: &Episode) -> bool {
    ep.tokens
        .as_ref()
        .is_some_and(|t| t.patch_grid.is_some() && t.patch.iter().any(|p| p.is_some()))
}

/// The overlay of `camera` at `step` from the timeline `timeline`. `None` where no token of the
/// camera carries a patch, or none of them has a finite value (a refused step).
pub fn patch_overlay(
    ep: &Episode,
    timeline: &Timeline,
    camera: &str,
    step: usize,
) -> Option<PatchOverlay> {
    let tokens = ep.tokens.as_ref()?;
    let (rows, cols) = tokens.patch_grid?;
    if rows == 0 || cols == 0 || step >= timeline.steps() {
        return None;
    }
    let row = timeline.rows.row(step);
    let mut values = Array2::<f64>::from_elem((rows, cols), f64::NAN);
    let mut any = false;
    for i in 0..tokens.len().min(row.len()) {
        if tokens.camera[i] != camera {
            continue;
        }
        if let Some((r, c)) = tokens.patch[i] {
            if r < rows && c < cols && row[i].is_finite() {
                let cell = &mut values[[r, c]];
                // Two tokens on one patch add up.
                *cell = if cell.is_nan() {
                    row[i]
                } else {
                    *cell + row[i]
                };
                any = true;
            }
        }
    }
    if !any {
        return None;
    }
    let max = values
        .iter()
        .filter(|x| x.is_finite())
        .fold(f64::NEG_INFINITY, |a, &b| a.max(b));
    if max > 0.0 {
        values.mapv_inplace(|x| x / max);
    }
    Some(PatchOverlay {
        camera: camera.to_string(),
        step,
        scale: OverlayScale::CameraMax,
        values,
    })
}
