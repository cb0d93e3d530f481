//! `attnscope relevancy`: the readout row (or the whole matrix) at each step asked for.

use serde::Serialize;

use crate::analysis::{
    block_row, full_matrix, map_steps, query_labels, readout, step_row, token_labels, AnalysisError,
};
use crate::episode::Episode;
use crate::relevancy::{Fusion, Heads, Method, Params};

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

/// One step of the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RelevancyStep {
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

/// The report: the parameters, what is explained, and a result per step.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RelevancyReport {
    pub method: Method,
    pub heads: Heads,
    pub fusion: Fusion,
    pub start_layer: i64,
    pub layer: i64,
    /// `None` for methods without a gradient.
    pub target: Option<String>,
    pub readout: usize,
    pub readout_label: String,
    /// The columns: the tokens' labels as the file gives them.
    pub tokens: Vec<String>,
    /// The columns as the screens and figures show them (`label[-k]` for earlier steps).
    #[serde(skip)]
    pub shown: Vec<String>,
    /// The rows of a full matrix (the decoder queries of an encoder-decoder model).
    #[serde(skip)]
    pub queries: Vec<String>,
    pub steps: Vec<RelevancyStep>,
}

impl RelevancyReport {
    /// Computes `steps` of `ep` (checked by the caller) with `params` for `target`.
    pub fn new(
        ep: &Episode,
        target: &str,
        params: &Params,
        steps: &[usize],
        full: bool,
    ) -> Result<RelevancyReport, AnalysisError> {
        Self::new_with(ep, target, params, steps, full, |_, _| {})
    }

