//! Chefer, Gur & Wolf (2021) for encoder-decoder (DETR-style) models: self-attention rules 5-6
//! in each stack, the co-attention rule 10 for cross-attention, with the normalisation of
//! eqs 8-9. The bi-modal (two-stream) form of rules 10-11 is in [`super::bimodal`].
//!
//! `R_ee = I`, `R_dd = I`, `R_de = 0` (Q x N). Encoder layers: `R_ee ← R_ee + Ā·R_ee`. Each
//! decoder layer `K..Ld-1`: self-attention `R_dd ← R_dd + Ā·R_dd`, `R_de ← R_de + Ā·R_de`;
//! then cross-attention `R_de ← R_de + n(R_dd)ᵀ · Ā_cross · n(R_ee)`. Rule 11 would add
//! `Ā_cross · R_ed` to `R_dd`, but the encoder never attends to the decoder (`R_ed = 0`).
//! This is the order of Chefer's `generate_ours` in Transformer-MM-Explainability's DETR code:
//! `n(R_dd)` is taken after the layer's self-attention update.
//!
//! `n(R) = (R − I)` with each row divided by its sum, `+ I` (eqs 8-9). A row of `R − I` that
//! sums to zero (it is then all zero: every `Ā ≥ 0`) stays an identity row of `n(R)`. Chefer's
//! code divides by zero there and zeroes the NaN of the product afterwards, which for `R = I`
//! (no encoder layers) loses the whole cross term; the identity row keeps it.
//!
//! Precision: the code carries `E = R − I` rather than `R` (`E ← E + Ā + Ā·E`), so `R − I` is
//! never formed by a cancelling subtraction, even where `Ā` is tiny.
//!
//! The row path (row `q` of `R_de`) unrolls the recursion:
//! `e_qᵀ R_de = Σ_l w_l · n(D_l)ᵀ · C_l · n(R_ee)` with `w_l = e_qᵀ (I+Ā_{Ld-1}) ⋯ (I+Ā_{l+1})`
//! and `D_l = (I+Ā_l) ⋯ (I+Ā_K)`. `w_l n(D_l)ᵀ = (S_l⁻¹ E_l w_lᵀ + w_lᵀ)ᵀ` with `S_l` the row
//! sums `E_l 1`, both computed as matrix-vector products; the sum over `l` then meets
//! `n(R_ee)` once: `V n(R_ee) = (V S⁻¹) E_ee + V`. Everything is matrix-vector:
//! `O(Ld²·Q² + Ld·H·Q·N + Le·H·N²)`.

use super::kernel::{axpy, fuse_row, gemm, matvec, vecmat, Stack};
use super::self_attn::{chefer_fuse, chefer_map};
use super::Heads;

/// `n(R)` from `E = R − I` (square, row-major, in place): each row of `E` divided by its sum,
/// plus `I`; a row summing to zero becomes an identity row.
pub fn normalise_residual(e: &mut [f64], n: usize) {
    if n == 0 {
        return;
    }
    for (j, row) in e.chunks_mut(n).enumerate() {
        let s: f64 = row.iter().sum();
        if s == 0.0 {
            row.fill(0.0);
        } else {
            let inv = 1.0 / s;
            row.iter_mut().for_each(|v| *v *= inv);
        }
        row[j] += 1.0;
    }
}

/// `E ← E + Ā + Ā·E` (that is `R ← R + Ā·R` with `R = I + E`), square n x n; `tmp` is scratch.
pub(crate) fn residual_step(e: &mut Vec<f64>, a: &[f64], tmp: &mut Vec<f64>, n: usize) {
    for ((t, &x), &y) in tmp.iter_mut().zip(e.iter()).zip(a) {
        *t = x + y;
    }
    gemm(1.0, a, e, 1.0, tmp, n, n, n);
    std::mem::swap(e, tmp);
}

/// The stacks of one encoder-decoder step, validated.
pub(crate) struct Ed<'s, 'a> {
    pub enc: &'s Stack<'a>,
    pub dec: &'s Stack<'a>,
    pub cross: &'s Stack<'a>,
    pub genc: &'s Stack<'a>,
    pub gdec: &'s Stack<'a>,
    pub gcross: &'s Stack<'a>,
    pub heads: Heads,
    /// First decoder layer used.
    pub k0: usize,
}

impl Ed<'_, '_> {
    /// `E_ee = R_ee − I` after every encoder layer, N x N.
    fn encoder_e(&self) -> Vec<f64> {
        let n = self.enc.nq;
        let mut e = vec![0.0; n * n];
        let mut tmp = vec![0.0; n * n];
        let mut f = vec![0.0; n * n];
        for l in 0..self.enc.layers {
            chefer_map(self.heads, self.enc, self.genc, l, &mut f);
            residual_step(&mut e, &f, &mut tmp, n);
        }
        e
    }

