//! The baselines: raw attention, attention rollout, gradient rollout and attention Grad-CAM,
//! for single-stream and encoder-decoder models.
//!
//! Single stream (`attn[L, H, N, N]`):
//! - `raw`: the head mean of layer `Params.layer` (default -1, the last).
//! - `rollout` (Abnar & Zuidema 2020): per layer fuse the heads by `Params.fusion`
//!   (mean, max or min), add `I`, divide each row by its sum, and multiply the layers with the
//!   first rightmost: `J = Â_{L-1} ⋯ Â_K` (`K = Params.start_layer`, as for chefer).
//! - `grad-rollout`: as rollout, with the per-layer map `max(0, mean_h(A_h ⊙ ∇A_h))` (the
//!   clamp after the mean; `Params.fusion` does not apply).
//! - `gradcam`: head weights `w_h` = the mean of `∇A_h` over the whole map; the map is
//!   `max(0, mean_h(w_h·A_h))` of layer `Params.layer`.
//! - `gradsam` (Barkan et al., CIKM 2021): `mean_{l,h} A_lh ⊙ max(0, ∇A_lh)` over every layer
//!   and head (the gradient clamped, the attention not: `A ≥ 0`). Barkan et al. then average
//!   the map over one axis to score tokens; here, as for every method, the readout's row is
//!   what the views show.
//!
//! A row of `F + I` that sums to zero (only negative inputs can do that) becomes an identity
//! row: never a division by zero.
//!
//! Encoder-decoder (as Chefer's DETR code, Transformer-MM-Explainability, does them):
//! - `raw`: the head mean of the cross-attention of decoder layer `Params.layer`.
//! - `gradcam`: Grad-CAM of that cross-attention layer.
//! - `gradsam`: Grad-SAM of the cross-attention, over every decoder layer.
//! - `rollout` / `grad-rollout`: `R_de = R_ddᵀ · C · R_ee`, with `R_ee` the rollout of every
//!   encoder layer, `R_dd` the rollout of decoder layers `K..Ld-1`, and `C` the last decoder
//!   layer's cross-attention fused the same way (without `+ I` or row normalisation, as it is
//!   not square). The transpose of `R_dd` is Chefer's (it mirrors rule 10).
//!
//! Row paths: `e_iᵀ J = e_iᵀ Â_{L-1} ⋯ Â_K` (row vector from the left, last layer first);
//! for the encoder-decoder rollout, `R_dd e_q` (column vector from the right, first layer first),
//! then `· C`, then the encoder rollout from the left.

use super::kernel::{
    axpy, fuse_map, fuse_row, gemm, gradcam_weights_at, identity, multiversion, rollout_normalise,
    rollout_normalise_row, Fuse, Stack, Value,
};
use super::Fusion;

/// The head fusion rollout uses for a [`Fusion`].
pub(crate) fn rollout_fuse(f: Fusion) -> Fuse<'static> {
    match f {
        Fusion::Mean => Fuse::Mean,
        Fusion::Max => Fuse::Max,
        Fusion::Min => Fuse::Min,
    }
}

/// Raw attention: the head mean of layer `l`, `Nq x Nk`.
pub(crate) fn raw_full<T: Value>(attn: &Stack<T>, l: usize) -> Vec<f64> {
    let mut out = vec![0.0; attn.nq * attn.nk];
    fuse_map(Fuse::Mean, attn, None, l, &mut out);
    out
}

/// Row `i` of [`raw_full`].
pub(crate) fn raw_row<T: Value>(attn: &Stack<T>, l: usize, i: usize) -> Vec<f64> {
    let mut out = vec![0.0; attn.nk];
    fuse_row(Fuse::Mean, attn, None, l, i, &mut out);
    out
}

/// Attention Grad-CAM of layer `l`, `Nq x Nk`.
pub(crate) fn gradcam_full<T: Value>(attn: &Stack<T>, grad: &Stack<T>, l: usize) -> Vec<f64> {
    let mut w = vec![0.0; attn.heads];
    gradcam_weights_at(super::kernel::Level::best(), grad, l, &mut w);
    let mut out = vec![0.0; attn.nq * attn.nk];
    fuse_map(Fuse::GradCam(&w), attn, Some(grad), l, &mut out);
    out
}

