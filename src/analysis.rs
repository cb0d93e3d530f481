//! What the views need from the relevancy core over a whole episode: the readout row of one
//! step, the T x N relevancy timeline per (target, params), modality shares, and a cache.
//!
//! The terminal app and the exports both take their numbers from here, so a figure and a
//! screen never disagree.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use ndarray::{Array1, Array2, ArrayView4};

use crate::episode::{Episode, EpisodeError, Modality, StepAttn, StepTensors, Tokens};
use crate::relevancy::{self, EncDec, Params, RelevancyError};

/// Why a number could not be computed.
#[derive(Debug)]
pub enum AnalysisError {
    /// The file could not be read.
    Episode(EpisodeError),
    /// The episode has no attention (a LIBERO demonstration).
    NoAttention { address: String },
    /// The core refused the step (NaN in attention, wrong shapes, a result that overflowed).
    Step { step: usize, error: RelevancyError },
}

impl std::fmt::Display for AnalysisError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            AnalysisError::Episode(e) => write!(f, "{e}"),
            AnalysisError::NoAttention { address } => {
                write!(f, "{address}: the episode has no attention to explain")
            }
            AnalysisError::Step { step, error } => write!(f, "step {step} is invalid: {error}"),
        }
    }
}

impl std::error::Error for AnalysisError {}

impl From<EpisodeError> for AnalysisError {
    fn from(e: EpisodeError) -> Self {
        AnalysisError::Episode(e)
    }
}

/// The row that is explained and the tokens it runs over.
pub fn readout_of(ep: &Episode) -> Option<usize> {
    match (&ep.decoder_tokens, &ep.tokens) {
        (Some(d), _) => Some(d.readout),
        (None, Some(t)) => Some(t.readout),
        _ => None,
    }
}

/// One step's attention and gradient as the core takes them (a gradient of the other layout
/// cannot come from a reader; it is dropped).
// A temporary of one call, on the stack: boxing the larger variant would only add an allocation.
#[allow(clippy::large_enum_variant)]
enum Views<'a> {
    SelfAttn(ArrayView4<'a, f64>, Option<ArrayView4<'a, f64>>),
    EncDec(EncDec<'a>, Option<EncDec<'a>>),
}

fn views(st: &StepTensors) -> Views<'_> {
    match (&st.attn, &st.grad) {
        (StepAttn::SelfAttn(a), g) => Views::SelfAttn(
            a.view(),
            match g {
                Some(StepAttn::SelfAttn(g)) => Some(g.view()),
                _ => None,
            },
        ),
        (
            StepAttn::EncDec {
                encoder,
                decoder,
                cross,
            },
            g,
        ) => Views::EncDec(
            EncDec {
                encoder: encoder.view(),
                decoder: decoder.view(),
                cross: cross.view(),
            },
            g.as_ref().and_then(encdec_view),
        ),
    }
}

fn encdec_view(a: &StepAttn) -> Option<EncDec<'_>> {
    match a {
        StepAttn::EncDec {
            encoder,
            decoder,
            cross,
        } => Some(EncDec {
            encoder: encoder.view(),
            decoder: decoder.view(),
            cross: cross.view(),
        }),
        StepAttn::SelfAttn(_) => None,
    }
}

/// Reads one step with what `params` needs.
pub fn read_step(
    ep: &Episode,
    step: usize,
    target: &str,
    params: &Params,
) -> Result<StepTensors, AnalysisError> {
    if ep.layout.is_none() {
        return Err(AnalysisError::NoAttention {
            address: ep.address.clone(),
        });
    }
    let target = if params.method.needs_grad() {
        Some(target)
    } else {
        None
    };
    Ok(ep.read_step(step, target)?)
}

/// The whole relevancy matrix of one step, untouched: N x N for a single-stream model, `R_de`
/// (Q x N) for an encoder-decoder one.
pub fn full_matrix(st: &StepTensors, params: &Params) -> Result<Array2<f64>, AnalysisError> {
    let err = |error| AnalysisError::Step {
        step: st.step,
        error,
    };
    match views(st) {
        Views::SelfAttn(a, g) => relevancy::self_attn_full(a, g, params).map_err(err),
        Views::EncDec(a, g) => relevancy::encdec_full(&a, g.as_ref(), params).map_err(err),
    }
}