    /// `R_de`, Q x N row-major.
    pub fn full(&self) -> Vec<f64> {
        let (q, n) = (self.cross.nq, self.cross.nk);
        let mut n_ee = self.encoder_e();
        normalise_residual(&mut n_ee, n);

        let mut e_dd = vec![0.0; q * q];
        let mut tmp_qq = vec![0.0; q * q];
        let mut n_dd_t = vec![0.0; q * q];
        let mut f = vec![0.0; q * q];
        let mut r_de = vec![0.0; q * n];
        let mut tmp_qn = vec![0.0; q * n];
        let mut c = vec![0.0; q * n];
        for l in self.k0..self.dec.layers {
            // Self-attention: R_de ← R_de + Ā·R_de, R_dd ← R_dd + Ā·R_dd.
            chefer_map(self.heads, self.dec, self.gdec, l, &mut f);
            tmp_qn.copy_from_slice(&r_de);
            gemm(1.0, &f, &r_de, 1.0, &mut tmp_qn, q, q, n);
            std::mem::swap(&mut r_de, &mut tmp_qn);
            residual_step(&mut e_dd, &f, &mut tmp_qq, q);

            // Cross-attention: R_de ← R_de + n(R_dd)ᵀ · Ā_cross · n(R_ee).
            chefer_map(self.heads, self.cross, self.gcross, l, &mut c);
            // tmp_qn = Ā_cross · n(R_ee)
            gemm(1.0, &c, &n_ee, 0.0, &mut tmp_qn, q, n, n);
            let mut n_dd = e_dd.clone();
            normalise_residual(&mut n_dd, q);
            for a in 0..q {
                for b in 0..q {
                    n_dd_t[b * q + a] = n_dd[a * q + b];
                }
            }
            gemm(1.0, &n_dd_t, &tmp_qn, 1.0, &mut r_de, q, q, n);
        }
        r_de
    }

    /// Row `qi` of [`Ed::full`], by matrix-vector products (see the module docs).
    pub fn row(&self, qi: usize) -> Vec<f64> {
        let (q, n) = (self.cross.nq, self.cross.nk);
        let ld = self.dec.layers;
        let k0 = self.k0;
        let used = ld - k0;
        if used == 0 {
            return vec![0.0; n];
        }
        // Fused decoder self-attention maps of the used layers, Ā_l at (l - k0) * q * q.
        let qq = q * q;
        let mut fd = vec![0.0; used * qq];
        for l in k0..ld {
            let off = (l - k0) * qq;
            chefer_map(self.heads, self.dec, self.gdec, l, &mut fd[off..off + qq]);
        }
        let fdl = |l: usize| &fd[(l - k0) * qq..(l - k0 + 1) * qq];

        // w_l = e_qᵀ (I+Ā_{Ld-1}) ⋯ (I+Ā_{l+1}), top-down.
        let mut w = vec![0.0; used * q];
        w[(ld - 1 - k0) * q + qi] = 1.0;
        let mut inc = vec![0.0; q];
        for l in (k0 + 1..ld).rev() {
            let (lo, hi) = w.split_at_mut((l - k0) * q);
            let wl = &hi[..q];
            vecmat(wl, fdl(l), q, &mut inc);
            let prev = &mut lo[(l - 1 - k0) * q..];
            for ((p, &a), &b) in prev.iter_mut().zip(wl).zip(&inc) {
                *p = a + b;
            }
        }

        // S_l = E_l 1 for every used l, bottom-up, as sums of increments.
        let mut s = vec![0.0; used * q];
        {
            let mut y = vec![1.0; q];
            let mut e = vec![0.0; q];
            for l in k0..ld {
                matvec(fdl(l), q, &y, &mut inc);
                axpy(&mut y, 1.0, &inc);
                axpy(&mut e, 1.0, &inc);
                s[(l - k0) * q..(l - k0 + 1) * q].copy_from_slice(&e);
            }
        }

        // V = Σ_l z_lᵀ C_l with z_l = S_l⁻¹ E_l w_l + w_l.
        let mut v = vec![0.0; n];
        let mut y = vec![0.0; q];
        let mut e = vec![0.0; q];
        let mut z = vec![0.0; q];
        let mut buf = vec![0.0; n];
        let mut hw = vec![0.0; self.cross.heads];
        for l in k0..ld {
            let wl = &w[(l - k0) * q..(l - k0 + 1) * q];
            y.copy_from_slice(wl);
            e.fill(0.0);
            for m in k0..=l {
                matvec(fdl(m), q, &y, &mut inc);
                axpy(&mut y, 1.0, &inc);
                axpy(&mut e, 1.0, &inc);
            }
            let sl = &s[(l - k0) * q..(l - k0 + 1) * q];
            for j in 0..q {
                z[j] = if sl[j] == 0.0 {
                    wl[j]
                } else {
                    e[j] / sl[j] + wl[j]
                };
            }
            let fu = chefer_fuse(self.heads, self.gcross, l, &mut hw);
            for (j, &zj) in z.iter().enumerate() {
                if zj != 0.0 {
                    fuse_row(fu, self.cross, Some(self.gcross), l, j, &mut buf);
                    axpy(&mut v, zj, &buf);
                }
            }
        }

        // V · n(R_ee) = (V S_ee⁻¹) · E_ee + V.
        let le = self.enc.layers;
        if le == 0 {
            return v;
        }
        let nn = n * n;
        let mut fe = vec![0.0; le * nn];
        for l in 0..le {
            chefer_map(
                self.heads,
                self.enc,
                self.genc,
                l,
                &mut fe[l * nn..(l + 1) * nn],
            );
        }
        let mut inc = vec![0.0; n];
        let mut yv = vec![1.0; n];
        let mut s_ee = vec![0.0; n];
        for l in 0..le {
            matvec(&fe[l * nn..(l + 1) * nn], n, &yv, &mut inc);
            axpy(&mut yv, 1.0, &inc);
            axpy(&mut s_ee, 1.0, &inc);
        }
        let mut p: Vec<f64> = v
            .iter()
            .zip(&s_ee)
            .map(|(&vj, &sj)| if sj == 0.0 { 0.0 } else { vj / sj })
            .collect();
        let mut d = vec![0.0; n];
        for l in (0..le).rev() {
            vecmat(&p, &fe[l * nn..(l + 1) * nn], n, &mut inc);
            axpy(&mut p, 1.0, &inc);
            axpy(&mut d, 1.0, &inc);
        }
        axpy(&mut d, 1.0, &v);
        d
    }
}
