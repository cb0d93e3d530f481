//! What the files are called, and how a figure names its episode and step: every name is built
//! here.

use crate::analysis::views::Stack;
use crate::episode::Episode;
use crate::relevancy::{Method, Params};

/// A name part safe in a file name.
pub(crate) fn safe(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// `stepNNNN`: the step zero-padded to 4 digits, or to the digits of the last step.
pub fn step_part(step: usize, steps: usize) -> String {
    let w = steps.saturating_sub(1).to_string().len().max(4);
    format!("step{step:0w$}")
}

/// What a relevancy figure shows: `<target>_<method>[_<heads>]` or `<method>` (see the module
/// docs).
pub fn relevancy_key(target: &str, params: &Params) -> String {
    let m = params.method.name();
    match params.method {
        Method::Chefer => format!("{}_{m}_{}", safe(target), params.heads.name()),
        Method::GradRollout
        | Method::GradCam
        | Method::GradSam
        | Method::AttCat
        | Method::AttnLrp
        | Method::CpLrp
        | Method::IntGrad => format!("{}_{m}", safe(target)),
        Method::Raw | Method::Rollout | Method::ValueNorm => m.to_string(),
        Method::Precomputed(name) => format!("precomputed_{}", safe(name)),
        Method::Shapley => format!("{}_shapley", safe(target)),
    }
}

/// The file stem of a heatmap.
pub fn heatmap_stem(target: &str, params: &Params, step: usize, steps: usize) -> String {
    format!(
        "heatmap_{}_{}",
        relevancy_key(target, params),
        step_part(step, steps)
    )
}

pub(crate) fn step_desc(ep: &Episode, step: usize) -> String {
    match ep.t.get(step) {
        Some(t) => format!("step {step} (t={t})"),
        None => format!("step {step}"),
    }
}

/// An attention figure's file stem: `attention_layer<K>_head<H>` for a single-stream model,
/// `attention_<stack>_layer<K>_head<H>` for each stack of an encoder-decoder one.
pub fn attention_stem(
    stack: Stack,
    layer: usize,
    head: Option<usize>,
    step: usize,
    steps: usize,
) -> String {
    let h = head.map(|h| h.to_string()).unwrap_or_else(|| "mean".into());
    let s = match stack {
        Stack::SelfAttn => String::new(),
        other => format!("{}_", other.name()),
    };
    format!(
        "attention_{s}layer{layer}_head{h}_{}",
        step_part(step, steps)
    )
}

/// A spatial frame's file stem: `frame_<camera>_spatial_<target>_stepNNNN` for the default
/// method (`grad_x_act`), `frame_<camera>_spatial_<method>_<target>_stepNNNN` for the others.
pub fn spatial_stem(camera: &str, method: &str, target: &str, step: usize, steps: usize) -> String {
    let m = if method == "grad_x_act" {
        String::new()
    } else {
        format!("{}_", safe(method))
    };
    format!(
        "frame_{}_spatial_{m}{}_{}",
        safe(camera),
        safe(target),
        step_part(step, steps)
    )
}

/// How a figure names its episode: the file name (with `#demo_<i>`), not the whole path, so a
/// figure reads the same wherever the file lives.
pub(crate) fn figure_name(ep: &Episode) -> String {
    let base = ep
        .path
        .file_name()
        .map(|f| f.to_string_lossy().into_owned())
        .unwrap_or_else(|| ep.address.clone());
    match ep.address.rsplit_once('#') {
        Some((_, frag)) if ep.kind != crate::episode::Kind::Episode => format!("{base}#{frag}"),
        _ => base,
    }
}
