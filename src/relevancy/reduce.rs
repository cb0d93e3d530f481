//! One step reduced to what the views need, by the rules of the rest of the core: every readout
//! row the inspector offers (each method, head weighting, fusion, start layer and layer) for one
//! or more readouts, the readout's attention row at every layer and head, and the attention each
//! key receives (the sink report). A recorder of a π0-size policy calls this at record time
//! (through the `attnscope_core` Python module) and stores kilobytes where the step's tensors
//! are hundreds of megabytes; FORMAT.md `steps/reduced` says how they are stored.
//!
//! Same rules, same bits: the rows come from the functions [`super::self_attn_row_with`] runs
//! (the row path's vectors, its layer maps and its fusions), driven for several start vectors
//! at once, and a start layer's row is the row path's vector after that layer (the path goes
//! from the last layer down, so one pass gives every start layer). Each row equals
//! `self_attn_row_with` of its parameters bit for bit (tested for every key, index and readout).
//!
//! Families ([`RowKey`]): `chefer_mean`, `chefer_gradnorm`, `chefer_max`, `grad-rollout`,
//! `rollout_mean`, `rollout_max`, `rollout_min`, indexed by start layer; `raw`, `gradcam`,
//! indexed by layer; `gradsam` (Grad-SAM: the mean over every layer and head, which no start
//! layer or layer changes), one row, index 0 (start layer 0: it runs over layers 0..L-1).
//! Single-stream models only.

use ndarray::{Array2, Array3, Array4, ArrayView4};

use super::baselines::{gradsam_row, rollout_fuse, rollout_vecs_at};
use super::kernel::{
    fuse_row, gradcam_weights_at, need_heads, one_layer, same_shape, shape_err, start_layer, Fuse,
    Stack, Value,
};
use super::self_attn::{chefer_states, RowState};
use super::{Exec, Fusion, Heads, Method, Params, RelevancyError};

/// A family of readout rows: one method with its head weighting or fusion, over every start
/// layer (or every layer, for `raw` and `gradcam`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum RowKey {
    Chefer(Heads),
    GradRollout,
    GradCam,
    /// Grad-SAM: one row (`mean_{l,h} A ⊙ max(0, ∇A)` over every layer and head).
    GradSam,
    Raw,
    Rollout(Fusion),
}

impl RowKey {
    /// The families that need a target's gradient, in the order the format lists them.
    pub const GRADIENT: [RowKey; 6] = [
        RowKey::Chefer(Heads::Mean),
        RowKey::Chefer(Heads::GradNorm),
        RowKey::Chefer(Heads::Max),
        RowKey::GradRollout,
        RowKey::GradCam,
        RowKey::GradSam,
    ];
    /// The families of the attention alone.
    pub const ATTENTION: [RowKey; 4] = [
        RowKey::Raw,
        RowKey::Rollout(Fusion::Mean),
        RowKey::Rollout(Fusion::Max),
        RowKey::Rollout(Fusion::Min),
    ];

    /// Every family: the gradient ones, then the attention ones.
    pub fn all() -> impl Iterator<Item = RowKey> {
        RowKey::GRADIENT.into_iter().chain(RowKey::ATTENTION)
    }

