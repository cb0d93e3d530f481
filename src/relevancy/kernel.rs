//! Shared machinery of the relevancy core: validated, contiguous attention stacks, head fusion
//! of one row at a time, layer indices, and the small vector kernels the rules are built from.
//!
//! Everything here works on contiguous `f64` slices and reuses caller-provided buffers, so the
//! per-layer and per-head work allocates nothing.

use std::borrow::Cow;

use ndarray::{linalg::general_mat_mul, Array1, Array2, ArrayView2, ArrayView3, ArrayView4};

use super::{Method, RelevancyError};

/// One attention (or gradient) stack `[L, H, Nq, Nk]`, contiguous in standard order.
#[derive(Debug, Clone)]
pub(crate) struct Stack<'a> {
    data: Cow<'a, [f64]>,
    pub layers: usize,
    pub heads: usize,
    /// Query count (rows of each map).
    pub nq: usize,
    /// Key count (columns of each map).
    pub nk: usize,
}

impl<'a> Stack<'a> {
    /// Borrows a standard-layout view; copies anything else (once) into standard order.
    pub fn new(v: ArrayView4<'a, f64>) -> Stack<'a> {
        let (layers, heads, nq, nk) = v.dim();
        let data = match v.to_slice() {
            Some(s) => Cow::Borrowed(s),
            None => Cow::Owned(v.iter().copied().collect()),
        };
        Stack {
            data,
            layers,
            heads,
            nq,
            nk,
        }
    }

    /// A one-layer stack from a `[H, Nq, Nk]` view.
    pub fn from3(v: ArrayView3<'a, f64>) -> Stack<'a> {
        let (heads, nq, nk) = v.dim();
        let data = match v.to_slice() {
            Some(s) => Cow::Borrowed(s),
            None => Cow::Owned(v.iter().copied().collect()),
        };
        Stack {
            data,
            layers: 1,
            heads,
            nq,
            nk,
        }
    }

    pub fn shape(&self) -> [usize; 4] {
        [self.layers, self.heads, self.nq, self.nk]
    }

    /// The `[Nq, Nk]` map of head `h` of layer `l`.
    #[inline]
    pub fn head(&self, l: usize, h: usize) -> &[f64] {
        let m = self.nq * self.nk;
        let off = (l * self.heads + h) * m;
        &self.data[off..off + m]
    }

    /// Row `j` of head `h` of layer `l`.
    #[inline]
    pub fn row(&self, l: usize, h: usize, j: usize) -> &[f64] {
        let off = ((l * self.heads + h) * self.nq + j) * self.nk;
        &self.data[off..off + self.nk]
    }

    /// The first NaN or Inf, in (layer, head, row, column) order.
    pub fn check_finite(&self, tensor: &str) -> Result<(), RelevancyError> {
        let m = self.nq * self.nk;
        if m == 0 {
            return Ok(());
        }
        for (i, map) in self.data.chunks(m).enumerate() {
            // A branch-free fold per chunk (vectorises); locate the value only on failure.
            let ok = map
                .chunks(64)
                .all(|c| c.iter().fold(true, |acc, x| acc & x.is_finite()));
            if !ok {
                let value = map.iter().copied().find(|x| !x.is_finite()).unwrap_or(0.0);
                return Err(RelevancyError::NonFinite {
                    tensor: tensor.to_string(),
                    layer: i / self.heads.max(1),
                    head: i % self.heads.max(1),
                    value,
                });
            }
        }
        Ok(())
    }
}

pub(crate) fn shape_err(what: &str, detail: String) -> RelevancyError {
    RelevancyError::Shape {
        what: what.to_string(),
        detail,
    }
}

/// Checks that `grad` has exactly the shape of `attn`.
pub(crate) fn same_shape(what: &str, attn: &Stack, grad: &Stack) -> Result<(), RelevancyError> {
    if attn.shape() != grad.shape() {
        return Err(shape_err(
            what,
            format!(
                "gradient has shape {:?}, attention has {:?}",
                grad.shape(),
                attn.shape()
            ),
        ));
    }
    Ok(())
}

/// Heads must exist wherever layers do.
pub(crate) fn need_heads(what: &str, s: &Stack) -> Result<(), RelevancyError> {
    if s.layers > 0 && s.heads == 0 {
        return Err(shape_err(what, format!("{} layers with 0 heads", s.layers)));
    }
    Ok(())
}

/// The gradient stack a gradient method needs, or [`RelevancyError::NoGradient`].
pub(crate) fn need_grad<T>(method: Method, grad: Option<&T>) -> Result<&T, RelevancyError> {
    grad.ok_or(RelevancyError::NoGradient { method })
}

/// First layer of `K..L`: `K` in `0..L`, or `-L..=-1` counting from the end. `K = 0` is valid
/// for any `L`, including `L = 0` (no layers: the empty product).
pub(crate) fn start_layer(what: &str, k: i64, layers: usize) -> Result<usize, RelevancyError> {
    if k == 0 {
        return Ok(0);
    }
    one_layer(what, k, layers)
}

/// One layer index: `0..L`, or `-L..=-1` counting from the end.
pub(crate) fn one_layer(what: &str, k: i64, layers: usize) -> Result<usize, RelevancyError> {
    let l = layers as i64;
    let idx = if k < 0 { l + k } else { k };
    if idx < 0 || idx >= l {
        return Err(RelevancyError::Layer {
            what: what.to_string(),
            index: k,
            layers,
        });
    }
    Ok(idx as usize)
}

/// How the heads of one layer become one map.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Fuse<'w> {
    /// Chefer rule 5: `mean_h max(0, ∇A_h ⊙ A_h)`.
    CheferMean,
    /// `Σ_h w_h max(0, ∇A_h ⊙ A_h)` with weights that sum to 1 (gradnorm).
    CheferWeighted(&'w [f64]),
    /// `max_h max(0, ∇A_h ⊙ A_h)`.
    CheferMax,
    /// `mean_h A_h` (raw attention, rollout with mean fusion).
    Mean,
    /// `max_h A_h`.
    Max,
    /// `min_h A_h`.
    Min,
    /// Gradient rollout: `max(0, mean_h(A_h ⊙ ∇A_h))`, the clamp after the mean.
    GradMean,
    /// Attention Grad-CAM with per-head weights `w_h`: `max(0, mean_h(w_h A_h))`.
    GradCam(&'w [f64]),
}

/// Row `j` of layer `l`, heads fused by `f`, written to `out` (length `Nk`).
/// `grad` must be given when `f.needs_grad()`; the callers guarantee it.
#[inline]
pub(crate) fn fuse_row(
    f: Fuse,
    attn: &Stack,
    grad: Option<&Stack>,
    l: usize,
    j: usize,
    out: &mut [f64],
) {
    let hn = attn.heads;
    let inv_h = 1.0 / hn as f64;
    let g = |h: usize| grad.expect("fusion needs the gradient").row(l, h, j);
    match f {
        Fuse::CheferMean | Fuse::CheferWeighted(_) => {
            out.fill(0.0);
            for h in 0..hn {
                let w = match f {
                    Fuse::CheferWeighted(w) => w[h],
                    _ => inv_h,
                };
                if w == 0.0 {
                    continue;
                }
                for ((o, &a), &d) in out.iter_mut().zip(attn.row(l, h, j)).zip(g(h)) {
                    *o += w * (a * d).max(0.0);
                }
            }
        }
        Fuse::CheferMax => {
            out.fill(0.0);
            for h in 0..hn {
                for ((o, &a), &d) in out.iter_mut().zip(attn.row(l, h, j)).zip(g(h)) {
                    *o = o.max(a * d);
                }
            }
        }
        Fuse::Mean => {
            out.copy_from_slice(attn.row(l, 0, j));
            for h in 1..hn {
                for (o, &a) in out.iter_mut().zip(attn.row(l, h, j)) {
                    *o += a;
                }
            }
            out.iter_mut().for_each(|o| *o *= inv_h);
        }
        Fuse::Max | Fuse::Min => {
            out.copy_from_slice(attn.row(l, 0, j));
            let is_max = matches!(f, Fuse::Max);
            for h in 1..hn {
                for (o, &a) in out.iter_mut().zip(attn.row(l, h, j)) {
                    *o = if is_max { o.max(a) } else { o.min(a) };
                }
            }
        }
        Fuse::GradMean => {
            out.fill(0.0);
            for h in 0..hn {
                for ((o, &a), &d) in out.iter_mut().zip(attn.row(l, h, j)).zip(g(h)) {
                    *o += a * d;
                }
            }
            out.iter_mut().for_each(|o| *o = (*o * inv_h).max(0.0));
        }
        Fuse::GradCam(w) => {
            out.fill(0.0);
            for h in 0..hn {
                let wh = w[h];
                for (o, &a) in out.iter_mut().zip(attn.row(l, h, j)) {
                    *o += wh * a;
                }
            }
            out.iter_mut().for_each(|o| *o = (*o * inv_h).max(0.0));
        }
    }
}

/// The whole fused map of layer `l` into `out` (`Nq * Nk`, row-major).
pub(crate) fn fuse_map(f: Fuse, attn: &Stack, grad: Option<&Stack>, l: usize, out: &mut [f64]) {
    let nk = attn.nk;
    if nk == 0 {
        return;
    }
    for (j, row) in out.chunks_mut(nk).enumerate() {
        fuse_row(f, attn, grad, l, j, row);
    }
}

/// Frobenius norm of a slice, without overflow for large finite values.
fn frobenius(x: &[f64]) -> f64 {
    let s: f64 = x.iter().map(|v| v * v).sum();
    if s.is_finite() {
        return s.sqrt();
    }
    let m = x.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if m == 0.0 {
        return 0.0;
    }
    let s: f64 = x.iter().map(|v| (v / m) * (v / m)).sum();
    m * s.sqrt()
}

/// Gradnorm head weights of layer `l`: `‖∇A_h‖_F / Σ_h' ‖∇A_h'‖_F`, uniform when every
/// gradient of the layer is zero. Written to `w` (length H).
pub(crate) fn gradnorm_weights(grad: &Stack, l: usize, w: &mut [f64]) {
    for (h, wh) in w.iter_mut().enumerate() {
        *wh = frobenius(grad.head(l, h));
    }
    let m = w.iter().fold(0.0f64, |m, &v| m.max(v));
    if m == 0.0 || !m.is_finite() {
        let u = 1.0 / w.len() as f64;
        w.iter_mut().for_each(|v| *v = u);
        return;
    }
    w.iter_mut().for_each(|v| *v /= m);
    let s: f64 = w.iter().sum();
    w.iter_mut().for_each(|v| *v /= s);
}

/// Grad-CAM head weights of layer `l`: the mean of `∇A_h` over the whole map.
pub(crate) fn gradcam_weights(grad: &Stack, l: usize, w: &mut [f64]) {
    let m = (grad.nq * grad.nk).max(1) as f64;
    for (h, wh) in w.iter_mut().enumerate() {
        *wh = grad.head(l, h).iter().sum::<f64>() / m;
    }
}

/// `acc += c * x`.
#[inline]
pub(crate) fn axpy(acc: &mut [f64], c: f64, x: &[f64]) {
    for (a, &v) in acc.iter_mut().zip(x) {
        *a += c * v;
    }
}

/// `out = m · x` for a row-major `rows x cols` matrix `m` and a column vector `x`.
#[inline]
pub(crate) fn matvec(m: &[f64], cols: usize, x: &[f64], out: &mut [f64]) {
    if cols == 0 {
        out.fill(0.0);
        return;
    }
    for (o, row) in out.iter_mut().zip(m.chunks(cols)) {
        *o = row.iter().zip(x).map(|(a, b)| a * b).sum();
    }
}

/// `out = xᵀ · m` for a row-major `rows x cols` matrix `m` and a row vector `x`.
#[inline]
pub(crate) fn vecmat(x: &[f64], m: &[f64], cols: usize, out: &mut [f64]) {
    out.fill(0.0);
    if cols == 0 {
        return;
    }
    for (&c, row) in x.iter().zip(m.chunks(cols)) {
        if c != 0.0 {
            axpy(out, c, row);
        }
    }
}

/// `c = alpha · a · b + beta · c` on row-major slices (`a`: m x k, `b`: k x n, `c`: m x n).
pub(crate) fn gemm(
    alpha: f64,
    a: &[f64],
    b: &[f64],
    beta: f64,
    c: &mut [f64],
    m: usize,
    k: usize,
    n: usize,
) {
    let av = ArrayView2::from_shape((m, k), a).expect("gemm a");
    let bv = ArrayView2::from_shape((k, n), b).expect("gemm b");
    let mut cv = ndarray::ArrayViewMut2::from_shape((m, n), c).expect("gemm c");
    general_mat_mul(alpha, &av, &bv, beta, &mut cv);
}

/// Rollout's per-layer matrix, in place: `(F + I)` with each row divided by its sum; a row
/// summing to zero (possible only with negative inputs) becomes an identity row, never NaN.
pub(crate) fn rollout_normalise(f: &mut [f64], n: usize) {
    if n == 0 {
        return;
    }
    for (j, row) in f.chunks_mut(n).enumerate() {
        row[j] += 1.0;
        let s: f64 = row.iter().sum();
        if s == 0.0 {
            row.fill(0.0);
            row[j] = 1.0;
        } else {
            let inv = 1.0 / s;
            row.iter_mut().for_each(|v| *v *= inv);
        }
    }
}

/// One row of rollout's per-layer matrix, in place (see [`rollout_normalise`]).
#[inline]
pub(crate) fn rollout_normalise_row(row: &mut [f64], j: usize) {
    row[j] += 1.0;
    let s: f64 = row.iter().sum();
    if s == 0.0 {
        row.fill(0.0);
        row[j] = 1.0;
    } else {
        let inv = 1.0 / s;
        row.iter_mut().for_each(|v| *v *= inv);
    }
}

/// Row-major identity.
pub(crate) fn identity(n: usize) -> Vec<f64> {
    let mut v = vec![0.0; n * n];
    for i in 0..n {
        v[i * n + i] = 1.0;
    }
    v
}

/// The final guard: finite inputs so large that the products overflow are refused, so no NaN
/// or Inf ever leaves the core.
pub(crate) fn finite_out(v: &[f64]) -> Result<(), RelevancyError> {
    match v.iter().copied().find(|x| !x.is_finite()) {
        None => Ok(()),
        Some(value) => Err(RelevancyError::NonFinite {
            tensor: "result (overflow of finite inputs)".to_string(),
            layer: 0,
            head: 0,
            value,
        }),
    }
}

pub(crate) fn to_array2(
    v: Vec<f64>,
    rows: usize,
    cols: usize,
) -> Result<Array2<f64>, RelevancyError> {
    finite_out(&v)?;
    Ok(Array2::from_shape_vec((rows, cols), v).expect("shape of a result"))
}

pub(crate) fn to_array1(v: Vec<f64>) -> Result<Array1<f64>, RelevancyError> {
    finite_out(&v)?;
    Ok(Array1::from(v))
}
