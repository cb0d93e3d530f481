//! A step's report: what `export` writes as `stepNNNN.txt` and `stepNNNN.json`, one struct,
//! rendered twice.

use serde::Serialize;

use super::ordered_map;
use crate::analysis::views::{readout_rows, ReadoutRow};
use crate::analysis::{readout, token_labels, AnalysisError, Readout};
use crate::episode::{Episode, MetaValue};
use crate::relevancy::Params;

/// The goal at a step.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Goal {
    /// Achieved after this step (`None`: the file does not say).
    pub achieved: Option<bool>,
    /// The first step after which the goal was achieved.
    pub first_success_step: Option<usize>,
    /// Whether the file records success at all.
    pub recorded: bool,
}

/// One token of the attention sequence.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TokenInfo {
    pub index: usize,
    /// As every screen and figure shows it (`label[-k]` for earlier steps).
    pub label: String,
    pub modality: &'static str,
    pub camera: String,
}

/// The parameters every readout row of a step was computed with (the method varies by row).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RowParams {
    pub heads: crate::relevancy::Heads,
    pub fusion: crate::relevancy::Fusion,
    pub start_layer: i64,
    pub layer: i64,
}

impl From<&Params> for RowParams {
    fn from(p: &Params) -> Self {
        RowParams {
            heads: p.heads,
            fusion: p.fusion,
            start_layer: p.start_layer,
            layer: p.layer,
        }
    }
}

/// Everything a step's text file says, as data.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepReport {
    /// The episode's address (`FILE#demo_<i>` for a demonstration).
    pub file: String,
    pub kind: &'static str,
    pub step: usize,
    pub steps: usize,
    /// The environment step.
    pub t: Option<i64>,
    #[serde(serialize_with = "ordered_map")]
    pub meta: Vec<(String, MetaValue)>,
    pub goal: Goal,
    /// `None` for an episode without attention.
    pub tokens: Option<Vec<TokenInfo>>,
    pub readout: Option<Readout>,
    /// Valid tokens at this step, where the count varies (`n_tokens`).
    pub valid_tokens: Option<usize>,
    pub params: RowParams,
    /// The recorder's warnings on degenerate targets.
    pub warnings: Vec<crate::report::info::TargetWarning>,
    /// Per target and method (see [`readout_rows`]).
    pub rows: Vec<ReadoutRow>,
    /// The file's faithfulness evaluation at this step, per evaluated target (empty without
    /// one).
    pub faithfulness: Vec<crate::analysis::faith::FaithStep>,
}

impl StepReport {
    /// The report of `step` with every method under `params`.
    pub fn new(ep: &Episode, params: &Params, step: usize) -> Result<StepReport, AnalysisError> {
        let tokens = ep.tokens.as_ref().map(|t| {
            token_labels(ep)
                .into_iter()
                .enumerate()
                .map(|(i, label)| TokenInfo {
                    index: i,
                    label,
                    modality: t.modality[i].as_str(),
                    camera: t.camera[i].clone(),
                })
                .collect()
        });
        Ok(StepReport {
            file: ep.address.clone(),
            kind: ep.kind.as_str(),
            step,
            steps: ep.steps,
            t: ep.t.get(step).copied(),
            meta: ep.meta.clone(),
            goal: Goal {
                achieved: ep.success.as_ref().and_then(|v| v.get(step).copied()),
                first_success_step: ep.first_success(),
                recorded: ep.success.is_some(),
            },
            tokens,
            readout: readout(ep),
            valid_tokens: ep.n_tokens.as_ref().and_then(|v| v.get(step).copied()),
            params: RowParams::from(params),
            warnings: crate::report::info::EpisodeInfo::new(ep).warnings,
            rows: readout_rows(ep, params, step)?,
            faithfulness: Vec::new(),
        })
    }

    /// With the faithfulness evaluation's numbers at the step (`data`: each evaluated
    /// target's, read once for every step exported).
    pub fn with_faithfulness(mut self, data: &[crate::analysis::faith::FaithTarget]) -> Self {
        self.faithfulness = data.iter().map(|d| d.step(self.step)).collect();
        self
    }

    /// `step 3 (t=3)`.
    pub fn step_desc(&self) -> String {
        match self.t {
            Some(t) => format!("step {} (t={t})", self.step),
            None => format!("step {}", self.step),
        }
    }