    /// The dataset name (FORMAT.md `steps/reduced`).
    pub fn name(self) -> &'static str {
        match self {
            RowKey::Chefer(Heads::Mean) => "chefer_mean",
            RowKey::Chefer(Heads::GradNorm) => "chefer_gradnorm",
            RowKey::Chefer(Heads::Max) => "chefer_max",
            RowKey::GradRollout => "grad-rollout",
            RowKey::GradCam => "gradcam",
            RowKey::GradSam => "gradsam",
            RowKey::Raw => "raw",
            RowKey::Rollout(Fusion::Mean) => "rollout_mean",
            RowKey::Rollout(Fusion::Max) => "rollout_max",
            RowKey::Rollout(Fusion::Min) => "rollout_min",
        }
    }

    pub fn parse(s: &str) -> Option<RowKey> {
        RowKey::all().find(|k| k.name() == s)
    }

    /// Whether the family is of a target (its gradient).
    pub fn needs_grad(self) -> bool {
        matches!(
            self,
            RowKey::Chefer(_) | RowKey::GradRollout | RowKey::GradCam | RowKey::GradSam
        )
    }

    /// Whether its rows are indexed by the layer shown (`raw`, `gradcam`) rather than by the
    /// start layer.
    pub fn by_layer(self) -> bool {
        matches!(self, RowKey::Raw | RowKey::GradCam)
    }

    /// The indices of a main readout's rows over `layers` layers: every start layer (or layer),
    /// or for `gradsam`, which no start layer changes, start layer 0 alone.
    pub fn indices(self, layers: usize) -> Vec<usize> {
        match self {
            RowKey::GradSam => vec![0],
            _ => (0..layers).collect(),
        }
    }

    /// The method, with the defaults for what the family does not fix.
    pub fn method(self) -> Method {
        match self {
            RowKey::Chefer(_) => Method::Chefer,
            RowKey::GradRollout => Method::GradRollout,
            RowKey::GradCam => Method::GradCam,
            RowKey::GradSam => Method::GradSam,
            RowKey::Raw => Method::Raw,
            RowKey::Rollout(_) => Method::Rollout,
        }
    }

    /// The parameters of the row at `index` (a start layer, or a layer): the family's method,
    /// head weighting and fusion, the defaults elsewhere.
    pub fn params(self, index: usize) -> Params {
        let mut p = Params {
            method: self.method(),
            ..Params::DEFAULT
        };
        match self {
            RowKey::Chefer(h) => p.heads = h,
            RowKey::Rollout(f) => p.fusion = f,
            _ => {}
        }
        if self.by_layer() {
            p.layer = index as i64;
        } else {
            p.start_layer = index as i64;
        }
        p
    }

    /// The family and index whose row is the readout row of `params` over `layers` layers
    /// (indices resolved: a negative start layer or layer counts from the end). Precomputed
    /// maps and Shapley values are read from the file, not reduced: `None`; so are the methods
    /// no family reduces (AttCAT, value-norm, the replay's attributions). Grad-SAM's one row
    /// (index 0) serves every start layer and layer, as the core's Grad-SAM takes neither.
    pub fn of(params: &Params, layers: usize) -> Option<Result<(RowKey, usize), RelevancyError>> {
        let (key, by_layer) = match params.method {
            Method::Chefer => (RowKey::Chefer(params.heads), false),
            Method::Rollout => (RowKey::Rollout(params.fusion), false),
            Method::GradRollout => (RowKey::GradRollout, false),
            Method::Raw => (RowKey::Raw, true),
            Method::GradCam => (RowKey::GradCam, true),
            Method::GradSam => return Some(Ok((RowKey::GradSam, 0))),
            // Read from the file, or (AttCAT, value-norm) not among the reduced families.
            Method::Precomputed(_)
            | Method::Shapley
            | Method::AttCat
            | Method::ValueNorm
            | Method::AttnLrp
            | Method::CpLrp
            | Method::IntGrad => return None,
        };
        let index = if by_layer {
            one_layer("layer", params.layer, layers)
        } else {
            start_layer("start layer", params.start_layer, layers)
        };
        Some(index.map(|i| (key, i)))
    }
}

/// One family's rows for several readouts: `rows[[r, k, j]]`, for readout `r`, index `k` (the
/// start layer, or the layer: [`RowKey::indices`], one for `gradsam`) and token `j` (over every
/// token of the step, 0 at absent ones).
/// A row that overflowed from finite inputs (the full path refuses it) is all NaN.
#[derive(Debug, Clone, PartialEq)]
pub struct Rows {
    pub key: RowKey,
    pub rows: Array3<f64>,
}

/// A step cut to the tokens it has: the attention and gradient as contiguous stacks.
struct Cut<'a, T: Value> {
    attn: Stack<'a, T>,
    grad: Option<Stack<'a, T>>,
    /// The step's tokens in the cut (`None`: all of them).
    present: Option<&'a [usize]>,
    /// Every token of the step.
    n: usize,
}

/// A step cut to the tokens `idx` (increasing): the rows and columns `idx` of every map, in the
/// input's own type (a masked float16 step stays float16). What [`rows`] computes over, and what
/// a caller computing one row of a masked step cuts it with.
pub fn cut_step<T: Value>(a: ArrayView4<T>, idx: &[usize]) -> Array4<T> {
    cut4(a, idx)
}

/// Copies the rows and columns `idx` of every map.
fn cut4<T: Value>(a: ArrayView4<T>, idx: &[usize]) -> Array4<T> {
    let (l, h) = (a.shape()[0], a.shape()[1]);
    let m = idx.len();
    let mut out = Vec::with_capacity(l * h * m * m);
    for li in 0..l {
        for hi in 0..h {
            for &i in idx {
                for &j in idx {
                    out.push(a[[li, hi, i, j]]);
                }
            }
        }
    }
    Array4::from_shape_vec((l, h, m, m), out).expect("cut shape")
}

