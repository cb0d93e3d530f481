//! Chefer, Gur & Wolf (2021) for bi-modal two-stream models (LXMERT, ViLBERT): self-attention
//! rules 5-7 in each stream and the co-attention rules 10-11, with the normalisation of
//! eqs 8-9 ([`normalise_residual`]).
//!
//! Two streams: `t` (text, `T` tokens) and `i` (image, `I` tokens). `R_tt = I`, `R_ii = I`,
//! `R_ti = 0` (T x I), `R_it = 0` (I x T). The model is a sequence of [`Block`]s, in forward
//! order:
//! - [`Block::SelfT`] (`[H, T, T]`): `R_tt ← R_tt + Ā·R_tt`, `R_ti ← R_ti + Ā·R_ti`.
//! - [`Block::SelfI`] (`[H, I, I]`): `R_ii ← R_ii + Ā·R_ii`, `R_it ← R_it + Ā·R_it`.
//! - [`Block::Co`]: text queries over image keys `ti` (`[H, T, I]`) and/or image queries over
//!   text keys `it` (`[H, I, T]`), both computed from the state before the block:
//!   rule 10 `R_ti ← R_ti + n(R_tt)ᵀ · Ā_ti · n(R_ii)`, rule 11 `R_tt ← R_tt + Ā_ti · R_it`;
//!   and symmetrically `R_it ← R_it + n(R_ii)ᵀ · Ā_it · n(R_tt)`, `R_ii ← R_ii + Ā_it · R_ti`.
//!   Either direction may be absent (LXMERT's last cross layer only updates the text side).
//!
//! `Ā = fuse_h max(0, ∇A_h ⊙ A_h)` with the [`Heads`] weighting, as everywhere in the core.
//! This is the order of Chefer's LXMERT generator (Transformer-MM-Explainability); as in
//! [`super::encdec`], a zero row of `R − I` stays an identity row of `n(R)`.

use ndarray::{Array2, ArrayView3};

use super::encdec::{normalise_residual, residual_step};
use super::kernel::{gemm, need_heads, same_shape, shape_err, to_array2, Stack};
use super::self_attn::chefer_map;
use super::{Heads, RelevancyError};

/// One attention module: probabilities and the gradient of the target, both `[H, Nq, Nk]`.
#[derive(Debug, Clone, Copy)]
pub struct Attention<'a> {
    pub attn: ArrayView3<'a, f64>,
    pub grad: ArrayView3<'a, f64>,
}

/// One step of a two-stream model, in forward order.
#[derive(Debug, Clone, Copy)]
pub enum Block<'a> {
    /// Self-attention of the text stream, `[H, T, T]`.
    SelfT(Attention<'a>),
    /// Self-attention of the image stream, `[H, I, I]`.
    SelfI(Attention<'a>),
    /// Co-attention: `ti` text queries over image keys `[H, T, I]`, `it` image queries over
    /// text keys `[H, I, T]`.
    Co {
        ti: Option<Attention<'a>>,
        it: Option<Attention<'a>>,
    },
}

/// The four relevancy maps of a two-stream model.
#[derive(Debug, Clone, PartialEq)]
pub struct BiModal {
    /// T x T
    pub tt: Array2<f64>,
    /// T x I: the relevance of image tokens for text tokens.
    pub ti: Array2<f64>,
    /// I x T
    pub it: Array2<f64>,
    /// I x I
    pub ii: Array2<f64>,
}

struct Mod<'a> {
    a: Stack<'a>,
    g: Stack<'a>,
}

fn module<'a>(
    m: &Attention<'a>,
    block: usize,
    name: &str,
    nq: usize,
    nk: usize,
) -> Result<Mod<'a>, RelevancyError> {
    let what = format!("block {block} ({name})");
    let a = Stack::from3(m.attn);
    let g = Stack::from3(m.grad);
    if a.nq != nq || a.nk != nk {
        return Err(shape_err(
            &what,
            format!(
                "attention is [H, {}, {}], expected [H, {nq}, {nk}]",
                a.nq, a.nk
            ),
        ));
    }
    need_heads(&what, &a)?;
    same_shape(&what, &a, &g)?;
    let check = |s: &Stack, t: &str| {
        s.check_finite(&format!("{t}/{name}")).map_err(|e| match e {
            RelevancyError::NonFinite {
                tensor,
                head,
                value,
                ..
            } => RelevancyError::NonFinite {
                tensor,
                layer: block,
                head,
                value,
            },
            e => e,
        })
    };
    check(&a, "attn")?;
    check(&g, "grad")?;
    Ok(Mod { a, g })
}

fn transpose(m: &[f64], rows: usize, cols: usize) -> Vec<f64> {
    let mut t = vec![0.0; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = m[r * cols + c];
        }
    }
    t
}

