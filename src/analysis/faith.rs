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

/// The trapezoid area under a curve over `x` (FORMAT.md: x = k / M in [0, 1]).
pub fn trapezoid(x: &[f64], y: &[f64]) -> f64 {
    x.windows(2)
        .zip(y.windows(2))
        .map(|(x, y)| (x[1] - x[0]) * (y[0] + y[1]) / 2.0)
        .sum()
}

/// One method's numbers at one step.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MethodStep {
    pub key: String,
    /// d_k at the step's points (`FaithStep::k`), of the target value.
    pub deletion: Vec<f64>,
    pub insertion: Vec<f64>,
    pub deletion_area: f64,
    pub insertion_area: f64,
    pub gap: f64,
    /// Rank correlation with |Shapley| and top-1 agreement (FORMAT.md).
    pub spearman: f64,
    pub top1: f64,
    /// The same of the action vector, where the file has it.
    pub action: Option<ActionStep>,
    /// Token indices in deletion order (the removable tokens).
    pub order: Vec<usize>,
}

/// A method's curves of the action vector at one step.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ActionStep {
    pub deletion: Vec<f64>,
    pub insertion: Vec<f64>,
    pub deletion_area: f64,
    pub insertion_area: f64,
    pub gap: f64,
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
}

/// Everything the file says of one target at one step.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FaithStep {
    pub target: String,
    pub step: usize,
    /// M: the removable tokens.
    pub n_removable: usize,
    /// The points' k (tokens knocked out), and x = k / M.
    pub k: Vec<usize>,
    pub x: Vec<f64>,
    /// The target's value with nothing knocked out.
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

/// One method's arrays over the episode.
#[derive(Debug, Clone)]
struct MethodArrays {
    key: String,
    deletion: Array2<f64>,
    insertion: Array2<f64>,
    deletion_area: Array1<f64>,
    insertion_area: Array1<f64>,
    gap: Array1<f64>,
    spearman: Array1<f64>,
    top1: Array1<f64>,
    action: Option<[Array2<f64>; 2]>,
    action_areas: Option<[Array1<f64>; 3]>,
    order: Array2<f64>,
}

/// The faithfulness of one target over the episode, read whole (a few arrays of T x K).
#[derive(Debug, Clone)]
pub struct FaithTarget {
    pub target: String,
    pub steps: usize,
    k: Array2<f64>,
    n_removable: Array1<f64>,
    zero_rows: Array1<f64>,
    y0: Array1<f64>,
    methods: Vec<MethodArrays>,
    random: Option<[Array2<f64>; 2]>,
    random_areas: Option<[Array1<f64>; 2]>,
    shapley: Option<(Array2<f64>, Array2<f64>, Array1<f64>)>,
}

