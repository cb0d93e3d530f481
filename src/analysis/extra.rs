//! The methods beyond attention and its gradient: AttCAT and value-norm over the recorder's
//! reductions (`steps/layer_tokens`, computed by the core's [`relevancy::tokens`]), and the
//! replay's attributions (`attribution/<method>/<target>`, read). Their readout rows, [T, N],
//! as every view takes them: the readout's own entry 0, absent tokens 0, the signed ones as
//! |value| (a deletion order by |value|, as the Shapley values').

use ndarray::{s, Array1, Array2, Array3};

use super::{readout, AnalysisError};
use crate::episode::{Episode, EpisodeError, StepAttn};
use crate::relevancy::{self, Method, Params, RelevancyError};

fn read3(ep: &Episode, path: &str) -> Result<Array3<f64>, AnalysisError> {
    let a = ep.read_array(path)?;
    let shape = a.shape().to_vec();
    a.into_dimensionality::<ndarray::Ix3>().map_err(|_| {
        EpisodeError::invalid(
            &ep.path,
            format!("dataset '{path}'"),
            "shape [T, L, N]",
            format!("shape {shape:?}"),
        )
        .into()
    })
}

fn read2(ep: &Episode, path: &str) -> Result<Array2<f64>, AnalysisError> {
    let a = ep.read_array(path)?;
    let shape = a.shape().to_vec();
    a.into_dimensionality::<ndarray::Ix2>().map_err(|_| {
        EpisodeError::invalid(
            &ep.path,
            format!("dataset '{path}'"),
            "shape [T, N]",
            format!("shape {shape:?}"),
        )
        .into()
    })
}

fn not_held(ep: &Episode, m: Method, target: &str, what: &str) -> AnalysisError {
    EpisodeError::missing(
        &ep.path,
        format!(
            "{what} for method {} and target {target:?} (FORMAT.md: record with \
             Recorder(..., reductions=True), or evaluate with attnscope_recorder.faithfulness)",
            m.name()
        ),
    )
    .into()
}

/// A step's row made as the views show it: the readout 0, absent tokens 0.
fn finish(ep: &Episode, t: usize, mut row: Array1<f64>, ro: usize) -> Array1<f64> {
    for (i, x) in row.iter_mut().enumerate() {
        if i == ro || !ep.has_token(t, i) {
            *x = 0.0;
        }
    }
    row
}

/// The rows of a method the file holds whole, or whose rule needs no attention (value-norm):
/// `None` for the others. The dataset's name comes with them, for messages.
pub fn held_rows(
    ep: &Episode,
    target: &str,
    params: &Params,
) -> Result<Option<(Array2<f64>, String)>, AnalysisError> {
    let Some(ro) = readout(ep) else {
        return Ok(None);
    };
    let ro = ro.index;
    let n = ep.tokens.as_ref().map_or(0, |t| t.len());
    Ok(Some(match params.method {
        m if m.is_attribution() => {
            let has = ep
                .attributions
                .iter()
                .any(|(x, ts)| x == m.name() && ts.iter().any(|t| t == target));
            if !has {
                return Err(not_held(ep, m, target, "the replay's attribution"));
            }
            let path = format!("attribution/{}/{target}", m.name());
            let a = read2(ep, &path)?;
            let mut rows = Array2::zeros((ep.steps, n));
            for t in 0..ep.steps.min(a.nrows()) {
                let r = a.row(t).mapv(f64::abs);
                let r = finish(ep, t, r.slice(s![..n.min(r.len())]).to_owned(), ro);
                rows.slice_mut(s![t, ..r.len()]).assign(&r);
            }
            (rows, path)
        }
        Method::ValueNorm => {
            if !ep.layer_tokens.as_ref().is_some_and(|l| l.value_norm) {
                return Err(not_held(
                    ep,
                    Method::ValueNorm,
                    target,
                    "steps/layer_tokens/value_norm",
                ));
            }
            let path = "steps/layer_tokens/value_norm".to_string();
            let a = ep.read_array(&path)?;
            let shape = a.shape().to_vec();
            let a = a.into_dimensionality::<ndarray::Ix4>().map_err(|_| {
                AnalysisError::from(EpisodeError::invalid(
                    &ep.path,
                    format!("dataset '{path}'"),
                    "shape [T, L, N, N]",
                    format!("shape {shape:?}"),
                ))
            })?;
            let mut rows = Array2::from_elem((ep.steps, n), f64::NAN);
            for t in 0..ep.steps.min(a.shape()[0]) {
                match relevancy::tokens::value_norm_row(
                    a.index_axis(ndarray::Axis(0), t),
                    params.layer,
                    ro,
                ) {
                    Ok(r) => {
                        let r = finish(ep, t, r, ro);
                        rows.slice_mut(s![t, ..r.len().min(n)])
                            .assign(&r.slice(s![..r.len().min(n)]));
                    }
                    // A layer out of range is the request's error, not a step's.
                    Err(e @ RelevancyError::Layer { .. }) => {
                        return Err(AnalysisError::Step { step: t, error: e })
                    }
                    Err(_) => {}
                }
            }
            (rows, path)
        }
        _ => return Ok(None),
    }))
}