/// `n(R_ss)ᵀ · Ā · n(R_qq)` (rule 10), `ns`/`nq` already normalised; `a` is s x q.
fn rule10(ns: &[f64], a: &[f64], nqn: &[f64], s: usize, q: usize) -> Vec<f64> {
    let mut t = vec![0.0; s * q];
    gemm(1.0, a, nqn, 0.0, &mut t, s, q, q);
    let ns_t = transpose(ns, s, s);
    let mut out = vec![0.0; s * q];
    gemm(1.0, &ns_t, &t, 0.0, &mut out, s, s, q);
    out
}

/// The relevancy of a two-stream model with `n_t` text and `n_i` image tokens.
///
/// Errors: a module of the wrong shape ([`RelevancyError::Shape`]), NaN or Inf in one
/// ([`RelevancyError::NonFinite`], `layer` = the block index); checked for every block before
/// anything is computed. No blocks: `R_tt = I`, `R_ii = I`, `R_ti = R_it = 0`.
pub fn relevancy(
    n_t: usize,
    n_i: usize,
    blocks: &[Block],
    heads: Heads,
) -> Result<BiModal, RelevancyError> {
    enum V<'a> {
        SelfT(Mod<'a>),
        SelfI(Mod<'a>),
        Co(Option<Mod<'a>>, Option<Mod<'a>>),
    }
    let mut mods = Vec::with_capacity(blocks.len());
    for (b, blk) in blocks.iter().enumerate() {
        mods.push(match blk {
            Block::SelfT(m) => V::SelfT(module(m, b, "self_t", n_t, n_t)?),
            Block::SelfI(m) => V::SelfI(module(m, b, "self_i", n_i, n_i)?),
            Block::Co { ti, it } => V::Co(
                ti.as_ref()
                    .map(|m| module(m, b, "co_ti", n_t, n_i))
                    .transpose()?,
                it.as_ref()
                    .map(|m| module(m, b, "co_it", n_i, n_t))
                    .transpose()?,
            ),
        });
    }

    let (t, i) = (n_t, n_i);
    // E = R − I for the square maps (see encdec: no cancelling subtraction).
    let mut e_tt = vec![0.0; t * t];
    let mut e_ii = vec![0.0; i * i];
    let mut r_ti = vec![0.0; t * i];
    let mut r_it = vec![0.0; i * t];
    let mut f_tt = vec![0.0; t * t];
    let mut f_ii = vec![0.0; i * i];
    let mut tmp_tt = vec![0.0; t * t];
    let mut tmp_ii = vec![0.0; i * i];
    for v in &mods {
        match v {
            V::SelfT(m) => {
                chefer_map(heads, &m.a, &m.g, 0, &mut f_tt);
                let mut next = r_ti.clone();
                gemm(1.0, &f_tt, &r_ti, 1.0, &mut next, t, t, i);
                r_ti = next;
                residual_step(&mut e_tt, &f_tt, &mut tmp_tt, t);
            }
            V::SelfI(m) => {
                chefer_map(heads, &m.a, &m.g, 0, &mut f_ii);
                let mut next = r_it.clone();
                gemm(1.0, &f_ii, &r_it, 1.0, &mut next, i, i, t);
                r_it = next;
                residual_step(&mut e_ii, &f_ii, &mut tmp_ii, i);
            }
            V::Co(ti, it) => {
                let mut n_tt = e_tt.clone();
                normalise_residual(&mut n_tt, t);
                let mut n_ii = e_ii.clone();
                normalise_residual(&mut n_ii, i);
                // All four additions from the state before the block.
                let mut add_ti = None;
                let mut add_tt = None;
                if let Some(m) = ti {
                    let mut a = vec![0.0; t * i];
                    chefer_map(heads, &m.a, &m.g, 0, &mut a);
                    add_ti = Some(rule10(&n_tt, &a, &n_ii, t, i));
                    let mut tt = vec![0.0; t * t];
                    gemm(1.0, &a, &r_it, 0.0, &mut tt, t, i, t);
                    add_tt = Some(tt);
                }
                let mut add_it = None;
                let mut add_ii = None;
                if let Some(m) = it {
                    let mut a = vec![0.0; i * t];
                    chefer_map(heads, &m.a, &m.g, 0, &mut a);
                    add_it = Some(rule10(&n_ii, &a, &n_tt, i, t));
                    let mut ii = vec![0.0; i * i];
                    gemm(1.0, &a, &r_ti, 0.0, &mut ii, i, t, i);
                    add_ii = Some(ii);
                }
                let add = |dst: &mut Vec<f64>, src: Option<Vec<f64>>| {
                    if let Some(s) = src {
                        dst.iter_mut().zip(s).for_each(|(d, x)| *d += x);
                    }
                };
                add(&mut r_ti, add_ti);
                add(&mut e_tt, add_tt);
                add(&mut r_it, add_it);
                add(&mut e_ii, add_ii);
            }
        }
    }
    for k in 0..t {
        e_tt[k * t + k] += 1.0;
    }
    for k in 0..i {
        e_ii[k * i + k] += 1.0;
    }
    Ok(BiModal {
        tt: to_array2(e_tt, t, t)?,
        ti: to_array2(r_ti, t, i)?,
        it: to_array2(r_it, i, t)?,
        ii: to_array2(e_ii, i, i)?,
    })
}
