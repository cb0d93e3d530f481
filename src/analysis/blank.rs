//! Why a relevancy map is blank: every readout row all zero. Said on screen and in the figures,
//! since a blank map reads as "nothing mattered" when the rule's clamp is what removed it.

use ndarray::Axis;

use super::{read_step, AnalysisError};
use crate::episode::{Episode, StepAttn};
use crate::relevancy::{Method, Params};

/// Why the map of `target` under `params` is all zero, from step `step`'s tensors.
pub fn why_blank(ep: &Episode, target: &str, params: &Params, step: usize) -> String {
    match diagnose(ep, target, params, step) {
        Ok(s) => s,
        Err(e) => format!("(the step could not be read to say why: {e})"),
    }
}

fn diagnose(
    ep: &Episode,
    target: &str,
    params: &Params,
    step: usize,
) -> Result<String, AnalysisError> {
    if let Method::Precomputed(name) = params.method {
        return Ok(format!(
            "the file's precomputed map {name:?} is 0 everywhere"
        ));
    }
    if params.method == Method::Shapley {
        return Ok(format!(
            "the Shapley values of {target:?} are 0 everywhere: knocking tokens out never moved it"
        ));
    }
    if let Some(why) = reduction_why(target, params) {
        return Ok(why);
    }
    let tensors = read_step(ep, step, target, params)?;
    let layers = |a: &StepAttn| match a {
        StepAttn::SelfAttn(a) => a.clone(),
        StepAttn::EncDec { decoder, .. } => decoder.clone(),
    };
    let a = layers(&tensors.attn);
    let g = tensors.grad.as_ref().map(layers);
    let l = a.shape()[0];
    let layer = super::views::resolve_layer(params.layer, l).unwrap_or(l.saturating_sub(1));
    Ok(match (params.method, g) {
        (Method::Shapley, _) => format!("the Shapley values of {target:?} are 0 everywhere"),
        (Method::Precomputed(name), _) => {
            format!("the file's precomputed map {name:?} is 0 everywhere")
        }
        (Method::Raw | Method::Rollout, _) => {
            format!("the attention itself is 0 on the readout's row at layer {layer}, step {step}")
        }
        (_, None) => format!("the file has no gradient of {target:?}"),
        (_, Some(g)) if g.iter().all(|&x| x == 0.0) => format!(
            "the gradient of {target:?} is 0 everywhere at step {step} (a target that does not \
             depend on the attention, or a degenerate one: see the episode panel)"
        ),
        (Method::GradCam, Some(g)) => {
            let w: Vec<f64> = g
                .index_axis(Axis(0), layer)
                .outer_iter()
                .map(|h| h.mean().unwrap_or(0.0))
                .collect();
            if w.iter().all(|&x| x <= 0.0) {
                let shown: Vec<String> = w.iter().map(|x| format!("{x:.2e}")).collect();
                format!(
                    "every head's mean gradient is ≤ 0 at layer {layer} (w = [{}]): Grad-CAM \
                     clamps the weighted sum of attention to 0",
                    shown.join(", ")
                )
            } else {
                format!(
                    "the heads' gradient-weighted attention sums to ≤ 0 on the readout's row at \
                     layer {layer}: Grad-CAM clamps it to 0"
                )
            }
        }
        (Method::GradSam, Some(g)) => {
            let positive = g.iter().filter(|&&x| x > 0.0).count();
            if positive == 0 {
                format!(
                    "∇A ≤ 0 at every entry of every layer at step {step}: Grad-SAM keeps only \
                     the positive gradient"
                )
            } else {
                format!(
                    "∇A is positive at {positive} entries, none of them on the readout's row \
                     with attention on it"
                )
            }
        }
        (
            Method::AttCat | Method::ValueNorm | Method::AttnLrp | Method::CpLrp | Method::IntGrad,
            _,
        ) => reduction_why(target, params).unwrap_or_default(),
        (Method::Chefer | Method::GradRollout, Some(g)) => {
            let positive = (&a * &g).iter().filter(|&&x| x > 0.0).count();
            if positive == 0 {
                format!(
                    "∇A ⊙ A ≤ 0 at every entry of every layer at step {step}: the rule's clamp \
                     leaves nothing (the gradient is negative wherever attention is)"
                )
            } else {
                format!(
                    "∇A ⊙ A is positive at {positive} entries, none of them on a path to the \
                     readout: nothing reaches its row"
                )
            }
        }
    })
}

/// Why a map of the recorder's reductions or stored attributions is all zero.
fn reduction_why(target: &str, params: &Params) -> Option<String> {
    Some(match params.method {
        Method::AttnLrp | Method::CpLrp | Method::IntGrad => format!(
            "the file's {} relevance of {target:?} is 0 at every token and step",
            params.method.name()
        ),
        Method::ValueNorm => format!(
            "the recorder's value norms are 0 on the readout's row at layer {} (the values or \
             the output projection are 0)",
            params.layer
        ),
        Method::AttCat => format!(
            "the recorder's block gradient x input of {target:?} is 0 at every token and layer, \
             or no attention reaches the tokens where it is not (the target does not depend on \
             the token vectors, or a degenerate one)"
        ),
        _ => return None,
    })
}
