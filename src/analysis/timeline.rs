//! Timelines: the T x N matrix of readout rows of one (target, params), how it is normalised
//! for display, its columns summed into groups, and the cache that computes each once.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use ndarray::{Array1, Array2};

use super::{block_row, map_steps, map_steps_streamed, readout, AnalysisError};
use crate::episode::{Episode, EpisodeError};
use crate::relevancy::Params;

/// The T x N timeline of readout rows. Steps the core refused are rows of NaN, listed in
/// `invalid` with the reason.
#[derive(Debug, Clone)]
pub struct Timeline {
    pub target: String,
    pub params: Params,
    /// [T, N]; a step with fewer tokens (`n_tokens`) has zeros past them.
    pub rows: Array2<f64>,
    pub invalid: Vec<(usize, String)>,
    /// Why every value is 0, where every valid row is all zero ([`super::why_blank`]).
    pub blank: Option<String>,
}

impl Timeline {
    pub fn steps(&self) -> usize {
        self.rows.nrows()
    }
    /// Whether step `t` was computed.
    pub fn is_valid(&self, t: usize) -> bool {
        !self.invalid.iter().any(|(s, _)| *s == t)
    }
}

/// Computes the timeline of a target: one readout row per step. `progress(done, total)` is
/// called as steps are done; returning false stops early with `None`.
pub fn timeline(
    ep: &Episode,
    target: &str,
    params: &Params,
    progress: impl FnMut(usize, usize) -> bool,
) -> Result<Option<Timeline>, AnalysisError> {
    Ok(timelines(ep, &[target], params, progress)?.map(|mut v| v.remove(0)))
}

/// The timelines of several targets in one pass over the episode: each block of steps is read
/// once (the attention once, each target's gradient once) and computed on worker threads
/// ([`super::map_steps`]).
pub fn timelines(
    ep: &Episode,
    targets: &[&str],
    params: &Params,
    progress: impl FnMut(usize, usize) -> bool,
) -> Result<Option<Vec<Timeline>>, AnalysisError> {
    let no_attention = || AnalysisError::NoAttention {
        address: ep.address.clone(),
    };
    let n = ep
        .tokens
        .as_ref()
        .map(|t| t.len())
        .ok_or_else(no_attention)?;
    let readout = readout(ep).ok_or_else(no_attention)?;
    if params.method.per_target() {
        for target in targets {
            if ep.target(target).is_none() {
                return Err(AnalysisError::Episode(EpisodeError::not_found(
                    ep.address.clone(),
                    "target",
                    target,
                    ep.targets.iter().map(|t| t.name.clone()).collect(),
                )));
            }
        }
    }
    // Maps the file holds: read once, whole (a precomputed map is the same for every target;
    // the Shapley values are each target's).
    let file_rows = |target: &str| -> Result<Option<(Array2<f64>, String)>, AnalysisError> {
        Ok(match params.method {
            crate::relevancy::Method::Precomputed(name) => Some((
                super::precomputed_rows(ep, name)?,
                format!("relevancy/{name}"),
            )),
            crate::relevancy::Method::Shapley => Some((
                super::faith::shapley_rows(ep, target)?,
                format!("faithfulness/{target}/shapley/values"),
            )),
            _ => super::extra::held_rows(ep, target, params)?,
        })
    };
    // Methods whose rows the file holds, or that are computed from it whole (AttCAT): the rows
    // of every step at once, a step with a value that is not finite invalid.
    let whole_rows = |target: &str| -> Result<Option<super::extra::RowsWhy>, AnalysisError> {
        if params.method == crate::relevancy::Method::AttCat {
            return Ok(Some(super::extra::attcat_rows(ep, target)?));
        }
        let Some((pre, name)) = file_rows(target)? else {
            return Ok(None);
        };
        let mut rows = Array2::<f64>::zeros((ep.steps, n));
        let mut invalid = Vec::new();
        for t in 0..ep.steps.min(pre.nrows()) {
            let row = pre.row(t);
            if let Some(i) = row.iter().position(|x| !x.is_finite()) {
                rows.row_mut(t).fill(f64::NAN);
                invalid.push((t, format!("{} in {name} at token {i}", row[i])));
            } else {
                let m = row.len().min(n);
                rows.row_mut(t)
                    .slice_mut(ndarray::s![..m])
                    .assign(&row.slice(ndarray::s![..m]));
            }
        }
        Ok(Some((rows, invalid)))
    };
    if params.method == crate::relevancy::Method::AttCat
        || params.method.is_precomputed()
        || params.method == crate::relevancy::Method::ValueNorm
    {
        let mut out = Vec::new();
        for target in targets {
            let Some((rows, invalid)) = whole_rows(target)? else {
                continue;
            };
            out.push(Timeline {
                target: target.to_string(),
                params: *params,
                rows,
                invalid,
                blank: None,
            });
        }
        let mut progress = progress;
        progress(ep.steps, ep.steps);
        set_blank(ep, params, &mut out);
        return Ok(Some(out));
    }
    // A reduced recording's rows, where it holds them: read whole, no step's tensors.
    let mut served: Vec<Option<Timeline>> = Vec::with_capacity(targets.len());
    for target in targets {
        served.push(
            match super::reduced::reduced_rows(ep, target, params, &readout) {
                None => None,
                Some(r) => {
                    let (rows, invalid) = r?;
                    Some(Timeline {
                        target: target.to_string(),
                        params: *params,
                        rows,
                        invalid,
                        blank: None,
                    })
                }
            },
        );
    }
    if served.iter().all(Option::is_some) {
        let mut out: Vec<Timeline> = served.into_iter().flatten().collect();
        let mut progress = progress;
        progress(ep.steps, ep.steps);
        set_blank(ep, params, &mut out);
        return Ok(Some(out));
    }
    let rest: Vec<&str> = targets
        .iter()
        .zip(&served)
        .filter(|(_, s)| s.is_none())
        .map(|(t, _)| *t)
        .collect();
    let computed = computed_timelines(ep, &rest, params, &readout, n, progress)?;
    let Some(computed) = computed else {
        return Ok(None);
    };
    let mut computed = computed.into_iter();
    let mut out: Vec<Timeline> = served
        .into_iter()
        .map(|s| s.unwrap_or_else(|| computed.next().expect("a timeline per target computed")))
        .collect();
    set_blank(ep, params, &mut out);
    Ok(Some(out))
}