/// |Shapley value| of each token at each step for `target`, [T, N]: the ground truth as a map.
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
    let v = read2(
        ep,
        &format!("faithfulness/{target}/{SHAPLEY}/values"),
        ep.steps,
        n,
    )?;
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
    let ok = a.ndim() == dims.len()
        && a.shape()
            .iter()
            .zip(dims)
            .all(|(&got, &want)| want == 0 || got == want);
    if !ok {
        let want: Vec<String> = dims
            .iter()
            .map(|&d| if d == 0 { "*".into() } else { d.to_string() })
            .collect();
        return Err(EpisodeError::invalid(
            &ep.path,
            format!("dataset '{path}'"),
            format!("shape [{}]", want.join(", ")),
            format!("shape {:?}", a.shape()),
        )
        .into());
    }
    Ok(a)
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
    /// Reads a target's arrays. Errors name the dataset that is missing or misshapen.
    pub fn load(ep: &Episode, target: &str) -> Result<FaithTarget, AnalysisError> {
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
        let t = ep.steps;
        let kk = read(ep, "faithfulness/k", &[t, 0])?;
        let points = kk.shape()[1];
        let k: Array2<f64> = kk.into_dimensionality().expect("checked: two axes");
        let n = ep.tokens.as_ref().map(|t| t.len()).unwrap_or(0);
        let g = format!("faithfulness/{target}");
        let mut methods = Vec::new();
        for key in &f.methods {
            let m = format!("{g}/{key}");
            let r2 = |name: &str| read2(ep, &format!("{m}/{name}"), t, points);
            let r1 = |name: &str| read1(ep, &format!("{m}/{name}"), t);
            let has_action = f.action;
            methods.push(MethodArrays {
                key: key.clone(),
                deletion: r2("deletion")?,
                insertion: r2("insertion")?,
                deletion_area: r1("deletion_area")?,
                insertion_area: r1("insertion_area")?,
                gap: r1("gap")?,
                spearman: r1("spearman")?,
                top1: r1("top1")?,
                action: if has_action {
                    Some([r2("deletion_action")?, r2("insertion_action")?])
                } else {
                    None
                },
                action_areas: if has_action {
                    Some([
                        r1("deletion_area_action")?,
                        r1("insertion_area_action")?,
                        r1("gap_action")?,
                    ])
                } else {
                    None
                },
                order: read2(ep, &format!("{m}/order"), t, 0)?,
            });
        }
        let rg = format!("{g}/random");
        let random = match ep.read_array(&format!("{rg}/deletion_mean")) {
            Ok(_) => Some([
                read2(ep, &format!("{rg}/deletion_mean"), t, points)?,
                read2(ep, &format!("{rg}/deletion_std"), t, points)?,
            ]),
            Err(_) => None,
        };
        let random_areas = match random {
            Some(_) => Some([
                read1(ep, &format!("{rg}/area_mean"), t)?,
                read1(ep, &format!("{rg}/area_std"), t)?,
            ]),
            None => None,
        };
        let shapley = if f.methods.iter().any(|m| m == SHAPLEY) {
            let sg = format!("{g}/{SHAPLEY}");
            let want = if n > 0 { n } else { 0 };
            Some((
                read2(ep, &format!("{sg}/values"), t, want)?,
                read2(ep, &format!("{sg}/stderr"), t, want)?,
                read1(ep, &format!("{sg}/exact"), t)?,
            ))
        } else {
            None
        };
        Ok(FaithTarget {
            target: target.to_string(),
            steps: t,
            k,
            n_removable: read1(ep, "faithfulness/n_removable", t)?,
            zero_rows: read1(ep, "faithfulness/zero_rows", t)?,
            y0: read1(ep, &format!("{g}/y0"), t)?,
            methods,
            random,
            random_areas,
            shapley,
        })
    }

    /// The method keys, in the file's order.
    pub fn keys(&self) -> Vec<&str> {
        self.methods.iter().map(|m| m.key.as_str()).collect()
    }

    /// The gap of `key` at every step (NaN where the file has none).
    pub fn gaps(&self, key: &str) -> Option<Vec<f64>> {
        self.methods
            .iter()
            .find(|m| m.key == key)
            .map(|m| m.gap.to_vec())
    }

    /// |Shapley| per token and step, [T, N]: the ground truth as a map.
    pub fn shapley_abs(&self) -> Option<Array2<f64>> {
        self.shapley.as_ref().map(|(v, _, _)| v.mapv(f64::abs))
    }

    /// Zero rows at each step (kept queries left with no keys by a knockout).
    pub fn zero_rows(&self) -> Vec<i64> {
        self.zero_rows.iter().map(|&x| x as i64).collect()
    }

    /// Everything at step `t` (clamped to the episode).
    pub fn step(&self, t: usize) -> FaithStep {
        let t = t.min(self.steps.saturating_sub(1));
        // The points that exist at this step (k = -1 past them).
        let cols: Vec<usize> = (0..self.k.ncols())
            .filter(|&j| self.k[[t, j]] >= 0.0)
            .collect();
        let m = self.n_removable.get(t).copied().unwrap_or(0.0).max(0.0) as usize;
        let k: Vec<usize> = cols.iter().map(|&j| self.k[[t, j]] as usize).collect();
        let x: Vec<f64> = k
            .iter()
            .map(|&k| if m == 0 { 0.0 } else { k as f64 / m as f64 })
            .collect();
        let at = |a: &Array2<f64>| -> Vec<f64> { cols.iter().map(|&j| a[[t, j]]).collect() };
        let methods = self
            .methods
            .iter()
            .map(|a| MethodStep {
                key: a.key.clone(),
                deletion: at(&a.deletion),
                insertion: at(&a.insertion),
                deletion_area: a.deletion_area[t],
                insertion_area: a.insertion_area[t],
                gap: a.gap[t],
                spearman: a.spearman[t],
                top1: a.top1[t],
                action: match (&a.action, &a.action_areas) {
                    (Some([d, i]), Some([da, ia, g])) => Some(ActionStep {
                        deletion: at(d),
                        insertion: at(i),
                        deletion_area: da[t],
                        insertion_area: ia[t],
                        gap: g[t],
                    }),
                    _ => None,
                },
                order: a
                    .order
                    .row(t)
                    .iter()
                    .take_while(|&&i| i >= 0.0)
                    .map(|&i| i as usize)
                    .collect(),
            })
            .collect();
        let random = match (&self.random, &self.random_areas) {
            (Some([mean, std]), Some([am, asd])) => Some(RandomStep {
                deletion_mean: at(mean),
                deletion_std: at(std),
                area_mean: am[t],
                area_std: asd[t],
            }),
            _ => None,
        };
        let shapley = self.shapley.as_ref().map(|(v, e, x)| ShapleyStep {
            values: v.row(t).to_vec(),
            stderr: e.row(t).to_vec(),
            exact: x[t] != 0.0,
        });
        FaithStep {
            target: self.target.clone(),
            step: t,
            n_removable: m,
            k,
            x,
            y0: self.y0[t],
            zero_rows: self.zero_rows[t] as i64,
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
