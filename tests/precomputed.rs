//! Issue 13: a precomputed relevancy (`relevancy/<name>`, FORMAT.md) is a method like the
//! others: `relevancy --method NAME`, `summary --method NAME`, export, and the app's m and c.
//! The fixture `baku_f64_padded.h5` holds `relevancy/lrp` [T, N], read here with h5py.

mod common;
#[path = "common/python.rs"]
mod python;

use std::process::Command;

use attnscope::analysis;
use common::harness::{app, keys, settle};
use serde_json::Value;

fn file() -> String {
    format!(
        "{}/tests/fixtures/episodes/baku_f64_padded.h5",
        env!("CARGO_MANIFEST_DIR")
    )
}

fn run(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_attnscope"))
        .args(args)
        .output()
        .unwrap()
}

/// The stored map as h5py reads it, the readout's own entry set to 0.
fn stored() -> Vec<Vec<f64>> {
    let o = Command::new(python::python())
        .args([
            "-c",
            &format!(
                "import h5py, json; f = h5py.File({:?}); m = f['steps/relevancy/lrp'][()].astype(float); \
                 r = int(f['tokens'].attrs['readout']); m[:, r] = 0; print(json.dumps(m.tolist()))",
                file()
            ),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn relevancy_and_summary_take_the_maps_name_as_a_method() {
    let o = run(&["relevancy", &file(), "--method", "lrp", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["method"], "lrp");
    assert_eq!(v["target"], Value::Null);
    let want = stored();
    for (t, s) in v["steps"].as_array().unwrap().iter().enumerate() {
        let row: Vec<f64> = s["row"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert_eq!(row, want[t], "step {t}");
    }
    let o = run(&["summary", &file(), "--method", "lrp", "--format", "json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["method"], "lrp");
    assert!(!v["episodes"][0]["targets"].as_array().unwrap().is_empty());
    // An unknown name lists the valid ones, the file's map among them.
    let o = run(&["relevancy", &file(), "--method", "nope"]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("unknown method \"nope\"") && e.contains("gradsam, lrp"),
        "{e}"
    );
    // A file without that map: summary names what it has.
    let other = format!(
        "{}/tests/fixtures/episodes/baku_small.h5",
        env!("CARGO_MANIFEST_DIR")
    );
    let o = run(&["summary", &other, "--method", "lrp"]);
    assert_eq!(o.status.code(), Some(1));
    // The one message of an unknown method (summary had its own wording before the request
    // layer: `no method "lrp": ...`).
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown method \"lrp\""));
}

#[test]
fn export_draws_the_map_and_lists_its_rows() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_string_lossy().into_owned();
    let o = run(&[
        "export",
        &file(),
        "--step",
        "2",
        "--method",
        "lrp",
        "--out",
        &d,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(dir
        .path()
        .join("heatmap_precomputed_lrp_step0002.png")
        .exists());
    let j: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("step0002.json")).unwrap())
            .unwrap();
    let row = j["rows"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["method"] == "lrp")
        .expect("the precomputed map's row");
    let got: Vec<f64> = row["row"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(got, stored()[2]);
}

#[test]
fn the_app_cycles_to_the_map_and_compares_it() {
    let ep = attnscope::episode::open_one(&file()).unwrap();
    assert_eq!(analysis::methods(&ep).len(), 7);
    let mut a = app(vec![ep.clone()], 200, 60);
    keys(&mut a, "M");
    assert_eq!(
        a.choice().params.method.name(),
        "lrp",
        "M from chefer wraps to the last method"
    );
    settle(&mut a);
    let map = a
        .heatmap("action", a.choice().params)
        .expect("the map's heatmap");
    let want = stored();
    let max = want[3].iter().fold(0.0f64, |m, &x| m.max(x));
    assert!((map.values[[3, 0]] - want[3][0] / max).abs() < 1e-12);
    keys(&mut a, "c");
    settle(&mut a);
    assert_eq!(
        a.areas().heatmaps.len(),
        7,
        "a panel per method, the map's too"
    );
    let t = common::harness::text(&a);
    assert!(t.contains("lrp"), "{t}");
}