/// The timelines of `targets` computed from the full tensors of every step that keeps them
/// (every step, but in a reduced recording); a step that keeps none has no row and says why.
fn computed_timelines(
    ep: &Episode,
    targets: &[&str],
    params: &Params,
    readout: &super::Readout,
    n: usize,
    progress: impl FnMut(usize, usize) -> bool,
) -> Result<Option<Vec<Timeline>>, AnalysisError> {
    let readout = readout.clone();
    let needs_grad = params.method.needs_grad();
    // Methods without a gradient read none, and give every target the same rows.
    let grads: &[&str] = if needs_grad { targets } else { &[] };
    let steps: Vec<usize> = (0..ep.steps).filter(|&s| ep.has_full(s)).collect();
    if steps.is_empty() && ep.steps > 0 {
        return Err(AnalysisError::NotHeld {
            address: ep.address.clone(),
            what: format!(
                "{} for readout {}",
                super::views::describe(targets.first().copied().unwrap_or(""), params),
                readout.label
            ),
            no_full: ep.no_full_words(&[]),
            held: super::reduced::held(ep, readout.index),
        });
    }
    let per_block =
        |block: &crate::episode::StepBlock, i: usize| -> Vec<Result<Array1<f64>, String>> {
            let row = |t| match block_row(block, i, t, params, &readout) {
                Ok(r) => Ok(r),
                Err(AnalysisError::Step { error, .. }) => Err(error.to_string()),
                Err(other) => Err(other.to_string()),
            };
            if needs_grad {
                (0..targets.len()).map(|t| row(Some(t))).collect()
            } else {
                vec![row(None)]
            }
        };
    let rows = if super::step::streams_steps(ep, params) {
        // π0-size steps: each row read a run of layers at a time, never the step whole (the
        // whole-step way for a step where that path does not apply).
        let names: Vec<&str> = if needs_grad {
            targets.to_vec()
        } else {
            vec![""]
        };
        let streamed = |s| {
            let mut per_target = Vec::with_capacity(names.len());
            for &t in &names {
                match super::step::streamed_row(ep, s, t, params, &readout) {
                    Some(Ok(r)) => per_target.push(Ok(r)),
                    Some(Err(AnalysisError::Step { error, .. })) => {
                        per_target.push(Err(error.to_string()))
                    }
                    Some(Err(other)) => return Err(other),
                    None => return Ok(None),
                }
            }
            Ok(Some(per_target))
        };
        map_steps_streamed(ep, grads, &steps, per_block, streamed, progress)?
    } else {
        map_steps(ep, grads, &steps, per_block, progress)?
    };
    let Some(rows) = rows else {
        return Ok(None);
    };
    let mut out: Vec<Timeline> = targets
        .iter()
        .map(|t| Timeline {
            target: t.to_string(),
            params: *params,
            rows: Array2::<f64>::zeros((ep.steps, n)),
            invalid: Vec::new(),
            blank: None,
        })
        .collect();
    let no_full = format!(
        "no full tensors at this step ({}), and the reduced rows do not hold this map",
        ep.kept_words()
    );
    for t in (0..ep.steps).filter(|&s| !ep.has_full(s)) {
        for timeline in out.iter_mut() {
            timeline.rows.row_mut(t).fill(f64::NAN);
            timeline.invalid.push((t, no_full.clone()));
        }
    }
    for (&t, per_target) in steps.iter().zip(rows) {
        for (k, timeline) in out.iter_mut().enumerate() {
            let r = &per_target[if needs_grad { k } else { 0 }];
            match r {
                Ok(row) => {
                    let m = row.len().min(n);
                    timeline
                        .rows
                        .row_mut(t)
                        .slice_mut(ndarray::s![..m])
                        .assign(&row.slice(ndarray::s![..m]));
                }
                Err(why) => {
                    timeline.rows.row_mut(t).fill(f64::NAN);
                    timeline.invalid.push((t, why.clone()));
                }
            }
        }
    }
    for timeline in out.iter_mut() {
        timeline.invalid.sort_by_key(|(s, _)| *s);
    }
    Ok(Some(out))
}

