//! Relevancy laid over a camera frame, one view model for both kinds: the relevancy of a camera's
//! patch tokens on its patch grid (ViT-style models, FORMAT.md `/tokens/patch`), and the
//! image-space maps recorded inside a camera token (`steps/spatial/<method>/<target>/<camera>`:
//! where in the image, for models such as BAKU that turn each camera into one token).
//!
//! One scaling rule, for the screen and the figures alike. By default
//! ([`OverlayScale::CameraMax`]) each cell is over the largest cell of that camera's map at
//! that step, so the camera's most relevant place is the top of the scale. With
//! [`OverlayScale::Share`] the map is then multiplied by the camera's share of the readout row
//! over the largest camera share at that step, so brightness compares across cameras: the
//! camera that mattered more is brighter. Colours are blended over the frame at [`ALPHA`].

use ndarray::Array2;

use crate::analysis::{AnalysisError, Timeline};
use crate::episode::Episode;

/// What is laid over a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum OverlaySource {
    /// The camera's patch tokens' relevancy.
    Patches,
    /// An image-space map by its method (`grad_x_act`, `gradcam`, `input_x_grad`).
    Spatial(&'static str),
}

impl OverlaySource {
    pub fn name(self) -> &'static str {
        match self {
            OverlaySource::Patches => "patches",
            OverlaySource::Spatial(m) => m,
        }
    }
}

/// How an overlay's values are scaled (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum OverlayScale {
    /// Each cell over the camera's largest cell at the step.
    CameraMax,
    /// Also times the camera's share of the readout row over the largest camera's share.
    Share,
}

impl OverlayScale {
    pub fn name(self) -> &'static str {
        match self {
            OverlayScale::CameraMax => "max",
            OverlayScale::Share => "share",
        }
    }
    pub fn toggled(self) -> OverlayScale {
        match self {
            OverlayScale::CameraMax => OverlayScale::Share,
            OverlayScale::Share => OverlayScale::CameraMax,
        }
    }
}

/// How much of the ramp's colour an overlaid pixel takes.
pub const ALPHA: f64 = 0.5;

/// A frame's pixel `base` with an overlay's colour `over` laid over it at `alpha` (the screen's
/// frames and the figures' alike; [`ALPHA`] is the overlays' one).
pub fn blend(base: (u8, u8, u8), over: (u8, u8, u8), alpha: f64) -> (u8, u8, u8) {
    let a = alpha.clamp(0.0, 1.0);
    let mix = |b: u8, o: u8| (b as f64 * (1.0 - a) + o as f64 * a).round() as u8;
    (
        mix(base.0, over.0),
        mix(base.1, over.1),
        mix(base.2, over.2),
    )
}

/// What lies over one camera's frame at one step.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameOverlay {
    pub camera: String,
    pub step: usize,
    pub source: OverlaySource,
    pub scale: OverlayScale,
    /// [rows, cols] covering the frame, upright, in [0, 1]; NaN where nothing covers a cell.
    pub values: Array2<f64>,
    /// The factor the share scaling applied (1 for [`OverlayScale::CameraMax`]).
    pub factor: f64,
}

/// The patch overlay (the name kept: the figures and tests use it).
pub type PatchOverlay = FrameOverlay;

/// Whether any token of the episode carries an image patch.
pub fn has_patches(ep: &Episode) -> bool {
    ep.tokens
        .as_ref()
        .is_some_and(|t| t.patch_grid.is_some() && t.patch.iter().any(|p| p.is_some()))
}

/// What can be laid over the episode's frames: its patch tokens, then each method of
/// image-space maps it has.
pub fn sources(ep: &Episode) -> Vec<OverlaySource> {
    let mut out = Vec::new();
    if has_patches(ep) {
        out.push(OverlaySource::Patches);
    }
    for m in &ep.spatial {
        let s = OverlaySource::Spatial(crate::episode::intern(&m.method));
        if !out.contains(&s) {
            out.push(s);
        }
    }
    out
}

/// Each cell over the largest finite one (where that is positive).
fn over_max(values: &mut Array2<f64>) {
    let max = values
        .iter()
        .filter(|x| x.is_finite())
        .fold(f64::NEG_INFINITY, |a, &b| a.max(b));
    if max > 0.0 {
        values.mapv_inplace(|x| x / max);
    }
}

