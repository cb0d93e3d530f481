//! Faithfulness: what the file's `/faithfulness` group (FORMAT.md) says of each map: for a
//! target and a step, how far the policy's output moved as the tokens a map calls relevant
//! were knocked out (deletion) or kept (insertion), against random orders, and the Shapley
//! values of the tokens, the ground truth the maps are ranked against.
//!
//! The numbers were computed by the recorder's replay (python/attnscope_recorder/
//! faithfulness.py); this module reads them, says which of the inspector's maps each belongs
//! to ([`key_of`]), and recomputes nothing but the areas' check ([`trapezoid`]).

use ndarray::{Array1, Array2, ArrayD};

use super::AnalysisError;
use crate::episode::{Episode, EpisodeError, Faithfulness};
use crate::relevancy::{Method, Params};
#[allow(unused_imports)]
use ndarray::Array4;

/// The key of the Shapley values (the ground truth, not a map of the core).
pub const SHAPLEY: &str = "shapley";

/// The faithfulness key of the map `params` shows (`chefer_mean`, `raw`, `relevancy/<name>`,
/// `shapley`, ...), where the evaluation covers it: the methods at the parameters it used
/// (start layer 0, rollout's fusion by mean, the last layer for raw and Grad-CAM; the Chefer
/// rules with each head weighting). `None` for any other parameters: the
/// evaluated numbers are not of that map.
pub fn key_of(params: &Params) -> Option<String> {
    let d = Params::DEFAULT;
    let at_defaults = |layer: bool, start: bool, fusion: bool| {
        (!layer || params.layer == d.layer)
            && (!start || params.start_layer == d.start_layer)
            && (!fusion || params.fusion == d.fusion)
    };
    match params.method {
        Method::Chefer if at_defaults(false, true, false) => {
            Some(format!("chefer_{}", params.heads.name()))
        }
        Method::Raw | Method::GradCam | Method::ValueNorm if at_defaults(true, false, false) => {
            Some(params.method.name().to_string())
        }
        Method::Rollout if at_defaults(false, true, true) => Some("rollout".into()),
        Method::GradRollout if at_defaults(false, true, false) => Some("grad-rollout".into()),
        Method::GradSam | Method::AttCat | Method::AttnLrp | Method::CpLrp | Method::IntGrad => {
            Some(params.method.name().to_string())
        }
        Method::Precomputed(name) => Some(format!("relevancy/{name}")),
        Method::Shapley => Some(SHAPLEY.into()),
        _ => None,
    }
}

/// Why [`key_of`] has no key for `params`, in words for a panel.
pub fn not_evaluated(params: &Params) -> String {
    let d = Params::DEFAULT;
    let mut why = Vec::new();
    if params.start_layer != d.start_layer {
        why.push(format!("start layer {}", params.start_layer));
    }
    if params.layer != d.layer
        && matches!(
            params.method,
            Method::Raw | Method::GradCam | Method::ValueNorm
        )
    {
        why.push(format!("layer {}", params.layer));
    }
    if params.fusion != d.fusion && params.method == Method::Rollout {
        why.push(format!("fusion {}", params.fusion.name()));
    }
    format!(
        "not evaluated at {} (the evaluation used the defaults)",
        if why.is_empty() {
            "these parameters".to_string()
        } else {
            why.join(", ")
        }
    )
}

pub use crate::episode::faithgroup::{measure_words, trapezoid, FaithArrays};
pub use crate::episode::FaithSel;

/// One method's numbers at one step, in the selection's measure.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MethodStep {
    pub key: String,
    /// The curves at the step's points (`FaithStep::k`): the mean over the orders consistent
    /// with the method's row (version 2; version 1: the tie rule's order).
    pub deletion: Vec<f64>,
    pub insertion: Vec<f64>,
    /// The standard errors of those means where they were sampled (0 where exact; empty for
    /// version 1).
    pub deletion_se: Vec<f64>,
    pub insertion_se: Vec<f64>,
    pub deletion_area: f64,
    pub insertion_area: f64,
    pub gap: f64,
    /// The least and largest gap over the orders consistent with the row (NaN: not known).
    pub gap_min: f64,
    pub gap_max: f64,
    /// Rank correlation with |Shapley| and top-1 agreement (FORMAT.md).
    pub spearman: f64,
    pub top1: f64,
    /// Removable tokens the row ties (`None`: not counted, version 1).
    pub ties: Option<usize>,
    /// Token indices in the tie rule's deletion order (the removable tokens).
    pub order: Vec<usize>,
}

