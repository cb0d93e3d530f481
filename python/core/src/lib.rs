//! `attnscope_core`: attnscope's relevancy core as a Python module, for recorders that reduce a
//! step at record time (FORMAT.md `steps/reduced`) and for anyone who wants the inspector's own
//! numbers from NumPy arrays.
//!
//! The core is not re-implemented here: `src/relevancy/` of the inspector is compiled into this
//! module from the same files (the `#[path]` below), so the rows a recorder stores are computed
//! by the code `attnscope relevancy` runs. This file only converts NumPy arrays in and out and
//! releases the GIL while the core works.
//!
//! Arrays in: `[L, H, N, N]` attention (and gradients of the same shape and type), float16,
//! float32 or float64, any strides (copied once when not C-contiguous); widened exactly as the
//! kernels load them. Arrays out: float64 rows (float32 in what `reduce_step` returns for the
//! file). Errors of the core (a NaN, shapes that do not fit) are `ValueError`s with the core's
//! message.

#[allow(dead_code)]
#[path = "../../../src/relevancy/mod.rs"]
pub mod relevancy;

use half::f16;
use numpy::{IntoPyArray, PyReadonlyArray4, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};

use relevancy::reduce::{self, RowKey};
use relevancy::{Exec, Fusion, Heads, Method, Params, RelevancyError, SimdLevel};

fn value_error(e: RelevancyError) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// An attention (or gradient) argument: a 4-d NumPy array of one of the three float types.
enum Tensor<'py> {
    F16(PyReadonlyArray4<'py, f16>),
    F32(PyReadonlyArray4<'py, f32>),
    F64(PyReadonlyArray4<'py, f64>),
}

impl<'py> Tensor<'py> {
    fn of(obj: &Bound<'py, PyAny>, what: &str) -> PyResult<Tensor<'py>> {
        if let Ok(a) = obj.extract::<PyReadonlyArray4<f16>>() {
            return Ok(Tensor::F16(a));
        }
        if let Ok(a) = obj.extract::<PyReadonlyArray4<f32>>() {
            return Ok(Tensor::F32(a));
        }
        if let Ok(a) = obj.extract::<PyReadonlyArray4<f64>>() {
            return Ok(Tensor::F64(a));
        }
        let got = match obj.cast::<numpy::PyUntypedArray>() {
            Ok(a) => format!("a {}-d array of {}", a.ndim(), a.dtype()),
            Err(_) => format!("a {}", obj.get_type().name()?),
        };
        Err(PyTypeError::new_err(format!(
            "{what} must be a 4-d NumPy array [L, H, N, N] of float16, float32 or float64, got {got}"
        )))
    }

    fn dtype(&self) -> &'static str {
        match self {
            Tensor::F16(_) => "float16",
            Tensor::F32(_) => "float32",
            Tensor::F64(_) => "float64",
        }
    }

    fn shape(&self) -> Vec<usize> {
        match self {
            Tensor::F16(a) => a.shape().to_vec(),
            Tensor::F32(a) => a.shape().to_vec(),
            Tensor::F64(a) => a.shape().to_vec(),
        }
    }
}

/// The array of a [`Tensor`] of one type.
trait Pick: numpy::Element + Sized {
    fn pick<'a, 'py>(t: &'a Tensor<'py>) -> Option<&'a PyReadonlyArray4<'py, Self>>;
}

macro_rules! pick {
    ($t:ty, $variant:ident) => {
        impl Pick for $t {
            fn pick<'a, 'py>(t: &'a Tensor<'py>) -> Option<&'a PyReadonlyArray4<'py, Self>> {
                match t {
                    Tensor::$variant(a) => Some(a),
                    _ => None,
                }
            }
        }
    };
}
pick!(f16, F16);
pick!(f32, F32);
pick!(f64, F64);

/// The gradients as views of the attention's type `T`.
fn grad_views<'a, T: Pick>(
    attn: &str,
    grads: &'a [(String, Tensor<'_>)],
) -> PyResult<Vec<(&'a str, ndarray::ArrayView4<'a, T>)>> {
    grads
        .iter()
        .map(|(name, g)| match T::pick(g) {
            Some(g) => Ok((name.as_str(), g.as_array())),
            None => Err(PyTypeError::new_err(format!(
                "the gradient {name:?} is {}, the attention {attn}: give both in one type",
                g.dtype()
            ))),
        })
        .collect()
}

