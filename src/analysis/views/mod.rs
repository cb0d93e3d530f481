//! View models: what each thing shown is, computed once. The terminal app's screens, the
//! figures, `print` and the JSON reports all take these and only draw or serialise them, so a
//! screen and a figure of the same step never disagree.
//!
//! - [`heatmap`]: rows (tokens or groups) x steps, normalised, the readout row marked;
//! - [`shares`]: the share plot's lines, the share of each input group over steps;
//! - [`overlay`]: patch relevancy laid over a camera frame (one scaling rule);
//! - [`attention`]: one layer and head of a stack, with its own row and column labels;
//! - [`readout_rows`]: a step's readout rows per target and method;
//! - [`format`]: numbers and words (fitted text, outcomes, ranks and gaps, folded metadata) as
//!   every screen, figure and report writes them.

pub mod attention;
pub mod format;
pub mod heatmap;
pub mod overlay;
pub mod readout_rows;
pub mod shares;

pub use attention::{
    attention_matrix, resolve_layer, stacks, AttentionChoice, AttentionMatrix, Stack, StackInfo,
};
pub use heatmap::{Heatmap, Rows};
pub use overlay::{
    frame_overlay, patch_overlay, spatial_zero_why, spatial_zero_words, FrameOverlay, OverlayScale,
    OverlaySource, PatchOverlay,
};
pub use readout_rows::{readout_rows, ReadoutRow};
pub use shares::ShareLines;

use crate::relevancy::{Method, Params};

/// What a map is, in words: `target action · method chefer · heads mean` (the target only
/// where the method uses one; the one parameter besides the method that changes it).
pub fn describe(target: &str, params: &Params) -> String {
    let s = describe_params(params);
    if params.method.per_target() {
        format!("target {target} · {s}")
    } else {
        s
    }
}

/// [`describe`] without the target: `method chefer · heads mean` (the terminal's header, over
/// heatmaps of several targets).
pub fn describe_params(params: &Params) -> String {
    let mut s = format!("method {}", params.method.name());
    match params.method {
        Method::Chefer => s += &format!(" · heads {}", params.heads.name()),
        Method::Rollout => s += &format!(" · fusion {}", params.fusion.name()),
        Method::Raw | Method::GradCam | Method::ValueNorm => {
            s += &format!(" · layer {}", params.layer)
        }
        Method::GradRollout | Method::GradSam => {}
        Method::AttCat => s += " (|value|; the recorder's block gradient x input)",
        Method::AttnLrp | Method::CpLrp | Method::IntGrad => {
            s += " (|value|, by the recorder's replay, from the file)"
        }
        Method::Precomputed(_) => s += " (precomputed, from the file)",
        Method::Shapley => s += " (|Shapley value| by knockout, from the file)",
    }
    if params.start_layer != 0
        && matches!(
            params.method,
            Method::Chefer | Method::Rollout | Method::GradRollout
        )
    {
        s += &format!(" · from layer {}", params.start_layer);
    }
    s
}