/// The camera's share of the readout row at `step` over the largest camera's share (1 where
/// the row says nothing of the cameras).
pub fn camera_share_factor(ep: &Episode, timeline: &Timeline, camera: &str, step: usize) -> f64 {
    let Some(tokens) = &ep.tokens else { return 1.0 };
    if step >= timeline.steps() {
        return 1.0;
    }
    let row = timeline.rows.row(step);
    let mut per: Vec<(String, f64)> = Vec::new();
    for i in 0..tokens.len().min(row.len()) {
        let cam = &tokens.camera[i];
        if cam.is_empty() || !row[i].is_finite() {
            continue;
        }
        match per.iter_mut().find(|(c, _)| c == cam) {
            Some((_, v)) => *v += row[i],
            None => per.push((cam.clone(), row[i])),
        }
    }
    let max = per.iter().map(|(_, v)| *v).fold(0.0f64, f64::max);
    let mine = per.iter().find(|(c, _)| c == camera).map(|(_, v)| *v);
    match mine {
        Some(v) if max > 0.0 => v / max,
        _ => 1.0,
    }
}

/// The overlay of `source` for `camera` at `step`: the patches from the target's `timeline`,
/// an image-space map of `target` read from the file. `None` where the camera has none (no
/// patch tokens; no map of that method and target), or none of its values is finite.
#[allow(clippy::too_many_arguments)]
pub fn frame_overlay(
    ep: &Episode,
    timeline: Option<&Timeline>,
    source: OverlaySource,
    scale: OverlayScale,
    target: &str,
    camera: &str,
    step: usize,
) -> Result<Option<FrameOverlay>, AnalysisError> {
    let mut values = match source {
        OverlaySource::Patches => match timeline.and_then(|t| patch_values(ep, t, camera, step)) {
            Some(v) => v,
            None => return Ok(None),
        },
        OverlaySource::Spatial(method) => match ep.spatial_map(method, target, camera) {
            Some(map) => ep.read_spatial(map, step)?,
            None => return Ok(None),
        },
    };
    if !values.iter().any(|x| x.is_finite()) {
        return Ok(None);
    }
    // A map that is 0 everywhere is not drawn as if it were a map ([`spatial_zero_why`] says
    // why).
    if matches!(source, OverlaySource::Spatial(_)) && values.iter().all(|&x| x == 0.0 || x.is_nan())
    {
        return Ok(None);
    }
    over_max(&mut values);
    let factor = match (scale, timeline) {
        (OverlayScale::Share, Some(t)) => camera_share_factor(ep, t, camera, step),
        _ => 1.0,
    };
    if factor != 1.0 {
        values.mapv_inplace(|x| x * factor);
    }
    Ok(Some(FrameOverlay {
        camera: camera.to_string(),
        step,
        source,
        scale,
        values,
        factor,
    }))
}

/// Why the image-space map of `method` and `target` over `camera` is not drawn at `step`,
/// where the file has the map and it is 0 at every position: the recorder's finding (attr
/// `degenerate`: Grad-CAM at a spatial softmax's input, ...) or that this step's map is 0.
/// `None` where the map is not 0 everywhere, or the file has none.
pub fn spatial_zero_why(
    ep: &Episode,
    method: &str,
    target: &str,
    camera: &str,
    step: usize,
) -> Option<String> {
    let map = ep.spatial_map(method, target, camera)?;
    let values = ep.read_spatial(map, step).ok()?;
    if !values.iter().all(|&x| x == 0.0 || x.is_nan()) {
        return None;
    }
    spatial_zero_words(ep, method, target, camera)
}

/// The words [`spatial_zero_why`] says for a step where the map is 0 everywhere (the same at
/// every step of a map: an animation keeps room for them), without reading the map.
pub fn spatial_zero_words(
    ep: &Episode,
    method: &str,
    target: &str,
    camera: &str,
) -> Option<String> {
    let map = ep.spatial_map(method, target, camera)?;
    Some(format!(
        "zero everywhere: {}",
        map.degenerate.clone().unwrap_or_else(|| format!(
            "the {method} map of {target} is 0 at every position of this step (the file says no more)"
        ))
    ))
}

/// The patch overlay of `camera` at `step` from `timeline`, scaled to the camera's largest
/// patch ([`OverlayScale::CameraMax`]).
pub fn patch_overlay(
    ep: &Episode,
    timeline: &Timeline,
    camera: &str,
    step: usize,
) -> Option<PatchOverlay> {
    frame_overlay(
        ep,
        Some(timeline),
        OverlaySource::Patches,
        OverlayScale::CameraMax,
        "",
        camera,
        step,
    )
    .ok()
    .flatten()
}

/// The raw relevancy of a camera's patch tokens on the patch grid (two tokens on one patch add
/// up); NaN where no token covers a patch.
fn patch_values(
    ep: &Episode,
    timeline: &Timeline,
    camera: &str,
    step: usize,
) -> Option<Array2<f64>> {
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
                *cell = if cell.is_nan() {
                    row[i]
                } else {
                    *cell + row[i]
                };
                any = true;
            }
        }
    }
    any.then_some(values)
}