/// Runs `$body` with `$a` the attention as an `ArrayView4<T>` and `$gs` the gradients as
/// `(name, ArrayView4<T>)` of the same `T`.
macro_rules! with_views {
    ($attn:expr, $grads:expr, |$a:ident, $gs:ident| $body:expr) => {{
        let attn = &$attn;
        let grads: &[(String, Tensor)] = $grads;
        match attn {
            Tensor::F16(x) => {
                let $a = x.as_array();
                let $gs = grad_views::<f16>(attn.dtype(), grads)?;
                $body
            }
            Tensor::F32(x) => {
                let $a = x.as_array();
                let $gs = grad_views::<f32>(attn.dtype(), grads)?;
                $body
            }
            Tensor::F64(x) => {
                let $a = x.as_array();
                let $gs = grad_views::<f64>(attn.dtype(), grads)?;
                $body
            }
        }
    }};
}

/// How the core runs: `threads` (0: the machine's cores, at most 8), the CPU's best vector
/// extension.
fn exec(threads: usize) -> Exec {
    let t = if threads == 0 {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
            .min(8)
    } else {
        threads
    };
    Exec {
        threads: t,
        simd: SimdLevel::best(),
    }
}

/// The tokens a step has: `None`, a mask of length N (bool, or uint8 as `steps/token_mask`
/// stores it; non-zero: present), or token indices (any other integer type, increasing).
fn present(obj: Option<&Bound<'_, PyAny>>, n: usize) -> PyResult<Option<Vec<usize>>> {
    let Some(obj) = obj.filter(|o| !o.is_none()) else {
        return Ok(None);
    };
    let np = obj.py().import("numpy")?;
    let arr = np.call_method1("asarray", (obj,))?;
    let kind: String = arr.getattr("dtype")?.getattr("kind")?.extract()?;
    let size: usize = arr.getattr("dtype")?.getattr("itemsize")?.extract()?;
    let ndim: usize = arr.getattr("ndim")?.extract()?;
    if ndim != 1 {
        return Err(PyValueError::new_err(format!(
            "present must be 1-d (a mask of the N tokens, or token indices), got {ndim}-d"
        )));
    }
    if kind == "b" || (kind == "u" && size == 1) {
        let mask: Vec<i64> = arr
            .call_method1("astype", ("int64",))?
            .call_method0("tolist")?
            .extract()?;
        if mask.len() != n {
            return Err(PyValueError::new_err(format!(
                "present is a mask of {} tokens, the step has {n}",
                mask.len()
            )));
        }
        return Ok(Some(
            mask.iter()
                .enumerate()
                .filter(|(_, &m)| m != 0)
                .map(|(i, _)| i)
                .collect(),
        ));
    }
    if kind == "i" || kind == "u" {
        let v: Vec<i64> = arr.call_method0("tolist")?.extract()?;
        return v
            .into_iter()
            .map(|i| {
                usize::try_from(i)
                    .map_err(|_| PyValueError::new_err(format!("present: token {i} < 0")))
            })
            .collect::<PyResult<Vec<usize>>>()
            .map(Some);
    }
    Err(PyTypeError::new_err(format!(
        "present must be a bool or uint8 mask or integer token indices, got dtype kind {kind:?}"
    )))
}

fn keys_arg(keys: Option<Vec<String>>) -> PyResult<Vec<RowKey>> {
    match keys {
        None => Ok(RowKey::all().collect()),
        Some(v) => v
            .iter()
            .map(|k| {
                RowKey::parse(k).ok_or_else(|| {
                    PyValueError::new_err(format!(
                        "unknown row key {k:?} (known: {})",
                        RowKey::all()
                            .map(|k| k.name())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ))
                })
            })
            .collect(),
    }
}

fn last_token(shape: &[usize]) -> usize {
    shape.get(2).copied().unwrap_or(0).saturating_sub(1)
}

