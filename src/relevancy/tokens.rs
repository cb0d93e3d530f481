//! The rules over the recorder's per-token reductions: what attention and its gradient lack,
//! reduced at record time to a few numbers per layer and token (FORMAT.md `steps/block_gxi`,
//! `steps/value_norm`), combined here with the step's attention.
//!
//! - `attcat` (Qiang et al., NeurIPS 2022, "AttCAT: Explaining Transformers via Attentive
//!   Class Activation Tokens"): per layer `l`, the attention token `j` receives, averaged over
//!   heads and queries, `ᾱ_lj = mean_{h,i} A_lh[i, j]`, times the token's gradient x input at
//!   the block's input, `c_lj = Σ_d h_l[j, d] · ∂y/∂h_l[j, d]`; summed over layers:
//!   `AttCAT_j = Σ_l ᾱ_lj c_lj`. Signed (a token whose vector lowers the target is negative).
//!   One relevance per token, whatever the query: the row is the same for every readout.
//! - `value-norm` (Kobayashi, Kuribayashi, Yokoi & Inui, EMNLP 2020, "Attention is Not Only a
//!   Weight"): `‖Σ_h α_h[i, j] f_h(x_j)‖`, `f_h(x) = (x W_V,h + b_V,h) W_O,h`, the norm of what
//!   token `j` adds to token `i`'s attention output, per layer; the recorder stores the
//!   `[L, N, N]` norms, and the map is one layer's (`Params.layer`, default the last), as raw
//!   attention's is.
//!
//! Inputs are checked as the other rules' are: shapes first, then NaN or Inf.

use ndarray::{Array1, ArrayView2, ArrayView3, ArrayView4};

use super::kernel::{one_layer, shape_err, Stack, Value};
use super::RelevancyError;

fn finite2(what: &str, x: ArrayView2<f64>) -> Result<(), RelevancyError> {
    for ((l, _), &v) in x.indexed_iter() {
        if !v.is_finite() {
            return Err(RelevancyError::NonFinite {
                tensor: what.to_string(),
                layer: l,
                head: 0,
                value: v,
            });
        }
    }
    Ok(())
}

/// AttCAT of one step: `attn` `[L, H, N, N]`, `gxi` `[L, N]` (the block inputs' gradient x
/// input per token). One signed relevance per token.
pub fn attcat_row<T: Value>(
    attn: ArrayView4<T>,
    gxi: ArrayView2<f64>,
) -> Result<Array1<f64>, RelevancyError> {
    let a = Stack::new(attn);
    if a.nq != a.nk {
        return Err(shape_err(
            "attn",
            format!("expected [L, H, N, N], got {:?}", a.shape()),
        ));
    }
    if gxi.dim() != (a.layers, a.nk) {
        return Err(shape_err(
            "block_gxi",
            format!(
                "expected [L, N] = [{}, {}] (a layer per attention layer, a value per token), got {:?}",
                a.layers,
                a.nk,
                gxi.shape()
            ),
        ));
    }
    if a.layers == 0 {
        return Err(RelevancyError::Layer {
            what: "layer (AttCAT takes every layer)".into(),
            index: -1,
            layers: 0,
        });
    }
    if a.heads == 0 && a.nk > 0 {
        return Err(shape_err("attn", "no heads".into()));
    }
    a.check_finite("attn")?;
    finite2("block_gxi", gxi)?;
    let n = a.nk;
    let mut out = vec![0.0; n];
    let mut col = vec![0.0; n];
    let m = (a.heads * a.nq).max(1) as f64;
    for l in 0..a.layers {
        col.fill(0.0);
        for h in 0..a.heads {
            for i in 0..a.nq {
                for (c, &v) in col.iter_mut().zip(a.row(l, h, i)) {
                    *c += v.f();
                }
            }
        }
        for ((o, &c), &g) in out.iter_mut().zip(&col).zip(gxi.row(l)) {
            *o += c / m * g;
        }
    }
    finite_result(out)
}

/// Row `row` of the norm-based attention of layer `layer` (negative: from the end): `norms`
/// `[L, N, N]` as the recorder stores them.
pub fn value_norm_row(
    norms: ArrayView3<f64>,
    layer: i64,
    row: usize,
) -> Result<Array1<f64>, RelevancyError> {
    let (l, nq, nk) = norms.dim();
    if nq != nk {
        return Err(shape_err(
            "value_norm",
            format!("expected [L, N, N], got {:?}", norms.shape()),
        ));
    }
    if row >= nq {
        return Err(shape_err("row", format!("row {row} of {nq} tokens")));
    }
    let k = one_layer("layer", layer, l)?;
    let r = norms.slice(ndarray::s![k, row, ..]);
    for (j, &v) in r.iter().enumerate() {
        if !v.is_finite() {
            return Err(RelevancyError::NonFinite {
                tensor: format!("value_norm (row {row}, key {j})"),
                layer: k,
                head: 0,
                value: v,
            });
        }
    }
    Ok(r.to_owned())
}

fn finite_result(v: Vec<f64>) -> Result<Array1<f64>, RelevancyError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(Array1::from(v))
    } else {
        Err(RelevancyError::NonFinite {
            tensor: "result (overflow of finite inputs)".into(),
            layer: 0,
            head: 0,
            value: f64::NAN,
        })
    }
}