/// Says why, in each timeline whose every valid row is all zero ([`super::why_blank`]).
fn set_blank(ep: &Episode, params: &Params, timelines: &mut [Timeline]) {
    for timeline in timelines {
        let first_valid = (0..ep.steps).find(|&t| timeline.is_valid(t));
        if let Some(t) = first_valid {
            if timeline.rows.iter().all(|x| *x == 0.0 || x.is_nan()) {
                timeline.blank = Some(super::why_blank(ep, &timeline.target, params, t));
            }
        }
    }
}

/// How a row is normalised for display.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Normalisation {
    /// Each step's row divided by its maximum.
    PerStep,
    /// Every value divided by the episode's maximum.
    PerEpisode,
}

impl std::fmt::Display for Normalisation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl Normalisation {
    pub const ALL: [Normalisation; 2] = [Normalisation::PerStep, Normalisation::PerEpisode];
    /// The name the command line and the screen use.
    pub fn name(self) -> &'static str {
        match self {
            Normalisation::PerStep => "per-step",
            Normalisation::PerEpisode => "per-episode",
        }
    }
    pub fn parse(s: &str) -> Option<Normalisation> {
        Normalisation::ALL.into_iter().find(|n| n.name() == s)
    }
    /// What a figure says of it.
    pub fn describe(self) -> &'static str {
        match self {
            Normalisation::PerStep => "per step (each step's max = 1)",
            Normalisation::PerEpisode => "per episode",
        }
    }
    /// The other one.
    pub fn toggled(self) -> Normalisation {
        match self {
            Normalisation::PerStep => Normalisation::PerEpisode,
            Normalisation::PerEpisode => Normalisation::PerStep,
        }
    }
}

/// The timeline scaled to [0, 1] for colouring (NaN stays NaN), and the numeric range
/// `(min, max)` the scale stands for.
pub fn normalised(timeline: &Timeline, norm: Normalisation) -> (Array2<f64>, (f64, f64)) {
    let mut out = timeline.rows.clone();
    match norm {
        Normalisation::PerEpisode => {
            let max = scale(finite_max(timeline.rows.iter().copied()));
            out.mapv_inplace(|x| x / max);
            (out, (0.0, max))
        }
        Normalisation::PerStep => {
            for mut row in out.rows_mut() {
                let max = scale(finite_max(row.iter().copied()));
                row.mapv_inplace(|x| x / max);
            }
            (out, (0.0, 1.0))
        }
    }
}

/// One step's row of [`normalised`], without normalising the rest.
pub fn normalised_row(timeline: &Timeline, norm: Normalisation, step: usize) -> Array1<f64> {
    let row = timeline.rows.row(step);
    let max = match norm {
        Normalisation::PerEpisode => finite_max(timeline.rows.iter().copied()),
        Normalisation::PerStep => finite_max(row.iter().copied()),
    };
    let max = scale(max);
    row.mapv(|x| x / max)
}

