//! The readout row of a single-stream step from its layers handed over a run at a time, last
//! layer first: a π0-size step (434 MB of float16 attention and gradient) is never held whole.
//!
//! Every method's row path already works layer by layer, last first (`r ← r + r·Ā_l` for
//! Chefer, `r ← r·Â_l` for the rollouts), or needs one layer (raw, Grad-CAM) or one row of each
//! (Grad-SAM). Here each layer arrives as a one-layer stack and goes through the very function
//! the whole-step path runs on it, in the same order, so the row has the same bits as
//! [`super::self_attn_row_with`] gives from the whole step (tests below and in the reader's).
//!
//! Checks: each layer is tested as it arrives (Chefer as it fuses it; the others in one sweep),
//! the layers the method does not use included. On a value that is not finite, or a row that
//! overflowed, the streamed path gives up ([`Streamed::Recheck`]): the caller computes from the
//! whole step, whose check names the first bad value in (tensor, layer, head) order, which the
//! layers seen last first cannot.

use ndarray::{Array1, ArrayView3};

use super::kernel::{layers_finite_at, one_layer, shape_err, start_layer, Fuse, Stack, Value};
use super::self_attn::{row_layer_streamed_at, RowState};
use super::{baselines, Exec, Method, Params, RelevancyError};

/// Layers `layers` of a step (`[len, H, N, N]` each, standard order, at the start of each
/// buffer: a reused buffer may be longer): the attention, and the gradient where the method
/// needs it.
#[derive(Debug)]
pub struct LayerRun<T> {
    pub layers: std::ops::Range<usize>,
    pub attn: Vec<T>,
    pub grad: Option<Vec<T>>,
}

/// What the streamed row path gave.
#[derive(Debug)]
pub enum Streamed {
    /// The readout row.
    Row(Array1<f64>),
    /// The request cannot be computed from any step of this shape (a layer out of range, no
    /// gradient for a gradient method, a row past the tokens, ...): the whole-step path gives
    /// the same error.
    Refused(RelevancyError),
    /// A value that is not finite, or an overflow: compute from the whole step, whose checks
    /// say which value it is.
    Recheck,
}

/// What the path does with each layer.
enum Plan {
    Chefer(usize, RowState),
    Rollout(usize, Fuse<'static>, Vec<Vec<f64>>),
    Raw(usize, Option<Vec<f64>>),
    GradCam(usize, Option<Vec<f64>>),
    /// Row `row` of each layer's heads, attention and gradient: `[L, H, 1, N]` each.
    GradSam(Vec<f64>, Vec<f64>),
}

/// Whether the streamed path computes `method` (the rules over attention and gradients).
pub fn streams(method: Method) -> bool {
    matches!(
        method,
        Method::Chefer
            | Method::Rollout
            | Method::GradRollout
            | Method::Raw
            | Method::GradCam
            | Method::GradSam
    )
}

/// Row `row` of a single-stream step of `shape` (`[L, H, N, N]`) by `p`, from its layers as
/// `next` hands them over: runs of consecutive layers, together covering every layer once,
/// last layer first (`L-1` down to 0), each with the gradient where `p.method` needs it. A run
/// is handed back to `give_back` once used, for its buffers to be filled again. An error of
/// `next` stops the path and is returned.
pub fn self_attn_row_streamed<T: Value, E>(
    shape: [usize; 4],
    p: &Params,
    row: usize,
    exec: Exec,
    next: &mut dyn FnMut() -> Option<Result<LayerRun<T>, E>>,
    give_back: &mut dyn FnMut(LayerRun<T>),
) -> Result<Streamed, E> {
    let [layers, heads, nq, nk] = shape;
    let refused = |e| Ok(Streamed::Refused(e));
    if nq != nk {
        return refused(shape_err(
            "attn",
            format!("expected [L, H, N, N], got {shape:?}"),
        ));
    }
    let n = nk;
    if layers > 0 && heads == 0 {
        return refused(shape_err("attn", format!("{layers} layers with 0 heads")));
    }
    if !streams(p.method) {
        return Ok(Streamed::Recheck);
    }
    if row >= n {
        return refused(shape_err("row", format!("row {row} of {n} tokens")));
    }
    let resolved = match p.method {
        Method::Chefer => start_layer("start layer", p.start_layer, layers).map(|k| {
            let mut e = vec![0.0; n];
            e[row] = 1.0;
            Plan::Chefer(k, RowState::of(n, heads, e))
        }),
        Method::Rollout | Method::GradRollout => start_layer("start layer", p.start_layer, layers)
            .map(|k| {
                let mut e = vec![0.0; n];
                e[row] = 1.0;
                let fuse = if p.method == Method::Rollout {
                    baselines::rollout_fuse(p.fusion)
                } else {
                    Fuse::GradMean
                };
                Plan::Rollout(k, fuse, vec![e])
            }),
        Method::Raw => one_layer("layer", p.layer, layers).map(|l| Plan::Raw(l, None)),
        Method::GradCam => one_layer("layer", p.layer, layers).map(|l| Plan::GradCam(l, None)),
        _ => Ok(Plan::GradSam(
            vec![0.0; layers * heads * n],
            vec![0.0; layers * heads * n],
        )),
    };
    let mut plan = match resolved {
        Ok(plan) => plan,
        Err(e) => return refused(e),
    };
    let grad_needed = p.method.needs_grad();
    let m = heads * n * n;
    let level = exec.simd;
    // The layer every run must start below (runs come last first).
    let mut below = layers;
    let mut ok = true;
    while below > 0 {
        let Some(got) = next() else {
            // The feed stopped short: nothing to compute from.
            return Ok(Streamed::Recheck);
        };
        let run = got?;
        let sizes_ok = run.layers.end == below
            && run.layers.start < run.layers.end
            && run.attn.len() >= run.layers.len() * m
            && (!grad_needed
                || run
                    .grad
                    .as_ref()
                    .is_some_and(|g| g.len() >= run.layers.len() * m));
        if !sizes_ok {
            give_back(run);
            return Ok(Streamed::Recheck);
        }
        below = run.layers.start;
        for l in run.layers.clone().rev() {
            let i = l - run.layers.start;
            let a = layer_view(&run.attn, i, heads, n);
            let g = if grad_needed {
                run.grad.as_deref().map(|g| layer_view(g, i, heads, n))
            } else {
                None
            };
            ok = layer(&mut plan, &a, g.as_ref(), l, row, heads, n, p, level);
            if !ok {
                break;
            }
        }
        give_back(run);
        if !ok {
            return Ok(Streamed::Recheck);
        }
    }
    let r = match plan {
        Plan::Chefer(_, state) => state.r,
        Plan::Rollout(_, _, mut rs) => rs.pop().expect("one vector"),
        Plan::Raw(_, r) | Plan::GradCam(_, r) => match r {
            Some(r) => r,
            None => return Ok(Streamed::Recheck),
        },
        Plan::GradSam(a, g) => {
            let shape = (layers, heads, 1, n);
            let a = ndarray::ArrayView4::from_shape(shape, &a[..]).expect("a row per head");
            let g = ndarray::ArrayView4::from_shape(shape, &g[..]).expect("a row per head");
            baselines::gradsam_row(&Stack::new(a), &Stack::new(g), 0)
        }
    };
    Ok(match super::kernel::to_array1(r) {
        Ok(r) => Streamed::Row(r),
        // An overflow: the whole-step path says so in its own words.
        Err(_) => Streamed::Recheck,
    })
}

/// Layer `i` of a run (`[len, H, N, N]`) as a one-layer stack.
fn layer_view<T: Value>(v: &[T], i: usize, heads: usize, n: usize) -> Stack<'_, T> {
    let m = heads * n * n;
    Stack::from3(
        ArrayView3::from_shape((heads, n, n), &v[i * m..(i + 1) * m]).expect("a layer of the run"),
    )
}

