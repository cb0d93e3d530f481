//! The map of chosen steps, as `attnscope relevancy` asks for them: each step's readout row (or
//! its whole relevancy matrix), read in blocks and computed on worker threads, or read from
//! the file where the map is precomputed. A step the core refuses is a result of its own, with
//! why; the others go on.

use serde::Serialize;

use super::{
    block_row, full_matrix, map_steps, map_steps_streamed, readout, step_row, AnalysisError,
};
use crate::episode::Episode;
use crate::relevancy::{Method, Params};

/// What one step gave.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum StepResult {
    /// The readout row, its own entry 0.
    Row(Vec<f64>),
    /// The whole matrix, untouched (`--full`).
    Matrix(Vec<Vec<f64>>),
    /// Why the core refused the step (NaN or Inf in the attention, ...).
    Invalid(String),
}

/// One step's map.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepMap {
    pub step: usize,
    pub t: Option<i64>,
    /// The valid tokens, where the step has fewer than the file declares.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub n_tokens: Option<usize>,
    /// The tokens this step lacks (`token_mask`): their entries are 0 by construction.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub absent: Vec<usize>,
    #[serde(flatten)]
    pub result: StepResult,
}

/// The tokens step `s` lacks (`token_mask`).
fn absent(ep: &Episode, s: usize, n: usize) -> Vec<usize> {
    match &ep.token_mask {
        Some(_) => (0..n).filter(|&i| !ep.has_token(s, i)).collect(),
        None => Vec::new(),
    }
}