/// The readout row of one step, with the readout token's own entry set to 0 (single-stream
/// models; an encoder-decoder query row has no such entry). Computed by vector-matrix products.
pub fn readout_row(
    st: &StepTensors,
    params: &Params,
    readout: usize,
    self_entry_zeroed: bool,
) -> Result<Array1<f64>, AnalysisError> {
    let err = |error| AnalysisError::Step {
        step: st.step,
        error,
    };
    match views(st) {
        Views::SelfAttn(a, g) => {
            let n = a.shape()[2];
            // With n_tokens padding, the readout may sit past the valid tokens: use the last.
            let r = readout.min(n.saturating_sub(1));
            let mut row =
                relevancy::self_attn_row_with(a, g, params, r, crate::par::relevancy_exec())
                    .map_err(err)?;
            if self_entry_zeroed && r < row.len() {
                row[r] = 0.0;
            }
            Ok(row)
        }
        Views::EncDec(a, g) => relevancy::encdec_row(&a, g.as_ref(), params, readout).map_err(err),
    }
}

/// The readout row of `step` of an episode, read and computed.
pub fn step_row(
    ep: &Episode,
    step: usize,
    target: &str,
    params: &Params,
) -> Result<Array1<f64>, AnalysisError> {
    let st = read_step(ep, step, target, params)?;
    let readout = readout_of(ep).unwrap_or(0);
    readout_row(&st, params, readout, ep.decoder_tokens.is_none())
}