/// Row `i` of [`gradcam_full`].
pub(crate) fn gradcam_row<T: Value>(
    attn: &Stack<T>,
    grad: &Stack<T>,
    l: usize,
    i: usize,
) -> Vec<f64> {
    let mut w = vec![0.0; attn.heads];
    gradcam_weights_at(super::kernel::Level::best(), grad, l, &mut w);
    let mut out = vec![0.0; attn.nk];
    fuse_row(Fuse::GradCam(&w), attn, Some(grad), l, i, &mut out);
    out
}

/// Row `i` of Grad-SAM into `out` (length `Nk`): `Σ_{l,h} A ⊙ max(0, ∇A)`, then `/ (L·H)`.
#[inline(always)]
fn gradsam_into<T: Value>(attn: &Stack<T>, grad: &Stack<T>, i: usize, out: &mut [f64]) {
    out.fill(0.0);
    for l in 0..attn.layers {
        for h in 0..attn.heads {
            for ((o, &a), &d) in out.iter_mut().zip(attn.row(l, h, i)).zip(grad.row(l, h, i)) {
                let d = d.f();
                if d > 0.0 {
                    *o += a.f() * d;
                }
            }
        }
    }
    let m = (attn.layers * attn.heads).max(1) as f64;
    out.iter_mut().for_each(|o| *o /= m);
}

/// Grad-SAM, `Nq x Nk`.
pub(crate) fn gradsam_full<T: Value>(attn: &Stack<T>, grad: &Stack<T>) -> Vec<f64> {
    let nk = attn.nk;
    let mut out = vec![0.0; attn.nq * nk];
    if nk == 0 {
        return out;
    }
    for (i, row) in out.chunks_mut(nk).enumerate() {
        gradsam_into(attn, grad, i, row);
    }
    out
}

/// Row `i` of [`gradsam_full`].
pub(crate) fn gradsam_row<T: Value>(attn: &Stack<T>, grad: &Stack<T>, i: usize) -> Vec<f64> {
    let mut out = vec![0.0; attn.nk];
    gradsam_into(attn, grad, i, &mut out);
    out
}

/// `J = Â_{L-1} ⋯ Â_K`, N x N (the identity when no layer is used).
pub(crate) fn rollout_full<T: Value>(
    attn: &Stack<T>,
    grad: Option<&Stack<T>>,
    fuse: Fuse,
    k0: usize,
) -> Vec<f64> {
    let n = attn.nq;
    let mut j = identity(n);
    let mut f = vec![0.0; n * n];
    let mut tmp = vec![0.0; n * n];
    for l in k0..attn.layers {
        fuse_map(fuse, attn, grad, l, &mut f);
        rollout_normalise(&mut f, n);
        if l == k0 {
            std::mem::swap(&mut j, &mut f);
        } else {
            gemm(1.0, &f, &j, 0.0, &mut tmp, n, n, n);
            std::mem::swap(&mut j, &mut tmp);
        }
    }
    j
}

/// `vᵀ Â_{L-1} ⋯ Â_K` for a start row vector `v`.
pub(crate) fn rollout_vec<T: Value>(
    attn: &Stack<T>,
    grad: Option<&Stack<T>>,
    fuse: Fuse,
    k0: usize,
    r: Vec<f64>,
) -> Vec<f64> {
    let mut rs = vec![r];
    rollout_vecs(attn, grad, fuse, k0, &mut rs, &mut |_, _| {});
    rs.pop().expect("one vector")
}

multiversion! {
    /// [`rollout_vecs`] compiled for `level`.
    pub(crate) fn rollout_vecs_at (
        attn: &Stack<T>, grad: Option<&Stack<T>>, fuse: Fuse, k0: usize, rs: &mut [Vec<f64>],
        after: &mut dyn FnMut(usize, &[Vec<f64>]),
    ) -> () = rollout_vecs;
}

/// `vᵀ Â_{L-1} ⋯ Â_K` for several start row vectors at once, last layer first; `after(l, vs)`
/// sees the vectors after layer `l` (each the row of start layer `l`). Each layer's rows
/// `Â_l[j]` are fused and normalised once, for the `j` some vector needs (non-zero), and every
/// vector takes them in increasing `j`: the operations of a vector alone, the same bits.
#[inline(always)]
pub(crate) fn rollout_vecs<T: Value>(
    attn: &Stack<T>,
    grad: Option<&Stack<T>>,
    fuse: Fuse,
    k0: usize,
    rs: &mut [Vec<f64>],
    after: &mut dyn FnMut(usize, &[Vec<f64>]),
) {
    let n = attn.nk;
    let mut acc = vec![0.0; n];
    let mut map = vec![0.0; n * n];
    let mut need = vec![false; n];
    for l in (k0..attn.layers).rev() {
        need.fill(false);
        for r in rs.iter() {
            for (j, &rj) in r.iter().enumerate() {
                need[j] |= rj != 0.0;
            }
        }
        for (j, row) in map.chunks_mut(n.max(1)).enumerate().take(n) {
            if need[j] {
                fuse_row(fuse, attn, grad, l, j, row);
                rollout_normalise_row(row, j);
            }
        }
        for r in rs.iter_mut() {
            acc.fill(0.0);
            for (j, &rj) in r.iter().enumerate() {
                if rj != 0.0 {
                    axpy(&mut acc, rj, &map[j * n..(j + 1) * n]);
                }
            }
            std::mem::swap(r, &mut acc);
        }
        after(l, rs);
    }
}