/// The random orders at one step: the mean deletion curve, its spread, and their areas.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RandomStep {
    pub deletion_mean: Vec<f64>,
    pub deletion_std: Vec<f64>,
    pub area_mean: f64,
    pub area_std: f64,
}

/// The Shapley values at one step (per token; 0 at the readout and absent tokens).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ShapleyStep {
    pub values: Vec<f64>,
    /// 0 where exact.
    pub stderr: Vec<f64>,
    pub exact: bool,
    /// The Shapley values of the measure's deviation (-||a_S - a_0|| or -|y_S - y_0|), which
    /// order the `shapley` row's curves; `None` in files from before them (the row follows
    /// |values|).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub deviation: Option<Vec<f64>>,
}

/// Everything the file says of one target at one step, under one strategy and measure.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FaithStep {
    pub target: String,
    pub strategy: String,
    pub measure: String,
    pub step: usize,
    /// M: the removable tokens.
    pub n_removable: usize,
    /// The points' k (tokens removed), and x = k / M.
    pub k: Vec<usize>,
    pub x: Vec<f64>,
    /// The target's value with nothing removed.
    pub y0: f64,
    /// Attention rows of kept queries a knockout left all zero (non-zero: the step's numbers
    /// rest on such rows).
    pub zero_rows: i64,
    /// In the file's method order.
    pub methods: Vec<MethodStep>,
    pub random: Option<RandomStep>,
    pub shapley: Option<ShapleyStep>,
}

impl FaithStep {
    /// The methods (not Shapley) by decreasing gap at this step, ties in file order; NaN last.
    pub fn ranked(&self) -> Vec<&MethodStep> {
        let mut v: Vec<&MethodStep> = self.methods.iter().filter(|m| m.key != SHAPLEY).collect();
        v.sort_by(|a, b| {
            let key = |g: f64| if g.is_finite() { g } else { f64::NEG_INFINITY };
            key(b.gap).total_cmp(&key(a.gap))
        });
        v
    }
    pub fn method(&self, key: &str) -> Option<&MethodStep> {
        self.methods.iter().find(|m| m.key == key)
    }
}

/// The faithfulness of one target over the episode under one strategy and measure, read
/// whole (a few arrays of T x P x K).
#[derive(Debug, Clone)]
pub struct FaithTarget {
    pub target: String,
    pub sel: FaithSel,
    pub steps: usize,
    a: FaithArrays,
}

/// |Shapley value| of each token at each step for `target` (the default strategy), [T, N]: the
/// ground truth as a map.
pub fn shapley_rows(ep: &Episode, target: &str) -> Result<Array2<f64>, AnalysisError> {
    let f = faithfulness(ep)?;
    if !f.targets.iter().any(|t| t == target) {
        return Err(EpisodeError::not_found(
            ep.address.clone(),
            "faithfulness target",
            target,
            f.targets.clone(),
        )
        .into());
    }
    let n = ep.tokens.as_ref().map(|t| t.len()).unwrap_or(0);
    let path = if f.version == 1 {
        format!("faithfulness/{target}/{SHAPLEY}/values")
    } else {
        format!(
            "faithfulness/{}/{target}/shapley_values",
            f.default_sel(target).strategy
        )
    };
    let v = read2(ep, &path, ep.steps, n)?;
    Ok(v.mapv(f64::abs))
}

/// The episode's faithfulness group, or why there is none (and how to make one).
pub fn faithfulness(ep: &Episode) -> Result<&Faithfulness, AnalysisError> {
    ep.faithfulness
        .as_ref()
        .ok_or_else(|| AnalysisError::NoFaithfulness {
            address: ep.address.clone(),
        })
}

/// What a file without a faithfulness group lacks, and how to make one.
pub const NO_GROUP: &str = "no faithfulness group: record the episode with replay inputs \
     (Recorder(..., replay=True), or baku_eval --replay), then run \
     `python -m attnscope_recorder.faithfulness FILE --policy baku-arch` (or \
     baku_eval --faithfulness; python/README.md)";

fn read(ep: &Episode, path: &str, dims: &[usize]) -> Result<ArrayD<f64>, AnalysisError> {
    let a = ep.read_array(path)?;
    Ok(crate::episode::format::faithfulness::shaped(
        std::path::Path::new(&ep.path),
        path,
        a,
        dims,
    )?)
}