/// The T x N timeline of readout rows. Steps the core refused are rows of NaN, listed in
/// `invalid` with the reason.
#[derive(Debug, Clone)]
pub struct Timeline {
    pub target: String,
    pub params: Params,
    /// [T, N]; a step with fewer tokens (`n_tokens`) has zeros past them.
    pub rows: Array2<f64>,
    pub invalid: Vec<(usize, String)>,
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
/// called after each step; returning false stops early with `None`.
pub fn timeline(
    ep: &Episode,
    target: &str,
    params: &Params,
    mut progress: impl FnMut(usize, usize) -> bool,
) -> Result<Option<Timeline>, AnalysisError> {
    let n = match (&ep.decoder_tokens, &ep.tokens) {
        (Some(_), Some(t)) => t.len(),
        (None, Some(t)) => t.len(),
        _ => {
            return Err(AnalysisError::NoAttention {
                address: ep.address.clone(),
            })
        }
    };
    if params.method.needs_grad() && ep.target(target).is_none() {
        return Err(AnalysisError::Episode(EpisodeError::not_found(
            ep.address.clone(),
            "target",
            target,
            ep.targets.iter().map(|t| t.name.clone()).collect(),
        )));
    }
    let mut rows = Array2::<f64>::zeros((ep.steps, n));
    let mut invalid = Vec::new();
    for t in 0..ep.steps {
        match step_row(ep, t, target, params) {
            Ok(row) => {
                let m = row.len().min(n);
                rows.row_mut(t)
                    .slice_mut(ndarray::s![..m])
                    .assign(&row.slice(ndarray::s![..m]));
            }
            Err(AnalysisError::Step { step, error }) => {
                rows.row_mut(t).fill(f64::NAN);
                invalid.push((step, error.to_string()));
            }
            Err(e) => return Err(e),
        }
        if !progress(t + 1, ep.steps) {
            return Ok(None);
        }
    }
    Ok(Some(Timeline {
        target: target.to_string(),
        params: *params,
        rows,
        invalid,
    }))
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

/// The timeline scaled to [0, 1] for colouring (NaN stays NaN), and the numeric range
/// `(min, max)` the scale stands for.
pub fn normalised(tl: &Timeline, norm: Normalisation) -> (Array2<f64>, (f64, f64)) {
    let mut out = tl.rows.clone();
    let finite_max = |it: &mut dyn Iterator<Item = f64>| {
        it.filter(|x| x.is_finite())
            .fold(f64::NEG_INFINITY, f64::max)
    };
    match norm {
        Normalisation::PerEpisode => {
            let max = finite_max(&mut tl.rows.iter().copied());
            let max = if max > 0.0 { max } else { 1.0 };
            out.mapv_inplace(|x| x / max);
            (out, (0.0, max))
        }
        Normalisation::PerStep => {
            for mut row in out.rows_mut() {
                let max = finite_max(&mut row.iter().copied());
                if max > 0.0 {
                    row.mapv_inplace(|x| x / max);
                }
            }
            (out, (0.0, 1.0))
        }
    }
}

/// The share of each input group of a row: groups of the tokens (BAKU: one token each for
/// lang, agentview, eye_in_hand, proprio), each the group's sum over the row's total, readout
/// excluded.
#[derive(Debug, Clone, PartialEq)]
pub struct Shares {
    /// Group names, in token order of first appearance.
    pub groups: Vec<String>,
    /// [T, G]
    pub values: Array2<f64>,
}

/// Where a value in [0, 1] (clamped; NaN and Inf as 0) falls on a colour ramp of `stops`
/// (at least 2) evenly spaced stops: the stop below it and the fraction of the way to the next.
/// The screen and the figures colour by it, so they colour a value alike.
pub fn ramp_position(v: f64, stops: usize) -> (usize, f64) {
    let v = if v.is_finite() {
        v.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = v * (stops.max(2) - 1) as f64;
    let i = (x.floor() as usize).min(stops.max(2) - 2);
    (i, x - i as f64)
}

/// The sRGB colour a fraction `f` of the way from `a` to `b`, rounded.
pub fn ramp_mix(a: (u8, u8, u8), b: (u8, u8, u8), f: f64) -> (u8, u8, u8) {
    let mix = |p: u8, q: u8| (p as f64 + (q as f64 - p as f64) * f).round() as u8;
    (mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// The group a token belongs to: its camera for image tokens, its modality otherwise, with
/// single-token modalities keeping the token's own label.
pub fn token_groups(tokens: &Tokens) -> (Vec<String>, Vec<usize>) {
    let mut count: HashMap<(Modality, &str), usize> = HashMap::new();
    for i in 0..tokens.len() {
        *count
            .entry((tokens.modality[i], tokens.camera[i].as_str()))
            .or_default() += 1;
    }
    let mut groups: Vec<String> = Vec::new();
    let mut of = Vec::with_capacity(tokens.len());
    for i in 0..tokens.len() {
        let key = (tokens.modality[i], tokens.camera[i].as_str());
        let name = if count[&key] == 1 || tokens.modality[i] == Modality::Other {
            tokens.label[i].clone()
        } else if !tokens.camera[i].is_empty() {
            tokens.camera[i].clone()
        } else {
            tokens.modality[i].as_str().to_string()
        };
        let g = match groups.iter().position(|g| *g == name) {
            Some(g) => g,
            None => {
                groups.push(name);
                groups.len() - 1
            }
        };
        of.push(g);
    }
    (groups, of)
}

/// Shares of each input group per step, the readout token excluded.
pub fn modality_shares(tl: &Timeline, tokens: &Tokens, readout: Option<usize>) -> Shares {
    let (mut groups, of) = token_groups(tokens);
    let readout_group = readout.filter(|&r| r < of.len()).map(|r| of[r]);
    let n = tl.rows.ncols().min(of.len());
    let mut values = Array2::<f64>::zeros((tl.steps(), groups.len()));
    for (t, row) in tl.rows.rows().into_iter().enumerate() {
        let mut total = 0.0;
        for i in 0..n {
            if Some(i) == readout || !row[i].is_finite() {
                continue;
            }
            values[[t, of[i]]] += row[i];
            total += row[i];
        }
        if !row.iter().all(|x| !x.is_nan()) {
            values.row_mut(t).fill(f64::NAN);
        } else if total > 0.0 {
            values.row_mut(t).mapv_inplace(|x| x / total);
        }
    }
    // The readout group, if it holds only the readout token, carries no share: drop it.
    if let Some(g) = readout_group {
        if of.iter().filter(|&&x| x == g).count() == 1 {
            groups.remove(g);
            values = values.select(
                ndarray::Axis(1),
                &(0..values.ncols()).filter(|&c| c != g).collect::<Vec<_>>(),
            );
        }
    }
    Shares { groups, values }
}

/// Timelines computed once per (episode, target, params) and shared.
#[derive(Debug, Default)]
pub struct Cache {
    map: Mutex<HashMap<(String, String, Params), Arc<Timeline>>>,
}

impl Cache {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn get(&self, ep: &Episode, target: &str, params: &Params) -> Option<Arc<Timeline>> {
        let key = (ep.address.clone(), target.to_string(), *params);
        self.map.lock().ok()?.get(&key).cloned()
    }
    pub fn insert(&self, ep: &Episode, tl: Timeline) -> Arc<Timeline> {
        let key = (ep.address.clone(), tl.target.clone(), tl.params);
        let tl = Arc::new(tl);
        if let Ok(mut m) = self.map.lock() {
            m.insert(key, tl.clone());
        }
        tl
    }
    /// Computes (or returns the cached) timeline.
    pub fn timeline(
        &self,
        ep: &Episode,
        target: &str,
        params: &Params,
    ) -> Result<Arc<Timeline>, AnalysisError> {
        if let Some(tl) = self.get(ep, target, params) {
            return Ok(tl);
        }
        let tl = timeline(ep, target, params, |_, _| true)?.expect("not cancelled");
        Ok(self.insert(ep, tl))
    }
    /// Forgets everything of one episode (on reload).
    pub fn forget(&self, address: &str) {
        if let Ok(mut m) = self.map.lock() {
            m.retain(|k, _| k.0 != address);
        }
    }
}

/// The attention of one layer at one step, untouched by any relevancy rule: one head, or the
/// head mean (`head: None`). Layers run over the episode's self-attention; for an
/// encoder-decoder model, over the encoder's layers first, then the decoder's self-attention.
/// Data access for the plain attention view, not a relevancy method.
pub fn layer_attention(
    st: &StepTensors,
    layer: usize,
    head: Option<usize>,
) -> Result<Array2<f64>, AnalysisError> {
    let a = match &st.attn {
        StepAttn::SelfAttn(a) => a.view(),
        StepAttn::EncDec {
            encoder, decoder, ..
        } => {
            let le = encoder.shape()[0];
            if layer < le {
                encoder.view()
            } else {
                return layer_of(st.step, decoder.view(), layer - le, head, le);
            }
        }
    };
    layer_of(st.step, a, layer, head, 0)
}

fn layer_of(
    step: usize,
    a: ndarray::ArrayView4<f64>,
    layer: usize,
    head: Option<usize>,
    offset: usize,
) -> Result<Array2<f64>, AnalysisError> {
    let (l, h) = (a.shape()[0], a.shape()[1]);
    if layer >= l {
        return Err(AnalysisError::Step {
            step,
            error: RelevancyError::Layer {
                what: "layer".into(),
                index: (layer + offset) as i64,
                layers: l + offset,
            },
        });
    }
    let la = a.index_axis(ndarray::Axis(0), layer);
    match head {
        Some(hd) if hd >= h => Err(AnalysisError::Step {
            step,
            error: RelevancyError::Shape {
                what: "head".into(),
                detail: format!("head {hd} is out of range for {h} heads"),
            },
        }),
        Some(hd) => Ok(la.index_axis(ndarray::Axis(0), hd).to_owned()),
        None => Ok(la
            .mean_axis(ndarray::Axis(0))
            .unwrap_or_else(|| Array2::zeros((la.shape()[1], la.shape()[2])))),
    }
}

/// A timeline whose columns are summed into groups (`of[i]` is token i's group, as
/// [`token_groups`] returns it): many tokens shown as a few rows. A NaN step stays NaN.
pub fn group_columns(tl: &Timeline, of: &[usize], groups: usize) -> Timeline {
    let mut rows = Array2::<f64>::zeros((tl.steps(), groups));
    for (t, row) in tl.rows.rows().into_iter().enumerate() {
        for (i, &x) in row.iter().enumerate() {
            if let Some(&g) = of.get(i) {
                if g < groups {
                    rows[[t, g]] += x;
                }
            }
        }
    }
    Timeline {
        target: tl.target.clone(),
        params: tl.params,
        rows,
        invalid: tl.invalid.clone(),
    }
}

/// The relevancy of a camera's image-patch tokens laid out on the patch grid (FORMAT.md
/// `/tokens/patch` and attr `patch_grid`), each divided by the largest of them: `[rows, cols]` in
/// [0, 1], NaN where no token covers a patch. `None` where no token of `camera` carries a patch
/// or the row has no finite value there (an invalid step).
pub fn patch_relevancy(
    tokens: &Tokens,
    row: ndarray::ArrayView1<f64>,
    camera: &str,
) -> Option<Array2<f64>> {
    let (rows, cols) = tokens.patch_grid?;
    if rows == 0 || cols == 0 {
        return None;
    }
    let mut grid = Array2::<f64>::from_elem((rows, cols), f64::NAN);
    let mut any = false;
    for i in 0..tokens.len().min(row.len()) {
        if tokens.camera[i] != camera {
            continue;
        }
        if let Some((r, c)) = tokens.patch[i] {
            if r < rows && c < cols && row[i].is_finite() {
                let cell = &mut grid[[r, c]];
                *cell = if cell.is_nan() {
                    row[i]
                } else {
                    *cell + row[i]
                };
                any = true;
            }
        }
    }
    if !any {
        return None;
    }
    let max = grid
        .iter()
        .filter(|x| x.is_finite())
        .fold(f64::NEG_INFINITY, |a, &b| a.max(b));
    if max > 0.0 {
        grid.mapv_inplace(|x| x / max);
    }
    Some(grid)
}

/// The relevancy shares of one target over an episode.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TargetSummary {
    pub target: String,
    /// Input groups ([`token_groups`], the readout excluded).
    pub groups: Vec<String>,
    /// Mean share of each group over the valid steps.
    pub mean_share: Vec<f64>,
    /// Share of each group at the last valid step.
    pub final_share: Vec<f64>,
    /// Steps the core refused (NaN in attention, ...).
    pub invalid_steps: usize,
}

/// One row of `attnscope summary`: what the episode is, and per target the shares.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EpisodeSummary {
    pub path: String,
    pub kind: &'static str,
    pub task_name: Option<String>,
    pub steps: usize,
    pub success: Option<bool>,
    pub first_success_step: Option<usize>,
    pub targets: Vec<TargetSummary>,
}

/// Summarises an episode with `params` for each of its targets (none for episodes without
/// attention); the timelines go through `cache`.
pub fn summarise(
    ep: &Episode,
    cache: &Cache,
    params: &Params,
) -> Result<EpisodeSummary, AnalysisError> {
    let mut targets = Vec::new();
    if let (Some(tokens), Some(_)) = (&ep.tokens, ep.layout) {
        let names: Vec<String> = if params.method.needs_grad() {
            ep.targets.iter().map(|t| t.name.clone()).collect()
        } else {
            // Methods without a gradient give one map whatever the target.
            vec![ep
                .targets
                .first()
                .map(|t| t.name.clone())
                .unwrap_or_default()]
        };
        let readout = if ep.decoder_tokens.is_some() {
            None
        } else {
            readout_of(ep)
        };
        for name in names {
            let tl = cache.timeline(ep, &name, params)?;
            let shares = modality_shares(&tl, tokens, readout);
            let g = shares.groups.len();
            let valid: Vec<usize> = (0..shares.values.nrows())
                .filter(|&t| shares.values.row(t).iter().all(|x| x.is_finite()))
                .collect();
            let mut mean = vec![f64::NAN; g];
            let mut last = vec![f64::NAN; g];
            if !valid.is_empty() {
                for (j, m) in mean.iter_mut().enumerate() {
                    *m = valid.iter().map(|&t| shares.values[[t, j]]).sum::<f64>()
                        / valid.len() as f64;
                }
                let t = *valid.last().expect("non-empty");
                for (j, l) in last.iter_mut().enumerate() {
                    *l = shares.values[[t, j]];
                }
            }
            targets.push(TargetSummary {
                target: name,
                groups: shares.groups,
                mean_share: mean,
                final_share: last,
                invalid_steps: tl.invalid.len(),
            });
        }
    }
    Ok(EpisodeSummary {
        path: ep.address.clone(),
        kind: ep.kind.as_str(),
        task_name: ep.task_name(),
        steps: ep.steps,
        success: ep.succeeded(),
        first_success_step: ep.first_success(),
        targets,
    })
}