/// The checks of [`super::self_attn_row_with`] (shapes, then a present list that makes sense),
/// and the step cut to its present tokens.
fn prepare<'a, T: Value>(
    attn: ArrayView4<'a, T>,
    grad: Option<ArrayView4<'a, T>>,
    present: Option<&'a [usize]>,
    owned: &'a mut Option<(Array4<T>, Option<Array4<T>>)>,
) -> Result<Cut<'a, T>, RelevancyError> {
    let (_, _, nq, nk) = attn.dim();
    if nq != nk {
        return Err(shape_err(
            "attn",
            format!("expected [L, H, N, N], got {:?}", attn.shape()),
        ));
    }
    if let Some(p) = present {
        if let Some(w) = p.windows(2).find(|w| w[0] >= w[1]) {
            return Err(shape_err(
                "present",
                format!("token indices must increase ({} then {})", w[0], w[1]),
            ));
        }
        if let Some(&i) = p.iter().find(|&&i| i >= nq) {
            return Err(shape_err("present", format!("token {i} of {nq} tokens")));
        }
    }
    let (a, g) = match present {
        Some(p) if p.len() < nq => {
            *owned = Some((cut4(attn, p), grad.map(|g| cut4(g, p))));
            let (a, g) = owned.as_ref().expect("just set");
            (
                Stack::new(a.view()),
                g.as_ref().map(|g| Stack::new(g.view())),
            )
        }
        _ => (Stack::new(attn), grad.map(Stack::new)),
    };
    need_heads("attn", &a)?;
    if a.layers == 0 {
        return Err(shape_err(
            "attn",
            "a reduced step needs at least one layer".into(),
        ));
    }
    if let Some(g) = &g {
        same_shape("grad", &a, g)?;
    }
    Ok(Cut {
        attn: a,
        grad: g,
        present: present.filter(|p| p.len() < nq),
        n: nq,
    })
}

impl<T: Value> Cut<'_, T> {
    /// The position of token `i` in the cut.
    fn position(&self, i: usize) -> Result<usize, RelevancyError> {
        match self.present {
            None if i < self.n => Ok(i),
            None => Err(shape_err("row", format!("row {i} of {} tokens", self.n))),
            Some(p) => p.binary_search(&i).map_err(|_| {
                shape_err(
                    "token_mask",
                    format!("the readout token {i} is absent at this step"),
                )
            }),
        }
    }

    /// A row over the cut's tokens put back among every token of the step (0 at absent ones).
    fn scatter(&self, row: &[f64], out: &mut [f64]) {
        match self.present {
            None => out.copy_from_slice(row),
            Some(p) => {
                out.fill(0.0);
                for (&i, &v) in p.iter().zip(row) {
                    out[i] = v;
                }
            }
        }
    }
}

/// The readout rows of `keys` for the readouts `readouts` (token indices) of one step, every
/// index of each family: each row equal, bit for bit, to [`super::self_attn_row_with`] with
/// [`RowKey::params`] of its index, where the step is cut to `present` (the tokens it has,
/// increasing; `None`: all) as the analysis cuts a masked step, and the row put back among every
/// token. One result per key, in the order of `keys`: a gradient family without `grad` is
/// [`RelevancyError::NoGradient`]; a NaN or Inf in the attention refuses every family, one in
/// the gradient the gradient families (the error the full path gives). Families run side by
/// side on `exec.threads` threads (one at a time, on the row path's own threads, with one
/// family).
pub fn rows<T: Value>(
    attn: ArrayView4<T>,
    grad: Option<ArrayView4<T>>,
    keys: &[RowKey],
    readouts: &[usize],
    present: Option<&[usize]>,
    exec: Exec,
) -> Result<Vec<Result<Rows, RelevancyError>>, RelevancyError> {
    let mut owned = None;
    let cut = prepare(attn, grad, present, &mut owned)?;
    let pos: Vec<usize> = readouts
        .iter()
        .map(|&i| cut.position(i))
        .collect::<Result<_, _>>()?;
    let attn_ok = cut.attn.check_finite("attn");
    let grad_ok = match (&attn_ok, &cut.grad) {
        (Err(e), _) => Err(e.clone()),
        (Ok(()), Some(g)) => g.check_finite("grad"),
        (Ok(()), None) => Ok(()),
    };
    let threads = exec.threads.max(1).min(keys.len().max(1));
    let one = |k: RowKey, ex: Exec| -> Result<Rows, RelevancyError> {
        if k.needs_grad() {
            let g = cut
                .grad
                .as_ref()
                .ok_or(RelevancyError::NoGradient { method: k.method() })?;
            grad_ok.clone()?;
            Ok(family(&cut, Some(g), k, &pos, ex))
        } else {
            attn_ok.clone()?;
            Ok(family(&cut, None, k, &pos, ex))
        }
    };
    if threads == 1 {
        return Ok(keys.iter().map(|&k| one(k, exec)).collect());
    }
    // Families side by side, each on one thread.
    let next = std::sync::atomic::AtomicUsize::new(0);
    let single = Exec { threads: 1, ..exec };
    let mut done: Vec<(usize, Result<Rows, RelevancyError>)> = std::thread::scope(|s| {
        let work = || {
            let mut mine = Vec::new();
            loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let Some(&k) = keys.get(i) else { break };
                mine.push((i, one(k, single)));
            }
            mine
        };
        let others: Vec<_> = (1..threads)
            .filter_map(|_| std::thread::Builder::new().spawn_scoped(s, work).ok())
            .collect();
        let mut all = work();
        for h in others {
            all.extend(h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)));
        }
        all
    });
    done.sort_by_key(|(i, _)| *i);
    Ok(done.into_iter().map(|(_, r)| r).collect())
}