fn read1(ep: &Episode, path: &str, t: usize) -> Result<Array1<f64>, AnalysisError> {
    Ok(read(ep, path, &[t])?
        .into_dimensionality()
        .expect("checked: one axis"))
}

fn read2(ep: &Episode, path: &str, t: usize, k: usize) -> Result<Array2<f64>, AnalysisError> {
    Ok(read(ep, path, &[t, k])?
        .into_dimensionality()
        .expect("checked: two axes"))
}

impl FaithTarget {
    /// Reads a target's arrays under the file's default strategy and measure. Errors name the
    /// dataset that is missing or misshapen.
    pub fn load(ep: &Episode, target: &str) -> Result<FaithTarget, AnalysisError> {
        let f = faithfulness(ep)?;
        FaithTarget::load_in(ep, &f.default_sel(target))
    }

    /// Reads a target's arrays under `sel`.
    pub fn load_in(ep: &Episode, sel: &FaithSel) -> Result<FaithTarget, AnalysisError> {
        let f = faithfulness(ep)?;
        let read = |p: &str| ep.read_array(p);
        let a = crate::episode::faithgroup::load(&ep.path, &read, f, sel).map_err(|e| match e {
            EpisodeError::NotFound {
                what, name, valid, ..
            } => EpisodeError::NotFound {
                address: ep.address.clone(),
                what,
                name,
                valid,
            },
            e => e,
        })?;
        if a.steps != ep.steps {
            return Err(EpisodeError::invalid(
                &ep.path,
                "dataset 'faithfulness/k'".to_string(),
                format!("{} steps (the episode's)", ep.steps),
                format!("{}", a.steps),
            )
            .into());
        }
        Ok(FaithTarget {
            target: sel.target.clone(),
            sel: sel.clone(),
            steps: a.steps,
            a,
        })
    }

    /// The method keys, in the file's order.
    pub fn keys(&self) -> Vec<&str> {
        self.a.keys.iter().map(String::as_str).collect()
    }

    /// The measure's scale (NaN: relative) and its definition.
    pub fn scale(&self) -> (f64, &str) {
        (self.a.scale, &self.a.description)
    }

    /// The gap of `key` at every step (NaN where the file has none).
    pub fn gaps(&self, key: &str) -> Option<Vec<f64>> {
        let p = self.a.keys.iter().position(|k| k == key)?;
        Some(
            (0..self.steps)
                .map(|t| {
                    let (d, i) = self.a.areas(t, p);
                    d - i
                })
                .collect(),
        )
    }

    /// The means over the evaluated steps, recomputed from the arrays (the file's attrs hold
    /// the same numbers: tested).
    pub fn means(&self) -> Vec<crate::episode::FaithMeans> {
        self.a.means()
    }

    /// Per key: the steps whose row tied removable tokens (`None`: not counted, version 1).
    pub fn tie_steps(&self, key: &str) -> Option<Vec<usize>> {
        let p = self.a.keys.iter().position(|k| k == key)?;
        let ties = self.a.ties.as_ref()?;
        Some(
            (0..self.steps)
                .filter(|&t| self.a.evaluated(t) && ties[[t, p]] > 0.0)
                .collect(),
        )
    }

    /// |Shapley| per token and step, [T, N]: the ground truth as a map.
    pub fn shapley_abs(&self) -> Option<Array2<f64>> {
        self.a.shapley.as_ref().map(|(v, _, _)| v.mapv(f64::abs))
    }

    /// Zero rows at each step (kept queries left with no keys by a knockout).
    pub fn zero_rows(&self) -> Vec<i64> {
        self.a.zero_rows.iter().map(|&x| x as i64).collect()
    }