/// The map of `target` by `params` at each of `steps` (checked by the caller: see
/// [`super::request`]): the readout row, or with `full` the whole matrix. `progress(done,
/// total)` is called as steps finish.
pub fn step_maps(
    ep: &Episode,
    target: &str,
    params: &Params,
    steps: &[usize],
    full: bool,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<StepMap>, AnalysisError> {
    let ro = readout(ep).ok_or_else(|| AnalysisError::NoAttention {
        address: ep.address.clone(),
    })?;
    let n_declared = ep.tokens.as_ref().map(|t| t.len()).unwrap_or(0);
    if params.method.is_precomputed() || params.method.needs_reduction() {
        return precomputed_maps(ep, target, params, steps, full, &mut progress);
    }
    if ep.layout.is_none() {
        return Err(AnalysisError::NoAttention {
            address: ep.address.clone(),
        });
    }
    // A reduced recording's rows, where it holds them (the rows only: a full matrix needs the
    // step's tensors).
    if !full {
        if let Some(Err(e)) = super::reduced::reduced_family(ep, target, params, &ro) {
            return Err(e);
        }
    }
    if !full && super::reduced::reduced_family(ep, target, params, &ro).is_some() {
        return reduced_maps(ep, target, params, steps, &ro, n_declared, &mut progress);
    }
    let grads: Vec<&str> = if params.method.needs_grad() {
        vec![target]
    } else {
        Vec::new()
    };
    let grad = params.method.needs_grad().then_some(0);
    // A reduced recording computes from the steps that keep their full tensors only.
    let with_full: Vec<usize> = steps.iter().copied().filter(|&s| ep.has_full(s)).collect();
    if with_full.is_empty() && !steps.is_empty() {
        let what = if full {
            "the whole relevancy matrix (--full)".to_string()
        } else {
            format!(
                "{} for readout {}",
                super::views::describe(target, params),
                ro.label
            )
        };
        return Err(AnalysisError::NotHeld {
            address: ep.address.clone(),
            what,
            no_full: ep.no_full_words(steps),
            held: super::reduced::held(ep, ro.index),
        });
    }
    let compute = |block: &crate::episode::StepBlock, i: usize| {
        let nt = block.n_tokens[i];
        let n = (nt != n_declared).then_some(nt);
        let r = if full {
            full_matrix(&block.tensors(i, grad), params)
                .map(|m| StepResult::Matrix(m.rows().into_iter().map(|r| r.to_vec()).collect()))
        } else {
            block_row(block, i, grad, params, &ro).map(|r| StepResult::Row(r.to_vec()))
        };
        match r {
            Ok(r) => (n, r),
            Err(AnalysisError::Step { error, .. }) => {
                (None, StepResult::Invalid(error.to_string()))
            }
            Err(other) => (None, StepResult::Invalid(other.to_string())),
        }
    };
    let computed = if !full && super::step::streams_steps(ep, params) {
        // π0-size steps: each read a run of layers at a time, never whole (the whole-step way
        // where that path does not apply).
        let streamed = |s| match super::step::streamed_row(ep, s, target, params, &ro) {
            Some(Ok(row)) => {
                let n = ep.layout.and_then(|l| match l {
                    crate::episode::Layout::SelfAttn { n, .. } => (n != n_declared).then_some(n),
                    _ => None,
                });
                Ok(Some((n, StepResult::Row(row.to_vec()))))
            }
            Some(Err(AnalysisError::Step { error, .. })) => {
                Ok(Some((None, StepResult::Invalid(error.to_string()))))
            }
            Some(Err(other)) => Err(other),
            None => Ok(None),
        };
        map_steps_streamed(ep, &grads, &with_full, compute, streamed, |d, t| {
            progress(d, t);
            true
        })?
        .expect("never stopped")
    } else {
        map_steps(ep, &grads, &with_full, compute, |d, t| {
            progress(d, t);
            true
        })?
        .expect("never stopped")
    };
    let mut computed = computed.into_iter();
    Ok(steps
        .iter()
        .map(|&s| {
            let (n_tokens, result) = if ep.has_full(s) {
                computed.next().expect("a result per step with full tensors")
            } else {
                (
                    None,
                    StepResult::Invalid(format!(
                        "no full tensors at this step ({}), and the reduced rows do not hold this map",
                        ep.kept_words()
                    )),
                )
            };
            StepMap {
                step: s,
                t: ep.t.get(s).copied(),
                n_tokens,
                absent: absent(ep, s, n_declared),
                result,
            }
        })
        .collect())
}

/// The steps of a map the file holds (`relevancy/<name>`, the Shapley values), as it holds
/// them.
fn precomputed_maps(
    ep: &Episode,
    target: &str,
    params: &Params,
    steps: &[usize],
    full: bool,
    progress: &mut impl FnMut(usize, usize),
) -> Result<Vec<StepMap>, AnalysisError> {
    let n_declared = ep.tokens.as_ref().map(|t| t.len()).unwrap_or(0);
    let mut out = Vec::with_capacity(steps.len());
    let precomputed_full = match (params.method, full) {
        (Method::Precomputed(name), true) => Some(ep.read_precomputed(name)?.data),
        _ => None,
    };
    // The rows of the methods over the reductions and of the replay's attributions: computed
    // (or read) once for every step asked.
    let whole: Option<super::extra::RowsWhy> = match params.method {
        Method::AttCat => Some(super::extra::attcat_rows(ep, target)?),
        m if m == Method::ValueNorm || m.is_attribution() => {
            super::extra::held_rows(ep, target, params)?.map(|(r, _)| (r, Vec::new()))
        }
        _ => None,
    };
    for &s in steps {
        let computed = match &precomputed_full {
            _ if full && (params.method == Method::Shapley || whole.is_some()) => Ok((
                None,
                StepResult::Invalid(format!(
                    "{} is one value per token: rows only, no full matrix",
                    params.method.name()
                )),
            )),
            _ if whole.is_some() => {
                let (rows, invalid) = whole.as_ref().expect("checked");
                match invalid.iter().find(|(t, _)| *t == s) {
                    Some((_, why)) => Ok((None, StepResult::Invalid(why.clone()))),
                    None => Ok((None, StepResult::Row(rows.row(s).to_vec()))),
                }
            }
            _ if full && params.method == Method::Shapley => Ok((
                None,
                StepResult::Invalid(
                    "the Shapley values are one value per token: rows only, no full matrix".into(),
                ),
            )),
            Some(d) if d.ndim() == 3 => {
                let m = d.index_axis(ndarray::Axis(0), s);
                let rows = m
                    .outer_iter()
                    .map(|r| r.iter().copied().collect())
                    .collect();
                Ok((None, StepResult::Matrix(rows)))
            }
            Some(d) => Ok((
                None,
                StepResult::Invalid(format!(
                    "the precomputed map {:?} is {:?}: rows only, no full matrix",
                    params.method.name(),
                    d.shape()
                )),
            )),
            None => step_row(ep, s, target, params).map(|r| (None, StepResult::Row(r.to_vec()))),
        };
        let (n_tokens, result) = match computed {
            Ok(x) => x,
            Err(AnalysisError::Step { error, .. }) => {
                (None, StepResult::Invalid(error.to_string()))
            }
            Err(e) => return Err(e),
        };
        out.push(StepMap {
            step: s,
            t: ep.t.get(s).copied(),
            n_tokens,
            absent: absent(ep, s, n_declared),
            result,
        });
        progress(out.len(), steps.len());
    }
    Ok(out)
}

/// [`step_maps`] from a reduced recording's rows: read once, whole.
fn reduced_maps(
    ep: &Episode,
    target: &str,
    params: &Params,
    steps: &[usize],
    ro: &super::Readout,
    n_declared: usize,
    progress: &mut impl FnMut(usize, usize),
) -> Result<Vec<StepMap>, AnalysisError> {
    let (rows, invalid) = super::reduced::reduced_rows(ep, target, params, ro)
        .expect("the caller checked the family is held")?;
    let out = steps
        .iter()
        .map(|&s| {
            let result = match invalid.iter().find(|(t, _)| *t == s) {
                Some((_, why)) => StepResult::Invalid(why.clone()),
                None => StepResult::Row(rows.row(s).to_vec()),
            };
            let nt = ep.n_tokens.as_ref().and_then(|v| v.get(s)).copied();
            StepMap {
                step: s,
                t: ep.t.get(s).copied(),
                n_tokens: nt.filter(|&n| n != n_declared),
                absent: absent(ep, s, n_declared),
                result,
            }
        })
        .collect();
    progress(steps.len(), steps.len());
    Ok(out)
}