/// The largest finite value (-inf where there is none).
fn finite_max(it: impl Iterator<Item = f64>) -> f64 {
    it.filter(|x| x.is_finite())
        .fold(f64::NEG_INFINITY, f64::max)
}

/// What a maximum divides by: itself where positive, 1 otherwise (an all-zero row stays 0).
fn scale(max: f64) -> f64 {
    if max > 0.0 {
        max
    } else {
        1.0
    }
}

/// Timelines computed once per (episode, readout, target, params) and shared.
#[derive(Debug, Default)]
pub struct Cache {
    map: Mutex<HashMap<CacheKey, Arc<Timeline>>>,
}

/// (address, readout token, target, params).
type CacheKey = (String, Option<usize>, String, Params);

impl Cache {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn get(&self, ep: &Episode, target: &str, params: &Params) -> Option<Arc<Timeline>> {
        let key = (
            ep.address.clone(),
            super::readout_of(ep),
            target.to_string(),
            *params,
        );
        self.map.lock().ok()?.get(&key).cloned()
    }
    /// Keeps `timeline`, computed from `ep` (with its readout).
    pub fn insert(&self, ep: &Episode, timeline: Timeline) -> Arc<Timeline> {
        let key = (
            ep.address.clone(),
            super::readout_of(ep),
            timeline.target.clone(),
            timeline.params,
        );
        let timeline = Arc::new(timeline);
        if let Ok(mut m) = self.map.lock() {
            m.insert(key, timeline.clone());
        }
        timeline
    }
    /// Computes (or returns the cached) timeline.
    pub fn timeline(
        &self,
        ep: &Episode,
        target: &str,
        params: &Params,
    ) -> Result<Arc<Timeline>, AnalysisError> {
        if let Some(timeline) = self.get(ep, target, params) {
            return Ok(timeline);
        }
        let timeline = timeline(ep, target, params, |_, _| true)?.expect("not cancelled");
        Ok(self.insert(ep, timeline))
    }
    /// Forgets everything of one episode (on reload).
    pub fn forget(&self, address: &str) {
        if let Ok(mut m) = self.map.lock() {
            m.retain(|k, _| k.0 != address);
        }
    }
}

/// A timeline whose columns are summed into groups (`of[i]` is token i's group, as
/// [`token_groups`] returns it): many tokens shown as a few rows. A NaN step stays NaN.
pub fn group_columns(timeline: &Timeline, of: &[usize], groups: usize) -> Timeline {
    let mut rows = Array2::<f64>::zeros((timeline.steps(), groups));
    for (t, row) in timeline.rows.rows().into_iter().enumerate() {
        for (i, &x) in row.iter().enumerate() {
            if let Some(&g) = of.get(i) {
                if g < groups {
                    rows[[t, g]] += x;
                }
            }
        }
    }
    Timeline {
        target: timeline.target.clone(),
        params: timeline.params,
        rows,
        invalid: timeline.invalid.clone(),
        blank: timeline.blank.clone(),
    }
}

/// How much the readout row changes into each step: the L1 distance between the step's row and
/// the one before, each over its sum (the share of each token), so that a row that only grows
/// does not count as a change. 0 at step 0, and where either row is refused or all zero.
pub fn row_changes(timeline: &Timeline) -> Vec<f64> {
    let shares = |t: usize| -> Option<Vec<f64>> {
        let row = timeline.rows.row(t);
        let sum: f64 = row.iter().sum();
        (sum.is_finite() && sum > 0.0).then(|| row.iter().map(|x| x / sum).collect())
    };
    (0..timeline.steps())
        .map(|t| match (t.checked_sub(1).and_then(shares), shares(t)) {
            (Some(a), Some(b)) => a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum(),
            _ => 0.0,
        })
        .collect()
}

/// The steps where the readout row changes most: those whose [`row_changes`] is among the
/// largest tenth of the episode's (and not 0), in step order.
pub fn big_changes(timeline: &Timeline) -> Vec<usize> {
    let c = row_changes(timeline);
    let mut sorted: Vec<f64> = c.iter().copied().filter(|x| *x > 0.0).collect();
    if sorted.is_empty() {
        return Vec::new();
    }
    sorted.sort_by(|a, b| b.total_cmp(a));
    let k = (sorted.len() / 10).max(1);
    let threshold = sorted[k - 1];
    (0..c.len())
        .filter(|&t| c[t] > 0.0 && c[t] >= threshold)
        .collect()
}
