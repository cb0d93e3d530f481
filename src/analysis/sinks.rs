//! Attention sinks: tokens that take most of the attention at most layers (the first token of
//! an LLM or VLM trunk, a `<bos>`, a register), whatever the input. A sink's share of a readout
//! row says little about what the policy used, and it hides the rest of the row; the sink
//! report names them, and [`drop_tokens`] leaves them out of the rows and renormalises, giving
//! the mass left out as a number.
//!
//! What a token receives at a layer: the mean over heads and over the step's present query
//! tokens of its attention column ([`crate::relevancy::reduce::received`], `[L, N]`, each layer
//! summing to 1), from the file's `steps/reduced/received` where it has it, from the full
//! tensors otherwise; averaged over the steps examined. A token is a sink where it receives at
//! least `share` of the attention at more than half of the layers.

use ndarray::{Array1, Array2};

use super::{map_steps, AnalysisError};
use crate::episode::{Episode, StepAttn, StepRef};
use crate::relevancy::reduce::received;
use crate::relevancy::RelevancyError;

/// The share of a layer's attention a token must receive, at most layers, to be a sink, by
/// default: far above an even share (1/N), below the 0.5 to 0.9 the first token takes in the
/// trunks users report sinks in.
pub const DEFAULT_SHARE: f64 = 0.25;

/// How many tokens the report lists besides the sinks (the ones that receive most).
pub const TOP: usize = 5;

/// One token of the report.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SinkToken {
    pub index: usize,
    pub label: String,
    /// The layers at which it receives at least the report's share (mean over the steps).
    pub layers: Vec<usize>,
    /// What it receives, mean over the layers and the steps.
    pub mean: f64,
    /// What it receives at each layer, mean over the steps.
    pub per_layer: Vec<f64>,
}

/// The sink report of an episode's steps.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SinkReport {
    pub address: String,
    /// The steps examined (those with `received` or their full tensors).
    pub steps: Vec<usize>,
    pub layers: usize,
    pub share: f64,
    /// Where the values came from: `reduced` (`steps/reduced/received`) or `full tensors`.
    pub source: String,
    /// The sinks, most received first.
    pub sinks: Vec<SinkToken>,
    /// The tokens that receive most, sinks or not ([`TOP`] besides the sinks).
    pub top: Vec<SinkToken>,
}

impl SinkReport {
    /// The sinks' token indices.
    pub fn indices(&self) -> Vec<usize> {
        self.sinks.iter().map(|s| s.index).collect()
    }

    /// The report as text.
    pub fn text(&self) -> String {
        let mut out = format!(
            "{}: the attention each token receives (mean over heads and queries) at each of {} \
             layers, mean over {} step{} ({})\n",
            self.address,
            self.layers,
            self.steps.len(),
            if self.steps.len() == 1 { "" } else { "s" },
            self.source
        );
        if self.sinks.is_empty() {
            out += &format!(
                "no sinks: no token receives >= {:.2} of the attention at more than half of the \
                 layers\n",
                self.share
            );
        } else {
            out += &format!(
                "sinks (>= {:.2} of the attention at more than half of the layers):\n",
                self.share
            );
            for s in &self.sinks {
                out += &line(s, self.layers);
            }
        }
        out += "received most:\n";
        for s in &self.top {
            out += &line(s, self.layers);
        }
        out
    }
}

fn line(s: &SinkToken, layers: usize) -> String {
    format!(
        "  {:>5}  {:<24} mean {:.3}  >= share at {:>2}/{} layers  max {:.3}\n",
        s.index,
        s.label,
        s.mean,
        s.layers.len(),
        layers,
        s.per_layer.iter().copied().fold(0.0, f64::max)
    )
}

