//! The command line, through the real binary: `info` and `relevancy` on h5py fixtures, exit
//! codes and messages, and `relevancy --json` against the NumPy reference reading the same
//! file with h5py (tests/reference/episode_ref.py).

#[path = "common/python.rs"]
mod python;
use python::python;
use std::path::PathBuf;
use std::process::{Command, Output};

use serde_json::Value;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_attnscope"))
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[path = "common/fixtures.rs"]
mod fixtures;
use fixtures::episode as fixture;

fn bad(name: &str) -> String {
    root()
        .join("tests/fixtures/bad")
        .join(name)
        .to_string_lossy()
        .into_owned()
}

fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("run attnscope")
}

fn stdout_json(o: &Output) -> Value {
    assert!(
        o.status.success(),
        "exit {:?}: {}",
        o.status.code(),
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).expect("JSON on stdout")
}

#[test]
fn info_json_has_every_field() {
    let o = run(&["info", &fixture("baku_small.h5"), "--json"]);
    let v = stdout_json(&o);
    let e = &v[0];
    for key in [
        "path",
        "kind",
        "steps",
        "tokens",
        "layers",
        "heads",
        "targets",
        "cameras",
        "series",
        "success",
        "task_name",
        "language_instruction",
        "file_size",
    ] {
        assert!(e.get(key).is_some(), "missing {key}");
    }
    assert_eq!(e["kind"], "episode");
    assert_eq!(e["steps"], 12);
    assert_eq!(e["layers"], 2);
    assert_eq!(e["heads"], 2);
    assert_eq!(e["tokens"][4], "action");
    assert_eq!(e["targets"][1], "action_features");
    assert_eq!(e["cameras"][0]["name"], "agentview");
    assert_eq!(e["cameras"][0]["width"], 20);
    assert_eq!(e["success"], true);
    assert_eq!(e["language_instruction"], "turn on the stove");
    let size = std::fs::metadata(fixture("baku_small.h5")).unwrap().len();
    assert_eq!(e["file_size"].as_u64(), Some(size));
}

#[test]
fn info_on_a_directory_lists_every_episode_and_totals() {
    let dir = root().join("tests/fixtures/episodes");
    let o = run(&["info", &dir.to_string_lossy()]);
    assert!(o.status.success());
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(s.contains("#demo_10"), "{s}");
    assert!(s.contains("libero-demo"));
    assert!(s.contains("total: 9 episodes in 7 files"), "{s}");
    let v = stdout_json(&run(&["info", &dir.to_string_lossy(), "--json"]));
    assert_eq!(v.as_array().unwrap().len(), 9);
    let demo = v
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["path"].as_str().unwrap().ends_with("#demo_0"))
        .unwrap();
    assert_eq!(demo["kind"], "libero-demo");
    assert_eq!(demo["layers"], Value::Null);
    assert_eq!(demo["success"], true);
    assert_eq!(
        demo["task_name"],
        "KITCHEN_SCENE1_put_the_black_bowl_on_the_plate"
    );
}