/// One family's rows, the inputs checked finite already.
fn family<T: Value>(
    cut: &Cut<T>,
    grad: Option<&Stack<T>>,
    key: RowKey,
    pos: &[usize],
    exec: Exec,
) -> Rows {
    let k = key.indices(cut.attn.layers).len();
    let mut out = Array3::<f64>::zeros((pos.len(), k, cut.n));
    fill(cut, grad, key, pos, exec, &mut out);
    Rows { key, rows: out }
}

/// [`family`] into `out` ([R, K, N]).
fn fill<T: Value>(
    cut: &Cut<T>,
    grad: Option<&Stack<T>>,
    key: RowKey,
    pos: &[usize],
    exec: Exec,
    out: &mut Array3<f64>,
) {
    let a = &cut.attn;
    let (l, m) = (a.layers, a.nq);
    let mut put = |r: usize, k: usize, row: &[f64]| {
        let mut dst = out.slice_mut(ndarray::s![r, k, ..]);
        let dst = dst.as_slice_mut().expect("a row of a standard array");
        if row.iter().all(|x| x.is_finite()) {
            cut.scatter(row, dst);
        } else {
            dst.fill(f64::NAN);
        }
    };
    let unit = |i: usize| {
        let mut e = vec![0.0; m];
        e[i] = 1.0;
        e
    };
    match key {
        RowKey::Chefer(heads) => {
            let g = grad.expect("a gradient family has its gradient");
            let mut states: Vec<RowState> =
                pos.iter().map(|&i| RowState::new(a, unit(i))).collect();
            let mut after = |layer: usize, s: &[RowState]| {
                for (r, st) in s.iter().enumerate() {
                    put(r, layer, &st.r);
                }
            };
            // Inputs checked already: the row path runs without its checks (the same values).
            chefer_states(
                a,
                g,
                heads,
                0,
                false,
                &mut states,
                &mut after,
                exec.simd,
                exec.threads,
            );
        }
        RowKey::Rollout(_) | RowKey::GradRollout => {
            let (fuse, g) = match key {
                RowKey::Rollout(f) => (rollout_fuse(f), None),
                _ => (Fuse::GradMean, grad),
            };
            let mut rs: Vec<Vec<f64>> = pos.iter().map(|&i| unit(i)).collect();
            let mut after = |layer: usize, s: &[Vec<f64>]| {
                for (r, v) in s.iter().enumerate() {
                    put(r, layer, v);
                }
            };
            rollout_vecs_at(exec.simd, a, g, fuse, 0, &mut rs, &mut after);
        }
        RowKey::GradSam => {
            // The row path's own function: the same operations in the same order.
            let g = grad.expect("gradsam has its gradient");
            for (r, &i) in pos.iter().enumerate() {
                put(r, 0, &gradsam_row(a, g, i));
            }
        }
        RowKey::Raw | RowKey::GradCam => {
            let mut w = vec![0.0; a.heads];
            let mut buf = vec![0.0; m];
            for layer in 0..l {
                let fuse = if key == RowKey::GradCam {
                    gradcam_weights_at(
                        exec.simd,
                        grad.expect("gradcam has its gradient"),
                        layer,
                        &mut w,
                    );
                    Fuse::GradCam(&w)
                } else {
                    Fuse::Mean
                };
                for (r, &i) in pos.iter().enumerate() {
                    fuse_row(fuse, a, grad, layer, i, &mut buf);
                    put(r, layer, &buf);
                }
            }
        }
    }
}

/// The attention each key token receives at each layer, `[L, N]`: the mean over heads and over
/// the step's query tokens of its column, `mean_{h,i} A[l, h, i, j]` (rows sum to 1, so each
/// layer's values sum to 1 where every row does). Over the tokens of `present` (0 at absent
/// ones). What the sink report ranks tokens by. A NaN or Inf in the attention is refused.
pub fn received<T: Value>(
    attn: ArrayView4<T>,
    present: Option<&[usize]>,
) -> Result<Array2<f64>, RelevancyError> {
    let mut owned = None;
    let cut = prepare(attn, None, present, &mut owned)?;
    cut.attn.check_finite("attn")?;
    let a = &cut.attn;
    let (l, h, m) = (a.layers, a.heads, a.nq);
    let mut out = Array2::<f64>::zeros((l, cut.n));
    let mut acc = vec![0.0; m];
    let inv = 1.0 / (h * m).max(1) as f64;
    for layer in 0..l {
        acc.fill(0.0);
        for head in 0..h {
            for i in 0..m {
                for (o, &x) in acc.iter_mut().zip(a.row(layer, head, i)) {
                    *o += x.f();
                }
            }
        }
        acc.iter_mut().for_each(|x| *x *= inv);
        let mut dst = out.row_mut(layer);
        cut.scatter(&acc, dst.as_slice_mut().expect("a row of a standard array"));
    }
    Ok(out)
}

