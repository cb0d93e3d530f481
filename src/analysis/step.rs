//! One step's numbers: the step read with what a method needs, the readout row, the full
//! matrix, and a layer's plain attention.

use ndarray::{Array1, Array2, Array4, ArrayView4};

use super::views::Stack;
use super::{readout, AnalysisError, Readout};
use crate::episode::hdf5file::{zeroed, Decoded};
use crate::episode::{Episode, StepAttn, StepBlock, StepRef, StepTensors};
use crate::relevancy::{self, EncDec, Params, RelevancyError, Value};

/// One step's attention and gradient as the core takes them (a gradient of the other layout
/// cannot come from a reader; it is dropped).
// A temporary of one call, on the stack: boxing the larger variant would only add an allocation.
#[allow(clippy::large_enum_variant)]
enum Views<'a> {
    SelfAttn(ArrayView4<'a, f64>, Option<ArrayView4<'a, f64>>),
    EncDec(EncDec<'a>, Option<EncDec<'a>>),
}

fn views(tensors: &StepTensors) -> Views<'_> {
    views_of(&tensors.attn, tensors.grad.as_ref())
}

fn views_of<'a>(attn: &'a StepAttn, grad: Option<&'a StepAttn>) -> Views<'a> {
    match (attn, grad) {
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
            g.and_then(encdec_view),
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
pub fn full_matrix(tensors: &StepTensors, params: &Params) -> Result<Array2<f64>, AnalysisError> {
    let err = |error| AnalysisError::Step {
        step: tensors.step,
        error,
    };
    if let Some((idx, a, g)) = compact(tensors) {
        let m = relevancy::self_attn_full(a.view(), g.as_ref().map(|g| g.view()), params)
            .map_err(err)?;
        let n = full_n(tensors);
        let mut out = Array2::zeros((n, n));
        for (i, &p) in idx.iter().enumerate() {
            for (j, &q) in idx.iter().enumerate() {
                out[[p, q]] = m[[i, j]];
            }
        }
        return Ok(out);
    }
    match views(tensors) {
        Views::SelfAttn(a, g) => relevancy::self_attn_full(a, g, params).map_err(err),
        Views::EncDec(a, g) => relevancy::encdec_full(&a, g.as_ref(), params).map_err(err),
    }
}

/// The number of tokens in a step's arrays.
fn full_n(tensors: &StepTensors) -> usize {
    match &tensors.attn {
        StepAttn::SelfAttn(a) => a.shape()[2],
        StepAttn::EncDec { encoder, .. } => encoder.shape()[2],
    }
}

/// A step cut to its present tokens: their indices, the attention, the gradient.
type Compact = (Vec<usize>, Array4<f64>, Option<Array4<f64>>);

/// A single-stream step whose tokens are not all there (`token_mask`), cut to the tokens it
/// has: their indices, the attention and the gradient. Relevancy is computed over these, so
/// that a rule that averages over entries (Grad-CAM's head weights) averages over the step's
/// own tokens, as the model saw them.
fn compact(tensors: &StepTensors) -> Option<Compact> {
    let idx = tensors.present.as_ref()?;
    let cut = |a: &Array4<f64>| {
        a.select(ndarray::Axis(2), idx)
            .select(ndarray::Axis(3), idx)
    };
    match (&tensors.attn, &tensors.grad) {
        (StepAttn::SelfAttn(a), g) => {
            let g = match g {
                Some(StepAttn::SelfAttn(g)) => Some(cut(g)),
                _ => None,
            };
            Some((idx.clone(), cut(a), g))
        }
        _ => None,
    }
}

/// The readout row of one step, with the readout token's own entry set to 0 (single-stream
/// models; an encoder-decoder query row has no such entry). Computed by vector-matrix products.
pub fn readout_row(
    tensors: &StepTensors,
    params: &Params,
    readout: &Readout,
) -> Result<Array1<f64>, AnalysisError> {
    let err = |error| AnalysisError::Step {
        step: tensors.step,
        error,
    };
    if let Some((idx, a, g)) = compact(tensors) {
        let Some(r) = idx.iter().position(|&i| i == readout.index) else {
            return Err(err(RelevancyError::Shape {
                what: "token_mask".into(),
                detail: format!("the readout token {} is absent at this step", readout.index),
            }));
        };
        let exec = crate::par::relevancy_exec();
        let own =
            relevancy::self_attn_row_with(a.view(), g.as_ref().map(|g| g.view()), params, r, exec)
                .map_err(err)?;
        let mut row = Array1::zeros(full_n(tensors));
        for (j, &i) in idx.iter().enumerate() {
            row[i] = own[j];
        }
        if readout.in_row {
            row[readout.index] = 0.0;
        }
        return Ok(row);
    }
    row_of(views(tensors), params, readout).map_err(err)
}

/// The readout row of step `block.start + i` of a block, with the `target`-th gradient read
/// (float32 files straight from their f32 values: the same bits as through f64). A step with
/// absent tokens (`token_mask`) goes through [`readout_row`] (as f64, cut to its tokens).
pub fn block_row(
    block: &StepBlock,
    i: usize,
    target: Option<usize>,
    params: &Params,
    readout: &Readout,
) -> Result<Array1<f64>, AnalysisError> {
    if let Some(idx) = block.cut_tokens(i) {
        // Cut to its tokens in place by the reader: computed over them, in the file's width.
        let err = |error| AnalysisError::Step {
            step: block.start + i,
            error,
        };
        let Ok(r) = idx.binary_search(&readout.index) else {
            return Err(err(RelevancyError::Shape {
                what: "token_mask".into(),
                detail: format!("the readout token {} is absent at this step", readout.index),
            }));
        };
        let exec = crate::par::relevancy_exec();
        let own = match block.step(i, target) {
            StepRef::F16(a, g) => relevancy::self_attn_row_with(a, g, params, r, exec),
            StepRef::F32(a, g) => relevancy::self_attn_row_with(a, g, params, r, exec),
            StepRef::F64(a, g) => relevancy::self_attn_row_with(a, g, params, r, exec),
            StepRef::Tensors(..) => unreachable!("only single-stream blocks are cut"),
        }
        .map_err(err)?;
        let mut row = Array1::zeros(block.n_tokens[i]);
        for (j, &t) in idx.iter().enumerate() {
            row[t] = own[j];
        }
        if readout.in_row && readout.index < row.len() {
            row[readout.index] = 0.0;
        }
        return Ok(row);
    }
    if block.present[i].is_some() {
        return readout_row(&block.tensors(i, target), params, readout);
    }
    let r = match block.step(i, target) {
        StepRef::F16(a, g) => self_row(a, g, params, readout),
        StepRef::F32(a, g) => self_row(a, g, params, readout),
        StepRef::F64(a, g) => self_row(a, g, params, readout),
        StepRef::Tensors(a, g) => row_of(views_of(a, g), params, readout),
    };
    r.map_err(|error| AnalysisError::Step {
        step: block.start + i,
        error,
    })
}

fn row_of(v: Views, params: &Params, readout: &Readout) -> Result<Array1<f64>, RelevancyError> {
    match v {
        Views::SelfAttn(a, g) => self_row(a, g, params, readout),
        Views::EncDec(a, g) => relevancy::encdec_row(&a, g.as_ref(), params, readout.index),
    }
}

/// The readout row of a single-stream step, its own entry 0.
fn self_row<T: Value>(
    a: ArrayView4<T>,
    g: Option<ArrayView4<T>>,
    params: &Params,
    readout: &Readout,
) -> Result<Array1<f64>, RelevancyError> {
    let n = a.shape()[2];
    // With n_tokens padding, the readout may sit past the valid tokens: use the last.
    let r = readout.index.min(n.saturating_sub(1));
    let mut row = relevancy::self_attn_row_with(a, g, params, r, crate::par::relevancy_exec())?;
    if readout.in_row && r < row.len() {
        row[r] = 0.0;
    }
    Ok(row)
}

/// Steps of at least this many values (attention and gradient) are read a run of layers at
/// a time for a readout row ([`streamed_row`]), never whole: π0's 217 M values.
pub const STREAM_STEP_VALUES: usize = super::stream::BIG_STEP_VALUES;

/// Whether the readout rows of `params` go [`streamed_row`]'s way in `ep`: steps of at least
/// [`STREAM_STEP_VALUES`] (π0 size) of a method the streamed path computes.
pub fn streams_steps(ep: &Episode, params: &Params) -> bool {
    let Some(crate::episode::Layout::SelfAttn { layers, heads, n }) = ep.layout else {
        return false;
    };
    let grads = 1 + params.method.needs_grad() as usize;
    relevancy::stream::streams(params.method)
        && layers * heads * n * n * grads >= stream_step_values()
}

/// [`STREAM_STEP_VALUES`], or `ATTNSCOPE_STREAM_STEP_VALUES` where it is set (the tests run
/// small steps the streamed way through the binary with it: the same numbers either way).
fn stream_step_values() -> usize {
    static V: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *V.get_or_init(|| {
        std::env::var("ATTNSCOPE_STREAM_STEP_VALUES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(STREAM_STEP_VALUES)
    })
}

/// The readout row of `step` from its layers read a run at a time (a reused buffer per run,
/// the next run read on another thread while this one is computed), by the functions and in
/// the order of the whole-step path: the same bits as [`block_row`] gives. Peak memory is a
/// few runs of layers, not the step. Meant for π0-size steps ([`streams_steps`]); any size
/// works. `None` where this path does not apply (a source that reads whole steps, a method over other data, padding by `n_tokens`) or gives up
/// (a value that is not finite, a part that must be read with its step): the caller reads
/// the step whole, and its error, if any, is the one reported.
pub fn streamed_row(
    ep: &Episode,
    step: usize,
    target: &str,
    params: &Params,
    readout: &Readout,
) -> Option<Result<Array1<f64>, AnalysisError>> {
    use crate::episode::chunks::Elem;
    if !relevancy::stream::streams(params.method) {
        return None;
    }
    let crate::episode::Layout::SelfAttn { n, .. } = ep.layout? else {
        return None;
    };
    let grad = params.method.needs_grad().then_some(target);
    let sl = ep.step_layers(step, grad).ok()??;
    let err = |error| AnalysisError::Step { step, error };
    let (row, m) = match &sl.present {
        Some(idx) => (idx.binary_search(&readout.index).ok()?, idx.len()),
        None => (readout.index.min(n.saturating_sub(1)), n),
    };
    let exec = crate::par::relevancy_exec();
    let got = match sl.elem {
        Elem::F16 => stream_layers::<half::f16>(&sl, params, row, m, exec),
        Elem::F32 => stream_layers::<f32>(&sl, params, row, m, exec),
        Elem::F64 => stream_layers::<f64>(&sl, params, row, m, exec),
    };
    let own = match got {
        Err(e) => return Some(Err(e.into())),
        Ok(relevancy::stream::Streamed::Row(r)) => r,
        Ok(relevancy::stream::Streamed::Refused(e)) => return Some(Err(err(e))),
        Ok(relevancy::stream::Streamed::Recheck) => return None,
    };
    let mut out = match &sl.present {
        Some(idx) => {
            let mut full = Array1::zeros(n);
            for (j, &t) in idx.iter().enumerate() {
                full[t] = own[j];
            }
            full
        }
        None => own,
    };
    let at = if sl.present.is_some() {
        readout.index
    } else {
        row
    };
    if readout.in_row && at < out.len() {
        out[at] = 0.0;
    }
    Some(Ok(out))
}

/// One layer run's buffers: the attention and the gradient.
type RunBuffers<T> = (Vec<T>, Option<Vec<T>>);

/// [`streamed_row`]'s reading and computing, in type `T` (the file's width): the runs read into
/// two reused buffers (one read while the other is computed) on a thread of their own where
/// `exec` has more than one (only the present tokens' rows where the file's chunks are
/// unfiltered), cut to the step's present tokens, handed to the core's streamed row path.
fn stream_layers<T: Value + Decoded>(
    sl: &crate::episode::StepLayers,
    params: &Params,
    row: usize,
    m: usize,
    exec: relevancy::Exec,
) -> Result<relevancy::stream::Streamed, crate::episode::EpisodeError> {
    use relevancy::stream::{self_attn_row_streamed, LayerRun, Streamed};
    let [layers, heads, n, _] = sl.shape;
    let per = sl.unit.max(1) * heads * n * n;
    let grad = sl.has_grad();
    // Fresh memory, zero without a pass to clear it (huge pages where the system gives them).
    let fresh = || -> RunBuffers<T> { (zeroed(per), grad.then(|| zeroed(per))) };
    // One run read: `None` when it cannot be read on its own.
    let load = |run: std::ops::Range<usize>,
                (mut a, mut g): RunBuffers<T>|
     -> Result<Option<LayerRun<T>>, crate::episode::EpisodeError> {
        // The buffers keep their length (the core reads the run's values at their start).
        let len = sl.read_len(run.len());
        let g_out = g.as_mut().map(|g| T::out(&mut g[..len]));
        if !sl.read(run.clone(), T::out(&mut a[..len]), g_out)? {
            return Ok(None);
        }
        Ok(Some(LayerRun {
            layers: run,
            attn: a,
            grad: g,
        }))
    };
    // A run cut to the step's present tokens, in place (on the computing thread: the reader's
    // copy from the file is the longer task).
    let cut = |mut r: LayerRun<T>| -> LayerRun<T> {
        if let Some(idx) = &sl.present {
            let maps = r.layers.len() * heads;
            let len = sl.read_len(r.layers.len());
            for v in std::iter::once(&mut r.attn).chain(r.grad.as_mut()) {
                if sl.rows_cut() {
                    crate::episode::pack_cols(&mut v[..len], maps, m, n, idx);
                } else {
                    crate::episode::pack_layers(&mut v[..len], r.layers.len(), heads, n, idx);
                }
            }
        }
        r
    };
    let read = |run, bufs| Ok(load(run, bufs)?.map(cut));
    let shape = [layers, heads, m, m];
    let runs = sl.runs();
    if exec.threads <= 1 {
        // On this thread alone: one set of buffers, read then computed run by run.
        let spare = std::cell::RefCell::new(Some(fresh()));
        let mut runs = runs.into_iter();
        let mut next = || {
            let run = runs.next()?;
            let bufs = spare.borrow_mut().take().unwrap_or_else(fresh);
            read(run, bufs).transpose()
        };
        let mut back = |r: LayerRun<T>| *spare.borrow_mut() = Some((r.attn, r.grad));
        return self_attn_row_streamed(shape, params, row, exec, &mut next, &mut back);
    }
    type Sent<T> = Result<Option<LayerRun<T>>, crate::episode::EpisodeError>;
    let (tx, rx) = std::sync::mpsc::sync_channel::<Sent<T>>(1);
    let (free_tx, free_rx) = std::sync::mpsc::channel::<RunBuffers<T>>();
    for _ in 0..runs.len().min(2) {
        let _ = free_tx.send(fresh());
    }
    std::thread::scope(|s| {
        let reader = std::thread::Builder::new().spawn_scoped(s, move || {
            for run in runs {
                let Ok(bufs) = free_rx.recv() else { return };
                let got = load(run, bufs);
                let stop = !matches!(got, Ok(Some(_)));
                if tx.send(got).is_err() || stop {
                    return;
                }
            }
        });
        if reader.is_err() {
            // No thread from the system: the whole-step path.
            return Ok(Streamed::Recheck);
        }
        let mut next = move || match rx.recv() {
            Ok(Ok(Some(run))) => Some(Ok(cut(run))),
            Ok(Ok(None)) | Err(_) => None,
            Ok(Err(e)) => Some(Err(e)),
        };
        let mut back = move |r: LayerRun<T>| {
            let _ = free_tx.send((r.attn, r.grad));
        };
        let r = self_attn_row_streamed(shape, params, row, exec, &mut next, &mut back);
        // The reader stops at its next send or wait for buffers.
        drop(next);
        drop(back);
        r
    })
}

/// The readout row of `step` of an episode, read and computed.
pub fn step_row(
    ep: &Episode,
    step: usize,
    target: &str,
    params: &Params,
) -> Result<Array1<f64>, AnalysisError> {
    let file_rows = match params.method {
        crate::relevancy::Method::Precomputed(name) => {
            Some((precomputed_rows(ep, name)?, format!("relevancy/{name}")))
        }
        crate::relevancy::Method::Shapley => Some((
            super::faith::shapley_rows(ep, target)?,
            format!("faithfulness/{target}/shapley/values"),
        )),
        crate::relevancy::Method::AttCat => {
            let (rows, invalid) = super::extra::attcat_rows(ep, target)?;
            if let Some((_, why)) = invalid.iter().find(|(t, _)| *t == step) {
                return Err(AnalysisError::Step {
                    step,
                    error: RelevancyError::Shape {
                        what: "attcat".into(),
                        detail: why.clone(),
                    },
                });
            }
            Some((rows, format!("steps/layer_tokens/gxi/{target}")))
        }
        _ => super::extra::held_rows(ep, target, params)?,
    };
    if let Some((rows, name)) = file_rows {
        let row = rows
            .row(step.min(rows.nrows().saturating_sub(1)))
            .to_owned();
        if let Some(i) = row.iter().position(|x| !x.is_finite()) {
            return Err(AnalysisError::Step {
                step,
                error: RelevancyError::NonFinite {
                    tensor: name,
                    layer: 0,
                    head: i,
                    value: row[i],
                },
            });
        }
        return Ok(row);
    }
    let readout = readout(ep).ok_or_else(|| AnalysisError::NoAttention {
        address: ep.address.clone(),
    })?;
    // A reduced recording's row, where it holds it.
    if let Some(r) = super::reduced::reduced_row(ep, step, target, params, &readout) {
        return r;
    }
    if ep.has_full(step) && streams_steps(ep, params) {
        if let Some(r) = streamed_row(ep, step, target, params, &readout) {
            return r;
        }
    }
    let tensors = read_step(ep, step, target, params)?;
    readout_row(&tensors, params, &readout)
}

/// The attention of one layer of one stack at one step, untouched by any relevancy rule: one
/// head, or the head mean (`head: None`). Data access for the attention screen, not a
/// relevancy method.
pub fn layer_attention(
    tensors: &StepTensors,
    stack: Stack,
    layer: usize,
    head: Option<usize>,
) -> Result<Array2<f64>, AnalysisError> {
    let a = match (&tensors.attn, stack) {
        (StepAttn::SelfAttn(a), Stack::SelfAttn) => a.view(),
        (StepAttn::EncDec { encoder, .. }, Stack::Encoder) => encoder.view(),
        (StepAttn::EncDec { decoder, .. }, Stack::Decoder) => decoder.view(),
        (StepAttn::EncDec { cross, .. }, Stack::Cross) => cross.view(),
        _ => {
            return Err(AnalysisError::Step {
                step: tensors.step,
                error: RelevancyError::Shape {
                    what: "stack".into(),
                    detail: format!("the episode has no {} attention", stack.name()),
                },
            })
        }
    };
    let (l, h) = (a.shape()[0], a.shape()[1]);
    if layer >= l {
        return Err(AnalysisError::Step {
            step: tensors.step,
            error: RelevancyError::Layer {
                what: format!("{} layer", stack.name()),
                index: layer as i64,
                layers: l,
            },
        });
    }
    let la = a.index_axis(ndarray::Axis(0), layer);
    match head {
        Some(hd) if hd >= h => Err(AnalysisError::Step {
            step: tensors.step,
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

/// A precomputed map's readout rows, [T, N]: the stored rows of a [T, N] map, or the readout's
/// row of each step of a [T, N, N] one; the readout's own entry 0 as for a computed row.
pub fn precomputed_rows(ep: &Episode, name: &str) -> Result<Array2<f64>, AnalysisError> {
    let ro = readout(ep).ok_or_else(|| AnalysisError::NoAttention {
        address: ep.address.clone(),
    })?;
    let map = ep.read_precomputed(name)?;
    let d = map.data;
    let mut rows = match d.ndim() {
        2 => d
            .into_dimensionality::<ndarray::Ix2>()
            .map_err(|e| shape_error(ep, name, e))?,
        3 => {
            let d = d
                .into_dimensionality::<ndarray::Ix3>()
                .map_err(|e| shape_error(ep, name, e))?;
            let r = ro.index.min(d.shape()[1].saturating_sub(1));
            d.index_axis(ndarray::Axis(1), r).to_owned()
        }
        _ => {
            return Err(AnalysisError::Episode(
                crate::episode::EpisodeError::invalid(
                    &ep.path,
                    format!("dataset 'steps/relevancy/{name}'"),
                    "[T, N] or [T, N, N]",
                    format!("shape {:?}", d.shape()),
                ),
            ))
        }
    };
    if ro.in_row && ro.index < rows.ncols() {
        rows.column_mut(ro.index).fill(0.0);
    }
    Ok(rows)
}

fn shape_error(ep: &Episode, name: &str, e: ndarray::ShapeError) -> AnalysisError {
    AnalysisError::Episode(crate::episode::EpisodeError::invalid(
        &ep.path,
        format!("dataset 'steps/relevancy/{name}'"),
        "[T, N] or [T, N, N]",
        e.to_string(),
    ))
}