/// rows(attn, grad=None, keys=None, readouts=None, present=None, threads=0) -> dict
///
/// The readout rows of the families `keys` (default: all of ROW_KEYS; the gradient ones need
/// `grad`) for the readouts `readouts` (token indices; default: the last token), every index:
/// `{key: float64 [R, K, N]}`, row `[r, k]` the readout row of readout r at start layer k (or
/// layer k for raw and gradcam; K = L), or for gradsam its one row (K = 1), untouched (the readout's own entry as computed), 0 at tokens
/// not in `present`. Each equals `readout_row` of its parameters bit for bit. A family the core
/// refuses (a NaN in the gradient) raises ValueError.
#[pyfunction]
#[pyo3(signature = (attn, grad=None, keys=None, readouts=None, present=None, threads=0))]
fn rows<'py>(
    py: Python<'py>,
    attn: &Bound<'py, PyAny>,
    grad: Option<&Bound<'py, PyAny>>,
    keys: Option<Vec<String>>,
    readouts: Option<Vec<usize>>,
    present: Option<&Bound<'py, PyAny>>,
    threads: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let a = Tensor::of(attn, "attn")?;
    let shape = a.shape();
    let grads: Vec<(String, Tensor)> = match grad.filter(|g| !g.is_none()) {
        Some(g) => vec![("grad".to_string(), Tensor::of(g, "grad")?)],
        None => Vec::new(),
    };
    let keys = keys_arg(keys)?;
    let readouts = readouts.unwrap_or_else(|| vec![last_token(&shape)]);
    let present = self::present(present, shape[2])?;
    let ex = exec(threads);
    let out = with_views!(a, &grads, |av, gs| {
        let g = gs.first().map(|(_, g)| g.view());
        py.detach(|| reduce::rows(av, g, &keys, &readouts, present.as_deref(), ex))
    })
    .map_err(value_error)?;
    let d = PyDict::new(py);
    for (k, r) in keys.iter().zip(out) {
        let r = r.map_err(value_error)?;
        d.set_item(k.name(), r.rows.into_pyarray(py))?;
    }
    Ok(d)
}

/// readout_row(attn, grad=None, method="chefer", heads="mean", fusion="mean", start_layer=0,
///             layer=-1, row=None, present=None, threads=0) -> float64 [N]
///
/// One readout row, as `attnscope relevancy` computes it: the core's row `row` (default the
/// last token) of the map of `method` (chefer, raw, rollout, grad-rollout, gradcam, gradsam)
/// with those parameters, untouched; a masked step (`present`) cut to its tokens first and the
/// row put back among all N (0 at the absent ones).
#[pyfunction]
#[pyo3(signature = (attn, grad=None, method="chefer", heads="mean", fusion="mean", start_layer=0, layer=-1, row=None, present=None, threads=0))]
#[allow(clippy::too_many_arguments)]
fn readout_row<'py>(
    py: Python<'py>,
    attn: &Bound<'py, PyAny>,
    grad: Option<&Bound<'py, PyAny>>,
    method: &str,
    heads: &str,
    fusion: &str,
    start_layer: i64,
    layer: i64,
    row: Option<usize>,
    present: Option<&Bound<'py, PyAny>>,
    threads: usize,
) -> PyResult<Bound<'py, numpy::PyArray1<f64>>> {
    let bad = |what: &str, v: &str, known: Vec<&str>| {
        PyValueError::new_err(format!(
            "unknown {what} {v:?} (known: {})",
            known.join(", ")
        ))
    };
    let p = Params {
        method: Method::parse(method).ok_or_else(|| {
            bad(
                "method",
                method,
                Method::ALL.iter().map(|m| m.name()).collect(),
            )
        })?,
        heads: Heads::parse(heads).ok_or_else(|| {
            bad(
                "heads",
                heads,
                Heads::ALL.iter().map(|m| m.name()).collect(),
            )
        })?,
        fusion: Fusion::parse(fusion).ok_or_else(|| {
            bad(
                "fusion",
                fusion,
                Fusion::ALL.iter().map(|m| m.name()).collect(),
            )
        })?,
        start_layer,
        layer,
    };
    let a = Tensor::of(attn, "attn")?;
    let shape = a.shape();
    let n = shape[2];
    let grads: Vec<(String, Tensor)> = match grad.filter(|g| !g.is_none()) {
        Some(g) => vec![("grad".to_string(), Tensor::of(g, "grad")?)],
        None => Vec::new(),
    };
    let row = row.unwrap_or_else(|| last_token(&shape));
    let present = self::present(present, n)?;
    let ex = exec(threads);
    let out: Result<Vec<f64>, RelevancyError> = with_views!(a, &grads, |av, gs| {
        let g = gs.first().map(|(_, g)| g.view());
        py.detach(|| -> Result<Vec<f64>, RelevancyError> {
            match &present {
                None => Ok(relevancy::self_attn_row_with(av, g, &p, row, ex)?.to_vec()),
                Some(idx) => {
                    let r = idx.binary_search(&row).map_err(|_| RelevancyError::Shape {
                        what: "token_mask".into(),
                        detail: format!("the readout token {row} is absent at this step"),
                    })?;
                    if idx.windows(2).any(|w| w[0] >= w[1]) || idx.iter().any(|&i| i >= n) {
                        return Err(RelevancyError::Shape {
                            what: "present".into(),
                            detail: "token indices must increase, each below N".into(),
                        });
                    }
                    let ca = reduce::cut_step(av, idx);
                    let cg = g.map(|g| reduce::cut_step(g, idx));
                    let own = relevancy::self_attn_row_with(
                        ca.view(),
                        cg.as_ref().map(|g| g.view()),
                        &p,
                        r,
                        ex,
                    )?;
                    let mut full = vec![0.0; n];
                    for (&i, &v) in idx.iter().zip(own.iter()) {
                        full[i] = v;
                    }
                    Ok(full)
                }
            }
        })
    });
    Ok(out.map_err(value_error)?.into_pyarray(py))
}

