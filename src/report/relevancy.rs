//! `attnscope relevancy`: the readout row (or the whole matrix) at each step asked for.

use serde::Serialize;

pub use crate::analysis::StepResult;
use crate::analysis::{query_labels, readout, token_labels, AnalysisError, StepMap};
use crate::episode::Episode;
use crate::relevancy::{Fusion, Heads, Method, Params};

/// One step of the report (computed by [`crate::analysis::step_maps`]).
pub type RelevancyStep = StepMap;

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
    /// The report of the maps `analysis` computed for `steps` of `ep` (see
    /// [`crate::analysis::step_maps`]) with `params` for `target`.
    pub fn new(
        ep: &Episode,
        target: &str,
        params: &Params,
        steps: Vec<StepMap>,
    ) -> Result<RelevancyReport, AnalysisError> {
        let ro = readout(ep).ok_or_else(|| AnalysisError::NoAttention {
            address: ep.address.clone(),
        })?;
        Ok(RelevancyReport {
            method: params.method,
            heads: params.heads,
            fusion: params.fusion,
            start_layer: params.start_layer,
            layer: params.layer,
            target: params.method.per_target().then(|| target.to_string()),
            readout: ro.index,
            readout_label: ro.label,
            tokens: ep
                .tokens
                .as_ref()
                .map(|t| t.label.clone())
                .unwrap_or_default(),
            shown: token_labels(ep),
            queries: query_labels(ep),
            steps,
        })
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