/// Layer `l` (the one-layer stacks `a` and `g`) into `plan`; `false` on a value that is not
/// finite.
#[allow(clippy::too_many_arguments)]
fn layer<T: Value>(
    plan: &mut Plan,
    a: &Stack<T>,
    g: Option<&Stack<T>>,
    l: usize,
    row: usize,
    heads: usize,
    n: usize,
    p: &Params,
    level: super::SimdLevel,
) -> bool {
    match plan {
        Plan::Chefer(k, state) if l >= *k => {
            let g = g.expect("Chefer reads the gradient");
            row_layer_streamed_at(level, state, p.heads, a, g)
        }
        Plan::Rollout(k, fuse, rs) if l >= *k => {
            if !layers_finite_at(level, a, g, 0..1) {
                return false;
            }
            baselines::rollout_vecs(a, g, *fuse, 0, rs, &mut |_, _| {});
            true
        }
        Plan::Raw(k, out) => {
            if !layers_finite_at(level, a, g, 0..1) {
                return false;
            }
            if l == *k {
                *out = Some(baselines::raw_row(a, 0, row));
            }
            true
        }
        Plan::GradCam(k, out) => {
            if !layers_finite_at(level, a, g, 0..1) {
                return false;
            }
            if l == *k {
                let g = g.expect("Grad-CAM reads the gradient");
                *out = Some(baselines::gradcam_row(a, g, 0, row));
            }
            true
        }
        Plan::GradSam(ra, rg) => {
            let g = g.expect("Grad-SAM reads the gradient");
            if !layers_finite_at(level, a, Some(g), 0..1) {
                return false;
            }
            for h in 0..heads {
                let at = (l * heads + h) * n;
                for (o, &x) in ra[at..at + n].iter_mut().zip(a.row(0, h, row)) {
                    *o = x.f();
                }
                for (o, &x) in rg[at..at + n].iter_mut().zip(g.row(0, h, row)) {
                    *o = x.f();
                }
            }
            true
        }
        // A layer before the start layer: checked only.
        Plan::Chefer(..) | Plan::Rollout(..) => layers_finite_at(level, a, g, 0..1),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::relevancy::{self_attn_row_with, Fusion, Heads};
    use ndarray::Array4;

    /// Softmax-like rows and signed gradients from a xorshift stream.
    fn step(l: usize, h: usize, n: usize, seed: u64) -> (Array4<f32>, Array4<f32>) {
        let mut s = seed | 1;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut a = Array4::<f32>::zeros((l, h, n, n));
        let mut g = Array4::<f32>::zeros((l, h, n, n));
        for mut r in a.rows_mut() {
            let v: Vec<f64> = (0..n).map(|_| next().powi(3)).collect();
            let sum: f64 = v.iter().sum();
            for (x, y) in r.iter_mut().zip(v) {
                *x = (y / sum) as f32;
            }
        }
        g.mapv_inplace(|_| (next() - 0.45) as f32);
        (a, g)
    }

    fn params() -> Vec<Params> {
        let mut out = Vec::new();
        for heads in [Heads::Mean, Heads::Max, Heads::GradNorm] {
            for start_layer in [0, 2, -1] {
                out.push(Params {
                    heads,
                    start_layer,
                    ..Params::DEFAULT
                });
            }
        }
        for method in [Method::Rollout, Method::GradRollout] {
            for fusion in [Fusion::Mean, Fusion::Max, Fusion::Min] {
                out.push(Params {
                    method,
                    fusion,
                    start_layer: 1,
                    ..Params::DEFAULT
                });
            }
        }
        for method in [Method::Raw, Method::GradCam] {
            for layer in [0, 2, -1] {
                out.push(Params {
                    method,
                    layer,
                    ..Params::DEFAULT
                });
            }
        }
        out.push(Params {
            method: Method::GradSam,
            ..Params::DEFAULT
        });
        out
    }

    /// The streamed row with runs of `per` layers.
    fn streamed(a: &Array4<f32>, g: &Array4<f32>, p: &Params, row: usize, per: usize) -> Streamed {
        let [l, h, n, _] = [a.shape()[0], a.shape()[1], a.shape()[2], a.shape()[3]];
        let m = h * n * n;
        let (av, gv) = (a.as_slice().unwrap(), g.as_slice().unwrap());
        let mut end = l;
        let (mut given, mut taken) = (0, 0);
        let mut next = || -> Option<Result<LayerRun<f32>, ()>> {
            if end == 0 {
                return None;
            }
            taken += 1;
            let start = end.saturating_sub(per);
            let run = LayerRun {
                layers: start..end,
                attn: av[start * m..end * m].to_vec(),
                grad: Some(gv[start * m..end * m].to_vec()),
            };
            end = start;
            Some(Ok(run))
        };
        let r = self_attn_row_streamed(
            [l, h, n, n],
            p,
            row,
            Exec::default(),
            &mut next,
            &mut |_| given += 1,
        )
        .unwrap();
        assert_eq!(given, taken, "every run taken handed back");
        if matches!(r, Streamed::Row(_)) {
            assert_eq!(taken, l.div_ceil(per), "every run taken");
        }
        r
    }

    #[test]
    fn the_streamed_row_has_the_whole_steps_bits() {
        let (a, g) = step(5, 3, 40, 7);
        for p in params() {
            for row in [0, 17, 39] {
                let want =
                    self_attn_row_with(a.view(), Some(g.view()), &p, row, Exec::default()).unwrap();
                for per in [1, 2, 5] {
                    match streamed(&a, &g, &p, row, per) {
                        Streamed::Row(r) => assert_eq!(
                            r.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                            want.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                            "{p:?} row {row} runs of {per}"
                        ),
                        other => panic!("{p:?}: {other:?}"),
                    }
                }
            }
        }
    }

    #[test]
    fn a_bad_value_anywhere_rechecks_and_bad_requests_are_refused() {
        let (a, g) = step(4, 2, 12, 3);
        for (l, which) in [(0, 0), (3, 1), (1, 0)] {
            let (mut a, mut g) = (a.clone(), g.clone());
            let t = if which == 0 { &mut a } else { &mut g };
            t[[l, 1, 5, 6]] = f32::NAN;
            for p in params() {
                if which == 1 && !p.method.needs_grad() {
                    continue;
                }
                assert!(
                    matches!(streamed(&a, &g, &p, 3, 2), Streamed::Recheck),
                    "{p:?} NaN at layer {l}"
                );
            }
        }
        let bad = Params {
            method: Method::Raw,
            layer: 9,
            ..Params::DEFAULT
        };
        match streamed(&a, &g, &bad, 3, 2) {
            Streamed::Refused(e) => assert!(e.to_string().contains("layer 9"), "{e}"),
            other => panic!("{other:?}"),
        }
        let mut next = || -> Option<Result<LayerRun<f32>, ()>> { None };
        let r = self_attn_row_streamed(
            [4, 2, 12, 12],
            &Params::DEFAULT,
            12,
            Exec::default(),
            &mut next,
            &mut |_| {},
        )
        .unwrap();
        assert!(matches!(r, Streamed::Refused(_)), "{r:?}");
        // A feed that stops short is not a row.
        let r = self_attn_row_streamed(
            [4, 2, 12, 12],
            &Params::DEFAULT,
            1,
            Exec::default(),
            &mut next,
            &mut |_| {},
        )
        .unwrap();
        assert!(matches!(r, Streamed::Recheck), "{r:?}");
    }
}