/// received(attn, present=None) -> float64 [L, N]
///
/// The attention each key token receives at each layer: the mean over heads and over the
/// step's query tokens of its column (0 at tokens not in `present`). What the sink report ranks.
#[pyfunction]
#[pyo3(signature = (attn, present=None))]
fn received<'py>(
    py: Python<'py>,
    attn: &Bound<'py, PyAny>,
    present: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, numpy::PyArray2<f64>>> {
    let a = Tensor::of(attn, "attn")?;
    let present = self::present(present, a.shape()[2])?;
    let out = with_views!(a, &[], |av, _gs| {
        py.detach(|| reduce::received(av, present.as_deref()))
    })
    .map_err(value_error)?;
    Ok(out.into_pyarray(py))
}

/// reduce_step(attn, grads, readout, extra_readouts=(), present=None, extra_keys=EXTRA_KEYS,
///             threads=0) -> dict
///
/// One step reduced for the file: `{path: array}`, every dataset of `reduced_layout` (paths
/// under `steps/reduced/`, in its order) with this step's values: float32 rows and received
/// attention, the readout's attention rows in the attention's own type. `grads` maps each
/// target's name to its gradient (`{}`: none; the order is the file's target order). Never
/// refuses a step for its values: families the core refuses (a NaN in a gradient) are NaN rows.
#[pyfunction]
#[pyo3(signature = (attn, grads, readout, extra_readouts=Vec::new(), present=None, extra_keys=None, threads=0))]
#[allow(clippy::too_many_arguments)]
fn reduce_step<'py>(
    py: Python<'py>,
    attn: &Bound<'py, PyAny>,
    grads: &Bound<'py, PyAny>,
    readout: usize,
    extra_readouts: Vec<usize>,
    present: Option<&Bound<'py, PyAny>>,
    extra_keys: Option<Vec<String>>,
    threads: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let a = Tensor::of(attn, "attn")?;
    let n = a.shape()[2];
    let mut gl: Vec<(String, Tensor)> = Vec::new();
    if !grads.is_none() {
        let items = grads.call_method0("items")?;
        for item in items.try_iter()? {
            let (name, g): (String, Bound<PyAny>) = item?.extract()?;
            let t = Tensor::of(&g, &format!("grads[{name:?}]"))?;
            gl.push((name, t));
        }
    }
    let extra_keys = match extra_keys {
        None => reduce::EXTRA_KEYS.to_vec(),
        some => keys_arg(some)?,
    };
    let present = self::present(present, n)?;
    let ex = exec(threads);
    let d = PyDict::new(py);
    macro_rules! emit {
        ($out:expr) => {{
            for (path, v) in $out {
                match v {
                    reduce::StepValues::F32(x) => d.set_item(path, x.into_pyarray(py))?,
                    reduce::StepValues::Own(x) => d.set_item(path, x.into_pyarray(py))?,
                }
            }
        }};
    }
    with_views!(a, &gl, |av, gs| {
        let out = py
            .detach(|| {
                reduce::step(
                    av,
                    &gs,
                    readout,
                    &extra_readouts,
                    &extra_keys,
                    present.as_deref(),
                    ex,
                )
            })
            .map_err(value_error)?;
        emit!(out)
    });
    Ok(d)
}

