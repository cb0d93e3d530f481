//! The relevancy core against an independent NumPy reference (tests/reference/relevancy_ref.py)
//! on the fixture cases of tests/fixtures/relevancy/inputs.h5 (written by
//! tests/fixtures/make_relevancy_fixtures.py with h5py).
//!
//! The reference runs at test time: `$ATTNSCOPE_PYTHON`, else `<crate>/.venv/bin/python`, else
//! `python3`. Without NumPy and h5py the test fails, saying so; it never skips.

#[path = "common/python.rs"]
mod python;
use python::python;
use std::path::{Path, PathBuf};
use std::process::Command;

use attnscope::relevancy::{self, bimodal, EncDec, Fusion, Heads, Method, Params, RelevancyError};
use ndarray::{Array2, Array3, Array4, ArrayView2};
use serde_json::Value;

const RTOL: f64 = 1e-9;
const ATOL: f64 = 1e-12;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Runs the reference on the fixtures and returns its JSON.
fn reference() -> Value {
    let py = python();
    let probe = Command::new(&py)
        .args(["-c", "import numpy, h5py"])
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e} (set ATTNSCOPE_PYTHON)", py.display()));
    assert!(
        probe.status.success(),
        "the NumPy reference needs numpy and h5py in {} (run `source scripts/bootstrap`, or set \
         ATTNSCOPE_PYTHON): {}",
        py.display(),
        String::from_utf8_lossy(&probe.stderr)
    );
    let out = tempfile::tempdir().unwrap();
    let json = out.path().join("ref.json");
    let run = Command::new(&py)
        .arg(root().join("tests/reference/relevancy_ref.py"))
        .arg(fixture())
        .arg(&json)
        .output()
        .expect("run the reference");
    assert!(
        run.status.success(),
        "reference failed: {}",
        String::from_utf8_lossy(&run.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap()
}

fn fixture() -> PathBuf {
    root().join("tests/fixtures/relevancy/inputs.h5")
}

fn read4(f: &hdf5::Group, name: &str) -> Array4<f64> {
    let ds = f.dataset(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    let s = ds.shape();
    assert_eq!(s.len(), 4, "{name}: shape {s:?}");
    Array4::from_shape_vec((s[0], s[1], s[2], s[3]), ds.read_raw::<f64>().unwrap()).unwrap()
}

fn read3(f: &hdf5::Group, name: &str) -> Array3<f64> {
    let ds = f.dataset(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    let s = ds.shape();
    assert_eq!(s.len(), 3, "{name}: shape {s:?}");
    Array3::from_shape_vec((s[0], s[1], s[2]), ds.read_raw::<f64>().unwrap()).unwrap()
}

/// A named attention module of a bi-modal fixture block: (name, attention, gradient).
type Module = (String, Array3<f64>, Array3<f64>);

fn matrix(v: &Value) -> Array2<f64> {
    let rows: Vec<Vec<f64>> = v
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        })
        .collect();
    let (r, c) = (rows.len(), rows.first().map_or(0, |x| x.len()));
    Array2::from_shape_vec((r, c), rows.concat()).unwrap()
}

fn close(what: &str, got: ArrayView2<f64>, want: ArrayView2<f64>) {
    assert_eq!(got.dim(), want.dim(), "{what}: shape");
    for ((idx, &g), &w) in got.indexed_iter().zip(want.iter()) {
        let tol = RTOL * g.abs().max(w.abs()) + ATOL;
        assert!(
            (g - w).abs() <= tol,
            "{what}: at {idx:?} rust {g:e} vs numpy {w:e} (diff {:e})",
            (g - w).abs()
        );
    }
}

fn params(e: &Value) -> Params {
    Params {
        method: Method::parse(e["method"].as_str().unwrap()).unwrap(),
        heads: Heads::parse(e["heads"].as_str().unwrap()).unwrap(),
        fusion: Fusion::parse(e["fusion"].as_str().unwrap()).unwrap(),
        start_layer: e["start_layer"].as_i64().unwrap(),
        layer: e["layer"].as_i64().unwrap(),
    }
}

fn label(e: &Value) -> String {
    format!(
        "{} {} {} heads={} fusion={} start={} layer={}",
        e["kind"], e["case"], e["method"], e["heads"], e["fusion"], e["start_layer"], e["layer"]
    )
}

#[test]
fn every_method_matches_the_numpy_reference() {
    let refs = reference();
    let results = refs["results"].as_array().unwrap();
    let file = hdf5::File::open(fixture()).unwrap();
    let mut checked = [0usize; 3];
    let mut rows_checked = 0usize;
    for e in results {
        let case = e["case"].as_str().unwrap();
        match e["kind"].as_str().unwrap() {
            "self" => {
                let g = file.group(&format!("self/{case}")).unwrap();
                let (a, gr) = (read4(&g, "attn"), read4(&g, "grad"));
                let p = params(e);
                let want = matrix(&e["matrix"]);
                let what = label(e);
                let got = relevancy::self_attn_full(a.view(), Some(gr.view()), &p)
                    .unwrap_or_else(|err| panic!("{what}: {err}"));
                close(&what, got.view(), want.view());
                // Methods without a gradient ignore it: the same without one.
                if !p.method.needs_grad() {
                    let got = relevancy::self_attn_full(a.view(), None, &p).unwrap();
                    close(&format!("{what} (no grad)"), got.view(), want.view());
                }
                for i in 0..want.nrows() {
                    let row = relevancy::self_attn_row(a.view(), Some(gr.view()), &p, i).unwrap();
                    let row2 = row.view().insert_axis(ndarray::Axis(0));
                    close(
                        &format!("{what} row {i}"),
                        row2.view(),
                        want.row(i).insert_axis(ndarray::Axis(0)),
                    );
                    rows_checked += 1;
                }
                checked[0] += 1;
            }
            "encdec" => {
                let g = file.group(&format!("encdec/{case}")).unwrap();
                let t = |k: &str| read4(&g, &format!("attn/{k}"));
                let d = |k: &str| read4(&g, &format!("grad/{k}"));
                let (ae, ad, ac) = (t("encoder"), t("decoder"), t("cross"));
                let (ge, gd, gc) = (d("encoder"), d("decoder"), d("cross"));
                let attn = EncDec {
                    encoder: ae.view(),
                    decoder: ad.view(),
                    cross: ac.view(),
                };
                let grad = EncDec {
                    encoder: ge.view(),
                    decoder: gd.view(),
                    cross: gc.view(),
                };
                let p = params(e);
                let want = matrix(&e["matrix"]);
                let what = label(e);
                let got = relevancy::encdec_full(&attn, Some(&grad), &p)
                    .unwrap_or_else(|err| panic!("{what}: {err}"));
                close(&what, got.view(), want.view());
                for q in 0..want.nrows() {
                    let row = relevancy::encdec_row(&attn, Some(&grad), &p, q).unwrap();
                    close(
                        &format!("{what} row {q}"),
                        row.view().insert_axis(ndarray::Axis(0)),
                        want.row(q).insert_axis(ndarray::Axis(0)),
                    );
                    rows_checked += 1;
                }
                checked[1] += 1;
            }
            "bimodal" => {
                let g = file.group(&format!("bimodal/{case}")).unwrap();
                let n_t = g.attr("n_t").unwrap().read_scalar::<i64>().unwrap() as usize;
                let n_i = g.attr("n_i").unwrap().read_scalar::<i64>().unwrap() as usize;
                let nb = g.attr("blocks").unwrap().read_scalar::<i64>().unwrap() as usize;
                // Owned tensors first, views after.
                let mut owned: Vec<(String, Vec<Module>)> = vec![];
                for b in 0..nb {
                    let bg = g.group(&format!("block{b}")).unwrap();
                    let kind: hdf5::types::VarLenUnicode =
                        bg.attr("kind").unwrap().read_scalar().unwrap();
                    let kind = kind.as_str().to_string();
                    let mods = if kind == "co" {
                        ["ti", "it"]
                            .iter()
                            .filter(|k| bg.link_exists(k))
                            .map(|k| {
                                (
                                    k.to_string(),
                                    read3(&bg, &format!("{k}/attn")),
                                    read3(&bg, &format!("{k}/grad")),
                                )
                            })
                            .collect()
                    } else {
                        vec![(kind.clone(), read3(&bg, "attn"), read3(&bg, "grad"))]
                    };
                    owned.push((kind, mods));
                }
                let blocks: Vec<bimodal::Block> = owned
                    .iter()
                    .map(|(kind, mods)| {
                        let att = |name: &str| {
                            mods.iter()
                                .find(|m| m.0 == name)
                                .map(|m| bimodal::Attention {
                                    attn: m.1.view(),
                                    grad: m.2.view(),
                                })
                        };
                        match kind.as_str() {
                            "self_t" => bimodal::Block::SelfT(att("self_t").unwrap()),
                            "self_i" => bimodal::Block::SelfI(att("self_i").unwrap()),
                            _ => bimodal::Block::Co {
                                ti: att("ti"),
                                it: att("it"),
                            },
                        }
                    })
                    .collect();
                let heads = Heads::parse(e["heads"].as_str().unwrap()).unwrap();
                let got = bimodal::relevancy(n_t, n_i, &blocks, heads).unwrap();
                let what = format!("bimodal {case} heads={heads:?}");
                close(
                    &format!("{what} tt"),
                    got.tt.view(),
                    matrix(&e["tt"]).view(),
                );
                close(
                    &format!("{what} ti"),
                    got.ti.view(),
                    matrix(&e["ti"]).view(),
                );
                close(
                    &format!("{what} it"),
                    got.it.view(),
                    matrix(&e["it"]).view(),
                );
                close(
                    &format!("{what} ii"),
                    got.ii.view(),
                    matrix(&e["ii"]).view(),
                );
                checked[2] += 1;
            }
            k => panic!("unknown kind {k}"),
        }
    }
    // 4 single-stream and 3 encoder-decoder cases x 6 methods x 3 heads x 3 fusions x
    // 3 start layers x 2 layers; 1 bi-modal case x 3 heads.
    assert_eq!(checked, [4 * 324, 3 * 324, 3], "combinations compared");
    assert!(rows_checked > 5000, "rows compared: {rows_checked}");
}

#[test]
fn the_fixtures_are_small_and_present() {
    let size = std::fs::metadata(fixture()).unwrap().len();
    assert!(size < 200_000, "fixtures are {size} bytes");
    assert!(Path::new(&root().join("tests/fixtures/make_relevancy_fixtures.py")).exists());
}

/// A non-finite input is refused with its tensor, layer and head, even in a file of otherwise
/// valid fixtures.
#[test]
fn fixture_with_a_nan_is_refused() {
    let file = hdf5::File::open(fixture()).unwrap();
    let g = file.group("self/dense").unwrap();
    let (a, mut gr) = (read4(&g, "attn"), read4(&g, "grad"));
    gr[[2, 1, 0, 3]] = f64::NAN;
    let err =
        relevancy::self_attn_row(a.view(), Some(gr.view()), &Params::default(), 4).unwrap_err();
    match err {
        RelevancyError::NonFinite {
            tensor,
            layer,
            head,
            value,
        } => {
            assert_eq!((tensor.as_str(), layer, head), ("grad", 2, 1));
            assert!(value.is_nan());
        }
        e => panic!("{e:?}"),
    }
}