    /// [`RelevancyReport::new`], the steps read in blocks and computed on worker threads,
    /// `progress(done, total)` called as they finish.
    pub fn new_with(
        ep: &Episode,
        target: &str,
        params: &Params,
        steps: &[usize],
        full: bool,
        mut progress: impl FnMut(usize, usize),
    ) -> Result<RelevancyReport, AnalysisError> {
        let ro = readout(ep).ok_or_else(|| AnalysisError::NoAttention {
            address: ep.address.clone(),
        })?;
        let shown = token_labels(ep);
        let tokens: Vec<String> = ep
            .tokens
            .as_ref()
            .map(|t| t.label.clone())
            .unwrap_or_default();
        let out = if params.method.is_precomputed() {
            Self::precomputed_steps(ep, target, params, steps, full, &tokens, &mut progress)?
        } else {
            if ep.layout.is_none() {
                return Err(AnalysisError::NoAttention {
                    address: ep.address.clone(),
                });
            }
            let grads: Vec<&str> = if params.method.needs_grad() {
                vec![target]
            } else {
                Vec::new()
            };
            let grad = params.method.needs_grad().then_some(0);
            let n_declared = tokens.len();
            let computed = map_steps(
                ep,
                &grads,
                steps,
                |block, i| {
                    let nt = block.n_tokens[i];
                    let n = (nt != n_declared).then_some(nt);
                    let r = if full {
                        full_matrix(&block.tensors(i, grad), params).map(|m| {
                            StepResult::Matrix(m.rows().into_iter().map(|r| r.to_vec()).collect())
                        })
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
                },
                |d, t| {
                    progress(d, t);
                    true
                },
            )?
            .expect("never stopped");
            let out = steps
                .iter()
                .zip(computed)
                .map(|(&s, (n_tokens, result))| RelevancyStep {
                    step: s,
                    t: ep.t.get(s).copied(),
                    n_tokens,
                    absent: match &ep.token_mask {
                        Some(_) => (0..tokens.len()).filter(|&i| !ep.has_token(s, i)).collect(),
                        None => Vec::new(),
                    },
                    result,
                })
                .collect();
            out
        };
        Ok(RelevancyReport {
            method: params.method,
            heads: params.heads,
            fusion: params.fusion,
            start_layer: params.start_layer,
            layer: params.layer,
            target: params.method.per_target().then(|| target.to_string()),
            readout: ro.index,
            readout_label: ro.label,
            tokens,
            shown,
            queries: query_labels(ep),
            steps: out,
        })
    }

    /// The steps of a precomputed map (`relevancy/<name>`), as the file holds them.
    fn precomputed_steps(
        ep: &Episode,
        target: &str,
        params: &Params,
        steps: &[usize],
        full: bool,
        tokens: &[String],
        progress: &mut impl FnMut(usize, usize),
    ) -> Result<Vec<RelevancyStep>, AnalysisError> {
        let mut out = Vec::with_capacity(steps.len());
        let precomputed_full = match (params.method, full) {
            (Method::Precomputed(name), true) => Some(ep.read_precomputed(name)?.data),
            _ => None,
        };
        for &s in steps {
            let computed = match &precomputed_full {
                _ if full && params.method == Method::Shapley => Ok((
                    None,
                    StepResult::Invalid(
                        "the Shapley values are one value per token: rows only, no full matrix"
                            .into(),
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
                None => {
                    step_row(ep, s, target, params).map(|r| (None, StepResult::Row(r.to_vec())))
                }
            };
            let (n_tokens, result) = match computed {
                Ok(x) => x,
                Err(AnalysisError::Step { error, .. }) => {
                    (None, StepResult::Invalid(error.to_string()))
                }
                Err(e) => return Err(e),
            };
            let absent = match &ep.token_mask {
                Some(_) => (0..tokens.len()).filter(|&i| !ep.has_token(s, i)).collect(),
                None => Vec::new(),
            };
            out.push(RelevancyStep {
                step: s,
                t: ep.t.get(s).copied(),
                n_tokens,
                absent,
                result,
            });
            progress(out.len(), steps.len());
        }
        Ok(out)
    }

    /// The steps the core refused, with why.
    pub fn invalid(&self) -> impl Iterator<Item = (usize, &str)> {
        self.steps.iter().filter_map(|s| match &s.result {
            StepResult::Invalid(e) => Some((s.step, e.as_str())),
            _ => None,
        })
    }

    /// A table: a row per step under the token labels, or each step's matrix.
    pub fn text(&self) -> String {
        let widths: Vec<usize> = self.shown.iter().map(|l| l.len().max(10)).collect();
        let header = |labels: &[String]| -> String {
            labels
                .iter()
                .zip(&widths)
                .map(|(l, w)| format!(" {l:>w$}"))
                .collect()
        };
        let mut text = format!(
            "method {} · heads {} · target {} · readout {} ({})\n",
            self.method.name(),
            self.heads.name(),
            self.target.as_deref().unwrap_or("-"),
            self.readout_label,
            self.readout
        );
        let full = self
            .steps
            .iter()
            .any(|s| matches!(s.result, StepResult::Matrix(_)));
        if !full {
            text += &format!("{:>6}{}\n", "step", header(&self.shown));
        }
        for s in &self.steps {
            match &s.result {
                StepResult::Row(row) => {
                    text += &format!("{:>6}{}\n", s.step, fmt_row(&widths, row, &s.absent))
                }
                StepResult::Matrix(m) => {
                    text += &format!("step {}\n", s.step);
                    let lw = self.queries.iter().map(|l| l.len()).max().unwrap_or(4);
                    text += &format!("{:>lw$}{}\n", "", header(&self.shown));
                    for (i, r) in m.iter().enumerate() {
                        let label = self
                            .queries
                            .get(i)
                            .cloned()
                            .unwrap_or_else(|| i.to_string());
                        text += &format!("{label:>lw$}{}\n", fmt_row(&widths, r, &[]));
                    }
                }
                StepResult::Invalid(msg) => text += &format!("{:>6} invalid: {msg}\n", s.step),
            }
        }
        text
    }
}

/// One row of numbers under the labels; columns past the row (padding at steps with fewer
/// tokens, `n_tokens`) and `absent` tokens (`token_mask`) show as `-`.
fn fmt_row(widths: &[usize], row: &[f64], absent: &[usize]) -> String {
    widths
        .iter()
        .enumerate()
        .map(|(i, w)| match row.get(i) {
            Some(x) if !absent.contains(&i) => format!(" {:>w$.6}", x, w = *w),
            _ => format!(" {:>w$}", "-", w = *w),
        })
        .collect()
}