/// reduced_layout(layers, heads, tokens, readout, extra_readouts=(), targets=(),
///                dtype="float16", extra_keys=EXTRA_KEYS) -> list of dict
///
/// The datasets of `steps/reduced/` (FORMAT.md), in order: each `{"path", "shape" (one step's),
/// "dtype", "attrs"}`, attrs `index` (int array: the start layers or layers of a family's rows)
/// and `by` ("start_layer" or "layer") where they apply. Create each as `[T] + shape`.
#[pyfunction]
#[pyo3(signature = (layers, heads, tokens, readout, extra_readouts=Vec::new(), targets=Vec::new(), dtype="float16", extra_keys=None))]
#[allow(clippy::too_many_arguments)]
fn reduced_layout<'py>(
    py: Python<'py>,
    layers: usize,
    heads: usize,
    tokens: usize,
    readout: usize,
    extra_readouts: Vec<usize>,
    targets: Vec<String>,
    dtype: &str,
    extra_keys: Option<Vec<String>>,
) -> PyResult<Bound<'py, PyList>> {
    if !["float16", "float32", "float64"].contains(&dtype) {
        return Err(PyValueError::new_err(format!(
            "dtype must be float16, float32 or float64, got {dtype:?}"
        )));
    }
    let extra_keys = match extra_keys {
        None => reduce::EXTRA_KEYS.to_vec(),
        some => keys_arg(some)?,
    };
    let t: Vec<&str> = targets.iter().map(String::as_str).collect();
    let specs = reduce::layout(
        layers,
        heads,
        tokens,
        readout,
        &extra_readouts,
        &t,
        &extra_keys,
        dtype,
    );
    let out = PyList::empty(py);
    for s in specs {
        let d = PyDict::new(py);
        d.set_item("path", s.path)?;
        d.set_item("shape", PyTuple::new(py, s.shape)?)?;
        d.set_item("dtype", s.dtype)?;
        let attrs = PyDict::new(py);
        if let Some(index) = s.index {
            let v: Vec<i64> = index.into_iter().map(|i| i as i64).collect();
            attrs.set_item("index", v.into_pyarray(py))?;
        }
        if let Some(by) = s.by {
            attrs.set_item("by", by)?;
        }
        d.set_item("attrs", attrs)?;
        out.append(d)?;
    }
    Ok(out)
}

/// reduced_group_attrs(layers, heads, tokens, readout, extra_readouts=(), targets=(),
///                     dtype="float16", extra_keys=EXTRA_KEYS) -> dict
///
/// The attributes of the `steps/reduced` group (FORMAT.md): format_version, readout, readouts,
/// layers, heads, tokens, targets, extra_keys, dtype, core.
#[pyfunction]
#[pyo3(signature = (layers, heads, tokens, readout, extra_readouts=Vec::new(), targets=Vec::new(), dtype="float16", extra_keys=None))]
#[allow(clippy::too_many_arguments)]
fn reduced_group_attrs<'py>(
    py: Python<'py>,
    layers: usize,
    heads: usize,
    tokens: usize,
    readout: usize,
    extra_readouts: Vec<usize>,
    targets: Vec<String>,
    dtype: &str,
    extra_keys: Option<Vec<String>>,
) -> PyResult<Bound<'py, PyDict>> {
    let extra_keys = match extra_keys {
        None => reduce::EXTRA_KEYS.to_vec(),
        some => keys_arg(some)?,
    };
    let mut readouts = vec![readout as i64];
    readouts.extend(
        extra_readouts
            .iter()
            .filter(|&&r| r != readout)
            .map(|&r| r as i64),
    );
    let d = PyDict::new(py);
    d.set_item("format_version", reduce::FORMAT_VERSION)?;
    d.set_item("readout", readout as i64)?;
    d.set_item("readouts", readouts.into_pyarray(py))?;
    d.set_item("layers", layers as i64)?;
    d.set_item("heads", heads as i64)?;
    d.set_item("tokens", tokens as i64)?;
    d.set_item("targets", targets)?;
    d.set_item(
        "extra_keys",
        extra_keys.iter().map(|k| k.name()).collect::<Vec<_>>(),
    )?;
    d.set_item("dtype", dtype)?;
    d.set_item("core", env!("CARGO_PKG_VERSION"))?;
    Ok(d)
}

#[pymodule]
fn attnscope_core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("FORMAT_VERSION", reduce::FORMAT_VERSION)?;
    m.add(
        "ROW_KEYS",
        RowKey::all().map(|k| k.name()).collect::<Vec<_>>(),
    )?;
    m.add(
        "GRADIENT_KEYS",
        RowKey::GRADIENT
            .iter()
            .map(|k| k.name())
            .collect::<Vec<_>>(),
    )?;
    m.add(
        "ATTENTION_KEYS",
        RowKey::ATTENTION
            .iter()
            .map(|k| k.name())
            .collect::<Vec<_>>(),
    )?;
    m.add(
        "EXTRA_KEYS",
        reduce::EXTRA_KEYS
            .iter()
            .map(|k| k.name())
            .collect::<Vec<_>>(),
    )?;
    m.add_function(wrap_pyfunction!(rows, m)?)?;
    m.add_function(wrap_pyfunction!(readout_row, m)?)?;
    m.add_function(wrap_pyfunction!(received, m)?)?;
    m.add_function(wrap_pyfunction!(reduce_step, m)?)?;
    m.add_function(wrap_pyfunction!(reduced_layout, m)?)?;
    m.add_function(wrap_pyfunction!(reduced_group_attrs, m)?)?;
    Ok(())
}
