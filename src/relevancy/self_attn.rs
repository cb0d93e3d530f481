//! Chefer, Gur & Wolf (2021), rules 5-6, for single-stream self-attention, and head fusion.
//!
//! Per layer `Ā = fuse_h max(0, ∇A_h ⊙ A_h)`; `R = I`; after each layer, first to last,
//! `R ← R + Ā·R`, so `R = (I + Ā_{L-1}) ⋯ (I + Ā_K)`. No normalisation at the end.
//!
//! Head fusion ([`Heads`]): `mean` is rule 5 (the clamp per head, before the mean);
//! `gradnorm` weights head `h` by `‖∇A_h‖_F / Σ_h' ‖∇A_h'‖_F` (uniform when every gradient of
//! the layer is zero); `max` takes the elementwise maximum over heads of `max(0, ∇A_h ⊙ A_h)`.
//!
//! The row path uses `e_iᵀ R = e_iᵀ (I + Ā_{L-1}) ⋯ (I + Ā_K)`: a row vector multiplied from
//! the left, last layer first, `r ← r + r·Ā`. Only the rows `j` of `Ā` with `r_j ≠ 0` are ever
//! fused, so the last layer costs `O(H·N)` and every other `O(H·N²)`.

use super::kernel::{axpy, fuse_map, fuse_row, gemm, gradnorm_weights, identity, Fuse, Stack};
use super::Heads;

/// The fusion of one layer for a head weighting; `w` holds the gradnorm weights of that layer
/// (filled here when needed, length H).
pub(crate) fn chefer_fuse<'w>(heads: Heads, grad: &Stack, l: usize, w: &'w mut [f64]) -> Fuse<'w> {
    match heads {
        Heads::Mean => Fuse::CheferMean,
        Heads::Max => Fuse::CheferMax,
        Heads::GradNorm => {
            gradnorm_weights(grad, l, w);
            Fuse::CheferWeighted(w)
        }
    }
}

/// The fused map `Ā` of layer `l` (`Nq x Nk`, row-major) for a head weighting.
pub(crate) fn chefer_map(heads: Heads, attn: &Stack, grad: &Stack, l: usize, out: &mut [f64]) {
    let mut w = vec![0.0; attn.heads];
    let f = chefer_fuse(heads, grad, l, &mut w);
    fuse_map(f, attn, Some(grad), l, out);
}

/// `R = (I + Ā_{L-1}) ⋯ (I + Ā_K)`, N x N row-major.
pub(crate) fn chefer_full(attn: &Stack, grad: &Stack, heads: Heads, k0: usize) -> Vec<f64> {
    let n = attn.nq;
    let mut r = identity(n);
    let mut tmp = vec![0.0; n * n];
    let mut f = vec![0.0; n * n];
    let mut w = vec![0.0; attn.heads];
    for l in k0..attn.layers {
        let fu = chefer_fuse(heads, grad, l, &mut w);
        fuse_map(fu, attn, Some(grad), l, &mut f);
        // tmp = R + Ā·R
        tmp.copy_from_slice(&r);
        gemm(1.0, &f, &r, 1.0, &mut tmp, n, n, n);
        std::mem::swap(&mut r, &mut tmp);
    }
    r
}

/// `vᵀ (I + Ā_{L-1}) ⋯ (I + Ā_K)` for a start row vector `v` (length N).
pub(crate) fn chefer_vec(
    attn: &Stack,
    grad: &Stack,
    heads: Heads,
    k0: usize,
    mut r: Vec<f64>,
) -> Vec<f64> {
    let n = attn.nk;
    let mut acc = vec![0.0; n];
    let mut buf = vec![0.0; n];
    let mut w = vec![0.0; attn.heads];
    for l in (k0..attn.layers).rev() {
        let fu = chefer_fuse(heads, grad, l, &mut w);
        acc.copy_from_slice(&r);
        for (j, &rj) in r.iter().enumerate() {
            if rj != 0.0 {
                fuse_row(fu, attn, Some(grad), l, j, &mut buf);
                axpy(&mut acc, rj, &buf);
            }
        }
        std::mem::swap(&mut r, &mut acc);
    }
    r
}

/// Row `i` of [`chefer_full`].
pub(crate) fn chefer_row(
    attn: &Stack,
    grad: &Stack,
    heads: Heads,
    k0: usize,
    i: usize,
) -> Vec<f64> {
    let mut e = vec![0.0; attn.nq];
    e[i] = 1.0;
    chefer_vec(attn, grad, heads, k0, e)
}