/// The readout's attention rows, `[L, H, N]`: `attn[l, h, readout, :]` for every layer and head,
/// the values untouched (what the layers x heads grid shows where a step's maps are not kept).
pub fn attention_rows<T: Value>(
    attn: ArrayView4<T>,
    readout: usize,
) -> Result<Array3<T>, RelevancyError> {
    let (_, _, nq, nk) = attn.dim();
    if nq != nk {
        return Err(shape_err(
            "attn",
            format!("expected [L, H, N, N], got {:?}", attn.shape()),
        ));
    }
    if readout >= nq {
        return Err(shape_err("row", format!("row {readout} of {nq} tokens")));
    }
    Ok(attn.index_axis(ndarray::Axis(2), readout).to_owned())
}

/// The format's version of `steps/reduced` (FORMAT.md).
pub const FORMAT_VERSION: i64 = 1;

/// The families a file keeps for the readouts besides the main one, by default: Chefer with
/// head mean and grad-rollout (of each target), raw attention and rollout by mean, each at its
/// default index (start layer 0; the last layer).
pub const EXTRA_KEYS: [RowKey; 4] = [
    RowKey::Chefer(Heads::Mean),
    RowKey::GradRollout,
    RowKey::Raw,
    RowKey::Rollout(Fusion::Mean),
];

/// The default index of a family over `layers` layers: start layer 0, or the last layer
/// (`gradsam`: 0, its one row).
pub fn default_index(key: RowKey, layers: usize) -> usize {
    if key.by_layer() {
        layers.saturating_sub(1)
    } else {
        0
    }
}

/// Where a family's rows of one readout are stored, under `steps/reduced/`:
/// `readout/<i>/<key>`, or `readout/<i>/<target>/<key>` for a gradient family.
pub fn row_path(readout: usize, target: Option<&str>, key: RowKey) -> String {
    match target {
        Some(t) if key.needs_grad() => format!("readout/{readout}/{t}/{}", key.name()),
        _ => format!("readout/{readout}/{}", key.name()),
    }
}

/// Where the readout's attention rows are stored, under `steps/reduced/`.
pub fn attention_path(readout: usize) -> String {
    format!("readout/{readout}/attention")
}

/// Where the received attention is stored, under `steps/reduced/`.
pub const RECEIVED_PATH: &str = "received";

/// What a reduced episode holds per step: the datasets under `steps/reduced/` (each `[T, ...]`
/// with the per-step `shape`), their element type and attributes.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetSpec {
    pub path: String,
    /// One step's shape.
    pub shape: Vec<usize>,
    /// `float32`, or the attention's own type (`float16`, `float32`, `float64`) for the
    /// readout's attention rows.
    pub dtype: String,
    /// Integer attributes: `index` (the start layers, or the layers, of a family's rows).
    pub index: Option<Vec<usize>>,
    /// `start_layer` or `layer`: what `index` counts.
    pub by: Option<&'static str>,
}

/// The datasets of a reduced episode of `layers` layers, `heads` heads and `tokens` tokens:
/// for the main readout every family of each target (and of the attention) at every index
/// ([`RowKey::indices`]), and
/// its attention rows; for each extra readout the families `extra_keys` at their default index;
/// the received attention. `dtype` is the attention's.
#[allow(clippy::too_many_arguments)]
pub fn layout(
    layers: usize,
    heads: usize,
    tokens: usize,
    readout: usize,
    extra_readouts: &[usize],
    targets: &[&str],
    extra_keys: &[RowKey],
    dtype: &str,
) -> Vec<DatasetSpec> {
    let mut out = Vec::new();
    let family = |out: &mut Vec<DatasetSpec>, r: usize, key: RowKey, index: Vec<usize>| {
        let push = |out: &mut Vec<DatasetSpec>, t: Option<&str>| {
            out.push(DatasetSpec {
                path: row_path(r, t, key),
                shape: vec![index.len(), tokens],
                dtype: "float32".into(),
                index: Some(index.clone()),
                by: Some(if key.by_layer() {
                    "layer"
                } else {
                    "start_layer"
                }),
            })
        };
        if key.needs_grad() {
            for t in targets {
                push(out, Some(t));
            }
        } else {
            push(out, None);
        }
    };
    for key in RowKey::all() {
        family(&mut out, readout, key, key.indices(layers));
    }
    out.push(DatasetSpec {
        path: attention_path(readout),
        shape: vec![layers, heads, tokens],
        dtype: dtype.into(),
        index: None,
        by: None,
    });
    for &r in extra_readouts.iter().filter(|&&r| r != readout) {
        for key in RowKey::all().filter(|k| extra_keys.contains(k)) {
            family(&mut out, r, key, vec![default_index(key, layers)]);
        }
    }
    out.push(DatasetSpec {
        path: RECEIVED_PATH.into(),
        shape: vec![layers, tokens],
        dtype: "float32".into(),
        index: None,
        by: None,
    });
    out
}

/// One dataset's values of one step: float32 (rows, received attention) or the attention's own
/// type (its rows).
#[derive(Debug, Clone, PartialEq)]
pub enum StepValues<T> {
    F32(ndarray::ArrayD<f32>),
    Own(ndarray::ArrayD<T>),
}