/// `Â_{L-1} ⋯ Â_K x` for a start column vector `x`.
pub(crate) fn rollout_colvec<T: Value>(
    attn: &Stack<T>,
    grad: Option<&Stack<T>>,
    fuse: Fuse,
    k0: usize,
    mut x: Vec<f64>,
) -> Vec<f64> {
    let n = attn.nk;
    let mut y = vec![0.0; n];
    let mut buf = vec![0.0; n];
    for l in k0..attn.layers {
        for (j, yj) in y.iter_mut().enumerate() {
            fuse_row(fuse, attn, grad, l, j, &mut buf);
            rollout_normalise_row(&mut buf, j);
            *yj = buf.iter().zip(&x).map(|(a, b)| a * b).sum();
        }
        std::mem::swap(&mut x, &mut y);
    }
    x
}

/// Row `i` of [`rollout_full`].
pub(crate) fn rollout_row<T: Value>(
    attn: &Stack<T>,
    grad: Option<&Stack<T>>,
    fuse: Fuse,
    k0: usize,
    i: usize,
) -> Vec<f64> {
    let mut e = vec![0.0; attn.nq];
    e[i] = 1.0;
    rollout_vec(attn, grad, fuse, k0, e)
}

/// Encoder-decoder rollout: `R_ddᵀ · C · R_ee` (Q x N). `cl` is the cross layer used (the
/// last), `k0` the first decoder layer of the decoder rollout.
pub(crate) struct EdRollout<'s, 'a> {
    pub enc: &'s Stack<'a>,
    pub dec: &'s Stack<'a>,
    pub cross: &'s Stack<'a>,
    pub genc: Option<&'s Stack<'a>>,
    pub gdec: Option<&'s Stack<'a>>,
    pub gcross: Option<&'s Stack<'a>>,
    pub fuse: Fuse<'static>,
    pub k0: usize,
    pub cl: usize,
}

impl EdRollout<'_, '_> {
    pub fn full(&self) -> Vec<f64> {
        let (q, n) = (self.cross.nq, self.cross.nk);
        let r_ee = rollout_full(self.enc, self.genc, self.fuse, 0);
        let r_dd = rollout_full(self.dec, self.gdec, self.fuse, self.k0);
        let mut c = vec![0.0; q * n];
        fuse_map(self.fuse, self.cross, self.gcross, self.cl, &mut c);
        // t = C · R_ee
        let mut t = vec![0.0; q * n];
        gemm(1.0, &c, &r_ee, 0.0, &mut t, q, n, n);
        // R_ddᵀ
        let mut r_dd_t = vec![0.0; q * q];
        for a in 0..q {
            for b in 0..q {
                r_dd_t[b * q + a] = r_dd[a * q + b];
            }
        }
        let mut out = vec![0.0; q * n];
        gemm(1.0, &r_dd_t, &t, 0.0, &mut out, q, q, n);
        out
    }

    pub fn row(&self, qi: usize) -> Vec<f64> {
        let (q, n) = (self.cross.nq, self.cross.nk);
        // c = R_dd e_q (column q of R_dd), so that cᵀ = e_qᵀ R_ddᵀ.
        let mut e = vec![0.0; q];
        e[qi] = 1.0;
        let c = rollout_colvec(self.dec, self.gdec, self.fuse, self.k0, e);
        // v = cᵀ · C
        let mut v = vec![0.0; n];
        let mut buf = vec![0.0; n];
        for (j, &cj) in c.iter().enumerate() {
            if cj != 0.0 {
                fuse_row(self.fuse, self.cross, self.gcross, self.cl, j, &mut buf);
                axpy(&mut v, cj, &buf);
            }
        }
        rollout_vec(self.enc, self.genc, self.fuse, 0, v)
    }
}