/// What each token receives at each layer, `[L, N]`, mean over `steps` (those that hold it:
/// the reduced `received`, or the full tensors), with the steps used and where it came from.
pub fn mean_received(
    ep: &Episode,
    steps: &[usize],
) -> Result<(Array2<f64>, Vec<usize>, &'static str), AnalysisError> {
    let n = ep.tokens.as_ref().map_or(0, |t| t.len());
    if ep.decoder_tokens.is_some() || n == 0 {
        return Err(AnalysisError::Step {
            step: steps.first().copied().unwrap_or(0),
            error: RelevancyError::Shape {
                what: "sinks".into(),
                detail: "the sink report is of single-stream attention (tokens attending to \
                         tokens); this episode has none"
                    .into(),
            },
        });
    }
    let reduced = ep.reduced.as_ref().is_some_and(|r| r.received);
    let mut sum: Option<Array2<f64>> = None;
    let mut used = Vec::new();
    let mut add = |a: Array2<f64>, s: usize, used: &mut Vec<usize>| {
        match &mut sum {
            None => sum = Some(a),
            Some(x) => *x += &a,
        }
        used.push(s);
    };
    if reduced {
        for &s in steps {
            let a = ep.read_reduced_step("received", s)?;
            let a = a
                .into_dimensionality::<ndarray::Ix2>()
                .map_err(|e| AnalysisError::Step {
                    step: s,
                    error: RelevancyError::Shape {
                        what: "steps/reduced/received".into(),
                        detail: e.to_string(),
                    },
                })?;
            if a.iter().all(|x| x.is_finite()) {
                add(a, s, &mut used);
            }
        }
    } else {
        let full: Vec<usize> = steps.iter().copied().filter(|&s| ep.has_full(s)).collect();
        let got = map_steps(
            ep,
            &[],
            &full,
            |block, i| -> Result<Array2<f64>, RelevancyError> {
                let present = block.present[i].as_deref();
                if let Some(idx) = block.cut_tokens(i) {
                    let cut = match block.step(i, None) {
                        StepRef::F16(a, _) => received(a, None),
                        StepRef::F32(a, _) => received(a, None),
                        StepRef::F64(a, _) => received(a, None),
                        StepRef::Tensors(..) => unreachable!("only single-stream blocks are cut"),
                    }?;
                    let mut out = Array2::zeros((cut.nrows(), block.n_tokens[i]));
                    for (j, &t) in idx.iter().enumerate() {
                        out.column_mut(t).assign(&cut.column(j));
                    }
                    return Ok(out);
                }
                match block.step(i, None) {
                    StepRef::F16(a, _) => received(a, present),
                    StepRef::F32(a, _) => received(a, present),
                    StepRef::F64(a, _) => received(a, present),
                    StepRef::Tensors(StepAttn::SelfAttn(a), _) => received(a.view(), present),
                    StepRef::Tensors(..) => Err(RelevancyError::Shape {
                        what: "sinks".into(),
                        detail: "an encoder-decoder step".into(),
                    }),
                }
            },
            |_, _| true,
        )?
        .unwrap_or_default();
        for (&s, r) in full.iter().zip(got) {
            // A step whose attention holds a NaN or Inf adds nothing (the core refused it).
            if let Ok(mut a) = r {
                if a.ncols() < n {
                    let mut wide = Array2::zeros((a.nrows(), n));
                    wide.slice_mut(ndarray::s![.., ..a.ncols()]).assign(&a);
                    a = wide;
                }
                add(a, s, &mut used);
            }
        }
    }
    let Some(mut sum) = sum else {
        if reduced || steps.iter().any(|&s| ep.has_full(s)) {
            // Rows or tensors there were, but none finite.
            return Err(AnalysisError::Refused {
                step: steps.first().copied().unwrap_or(0),
                reason: format!(
                    "the attention each token receives holds NaN or Inf at every step asked for ({} steps, from {})",
                    steps.len(),
                    if reduced { "steps/reduced/received" } else { "the full tensors" }
                ),
            });
        }
        return Err(AnalysisError::NotHeld {
            address: ep.address.clone(),
            what: "the attention each token receives (the sink report)".into(),
            no_full: ep.no_full_words(steps),
            held: "no steps/reduced/received".into(),
        });
    };
    sum /= used.len() as f64;
    Ok((
        sum,
        used,
        if reduced {
            "steps/reduced/received"
        } else {
            "full tensors"
        },
    ))
}

/// The sink report of `steps` at `share` ([`DEFAULT_SHARE`]).
pub fn sink_report(ep: &Episode, steps: &[usize], share: f64) -> Result<SinkReport, AnalysisError> {
    let (mean, used, source) = mean_received(ep, steps)?;
    Ok(report_of(ep, &mean, used, source, share))
}

fn report_of(
    ep: &Episode,
    mean: &Array2<f64>,
    steps: Vec<usize>,
    source: &str,
    share: f64,
) -> SinkReport {
    let labels = super::token_labels(ep);
    let (l, n) = mean.dim();
    let token = |j: usize| {
        let per_layer: Vec<f64> = mean.column(j).to_vec();
        SinkToken {
            index: j,
            label: labels.get(j).cloned().unwrap_or_default(),
            layers: (0..l).filter(|&k| per_layer[k] >= share).collect(),
            mean: per_layer.iter().sum::<f64>() / l.max(1) as f64,
            per_layer,
        }
    };
    let mut all: Vec<SinkToken> = (0..n).map(token).collect();
    all.sort_by(|a, b| b.mean.total_cmp(&a.mean).then(a.index.cmp(&b.index)));
    let sinks: Vec<SinkToken> = all
        .iter()
        .filter(|t| 2 * t.layers.len() > l)
        .cloned()
        .collect();
    let top = all.into_iter().take(sinks.len() + TOP).collect();
    SinkReport {
        address: ep.address.clone(),
        steps,
        layers: l,
        share,
        source: source.to_string(),
        sinks,
        top,
    }
}

/// Leaves `tokens` out of every row of `rows` (`[T, N]`) and renormalises: their entries set to
/// 0, the rest scaled so that the row keeps its total. Returns, per row, the mass left out: the
/// tokens' part of the row's total (0 for a row whose total is 0 or not finite, or whose tokens
/// held all of it: that row is then all 0).
pub fn drop_tokens(rows: &mut Array2<f64>, tokens: &[usize]) -> Array1<f64> {
    let n = rows.ncols();
    let mut mass = Array1::zeros(rows.nrows());
    for (t, mut row) in rows.rows_mut().into_iter().enumerate() {
        let total: f64 = row.sum();
        let out: f64 = tokens.iter().filter(|&&j| j < n).map(|&j| row[j]).sum();
        for &j in tokens.iter().filter(|&&j| j < n) {
            row[j] = 0.0;
        }
        if !total.is_finite() || total == 0.0 {
            continue;
        }
        mass[t] = out / total;
        let rest = total - out;
        if rest != 0.0 && rest.is_finite() {
            row *= total / rest;
        } else {
            row.fill(0.0);
        }
    }
    mass
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::array;

    #[test]
    fn dropping_keeps_the_rows_total_and_says_the_mass() {
        let mut rows = array![[0.5, 0.25, 0.25], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let mass = drop_tokens(&mut rows, &[0]);
        assert_eq!(mass.to_vec(), vec![0.5, 0.0, 1.0]);
        assert_eq!(rows.row(0).to_vec(), vec![0.0, 0.5, 0.5]);
        assert_eq!(rows.row(1).to_vec(), vec![0.0, 0.0, 0.0]);
        assert_eq!(rows.row(2).to_vec(), vec![0.0, 0.0, 0.0]);
    }
}
