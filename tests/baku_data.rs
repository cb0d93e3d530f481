//! BAKU's LIBERO data pickles (`generate_libero.py`'s layout) as episodes, one per
//! demonstration: the fixture is written by `tests/fixtures/make_baku_data.py` with NumPy's
//! pickle, and what a reader must find is read from it here by Python, not hard-coded.

#[path = "common/python.rs"]
mod python;

use std::process::Command;

use attnscope::episode::{self, Kind};
use serde_json::Value;

fn file() -> String {
    format!(
        "{}/tests/fixtures/baku_data/libero_90/KITCHEN_SCENE1_open_the_top_drawer_of_the_cabinet.pkl",
        env!("CARGO_MANIFEST_DIR")
    )
}

/// What Python's own pickle finds in demo `i`.
fn expected(i: usize) -> Value {
    let script = format!(
        r#"
import json, pickle, numpy as np
d = pickle.load(open({file:?}, "rb"))
o = d["observations"][{i}]
print(json.dumps({{
    "steps": len(d["actions"][{i}]),
    "proprio": np.concatenate([o["joint_states"], o["gripper_states"]], 1).astype(float).tolist(),
    "action": d["actions"][{i}].astype(float).tolist(),
    "pixel": o["pixels_egocentric"][2].astype(int).tolist(),
    "first_success": int(np.argmax(d["rewards"][{i}] > 0)),
}}))
"#,
        file = file()
    );
    let o = Command::new(python::python())
        .args(["-c", &script])
        .output()
        .expect("python");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn each_demonstration_is_an_episode_with_frames_proprio_and_actions() {
    let eps = episode::open(&file()).unwrap();
    assert_eq!(eps.len(), 2);
    for (i, ep) in eps.iter().enumerate() {
        let want = expected(i);
        assert_eq!(ep.kind, Kind::BakuDemo);
        assert_eq!(ep.address, format!("{}#demo_{i}", file()));
        assert_eq!(ep.steps as u64, want["steps"].as_u64().unwrap());
        assert!(ep.layout.is_none() && ep.tokens.is_none());
        assert_eq!(
            ep.language_instruction().as_deref(),
            Some("open the top drawer of the cabinet")
        );
        assert_eq!(ep.meta_str("suite").as_deref(), Some("libero_90"));
        assert!(ep.meta_str("task_emb").unwrap().contains("[384]"));
        let proprio = ep.read_series("proprio").unwrap();
        let rows: Vec<Vec<f64>> = proprio
            .data
            .rows()
            .into_iter()
            .map(|r| r.to_vec())
            .collect();
        assert_eq!(serde_json::to_value(&rows).unwrap(), want["proprio"]);
        assert_eq!(proprio.info.columns[7], "gripper_0");
        let action = ep.read_series("action").unwrap();
        let rows: Vec<Vec<f64>> = action.data.rows().into_iter().map(|r| r.to_vec()).collect();
        assert_eq!(serde_json::to_value(&rows).unwrap(), want["action"]);
        assert_eq!(
            ep.first_success(),
            want["first_success"].as_u64().map(|x| x as usize)
        );
        // Frames as BAKU stores them: upright (row 0 white, the last black), untouched.
        let f = ep.read_frame("pixels_egocentric", 2).unwrap();
        assert!(f
            .pixels
            .index_axis(ndarray::Axis(0), 0)
            .iter()
            .all(|&p| p == 255));
        assert!(f
            .pixels
            .index_axis(ndarray::Axis(0), 15)
            .iter()
            .all(|&p| p == 0));
        let px: Vec<Vec<Vec<i64>>> = (0..16)
            .map(|y| {
                (0..16)
                    .map(|x| (0..3).map(|c| f.pixels[[y, x, c]] as i64).collect())
                    .collect()
            })
            .collect();
        assert_eq!(serde_json::to_value(&px).unwrap(), want["pixel"]);
        assert_eq!(
            ep.cameras
                .iter()
                .map(|c| c.name.as_str())
                .collect::<Vec<_>>(),
            ["pixels", "pixels_egocentric"]
        );
    }
    let one = episode::open_one(&format!("{}#demo_1", file())).unwrap();
    assert_eq!(one.steps, 7);
    let e = episode::open(&format!("{}#demo_2", file()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("demo_0..demo_1 (2 in this file)"), "{e}");
}

#[test]
fn the_command_line_lists_and_exports_a_demonstration() {
    let bin = env!("CARGO_BIN_EXE_attnscope");
    let o = Command::new(bin)
        .args(["info", &file(), "--json"])
        .output()
        .unwrap();
    assert!(o.status.success());
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v.as_array().unwrap().len(), 2);
    assert_eq!(v[1]["kind"], "baku-demo");
    assert_eq!(v[1]["success"], true);
    let dir = tempfile::tempdir().unwrap();
    let o = Command::new(bin)
        .args([
            "export",
            &format!("{}#demo_0", file()),
            "--step",
            "4",
            "--out",
        ])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in [
        "frame_pixels_step0004.png",
        "proprio_step0004.png",
        "step0004.json",
    ] {
        assert!(dir.path().join(f).exists(), "{f}");
    }
}

/// A pickle that is neither an episode tree nor BAKU's data is refused with the layouts named.
#[test]
fn a_pickle_of_another_layout_names_the_layouts_attnscope_reads() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("other.pkl");
    let o = Command::new(python::python())
        .args([
            "-c",
            &format!(
                "import pickle, numpy as np; pickle.dump({{'obs': [np.zeros(3)]}}, open({:?}, 'wb'))",
                p.display().to_string()
            ),
        ])
        .output()
        .unwrap();
    assert!(o.status.success());
    let e = episode::open(&p.to_string_lossy()).unwrap_err().to_string();
    assert!(
        e.contains("an episode tree") && e.contains("a BAKU data pickle") && e.contains("[obs]"),
        "{e}"
    );
}