/// Readout rows [T, N] with the steps the core refused and why.
pub type RowsWhy = (Array2<f64>, Vec<(usize, String)>);

/// AttCAT's readout rows, [T, N] (NaN at a step the core refused, with why): the attention of
/// each step with the recorder's block gradient x input of `target`.
pub fn attcat_rows(ep: &Episode, target: &str) -> Result<RowsWhy, AnalysisError> {
    if !ep
        .layer_tokens
        .as_ref()
        .is_some_and(|l| l.gxi.iter().any(|t| t == target))
    {
        return Err(not_held(
            ep,
            Method::AttCat,
            target,
            "steps/layer_tokens/gxi",
        ));
    }
    let ro = readout(ep)
        .ok_or_else(|| AnalysisError::NoAttention {
            address: ep.address.clone(),
        })?
        .index;
    let n = ep.tokens.as_ref().map_or(0, |t| t.len());
    let gxi = read3(ep, &format!("steps/layer_tokens/gxi/{target}"))?;
    let steps: Vec<usize> = (0..ep.steps).collect();
    let rows = super::map_steps(
        ep,
        &[],
        &steps,
        |block, i| -> Result<Array1<f64>, String> {
            let t = block.start + i;
            let st = block.tensors(i, None);
            let StepAttn::SelfAttn(a) = &st.attn else {
                return Err("AttCAT is for single-stream attention".into());
            };
            if t >= gxi.shape()[0] {
                return Err(format!("steps/layer_tokens/gxi/{target} has no step {t}"));
            }
            let g = gxi.index_axis(ndarray::Axis(0), t);
            // Over the step's own tokens (an absent token's zeros would count in the mean).
            let idx: Vec<usize> = st
                .present
                .clone()
                .unwrap_or_else(|| (0..a.shape()[2]).collect());
            let cut = a
                .select(ndarray::Axis(2), &idx)
                .select(ndarray::Axis(3), &idx);
            let gc = g.select(ndarray::Axis(1), &idx);
            let own =
                relevancy::tokens::attcat_row(cut.view(), gc.view()).map_err(|e| e.to_string())?;
            let mut row = Array1::zeros(n);
            for (j, &k) in idx.iter().enumerate() {
                if k < n {
                    row[k] = own[j].abs();
                }
            }
            Ok(finish(ep, t, row, ro))
        },
        |_, _| true,
    )?
    .unwrap_or_default();
    let mut out = Array2::zeros((ep.steps, n));
    let mut invalid = Vec::new();
    for (t, r) in rows.into_iter().enumerate() {
        match r {
            Ok(row) => out.row_mut(t).assign(&row),
            Err(why) => {
                out.row_mut(t).fill(f64::NAN);
                invalid.push((t, why));
            }
        }
    }
    Ok((out, invalid))
}