    /// The text file: every meta attr, the goal at the step and the first success step, the
    /// tokens, and the readout row of every target and method in full precision (the shortest
    /// decimals that read back to the same f64).
    pub fn text(&self) -> String {
        let mut s = String::new();
        let kv = |s: &mut String, k: &str, v: &str| *s += &format!("{k:<22} {v}\n");
        s += &format!(
            "# attnscope export · {} of {}\n",
            self.step_desc(),
            self.steps
        );
        kv(&mut s, "file", &self.file);
        kv(&mut s, "kind", self.kind);
        kv(&mut s, "step", &self.step.to_string());
        if let Some(t) = self.t {
            kv(&mut s, "env step (t)", &t.to_string());
        }
        s += "\n## meta\n";
        if self.meta.is_empty() {
            s += "(none)\n";
        }
        for (k, v) in &self.meta {
            kv(
                &mut s,
                k,
                &crate::analysis::views::format::fold(&v.to_string()),
            );
        }
        s += "\n## goal\n";
        kv(
            &mut s,
            "achieved after step",
            match self.goal.achieved {
                Some(true) => "yes",
                Some(false) => "no",
                None => "unknown",
            },
        );
        let first = match (self.goal.first_success_step, self.goal.recorded) {
            (Some(t), _) => t.to_string(),
            (None, true) => "never".into(),
            (None, false) => "unknown".into(),
        };
        kv(&mut s, "first success step", &first);
        let (Some(tokens), Some(ro)) = (&self.tokens, &self.readout) else {
            s += "\n## attention\nnone (the episode has no attention)\n";
            return s;
        };
        s += "\n## tokens\n";
        for t in tokens {
            s += &format!(
                "{:<4} {:<20} {:<8} {}\n",
                t.index, t.label, t.modality, t.camera
            );
        }
        let readout = if ro.in_row {
            format!("{} ({})", ro.label, ro.index)
        } else {
            format!("decoder query {} ({})", ro.label, ro.index)
        };
        kv(&mut s, "readout", &readout);
        if let Some(n) = self.valid_tokens {
            kv(&mut s, "valid tokens", &n.to_string());
        }
        for w in &self.warnings {
            kv(&mut s, &format!("warning ({})", w.target), &w.warning);
        }
        let p = &self.params;
        s += &format!(
            "\n## readout rows (heads {}, fusion {}, start layer {}, layer {}; the readout's own \
             entry is 0)\n",
            p.heads.name(),
            p.fusion.name(),
            p.start_layer,
            p.layer
        );
        let w = tokens
            .iter()
            .map(|t| t.label.len())
            .max()
            .unwrap_or(0)
            .max(22);
        s += &format!("{:<18} {:<13}", "target", "method");
        for t in tokens {
            s += &format!(" {:>w$}", t.label);
        }
        s += "\n";
        for r in &self.rows {
            s += &format!(
                "{:<18} {:<13}",
                r.target.as_deref().unwrap_or("-"),
                r.method.name()
            );
            match &r.row {
                Ok(row) => {
                    for x in row {
                        s += &format!(" {:>w$}", format!("{x}"));
                    }
                }
                Err(e) => s += &format!(" invalid: {e}"),
            }
            s += "\n";
        }
        for f in &self.faithfulness {
            s += &faith_text(f);
        }
        s
    }
}

/// A step's faithfulness table: the methods by the step's gap, the random orders, Shapley.
fn faith_text(f: &crate::analysis::faith::FaithStep) -> String {
    use crate::analysis::faith::SHAPLEY;
    let n = |x: f64| {
        if x.is_finite() {
            format!("{x:.6}")
        } else {
            "-".to_string()
        }
    };
    let mut s = format!(
        "\n## faithfulness of {} (strategy {}, measure {}: {} removable tokens, y0 {}; gap = \
         deletion - insertion area)\n",
        f.target,
        f.strategy,
        f.measure,
        f.n_removable,
        n(f.y0)
    );
    if f.zero_rows > 0 {
        s += &format!(
            "warning: {} attention rows of kept queries were left all zero by a knockout\n",
            f.zero_rows
        );
    }
    s += &format!(
        "{:<5} {:<20} {:>10} {:>10} {:>10} {:>10} {:>10}  deletion curve at k = {:?}\n",
        "rank", "method", "deletion", "insertion", "gap", "spearman", "top1", f.k
    );
    let curve = |c: &[f64]| c.iter().map(|&x| n(x)).collect::<Vec<_>>().join(" ");
    for (i, m) in f.ranked().into_iter().enumerate() {
        s += &format!(
            "{:<5} {:<20} {:>10} {:>10} {:>10} {:>10} {:>10}  {}\n",
            i + 1,
            m.key,
            n(m.deletion_area),
            n(m.insertion_area),
            n(m.gap),
            n(m.spearman),
            n(m.top1),
            curve(&m.deletion)
        );
    }
    if let Some(m) = f.method(SHAPLEY) {
        s += &format!(
            "{:<5} {:<20} {:>10} {:>10} {:>10} {:>10} {:>10}  {}\n",
            "-",
            SHAPLEY,
            n(m.deletion_area),
            n(m.insertion_area),
            n(m.gap),
            n(m.spearman),
            n(m.top1),
            curve(&m.deletion)
        );
    }
    if let Some(r) = &f.random {
        s += &format!(
            "{:<5} {:<20} {:>10} (± {} over the orders)  {}\n",
            "-",
            "random (mean)",
            n(r.area_mean),
            n(r.area_std),
            curve(&r.deletion_mean)
        );
    }
    if let Some(sh) = &f.shapley {
        s += &format!(
            "shapley values ({}): {}\n",
            if sh.exact { "exact" } else { "sampled" },
            curve(&sh.values)
        );
        if !sh.exact {
            s += &format!("shapley stderr: {}\n", curve(&sh.stderr));
        }
        if let Some(d) = &sh.deviation {
            s += &format!(
                "shapley values of the deviation (the shapley row's order): {}\n",
                curve(d)
            );
        }
    }
    s
}