#[test]
fn relevancy_json_matches_numpy_reading_the_same_file() {
    let files = ["baku_small.h5", "baku_f16_lzf.h5", "baku_f64_padded.h5"];
    let combos: &[(&str, &str, &str, &str, &str)] = &[
        ("chefer", "mean", "mean", "0", "-1"),
        ("chefer", "gradnorm", "mean", "0", "-1"),
        ("chefer", "max", "mean", "1", "-1"),
        ("chefer", "mean", "mean", "-1", "-1"),
        ("raw", "mean", "mean", "0", "0"),
        ("rollout", "mean", "max", "0", "-1"),
        ("rollout", "mean", "min", "0", "-1"),
        ("grad-rollout", "mean", "mean", "0", "-1"),
        ("gradcam", "mean", "mean", "0", "-1"),
    ];
    for file in files {
        for &(method, heads, fusion, start, layer) in combos {
            for target in ["action", "action_features"] {
                let path = fixture(file);
                let rust = stdout_json(&run(&[
                    "relevancy",
                    &path,
                    "--json",
                    "--method",
                    method,
                    "--heads",
                    heads,
                    "--fusion",
                    fusion,
                    "--start-layer",
                    start,
                    "--layer",
                    layer,
                    "--target",
                    target,
                ]));
                let py = Command::new(python())
                    .arg(root().join("tests/reference/episode_ref.py"))
                    .args([&path, method, heads, fusion, start, layer, target])
                    .output()
                    .expect("run the NumPy reference");
                assert!(
                    py.status.success(),
                    "reference failed: {}",
                    String::from_utf8_lossy(&py.stderr)
                );
                let py: Value = serde_json::from_slice(&py.stdout).unwrap();
                let rs = rust["steps"].as_array().unwrap();
                let ps = py.as_array().unwrap();
                assert_eq!(rs.len(), ps.len());
                for (r, p) in rs.iter().zip(ps) {
                    let a: Vec<f64> = r["row"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .map(|x| x.as_f64().unwrap())
                        .collect();
                    let b: Vec<f64> = p["row"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .map(|x| x.as_f64().unwrap())
                        .collect();
                    assert_eq!(a.len(), b.len(), "{file} {method} step {}", r["step"]);
                    for (x, y) in a.iter().zip(&b) {
                        assert!(
                            (x - y).abs() <= 1e-9 * y.abs() + 1e-12,
                            "{file} {method} {heads} {fusion} {start} {layer} {target} step {}: \
                             {x} vs {y}",
                            r["step"]
                        );
                    }
                }
                assert_eq!(rust["method"], method);
                assert_eq!(rust["readout"], 4);
                assert_eq!(rust["tokens"].as_array().unwrap().len(), 5);
            }
        }
    }
}

#[test]
fn relevancy_full_and_single_step() {
    let v = stdout_json(&run(&[
        "relevancy",
        &fixture("baku_small.h5"),
        "--step",
        "3",
        "--full",
        "--json",
    ]));
    let steps = v["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 1);
    assert_eq!(steps[0]["step"], 3);
    let m = steps[0]["matrix"].as_array().unwrap();
    assert_eq!(m.len(), 5);
    // Untouched: the readout's own entry is the identity's 1 plus what the layers added.
    assert!(m[4][4].as_f64().unwrap() >= 1.0);
    let row = stdout_json(&run(&[
        "relevancy",
        &fixture("baku_small.h5"),
        "--step",
        "3",
        "--json",
    ]));
    let r = row["steps"][0]["row"].as_array().unwrap();
    for i in 0..4 {
        let (a, b) = (r[i].as_f64().unwrap(), m[4][i].as_f64().unwrap());
        // The row path sums in another order than the full product: equal to rounding.
        assert!(
            (a - b).abs() <= 1e-12 * b.abs(),
            "row equals the matrix's readout row"
        );
    }
    assert_eq!(r[4].as_f64(), Some(0.0));
    // Encoder-decoder: R_de, queries x encoder tokens.
    let v = stdout_json(&run(&[
        "relevancy",
        &fixture("encdec.h5"),
        "--full",
        "--json",
    ]));
    let m = v["steps"][0]["matrix"].as_array().unwrap();
    assert_eq!((m.len(), m[0].as_array().unwrap().len()), (3, 6));
    // The text table names the tokens.
    let o = run(&["relevancy", &fixture("baku_small.h5"), "--step", "0"]);
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(
        s.contains("eye_in_hand") && s.contains("method chefer"),
        "{s}"
    );
}

#[test]
fn wrong_command_lines_exit_2_listing_valid_values() {
    let f = fixture("baku_small.h5");
    let o = run(&["relevancy", &f, "--target", "nope"]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("unknown target \"nope\"") && e.contains("action, action_features"),
        "{e}"
    );
    let o = run(&["relevancy", &f, "--method", "lrp"]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("chefer") && e.contains("gradcam"), "{e}");
    let o = run(&["relevancy", &f, "--step", "12"]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("step 12 out of range (valid: 0..=11)"), "{e}");
    let o = run(&["relevancy", &f, "--heads", "min"]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn unreadable_input_exits_1_naming_the_file() {
    for (file, msg) in [
        ("truncated.h5", "truncated"),
        ("not_an_episode.h5", "not an HDF5 file: no HDF5 signature"),
        ("newer_version.h5", "format_version 2 is newer"),
        ("grad_shape.h5", "shapes disagree"),
        ("terabyte.h5", "refusing to allocate"),
    ] {
        for cmd in ["info", "relevancy"] {
            let o = run(&[cmd, &bad(file)]);
            assert_eq!(o.status.code(), Some(1), "{cmd} {file}");
            let e = String::from_utf8_lossy(&o.stderr);
            assert!(e.contains(file) && e.contains(msg), "{cmd} {file}: {e}");
        }
    }
    let o = run(&["relevancy", "/nonexistent/file.h5"]);
    assert_eq!(o.status.code(), Some(1));
}

#[test]
fn nan_attention_is_reported_per_step_with_layer_and_head() {
    let o = run(&["relevancy", &bad("nan_attn.h5"), "--json"]);
    let v = stdout_json(&o);
    let steps = v["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 12);
    let bad_steps: Vec<&Value> = steps
        .iter()
        .filter(|s| s.get("invalid").is_some())
        .collect();
    assert_eq!(bad_steps.len(), 1);
    assert_eq!(bad_steps[0]["step"], 4);
    let msg = bad_steps[0]["invalid"].as_str().unwrap();
    assert!(
        msg.contains("NaN") && msg.contains("layer 1") && msg.contains("head 0"),
        "{msg}"
    );
    // Every other step is a finite row.
    for s in steps.iter().filter(|s| s.get("row").is_some()) {
        assert!(s["row"].as_array().unwrap().iter().all(|x| x.is_f64()));
    }
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("step 4 is invalid"), "{e}");
}

#[test]
fn libero_demo_has_no_attention_to_explain() {
    let f = format!(
        "{}#demo_0",
        fixture("KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5")
    );
    let o = run(&["relevancy", &f]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no attention"));
}

/// Shares of each input token from a readout row: the row over its sum, readout excluded.
fn shares(row: &[f64], readout: usize) -> Vec<f64> {
    let total: f64 = row
        .iter()
        .enumerate()
        .filter(|(i, _)| *i != readout)
        .map(|(_, x)| x)
        .sum();
    row.iter()
        .enumerate()
        .filter(|(i, _)| *i != readout)
        .map(|(_, x)| x / total)
        .collect()
}

#[test]
fn summary_json_equals_shares_of_relevancy_rows() {
    let f = fixture("baku_small.h5");
    let sum = stdout_json(&run(&["summary", &f, "--format", "json"]));
    let ep = &sum["episodes"][0];
    assert_eq!(ep["steps"], 12);
    assert_eq!(ep["success"], true);
    assert_eq!(ep["first_success_step"], 8);
    assert_eq!(ep["task_name"], "KITCHEN_SCENE3_turn_on_the_stove");
    for (k, target) in ["action", "action_features"].iter().enumerate() {
        let t = &ep["targets"][k];
        assert_eq!(t["target"], *target);
        assert_eq!(
            t["groups"],
            serde_json::json!(["lang", "agentview", "eye_in_hand", "proprio"])
        );
        let rel = stdout_json(&run(&["relevancy", &f, "--target", target, "--json"]));
        let rows: Vec<Vec<f64>> = rel["steps"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| {
                s["row"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect()
            })
            .collect();
        let per_step: Vec<Vec<f64>> = rows.iter().map(|r| shares(r, 4)).collect();
        for g in 0..4 {
            let mean = per_step.iter().map(|s| s[g]).sum::<f64>() / per_step.len() as f64;
            let fin = per_step.last().unwrap()[g];
            let got_mean = t["mean_share"][g].as_f64().unwrap();
            let got_final = t["final_share"][g].as_f64().unwrap();
            assert!(
                (got_mean - mean).abs() < 1e-12,
                "{target} {g}: {got_mean} vs {mean}"
            );
            assert!(
                (got_final - fin).abs() < 1e-12,
                "{target} {g}: {got_final} vs {fin}"
            );
        }
    }
}

#[test]
fn summary_csv_schema_and_directories() {
    let dir = root().join("tests/fixtures/episodes");
    let o = run(&["summary", &dir.to_string_lossy(), "--format", "csv"]);
    assert!(o.status.success());
    let text = String::from_utf8(o.stdout).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(
        &header[..6],
        [
            "path",
            "kind",
            "task_name",
            "steps",
            "success",
            "first_success_step"
        ]
    );
    assert!(
        header.contains(&"action.mean.lang") && header.contains(&"action_features.final.proprio")
    );
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 9);
    for r in &rows {
        assert_eq!(r.len(), header.len(), "ragged row {r:?}");
    }
    // A demo has no attention: its share cells are empty.
    let demo = rows.iter().find(|r| r[0].ends_with("#demo_0")).unwrap();
    assert_eq!(demo[1], "libero-demo");
    assert!(demo[6..].iter().all(|c| c.is_empty()));
    // A BAKU row's shares of a target sum to 1.
    let baku = rows
        .iter()
        .find(|r| r[0].ends_with("baku_small.h5"))
        .unwrap();
    let idx: Vec<usize> = header
        .iter()
        .enumerate()
        .filter(|(i, h)| h.starts_with("action.mean.") && !baku[*i].is_empty())
        .map(|(i, _)| i)
        .collect();
    assert_eq!(idx.len(), 4, "lang, agentview, eye_in_hand, proprio");
    let total: f64 = idx.iter().map(|&i| baku[i].parse::<f64>().unwrap()).sum();
    assert!((total - 1.0).abs() < 1e-9, "{total}");
    let t = run(&["summary", &dir.to_string_lossy()]);
    let s = String::from_utf8_lossy(&t.stdout);
    assert!(
        s.contains("total: 9 episodes, 5 succeeded") && s.contains("(no attention)"),
        "{s}"
    );
}

/// The rows of `relevancy --json` for a file and target.
fn relevancy_rows(file: &str, target: &str) -> (Vec<String>, usize, Vec<Vec<f64>>) {
    let rel = stdout_json(&run(&["relevancy", file, "--target", target, "--json"]));
    let tokens = rel["tokens"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_str().unwrap().to_string())
        .collect();
    let rows = rel["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            s["row"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        })
        .collect();
    (tokens, rel["readout"].as_u64().unwrap() as usize, rows)
}

/// Mean and final share per group, from readout rows: `group_of` maps a token label to its
/// group.
fn group_shares(
    tokens: &[String],
    readout: usize,
    rows: &[Vec<f64>],
    group_of: &dyn Fn(&str) -> String,
) -> Vec<(String, f64, f64)> {
    let mut groups: Vec<String> = Vec::new();
    for (i, t) in tokens.iter().enumerate() {
        let g = group_of(t);
        if i != readout && !groups.contains(&g) {
            groups.push(g);
        }
    }
    let per_step: Vec<Vec<f64>> = rows
        .iter()
        .map(|r| {
            let total: f64 = (0..r.len()).filter(|&i| i != readout).map(|i| r[i]).sum();
            groups
                .iter()
                .map(|g| {
                    (0..r.len())
                        .filter(|&i| i != readout && group_of(&tokens[i]) == *g)
                        .map(|i| r[i] / total)
                        .sum()
                })
                .collect()
        })
        .collect();
    groups
        .iter()
        .enumerate()
        .map(|(j, g)| {
            let mean = per_step.iter().map(|s| s[j]).sum::<f64>() / per_step.len() as f64;
            (g.clone(), mean, per_step.last().unwrap()[j])
        })
        .collect()
}

fn close_to(got: &Value, want: f64, what: &str) {
    let g = got.as_f64().unwrap_or_else(|| panic!("{what}: {got}"));
    assert!((g - want).abs() < 1e-12, "{what}: {g} vs {want}");
}

/// `diff A B`: per group the mean and final share in A and B and B - A, equal to shares
/// computed here from `relevancy --json`'s rows; a group only one side has is blank on the
/// other.
#[test]
fn diff_equals_shares_of_relevancy_rows_matched_by_group() {
    // The trained policy's success on task 20 against the untrained policy on the same task.
    let samples = root().join("samples");
    let a = samples
        .join("libero_90-task20-KITCHEN_SCENE3_turn_on_the_stove-ep0.h5")
        .to_string_lossy()
        .into_owned();
    let b = samples
        .join("untrained-libero_90-task20-KITCHEN_SCENE3_turn_on_the_stove-ep0.h5")
        .to_string_lossy()
        .into_owned();
    let patches = root()
        .join("tests/fixtures/export/patches.h5")
        .to_string_lossy()
        .into_owned();
    let small = fixture("baku_small.h5");
    // BAKU's tokens are their own groups; patches.h5's p00..p11 are patches of agentview.
    let label = |t: &str| t.to_string();
    let camera = |t: &str| {
        if t.starts_with('p') && t.len() == 3 {
            "agentview".to_string()
        } else {
            t.to_string()
        }
    };
    type GroupOf<'a> = &'a dyn Fn(&str) -> String;
    let cases: [(&str, &str, &str, GroupOf, GroupOf); 3] = [
        (&a, &b, "action", &label, &label),
        (&a, &b, "action_features", &label, &label),
        (&small, &patches, "action", &label, &camera),
    ];
    for (fa, fb, target, ga, gb) in cases {
        let v = stdout_json(&run(&[
            "diff", fa, fb, "--target", target, "--format", "json",
        ]));
        assert_eq!(v["target"], target);
        assert_eq!(v["method"], "chefer");
        assert_eq!(v["a"]["path"], fa);
        assert_eq!(v["b"]["path"], fb);
        let (ta, ra, rows_a) = relevancy_rows(fa, target);
        let (tb, rb, rows_b) = relevancy_rows(fb, target);
        let sa = group_shares(&ta, ra, &rows_a, ga);
        let sb = group_shares(&tb, rb, &rows_b, gb);
        let mut names: Vec<String> = sa.iter().map(|x| x.0.clone()).collect();
        for (g, _, _) in &sb {
            if !names.contains(g) {
                names.push(g.clone());
            }
        }
        let groups = v["groups"].as_array().unwrap();
        let got: Vec<&str> = groups
            .iter()
            .map(|g| g["group"].as_str().unwrap())
            .collect();
        assert_eq!(got, names, "{target}: A's groups, then B's others");
        for g in groups {
            let name = g["group"].as_str().unwrap();
            let what = format!("{fb} {target} {name}");
            let one = |s: &[(String, f64, f64)]| s.iter().find(|x| x.0 == name).cloned();
            match (one(&sa), one(&sb)) {
                (Some((_, ma, fa_)), Some((_, mb, fb_))) => {
                    close_to(&g["mean_a"], ma, &what);
                    close_to(&g["mean_b"], mb, &what);
                    close_to(&g["final_a"], fa_, &what);
                    close_to(&g["final_b"], fb_, &what);
                    close_to(&g["mean_diff"], mb - ma, &what);
                    close_to(&g["final_diff"], fb_ - fa_, &what);
                }
                (Some((_, ma, fa_)), None) => {
                    close_to(&g["mean_a"], ma, &what);
                    close_to(&g["final_a"], fa_, &what);
                    for k in ["mean_b", "final_b", "mean_diff", "final_diff"] {
                        assert_eq!(g[k], Value::Null, "{what} {k}");
                    }
                }
                (None, Some((_, mb, fb_))) => {
                    close_to(&g["mean_b"], mb, &what);
                    close_to(&g["final_b"], fb_, &what);
                    for k in ["mean_a", "final_a", "mean_diff", "final_diff"] {
                        assert_eq!(g[k], Value::Null, "{what} {k}");
                    }
                }
                (None, None) => panic!("{what}: a group neither side has"),
            }
        }
    }
    // baku_small has eye_in_hand, patches.h5 does not: blank on B's side in the CSV.
    let o = run(&["diff", &small, &patches, "--format", "csv"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let csv = String::from_utf8(o.stdout).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(
        lines[0],
        "group,mean_a,mean_b,mean_diff,final_a,final_b,final_diff"
    );
    assert_eq!(lines.len(), 5, "{csv}");
    let eye: Vec<&str> = lines
        .iter()
        .find(|l| l.starts_with("eye_in_hand,"))
        .unwrap()
        .split(',')
        .collect();
    assert!(
        !eye[1].is_empty() && eye[2].is_empty() && eye[3].is_empty(),
        "{eye:?}"
    );
    // The table's header names both episodes, their tasks and outcomes, as info reads them.
    let o = run(&["diff", &a, &b]);
    assert!(o.status.success());
    let table = String::from_utf8(o.stdout).unwrap();
    let mut want = vec![
        "relevancy shares, B - A: target action · method chefer · heads mean".to_string(),
        "eye_in_hand".into(),
    ];
    for (k, f) in [("A", &a), ("B", &b)] {
        let i = &stdout_json(&run(&["info", f, "--json"]))[0];
        let outcome = match (i["success"].as_bool(), i["first_success_step"].as_u64()) {
            (Some(true), Some(t)) => format!("success (first at step {t})"),
            (Some(true), None) => "success".into(),
            (Some(false), _) => "failure".into(),
            _ => "unknown".into(),
        };
        want.push(format!("{k}  {f}\n"));
        want.push(format!(
            "   task {} · {outcome} · {} steps",
            i["task_name"].as_str().unwrap(),
            i["steps"]
        ));
    }
    for w in want {
        assert!(table.contains(&w), "{w} in\n{table}");
    }
}

#[test]
fn diff_refuses_what_it_cannot_compare() {
    let small = fixture("baku_small.h5");
    let patches = root()
        .join("tests/fixtures/export/patches.h5")
        .to_string_lossy()
        .into_owned();
    // A target only A has: B's targets listed, exit 2.
    let o = run(&["diff", &small, &patches, "--target", "action_features"]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("patches.h5: unknown target \"action_features\" (valid: action)"),
        "{e}"
    );
    // A demonstration has no attention: exit 1.
    let demo = format!(
        "{}#demo_0",
        fixture("KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5")
    );
    let o = run(&["diff", &small, &demo]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no attention"));
    let o = run(&["diff", &small]);
    assert_eq!(o.status.code(), Some(2), "B is required");
    // A precomputed map (relevancy/<name>) is a method by name: both files must hold it.
    let padded = fixture("baku_f64_padded.h5");
    let v = stdout_json(&run(&[
        "diff", &padded, &padded, "--method", "lrp", "--format", "json",
    ]));
    assert_eq!(v["method"], "lrp");
    for g in v["groups"].as_array().unwrap() {
        assert_eq!(g["mean_diff"], 0.0, "{g}");
    }
    let o = run(&["diff", &padded, &small, "--method", "lrp"]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("baku_small.h5: unknown method \"lrp\""), "{e}");
    // Methods without a target compare all the same, and say no target.
    let v = stdout_json(&run(&[
        "diff", &small, &patches, "--method", "rollout", "--format", "json",
    ]));
    assert_eq!(v["target"], Value::Null);
    assert_eq!(v["method"], "rollout");
}

/// `--theme NAME` that is no theme is a wrong command line (exit 2) listing the themes; a theme
/// file may define only what it changes.
#[test]
fn an_unknown_theme_exits_2_and_a_partial_theme_works() {
    let f = fixture("baku_small.h5");
    for args in [
        vec!["print", f.as_str(), "--theme", "solarized"],
        vec!["open", f.as_str(), "--theme", "solarized"],
        vec!["demo", "--theme", "solarized"],
    ] {
        let o = bin()
            .args(&args)
            .stdin(std::process::Stdio::null())
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{args:?}");
        assert_eq!(
            String::from_utf8_lossy(&o.stderr),
            "attnscope: unknown theme \"solarized\": built-in themes are dark, light, viridis, \
             mono, or give a path to a .toml file\n",
            "{args:?}"
        );
    }
    let dir = tempfile::tempdir().unwrap();
    let theme = dir.path().join("mine.toml");
    std::fs::write(&theme, "accent = \"#ff0000\"\n").unwrap();
    let o = run(&[
        "print",
        &f,
        "--theme",
        theme.to_str().unwrap(),
        "--color",
        "never",
        "--width",
        "120",
        "--height",
        "40",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::write(&theme, "acent = \"#ff0000\"\n").unwrap();
    let o = run(&["print", &f, "--theme", theme.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("acent"));
}

/// Long metadata (LIBERO's `bddl_file_content`) is one line in `info` and the step text, its
/// first line and how many more; whole in the JSON.
#[test]
fn long_metadata_is_folded_in_text_and_whole_in_json() {
    let name = "KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5";
    let ex: Value = serde_json::from_str(
        &std::fs::read_to_string(
            root()
                .join("tests/fixtures/episodes")
                .join(format!("{name}.expect.json")),
        )
        .unwrap(),
    )
    .unwrap();
    let bddl = ex["bddl_file_content"].as_str().unwrap();
    let lines: Vec<&str> = bddl.trim().lines().collect();
    assert!(lines.len() > 20);
    let folded = format!("{} (+{} lines)", lines[0], lines.len() - 1);
    let demo = format!("{}#demo_0", fixture(name));
    let o = run(&["info", &demo]);
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(
        text.contains(&format!("bddl_file_content {folded}\n")),
        "{text}"
    );
    assert!(!text.contains(lines[1]), "{text}");
    let v = stdout_json(&run(&["info", &demo, "--json"]));
    assert_eq!(v[0]["meta"]["bddl_file_content"], bddl);
    let dir = tempfile::tempdir().unwrap();
    let o = run(&[
        "export",
        &demo,
        "--step",
        "1",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let txt = std::fs::read_to_string(dir.path().join("step0001.txt")).unwrap();
    assert!(txt.contains(&folded) && !txt.contains(lines[1]), "{txt}");
    let json: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("step0001.json")).unwrap())
            .unwrap();
    assert_eq!(json["meta"]["bddl_file_content"], bddl);
}