    /// Everything at step `t` (clamped to the episode).
    pub fn step(&self, t: usize) -> FaithStep {
        let a = &self.a;
        let t = t.min(self.steps.saturating_sub(1));
        // The points that exist at this step (k = -1 past them).
        let cols: Vec<usize> = (0..a.k.ncols()).filter(|&j| a.k[[t, j]] >= 0.0).collect();
        let m = a.n_removable.get(t).copied().unwrap_or(0.0).max(0.0) as usize;
        let k: Vec<usize> = cols.iter().map(|&j| a.k[[t, j]] as usize).collect();
        let x = a.xs(t);
        let methods = a
            .keys
            .iter()
            .enumerate()
            .map(|(p, key)| {
                let c = |j: usize| -> Vec<f64> {
                    cols.iter().map(|&i| a.curves[[t, p, j, i]]).collect()
                };
                let se = |j: usize| -> Vec<f64> {
                    a.curves_se
                        .as_ref()
                        .map(|s| cols.iter().map(|&i| s[[t, p, j, i]]).collect())
                        .unwrap_or_default()
                };
                let (d, i) = a.areas(t, p);
                let (lo, hi) = a
                    .gap_range
                    .as_ref()
                    .map_or((f64::NAN, f64::NAN), |g| (g[[t, p, 0]], g[[t, p, 1]]));
                MethodStep {
                    key: key.clone(),
                    deletion: c(0),
                    insertion: c(1),
                    deletion_se: se(0),
                    insertion_se: se(1),
                    deletion_area: d,
                    insertion_area: i,
                    gap: d - i,
                    gap_min: lo,
                    gap_max: hi,
                    spearman: a.spearman[[t, p]],
                    top1: a.top1[[t, p]],
                    ties: a.ties.as_ref().map(|x| x[[t, p]].max(0.0) as usize),
                    order: a
                        .order
                        .index_axis(ndarray::Axis(0), t)
                        .row(p)
                        .iter()
                        .take_while(|&&i| i >= 0.0)
                        .map(|&i| i as usize)
                        .collect(),
                }
            })
            .collect();
        let random = a.random.as_ref().map(|(c, ar)| RandomStep {
            deletion_mean: cols.iter().map(|&i| c[[t, 0, i]]).collect(),
            deletion_std: cols.iter().map(|&i| c[[t, 1, i]]).collect(),
            area_mean: ar[[t, 0]],
            area_std: ar[[t, 1]],
        });
        let shapley = a.shapley.as_ref().map(|(v, e, x)| ShapleyStep {
            values: v.row(t).to_vec(),
            stderr: e.row(t).to_vec(),
            exact: x[t] != 0.0,
            deviation: a.shapley_deviation.as_ref().map(|d| d.row(t).to_vec()),
        });
        FaithStep {
            target: self.target.clone(),
            strategy: self.sel.strategy.clone(),
            measure: self.sel.measure.clone(),
            step: t,
            n_removable: m,
            k,
            x,
            y0: a.y0[t],
            zero_rows: a.zero_rows[t] as i64,
            methods,
            random,
            shapley,
        }
    }
}

/// `steps/film/<target>/share` [T]: the share of the FiLM path (language through the image
/// encoder's conditioning) in the gradient x input of the step, shown as "lang via FiLM"
/// beside the attention relevancy's shares. NaN stays NaN (a gap in a plot).
pub fn film_share(ep: &Episode, target: &str) -> Result<Vec<f64>, AnalysisError> {
    if !ep.film.iter().any(|t| t == target) {
        return Err(EpisodeError::not_found(
            ep.address.clone(),
            "FiLM target",
            target,
            ep.film.clone(),
        )
        .into());
    }
    Ok(read1(ep, &format!("steps/film/{target}/share"), ep.steps)?.to_vec())
}

/// An episode's faithfulness evaluation and FiLM shares, read once (the app reads them off
/// its UI thread; a figure reads them for its target).
#[derive(Debug, Clone, Default)]
pub struct EpisodeFaith {
    pub targets: Vec<FaithTarget>,
    /// Per target: the FiLM share at each step.
    pub film: Vec<(String, Vec<f64>)>,
    /// What could not be read (each names its dataset).
    pub errors: Vec<String>,
}

impl EpisodeFaith {
    pub fn load(ep: &Episode) -> EpisodeFaith {
        let mut out = EpisodeFaith::default();
        if let Some(f) = &ep.faithfulness {
            for t in &f.targets {
                match FaithTarget::load(ep, t) {
                    Ok(d) => out.targets.push(d),
                    Err(e) => out.errors.push(e.to_string()),
                }
            }
        }
        for t in &ep.film {
            match film_share(ep, t) {
                Ok(s) => out.film.push((t.clone(), s)),
                Err(e) => out.errors.push(e.to_string()),
            }
        }
        out
    }
    pub fn target(&self, target: &str) -> Option<&FaithTarget> {
        self.targets.iter().find(|t| t.target == target)
    }
    pub fn film(&self, target: &str) -> Option<&[f64]> {
        self.film
            .iter()
            .find(|(t, _)| t == target)
            .map(|(_, s)| s.as_slice())
    }
}