/// One step reduced as [`layout`] lays it out: every dataset's values, in the layout's order.
/// Never refuses a step for its values: where the full path refuses a family (a NaN or Inf in
/// the attention, or in a target's gradient), its rows are stored as NaN, as the received
/// attention is where the attention is not finite; a reader shows such a step as refused.
/// Shapes that do not fit, a readout absent at the step, a present list out of order: errors.
#[allow(clippy::too_many_arguments)]
pub fn step<T: Value>(
    attn: ArrayView4<T>,
    grads: &[(&str, ArrayView4<T>)],
    readout: usize,
    extra_readouts: &[usize],
    extra_keys: &[RowKey],
    present: Option<&[usize]>,
    exec: Exec,
) -> Result<Vec<(String, StepValues<T>)>, RelevancyError> {
    let (layers, heads, n, _) = attn.dim();
    let targets: Vec<&str> = grads.iter().map(|(t, _)| *t).collect();
    let extras: Vec<usize> = extra_readouts
        .iter()
        .copied()
        .filter(|&r| r != readout)
        .collect();
    let specs = layout(
        layers,
        heads,
        n,
        readout,
        &extras,
        &targets,
        extra_keys,
        T::NAME,
    );
    let mut values: std::collections::HashMap<String, StepValues<T>> = Default::default();
    let nan_rows = |k: usize| ndarray::ArrayD::<f32>::from_elem(vec![k, n], f32::NAN);
    let mut keep = |path: String, r: Result<&Rows, &RelevancyError>, ri: usize, index: &[usize]| {
        let v = match r {
            Ok(rows) => {
                let mut out = ndarray::ArrayD::<f32>::zeros(vec![index.len(), n]);
                for (o, &k) in index.iter().enumerate() {
                    for j in 0..n {
                        out[[o, j]] = rows.rows[[ri, k, j]] as f32;
                    }
                }
                out
            }
            Err(_) => nan_rows(index.len()),
        };
        values.insert(path, StepValues::F32(v));
    };
    // The families the extra readouts keep are computed with the main readout (one pass each);
    // the others for the main readout alone.
    let with_extras: Vec<RowKey> = RowKey::all().filter(|k| extra_keys.contains(k)).collect();
    let alone: Vec<RowKey> = RowKey::all().filter(|k| !extra_keys.contains(k)).collect();
    let mut readouts = vec![readout];
    readouts.extend(&extras);
    let attention: Vec<RowKey> = RowKey::ATTENTION.to_vec();
    let run = |keys: &[RowKey], g: Option<ArrayView4<T>>, rs: &[usize]| {
        rows(attn, g, keys, rs, present, exec)
    };
    for (keys, rs) in [(&with_extras, &readouts[..]), (&alone, &readouts[..1])] {
        let att: Vec<RowKey> = keys
            .iter()
            .copied()
            .filter(|k| attention.contains(k))
            .collect();
        let grd: Vec<RowKey> = keys.iter().copied().filter(|k| k.needs_grad()).collect();
        if !att.is_empty() {
            for (k, r) in att.iter().zip(run(&att, None, rs)?) {
                for (ri, &ro) in rs.iter().enumerate() {
                    let index = if ri == 0 {
                        k.indices(layers)
                    } else {
                        vec![default_index(*k, layers)]
                    };
                    keep(row_path(ro, None, *k), r.as_ref(), ri, &index);
                }
            }
        }
        for (t, g) in grads {
            if grd.is_empty() {
                break;
            }
            for (k, r) in grd.iter().zip(run(&grd, Some(*g), rs)?) {
                for (ri, &ro) in rs.iter().enumerate() {
                    let index = if ri == 0 {
                        k.indices(layers)
                    } else {
                        vec![default_index(*k, layers)]
                    };
                    keep(row_path(ro, Some(t), *k), r.as_ref(), ri, &index);
                }
            }
        }
    }
    values.insert(
        attention_path(readout),
        StepValues::Own(attention_rows(attn, readout)?.into_dyn()),
    );
    let rec = match received(attn, present) {
        Ok(r) => r.mapv(|x| x as f32),
        Err(RelevancyError::NonFinite { .. }) => Array2::from_elem((layers, n), f32::NAN),
        Err(e) => return Err(e),
    };
    values.insert(RECEIVED_PATH.into(), StepValues::F32(rec.into_dyn()));
    Ok(specs
        .into_iter()
        .map(|s| {
            let v = values
                .remove(&s.path)
                .expect("every dataset of the layout computed");
            (s.path, v)
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::relevancy::{self_attn_row_with, SimdLevel};
    use ndarray::Axis;

    /// Softmax-like rows and signed gradients from a xorshift stream.
    fn step(l: usize, h: usize, n: usize, seed: u64) -> (Array4<f64>, Array4<f64>) {
        let mut x = seed | 1;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut a = Array4::from_shape_simple_fn((l, h, n, n), || (3.0 * next()).exp());
        // Some exact zeros, as causal masks and padding make them.
        for ((_, _, i, j), v) in a.indexed_iter_mut() {
            if j > i + 3 {
                *v = 0.0;
            }
        }
        for mut row in a.rows_mut() {
            let s = row.sum();
            row /= s;
        }
        let g = Array4::from_shape_simple_fn((l, h, n, n), || 2.0 * next() - 1.0);
        (a, g)
    }

    /// Every row of every family against `self_attn_row_with` of its parameters, on the step
    /// cut to `present` as the analysis cuts it.
    fn check<T: Value>(
        a: &Array4<T>,
        g: &Array4<T>,
        readouts: &[usize],
        present: Option<&[usize]>,
        exec: Exec,
    ) {
        let keys: Vec<RowKey> = RowKey::all().collect();
        let got = rows(a.view(), Some(g.view()), &keys, readouts, present, exec).unwrap();
        let n = a.shape()[2];
        let idx: Vec<usize> = present.map(<[usize]>::to_vec).unwrap_or((0..n).collect());
        let (ca, cg) = (
            a.select(Axis(2), &idx).select(Axis(3), &idx),
            g.select(Axis(2), &idx).select(Axis(3), &idx),
        );
        for (k, r) in keys.iter().zip(got) {
            let r = r.unwrap();
            assert_eq!(r.key, *k);
            for (ri, &ro) in readouts.iter().enumerate() {
                let p = idx.iter().position(|&i| i == ro).unwrap();
                assert_eq!(r.rows.shape()[1], k.indices(a.shape()[0]).len());
                for (pos, index) in k.indices(a.shape()[0]).into_iter().enumerate() {
                    let want =
                        self_attn_row_with(ca.view(), Some(cg.view()), &k.params(index), p, exec)
                            .unwrap();
                    let mut full = vec![0.0; n];
                    for (&i, &v) in idx.iter().zip(want.iter()) {
                        full[i] = v;
                    }
                    let have = r.rows.slice(ndarray::s![ri, pos, ..]).to_vec();
                    assert_eq!(
                        have.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                        full.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                        "{} index {index} readout {ro} present {present:?} exec {exec:?}",
                        k.name()
                    );
                }
            }
        }
    }

    #[test]
    fn every_row_is_the_row_paths_bit_for_bit() {
        let one = Exec {
            threads: 1,
            simd: SimdLevel::best(),
        };
        let two = Exec { threads: 2, ..one };
        for (l, h, n) in [(1, 1, 2), (3, 2, 7), (4, 3, 41)] {
            let (a, g) = step(l, h, n, 11 + n as u64);
            let readouts = [n - 1, 0, n / 2];
            for exec in [one, two] {
                check(&a, &g, &readouts, None, exec);
                let a32 = a.mapv(|x| x as f32);
                let g32 = g.mapv(|x| x as f32);
                check(&a32, &g32, &readouts, None, exec);
                let a16 = a.mapv(half::f16::from_f64);
                let g16 = g.mapv(half::f16::from_f64);
                check(&a16, &g16, &readouts, None, exec);
                // A masked step: every other token absent but the readouts.
                let present: Vec<usize> = (0..n)
                    .filter(|i| i % 2 == 0 || readouts.contains(i))
                    .collect();
                check(&a16, &g16, &readouts, Some(&present), exec);
            }
        }
    }

    #[test]
    fn a_big_step_on_the_parallel_row_path_gives_the_same_bits() {
        // Past the size where the chefer row path fuses maps on several threads.
        let (l, h, n) = (3, 8, 160);
        assert!(l * h * n * n >= crate::relevancy::self_attn::PAR_MIN_VALUES);
        let (a, g) = step(l, h, n, 5);
        let (a, g) = (a.mapv(half::f16::from_f64), g.mapv(half::f16::from_f64));
        for threads in [1, 2, 3] {
            let exec = Exec {
                threads,
                simd: SimdLevel::best(),
            };
            // One family at a time uses the row path's threads; several share them out.
            let keys = [RowKey::Chefer(Heads::GradNorm)];
            let one = rows(a.view(), Some(g.view()), &keys, &[n - 1, 7], None, exec).unwrap();
            let r = one[0].as_ref().unwrap();
            for (ri, ro) in [n - 1, 7].into_iter().enumerate() {
                for k in 0..l {
                    let want =
                        self_attn_row_with(a.view(), Some(g.view()), &keys[0].params(k), ro, exec)
                            .unwrap();
                    assert_eq!(r.rows.slice(ndarray::s![ri, k, ..]).to_vec(), want.to_vec());
                }
            }
        }
        check(&a, &g, &[n - 1], None, Exec::default());
    }

    #[test]
    fn bad_steps_are_refused_as_the_full_path_refuses_them() {
        let (a, g) = step(2, 2, 5, 3);
        let keys: Vec<RowKey> = RowKey::all().collect();
        // A NaN in the gradient: the gradient families refused, the attention ones computed.
        let mut bad = g.clone();
        bad[[1, 0, 2, 3]] = f64::NAN;
        let r = rows(
            a.view(),
            Some(bad.view()),
            &keys,
            &[4],
            None,
            Exec::default(),
        )
        .unwrap();
        for (k, r) in keys.iter().zip(&r) {
            if k.needs_grad() {
                let e = r.as_ref().unwrap_err();
                assert_eq!(e.to_string(), "NaN in grad at layer 1, head 0");
            } else {
                assert!(r.is_ok(), "{}", k.name());
            }
        }
        // Without a gradient: the gradient families need one.
        let r = rows(a.view(), None, &keys, &[4], None, Exec::default()).unwrap();
        assert!(matches!(
            r[0],
            Err(RelevancyError::NoGradient {
                method: Method::Chefer
            })
        ));
        assert!(matches!(
            r[5],
            Err(RelevancyError::NoGradient {
                method: Method::GradSam
            })
        ));
        assert!(r[6].is_ok());
        // An Inf in the attention refuses every family.
        let mut bad = a.clone();
        bad[[0, 1, 0, 0]] = f64::INFINITY;
        let r = rows(
            bad.view(),
            Some(g.view()),
            &keys,
            &[4],
            None,
            Exec::default(),
        )
        .unwrap();
        assert!(r
            .iter()
            .all(|r| r.as_ref().unwrap_err().to_string() == "inf in attn at layer 0, head 1"));
        assert!(received(bad.view(), None).is_err());
        // A readout out of range or absent; a present list out of order.
        let e = rows(a.view(), Some(g.view()), &keys, &[5], None, Exec::default()).unwrap_err();
        assert_eq!(e.to_string(), "row: row 5 of 5 tokens");
        let e = rows(
            a.view(),
            Some(g.view()),
            &keys,
            &[3],
            Some(&[0, 1, 4]),
            Exec::default(),
        )
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            "token_mask: the readout token 3 is absent at this step"
        );
        let e = rows(
            a.view(),
            None,
            &keys,
            &[4],
            Some(&[1, 0, 4]),
            Exec::default(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("must increase"), "{e}");
        // A gradient of another shape.
        let g3 = Array4::<f64>::zeros((2, 2, 4, 4));
        let e = rows(
            a.view(),
            Some(g3.view()),
            &keys,
            &[4],
            None,
            Exec::default(),
        )
        .unwrap_err();
        assert!(e.to_string().starts_with("grad: gradient has shape"), "{e}");
    }

    #[test]
    fn received_attention_is_the_mean_column_over_heads_and_queries() {
        let (a, _) = step(3, 2, 6, 9);
        let r = received(a.view(), None).unwrap();
        for l in 0..3 {
            let layer = a.index_axis(Axis(0), l);
            for j in 0..6 {
                let want = layer.slice(ndarray::s![.., .., j]).sum() / 12.0;
                assert!((r[[l, j]] - want).abs() < 1e-15);
            }
            // Rows sum to one, so a layer's received attention does.
            assert!((r.row(l).sum() - 1.0).abs() < 1e-12);
        }
        // Over the present tokens only, put back among all.
        let p = [0, 2, 5];
        let r = received(a.view(), Some(&p)).unwrap();
        let cut = a.select(Axis(2), &p).select(Axis(3), &p);
        for l in 0..3 {
            for (c, &j) in p.iter().enumerate() {
                let want = cut
                    .index_axis(Axis(0), l)
                    .slice(ndarray::s![.., .., c])
                    .sum()
                    / 6.0;
                assert!((r[[l, j]] - want).abs() < 1e-15);
            }
            assert_eq!(r[[l, 1]], 0.0);
        }
        let rows = attention_rows(a.view(), 4).unwrap();
        assert_eq!(rows, a.index_axis(Axis(2), 4));
    }

    #[test]
    fn keys_name_parse_and_map_to_params() {
        for k in RowKey::all() {
            assert_eq!(RowKey::parse(k.name()), Some(k));
            for i in k.indices(4) {
                assert_eq!(RowKey::of(&k.params(i), 4).unwrap().unwrap(), (k, i));
            }
        }
        // Grad-SAM takes no start layer or layer: its one row serves every one.
        assert_eq!(RowKey::GradSam.indices(18), vec![0]);
        for (start_layer, layer) in [(0, -1), (3, 2), (-1, 0), (40, 40)] {
            let p = Params {
                method: Method::GradSam,
                start_layer,
                layer,
                ..Params::DEFAULT
            };
            assert_eq!(RowKey::of(&p, 4).unwrap().unwrap(), (RowKey::GradSam, 0));
        }
        // Negative indices count from the end; out of range is the core's own error.
        let p = Params {
            start_layer: -1,
            ..Params::DEFAULT
        };
        assert_eq!(
            RowKey::of(&p, 4).unwrap().unwrap(),
            (RowKey::Chefer(Heads::Mean), 3)
        );
        let p = Params {
            method: Method::Raw,
            layer: 4,
            ..Params::DEFAULT
        };
        assert!(RowKey::of(&p, 4).unwrap().is_err());
        let p = Params {
            method: Method::Shapley,
            ..Params::DEFAULT
        };
        assert!(RowKey::of(&p, 4).is_none());
    }
}
