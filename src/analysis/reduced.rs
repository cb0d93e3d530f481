//! Readout rows from a reduced recording (FORMAT.md `steps/reduced`): the rows the recorder
//! computed with attnscope's own core and stored, one family of the core's rules at a time.
//! Where the file holds the family, index and readout a view asks for, every view takes its rows
//! from here (the same numbers as from the full tensors, to float32 rounding); where it does
//! not, the rows are computed from the full tensors of the steps that keep them, and the others
//! say why they have none.

use ndarray::Array2;

use super::{AnalysisError, Readout};
use crate::episode::{Episode, Floats, ReducedRows};
use crate::relevancy::reduce::RowKey;
use crate::relevancy::Params;

/// Why a step of a reduced recording has no row.
pub const REFUSED: &str =
    "the recorder's reduction refused this step (a NaN or Inf in its attention or gradient)";

/// The family and row index of the file that hold the rows of `params`, `target` and `readout`:
/// `None` where the file has no reduced rows, or not these; an error where the readout's
/// datasets, read now for the first time, are not as FORMAT.md says.
pub fn reduced_family<'e>(
    ep: &'e Episode,
    target: &str,
    params: &Params,
    readout: &Readout,
) -> Option<Result<(&'e ReducedRows, usize), AnalysisError>> {
    let r = ep.reduced.as_ref()?;
    if ep.decoder_tokens.is_some() {
        return None;
    }
    let (key, index) = RowKey::of(params, r.layers)?.ok()?;
    let t = key.needs_grad().then_some(target);
    let rows = match r.rows_of(readout.index, t, key.name()) {
        Ok(rows) => rows?,
        Err(e) => return Some(Err(e.into())),
    };
    let k = rows.index.iter().position(|&i| i == index)?;
    Some(Ok((rows, k)))
}

/// Rows `[T, N]` and the steps without one, with the reason.
pub type Rows = (Array2<f64>, Vec<(usize, String)>);

/// The readout rows `[T, N]` of `params` from the file's reduced rows, each as the full path
/// gives it (the readout's own entry 0, tokens absent at a step 0), and the steps the recorder
/// refused; `None` where the file does not hold them ([`reduced_family`]).
pub fn reduced_rows(
    ep: &Episode,
    target: &str,
    params: &Params,
    readout: &Readout,
) -> Option<Result<Rows, AnalysisError>> {
    Some(
        reduced_family(ep, target, params, readout)?
            .and_then(|(f, k)| read_rows(ep, f, k, readout)),
    )
}

fn read_rows(
    ep: &Episode,
    family: &ReducedRows,
    k: usize,
    readout: &Readout,
) -> Result<Rows, AnalysisError> {
    let path = family
        .path
        .strip_prefix("steps/reduced/")
        .unwrap_or(&family.path);
    let (data, shape) = ep.read_reduced(path)?;
    let (t, kk, n) = (shape[0], shape[1], shape[2]);
    let mut rows = Array2::<f64>::zeros((ep.steps, n));
    let mut invalid = Vec::new();
    let widen = |i: usize| -> f64 {
        match &data {
            Floats::F16(v) => f64::from(v[i]),
            Floats::F32(v) => f64::from(v[i]),
            Floats::F64(v) => v[i],
        }
    };
    for s in 0..t.min(ep.steps) {
        let base = (s * kk + k) * n;
        let mut bad = false;
        for j in 0..n {
            let x = widen(base + j);
            bad |= !x.is_finite();
            rows[[s, j]] = x;
        }
        if bad {
            rows.row_mut(s).fill(f64::NAN);
            invalid.push((s, REFUSED.to_string()));
            continue;
        }
        if readout.in_row && readout.index < n {
            rows[[s, readout.index]] = 0.0;
        }
        if let Some(nt) = ep.n_tokens.as_ref().and_then(|v| v.get(s)) {
            rows.row_mut(s)
                .slice_mut(ndarray::s![(*nt).min(n)..])
                .fill(0.0);
        }
    }
    Ok((rows, invalid))
}

/// One step's readout row from the reduced rows, as [`reduced_rows`] gives it.
pub fn reduced_row(
    ep: &Episode,
    step: usize,
    target: &str,
    params: &Params,
    readout: &Readout,
) -> Option<Result<ndarray::Array1<f64>, AnalysisError>> {
    let (family, k) = match reduced_family(ep, target, params, readout)? {
        Ok(x) => x,
        Err(e) => return Some(Err(e)),
    };
    let path = family
        .path
        .strip_prefix("steps/reduced/")
        .unwrap_or(&family.path)
        .to_string();
    Some((|| {
        let a = ep.read_reduced_step(&path, step)?;
        let n = a.shape().get(1).copied().unwrap_or(0);
        let mut row = ndarray::Array1::from_iter((0..n).map(|j| a[[k, j]]));
        if row.iter().any(|x| !x.is_finite()) {
            return Err(AnalysisError::Refused {
                step,
                reason: REFUSED.to_string(),
            });
        }
        if readout.in_row && readout.index < n {
            row[readout.index] = 0.0;
        }
        if let Some(nt) = ep.n_tokens.as_ref().and_then(|v| v.get(step)) {
            row.slice_mut(ndarray::s![(*nt).min(n)..]).fill(0.0);
        }
        Ok(row)
    })())
}

/// What the file's reduced rows hold for `readout`, in words, for a message about a map they
/// do not hold: `chefer_mean (start layers 0..17), raw (layers 0..17), ...`.
pub fn held(ep: &Episode, readout: usize) -> String {
    let Some(r) = &ep.reduced else {
        return "none".into();
    };
    let families = match r.families(readout) {
        Ok(f) => f,
        Err(e) => return format!("none readable ({e})"),
    };
    let mut out: Vec<String> = Vec::new();
    for f in families {
        let what = if f.by_layer { "layer" } else { "start layer" };
        let idx = match (f.index.first(), f.index.last()) {
            (Some(a), Some(b)) if f.index.len() > 1 => format!("{what}s {a}..{b}"),
            (Some(a), _) => format!("{what} {a}"),
            _ => "none".into(),
        };
        let name = match &f.target {
            Some(t) => format!("{t}/{}", f.key),
            None => f.key.clone(),
        };
        let s = format!("{name} ({idx})");
        if !out.contains(&s) {
            out.push(s);
        }
    }
    if out.is_empty() {
        format!("none for this readout; {}", readouts_held(ep, &r.readouts))
    } else {
        out.join(", ")
    }
}

/// The readouts a reduced file holds rows for, in words: `rows for one readout only, readout
/// (867)`, `rows for 3 readouts: readout (43), action[0] (39), action[1] (40)`, or, for many,
/// `rows for 50 readouts: action[0] (817) and action[1] (818) to action[49] (866)`.
fn readouts_held(ep: &Episode, readouts: &[usize]) -> String {
    let labels = super::token_labels(ep);
    let name = |i: usize| format!("{} ({i})", labels.get(i).cloned().unwrap_or_default());
    match readouts {
        [] => "rows for no readout".into(),
        [one] => format!("rows for one readout only, {}", name(*one)),
        few if few.len() <= 4 => format!(
            "rows for {} readouts: {}",
            few.len(),
            few.iter().map(|&i| name(i)).collect::<Vec<_>>().join(", ")
        ),
        [first, rest @ ..] => {
            let mut extra = rest.to_vec();
            extra.sort_unstable();
            format!(
                "rows for {} readouts: {} and {} to {}",
                readouts.len(),
                name(*first),
                name(extra[0]),
                name(extra[extra.len() - 1])
            )
        }
    }
}
