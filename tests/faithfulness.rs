//! Issues 14 and 24, the inspector's side: the faithfulness group (FORMAT.md `/faithfulness`,
//! version 2) as the recorder wrote it for a real replay of the bundled policy
//! (`tests/fixtures/make_faithfulness_episode.py`): read, its means checked against the
//! inspector's own arithmetic, its orders against the inspector's maps, printed, shown; and the
//! same recording's version 1 group (`baku_arch_v1.h5`) still read, its derived measures equal
//! to version 2's.

mod common;
#[path = "common/python.rs"]
mod python;

use std::process::Command;

use attnscope::analysis::faith::{self, key_of, trapezoid, FaithSel, FaithTarget, SHAPLEY};
use attnscope::analysis::{self, readout, Cache};
use attnscope::episode::{self, FaithAxis};
use attnscope::relevancy::{Heads, Method, Params};
use serde_json::Value;

fn file() -> String {
    format!(
        "{}/tests/fixtures/faithfulness/baku_arch.h5",
        env!("CARGO_MANIFEST_DIR")
    )
}

fn file_v1() -> String {
    format!(
        "{}/tests/fixtures/faithfulness/baku_arch_v1.h5",
        env!("CARGO_MANIFEST_DIR")
    )
}

fn run(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_attnscope"))
        .args(args)
        .output()
        .unwrap()
}

/// The inspector's map for a faithfulness key.
fn params_of(key: &str) -> Params {
    let method = match key {
        "chefer_mean" | "chefer_gradnorm" | "chefer_max" => Method::Chefer,
        k => Method::parse_any(k).unwrap(),
    };
    let heads = match key {
        "chefer_gradnorm" => Heads::GradNorm,
        "chefer_max" => Heads::Max,
        _ => Heads::Mean,
    };
    Params {
        method,
        heads,
        ..Params::default()
    }
}

/// Spearman's rank correlation with mean ranks for ties (0 when either side is constant).
fn spearman(a: &[f64], b: &[f64]) -> f64 {
    fn ranks(v: &[f64]) -> Vec<f64> {
        let mut idx: Vec<usize> = (0..v.len()).collect();
        idx.sort_by(|&i, &j| v[i].total_cmp(&v[j]));
        let mut r = vec![0.0; v.len()];
        let mut i = 0;
        while i < idx.len() {
            let mut j = i;
            while j + 1 < idx.len() && v[idx[j + 1]] == v[idx[i]] {
                j += 1;
            }
            for &k in &idx[i..=j] {
                r[k] = (i + j) as f64 / 2.0;
            }
            i = j + 1;
        }
        r
    }
    let (ra, rb) = (ranks(a), ranks(b));
    let n = a.len() as f64;
    let (ma, mb) = (ra.iter().sum::<f64>() / n, rb.iter().sum::<f64>() / n);
    let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = ra.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = rb.iter().map(|y| (y - mb).powi(2)).sum();
    if va == 0.0 || vb == 0.0 {
        0.0
    } else {
        cov / (va * vb).sqrt()
    }
}

#[test]
fn the_group_is_read_with_its_means_and_ranking() {
    let ep = episode::open_one(&file()).unwrap();
    let f = ep.faithfulness.as_ref().expect("the fixture has the group");
    assert_eq!(f.version, 2);
    assert_eq!(f.targets, ["action", "action_features"]);
    assert_eq!(f.strategies, ["knockout", "mean_token", "mean_frame"]);
    assert_eq!(
        f.measures,
        [
            "action_spread",
            "target_spread",
            "target_relative",
            "action_relative"
        ]
    );
    assert_eq!(f.methods.first().map(String::as_str), Some("chefer_mean"));
    assert_eq!(f.methods.last().map(String::as_str), Some(SHAPLEY));
    for k in ["gradsam", "attcat", "value-norm", "attnlrp", "cp-lrp", "ig"] {
        assert!(f.methods.iter().any(|m| m == k), "{k}: {:?}", f.methods);
    }
    assert_eq!(f.points, 5);
    assert!(f.action);
    // The ranking is by decreasing mean gap, and each method's rank is its place in it, under
    // every strategy and measure.
    for st in &f.strategies {
        for t in &f.targets {
            for meas in &f.measures {
                let sel = FaithSel::new(st, t, meas);
                let r = f.ranking_in(&sel);
                assert_eq!(
                    r.len(),
                    f.methods.len() - 1,
                    "every method but shapley is ranked"
                );
                let gaps: Vec<f64> = r.iter().map(|k| f.means_in(&sel, k).unwrap().gap).collect();
                assert!(gaps.windows(2).all(|w| w[0] >= w[1]), "{sel:?}: {gaps:?}");
                for (i, k) in r.iter().enumerate() {
                    assert_eq!(f.means_in(&sel, k).unwrap().rank, Some(i as i64 + 1));
                }
            }
        }
    }
    // The default: knockout, action_spread.
    assert_eq!(
        f.ranking("action"),
        f.ranking_in(&FaithSel::new("knockout", "action", "action_spread"))
    );
    assert_eq!(ep.film, ["action", "action_features"]);
    assert_eq!(f.sanity.len(), 2, "the sanity check of both targets");
}

/// The means the recorder wrote (NumPy: trapezoids of the curves times the measure's factor,
/// over the evaluated steps) are the inspector's own arithmetic over the stored arrays, for
/// every strategy, target, measure and method; the areas are the trapezoids of the curves.
#[test]
fn the_means_equal_the_inspectors_arithmetic_over_the_arrays() {
    let ep = episode::open_one(&file()).unwrap();
    let f = ep.faithfulness.as_ref().unwrap();
    let mut checked = 0;
    for st in &f.strategies {
        for target in &f.targets {
            for meas in &f.measures {
                let sel = FaithSel::new(st, target, meas);
                let data = FaithTarget::load_in(&ep, &sel).unwrap();
                for m in data.means() {
                    let want = f.means_in(&sel, &m.key).unwrap();
                    let close = |a: f64, b: f64| (a - b).abs() <= 1e-5 * (1.0 + b.abs());
                    assert!(
                        close(m.deletion_area, want.deletion_area),
                        "{sel:?} {}",
                        m.key
                    );
                    assert!(
                        close(m.insertion_area, want.insertion_area),
                        "{sel:?} {}",
                        m.key
                    );
                    assert!(
                        close(m.gap, want.gap),
                        "{sel:?} {}: {} {}",
                        m.key,
                        m.gap,
                        want.gap
                    );
                    assert!(close(m.vs_random, want.vs_random), "{sel:?} {}", m.key);
                    assert!(close(m.gap_min, want.gap_min) && close(m.gap_max, want.gap_max));
                    assert!(close(m.spearman, want.spearman) && close(m.top1, want.top1));
                    assert_eq!(m.tie_steps, want.tie_steps);
                    assert_eq!(m.rank, want.rank, "{sel:?} {}", m.key);
                    checked += 1;
                }
                for t in 0..ep.steps {
                    let s = data.step(t);
                    assert_eq!(s.x.first(), Some(&0.0));
                    assert_eq!(s.x.last(), Some(&1.0), "the last point removes every token");
                    for m in &s.methods {
                        assert!((trapezoid(&s.x, &m.deletion) - m.deletion_area).abs() < 1e-12);
                        let tol = 1e-5 * (1.0 + m.gap.abs());
                        assert!(
                            m.gap_min <= m.gap + tol && m.gap <= m.gap_max + tol,
                            "{m:?}"
                        );
                    }
                    // Every order removes every token at the end: the same last point.
                    let r = s.random.as_ref().unwrap();
                    let last = s.methods[0].deletion.last().unwrap();
                    assert!((r.deletion_mean.last().unwrap() - last).abs() < 1e-6 * (1.0 + last));
                }
            }
        }
    }
    assert_eq!(checked, 3 * 2 * 4 * 14);
}

/// The version 1 group of the same recording is read: one strategy, the measures derived from
/// its relative curves; for the methods whose rows never tie (the tie rule then chose the one
/// order there is), the derived means equal version 2's.
#[test]
fn a_version_1_group_is_read_and_its_derived_measures_agree_with_version_2() {
    let v1 = episode::open_one(&file_v1()).unwrap();
    let v2 = episode::open_one(&file()).unwrap();
    let (f1, f2) = (
        v1.faithfulness.as_ref().unwrap(),
        v2.faithfulness.as_ref().unwrap(),
    );
    assert_eq!(f1.version, 1);
    assert_eq!(f1.strategies, ["knockout"]);
    assert_eq!(f1.measures, f2.measures);
    let mut compared = 0;
    for t in &f1.targets {
        for meas in &f1.measures {
            let sel = FaithSel::new("knockout", t, meas);
            for k in &f1.methods {
                let (a, b) = (f1.means_in(&sel, k).unwrap(), f2.means_in(&sel, k).unwrap());
                assert!(a.tie_steps.is_none() && a.gap_min.is_nan());
                if b.tie_steps == Some(0) {
                    assert!(
                        (a.gap - b.gap).abs() <= 1e-4 * (1.0 + b.gap.abs()),
                        "{sel:?} {k}: v1 {} v2 {}",
                        a.gap,
                        b.gap
                    );
                    compared += 1;
                }
            }
        }
    }
    assert!(compared > 40, "{compared}");
    let o = run(&["faithfulness", &file_v1(), "--target", "action"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(
        text.contains("a version 1 group") && text.contains("measure action_spread"),
        "{text}"
    );
}

/// The animation's modality plot, like the step's figure and the app's panel, carries the FiLM
/// share as a line of its own with steps/film/<target>/share's values.
#[test]
fn the_animation_frame_has_lang_via_film() {
    let ep = episode::open_one(&file()).unwrap();
    let film = faith::film_share(&ep, "action").unwrap();
    let fig = attnscope::export::animation::episode_frame(
        &ep,
        &attnscope::analysis::Cache::new(),
        &attnscope::export::ExportOptions::default(),
        3,
    )
    .unwrap();
    let plot = &fig.lines[0];
    let i = plot
        .names
        .iter()
        .position(|n| n == "lang via FiLM")
        .unwrap_or_else(|| panic!("{:?}", plot.names));
    assert_eq!(film.len(), ep.steps);
    for (t, &v) in film.iter().enumerate() {
        assert_eq!(plot.data[[t, i]], v, "step {t}");
    }
}

/// The orders the evaluation knocked out by are the inspector's own rows (what `relevancy`
/// prints), sorted by decreasing value, ties by token index, the readout left out; and the
/// rank correlation with |Shapley| recomputed from those rows is the stored one.
#[test]
fn the_orders_are_the_inspectors_maps() {
    let ep = episode::open_one(&file()).unwrap();
    let f = ep.faithfulness.as_ref().unwrap();
    let ro = readout(&ep).unwrap().index;
    for target in &f.targets {
        let data = FaithTarget::load(&ep, target).unwrap();
        for t in 0..ep.steps {
            let st = data.step(t);
            let shap: Vec<f64> = st
                .shapley
                .as_ref()
                .unwrap()
                .values
                .iter()
                .map(|v| v.abs())
                .collect();
            for m in st.methods.iter().filter(|m| m.key != SHAPLEY) {
                let p = params_of(&m.key);
                assert_eq!(key_of(&p).as_deref(), Some(m.key.as_str()));
                let row = analysis::step_row(&ep, t, target, &p).unwrap();
                let mut order: Vec<usize> = (0..row.len()).filter(|&i| i != ro).collect();
                order.sort_by(|&i, &j| row[j].total_cmp(&row[i]).then(i.cmp(&j)));
                assert_eq!(order, m.order, "{target} {} step {t}: {row}", m.key);
                let kept: Vec<usize> = (0..row.len()).filter(|&i| i != ro).collect();
                let a: Vec<f64> = kept.iter().map(|&i| row[i]).collect();
                let b: Vec<f64> = kept.iter().map(|&i| shap[i]).collect();
                assert!(
                    (spearman(&a, &b) - m.spearman).abs() < 1e-5,
                    "{target} {} step {t}",
                    m.key
                );
            }
        }
    }
}

/// The Shapley values as a map: |value| per token, and efficient: their sum is the change of
/// the (scalar) target from nothing to everything knocked out, which the last point of every
/// deletion curve measures relative to y0.
#[test]
fn the_shapley_map_is_the_abs_values_and_they_add_up() {
    let ep = episode::open_one(&file()).unwrap();
    assert!(analysis::methods(&ep).contains(&Method::Shapley));
    // The target's own change, relative to y0: the curve's last point is |y_M - y_0| / |y_0|.
    let data =
        FaithTarget::load_in(&ep, &FaithSel::new("knockout", "action", "target_relative")).unwrap();
    let p = params_of(SHAPLEY);
    let tl = Cache::new().timeline(&ep, "action", &p).unwrap();
    for t in 0..ep.steps {
        let st = data.step(t);
        let sh = st.shapley.as_ref().unwrap();
        assert!(sh.exact, "5 tokens: exact");
        for (i, v) in sh.values.iter().enumerate() {
            assert!((tl.rows[[t, i]] - v.abs()).abs() < 1e-12);
        }
        let sum: f64 = sh.values.iter().sum();
        let last = st
            .method(SHAPLEY)
            .unwrap()
            .deletion
            .last()
            .copied()
            .unwrap();
        assert!(
            (sum.abs() / st.y0.abs() - last).abs() < 1e-4,
            "step {t}: sum {sum} y0 {} d_M {last}",
            st.y0
        );
    }
    // The step row reads the same numbers (what `relevancy --method shapley` prints).
    let o = run(&[
        "relevancy",
        &file(),
        "--method",
        "shapley",
        "--target",
        "action",
        "--step",
        "3",
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    let row: Vec<f64> = serde_json::from_value(v["steps"][0]["row"].clone()).unwrap();
    for (i, x) in row.iter().enumerate() {
        assert!((x - tl.rows[[3, i]]).abs() < 1e-12);
    }
}

#[test]
fn key_of_covers_the_evaluated_parameters_only() {
    assert_eq!(key_of(&Params::default()).as_deref(), Some("chefer_mean"));
    let later = Params {
        start_layer: 1,
        ..Params::default()
    };
    assert_eq!(key_of(&later), None);
    assert!(faith::not_evaluated(&later).contains("start layer 1"));
    let raw0 = Params {
        method: Method::Raw,
        layer: 0,
        ..Params::default()
    };
    assert_eq!(key_of(&raw0), None);
    assert_eq!(
        key_of(&Params {
            method: Method::Precomputed("lrp"),
            ..Params::default()
        })
        .as_deref(),
        Some("relevancy/lrp")
    );
}

#[test]
fn the_command_prints_the_ranking_over_the_episode_and_per_step() {
    let o = run(&["faithfulness", &file(), "--target", "action"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    let ep = episode::open_one(&file()).unwrap();
    let f = ep.faithfulness.as_ref().unwrap();
    // The methods in rank order, each with its mean gap to 4 places.
    let mut at = 0;
    for (i, key) in f.ranking("action").iter().enumerate() {
        let m = f.means("action", key).unwrap();
        let line = format!("{:>4}  {:<20}", i + 1, key);
        let pos = text[at..]
            .find(&line)
            .unwrap_or_else(|| panic!("{line:?} in\n{text}"));
        at += pos;
        let row = text[at..].lines().next().unwrap();
        assert!(row.contains(&format!("{:.4}", m.gap)), "{row}");
    }
    assert!(text.contains("random"));
    assert!(text.contains("gap per step"));
    assert_eq!(
        text.lines()
            .skip_while(|l| !l.starts_with("gap per step"))
            .skip(2)
            .take_while(|l| !l.is_empty())
            .count(),
        6,
        "a row per step:\n{text}"
    );

    let o = run(&["faithfulness", &file(), "--format", "json", "--step", "4"]);
    assert!(o.status.success());
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["targets"].as_array().unwrap().len(), 2);
    let st = &v["targets"][0]["steps"][0];
    assert_eq!(st["step"], 4);
    let data = FaithTarget::load(&ep, "action").unwrap().step(4);
    let raw = st["methods"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["key"] == "raw")
        .unwrap();
    let want = data.method("raw").unwrap();
    let got: Vec<f64> = serde_json::from_value(raw["deletion"].clone()).unwrap();
    assert_eq!(got, want.deletion);

    // With --step, the table has the step's curves.
    let o = run(&["faithfulness", &file(), "--target", "action", "--step", "4"]);
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(text.contains("step 4 deletion curves"), "{text}");
    assert!(text.contains("shapley values (exact)"));
}

#[test]
fn bad_requests_and_files_without_the_group_say_what_to_do() {
    let o = run(&["faithfulness", &file(), "--target", "nope"]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("\"nope\"") && e.contains("action, action_features"),
        "{e}"
    );
    let o = run(&["faithfulness", &file(), "--step", "6"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("0..=5"));

    // A file without the group: how to make one.
    let plain = format!(
        "{}/tests/fixtures/spatial/spatial.h5",
        env!("CARGO_MANIFEST_DIR")
    );
    let o = run(&["faithfulness", &plain]);
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("no faithfulness group") && e.contains("replay=True"),
        "{e}"
    );
    assert!(
        e.contains("python -m attnscope_recorder.faithfulness"),
        "{e}"
    );
    let ep = episode::open_one(&plain).unwrap();
    assert!(FaithTarget::load(&ep, "action").is_err());
    assert!(!analysis::methods(&ep).contains(&Method::Shapley));
}

/// A misshapen dataset is named; a NaN in a curve is shown as a dash, not a number.
#[test]
fn a_damaged_group_is_named_and_nan_is_no_number() {
    let dir = std::env::temp_dir().join(format!("attnscope-faith-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.h5");
    let nan = dir.join("nan.h5");
    std::fs::copy(file(), &bad).unwrap();
    std::fs::copy(file(), &nan).unwrap();
    let script = format!(
        "import h5py, numpy as np\n\
         with h5py.File({bad:?}, 'r+') as f:\n\
         \x20   del f['faithfulness/knockout/action/spearman']\n\
         \x20   f['faithfulness/knockout/action/spearman'] = np.zeros(3, np.float32)\n\
         with h5py.File({nan:?}, 'r+') as f:\n\
         \x20   m = list(f['faithfulness'].attrs['methods']).index('gradcam')\n\
         \x20   f['faithfulness/knockout/action/curves_action'][2, m, 0, 1] = np.nan\n",
        bad = bad.display().to_string(),
        nan = nan.display().to_string()
    );
    let st = Command::new(python::python())
        .args(["-c", &script])
        .status()
        .unwrap();
    assert!(st.success());
    let o = run(&["faithfulness", bad.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("faithfulness/knockout/action/spearman")
            && e.contains("[6, 14]")
            && e.contains("[3]"),
        "{e}"
    );
    let o = run(&[
        "faithfulness",
        nan.to_str().unwrap(),
        "--target",
        "action",
        "--step",
        "2",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    let row = text
        .lines()
        .skip_while(|l| !l.starts_with("step 2 deletion curves"))
        .find(|l| l.starts_with("gradcam"))
        .unwrap();
    assert!(row.contains('—') && !row.contains("NaN"), "{row}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A file with the deviations' Shapley values (`deviation_shapley_<q>`, `deviation_order_<q>`):
/// the `shapley` row's order under a measure of that quantity is the file's deviation order, the
/// step's Shapley values carry them, and the step's table prints them; under a measure of the
/// other quantity (no dataset for it here) and in a file from before them, neither.
#[test]
fn the_shapley_row_follows_the_deviations_shapley_values_where_the_file_has_them() {
    let dir = std::env::temp_dir().join(format!("attnscope-faith-dev-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let dev = dir.join("dev.h5");
    std::fs::copy(file(), &dev).unwrap();
    let script = format!(
        "import h5py, numpy as np\n\
         with h5py.File({dev:?}, 'r+') as f:\n\
         \x20   g = f['faithfulness/knockout/action']\n\
         \x20   T, N = g['shapley_values'].shape\n\
         \x20   v = np.zeros((T, N), np.float32); v[:, :4] = [0.25, -0.5, 1.0, 0.125]\n\
         \x20   g['deviation_shapley_action'] = v\n\
         \x20   o = np.full((T, N), -1, np.int16); o[:, :4] = [2, 0, 3, 1]\n\
         \x20   g['deviation_order_action'] = o\n\
         \x20   f['faithfulness'].attrs['shapley_curves'] = 'deviation'\n",
        dev = dev.display().to_string()
    );
    let st = Command::new(python::python())
        .args(["-c", &script])
        .status()
        .unwrap();
    assert!(st.success());
    let ep = episode::open_one(dev.to_str().unwrap()).unwrap();
    let old = episode::open_one(&file()).unwrap();
    let sel = FaithSel::new("knockout", "action", "action_spread");
    let data = FaithTarget::load_in(&ep, &sel).unwrap();
    let before = FaithTarget::load_in(&old, &sel).unwrap();
    for t in 0..ep.steps {
        let (s, b) = (data.step(t), before.step(t));
        let sh = s.shapley.as_ref().unwrap();
        assert_eq!(
            sh.deviation.as_deref(),
            Some(&[0.25, -0.5, 1.0, 0.125, 0.0][..])
        );
        assert_eq!(s.method(SHAPLEY).unwrap().order, vec![2, 0, 3, 1]);
        // The values |phi| of the target and every other row are the file's as before.
        assert_eq!(sh.values, b.shapley.as_ref().unwrap().values);
        assert_eq!(b.shapley.as_ref().unwrap().deviation, None);
        for (m, n) in s.methods.iter().zip(&b.methods) {
            if m.key != SHAPLEY {
                assert_eq!(m, n);
            }
        }
    }
    let other = FaithTarget::load_in(&ep, &FaithSel::new("knockout", "action", "target_spread"))
        .unwrap()
        .step(2);
    assert_eq!(other.shapley.as_ref().unwrap().deviation, None);
    let line = "shapley values of the deviation (the shapley row's order): ";
    let o = run(&[
        "faithfulness",
        dev.to_str().unwrap(),
        "--target",
        "action",
        "--step",
        "2",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(text.contains(line), "{text}");
    let o = run(&["faithfulness", &file(), "--target", "action", "--step", "2"]);
    assert!(!String::from_utf8(o.stdout).unwrap().contains(line));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `summary` gains the evaluation of the map it summarises: the rank, gap and agreement of
/// that method for each target, in the table, the CSV and the JSON.
#[test]
fn summary_has_the_faithfulness_of_its_map() {
    let ep = episode::open_one(&file()).unwrap();
    let f = ep.faithfulness.as_ref().unwrap();
    for (method, heads, key) in [
        ("chefer", "gradnorm", "chefer_gradnorm"),
        ("raw", "mean", "raw"),
        ("shapley", "mean", "shapley"),
    ] {
        let o = run(&[
            "summary",
            &file(),
            "--method",
            method,
            "--heads",
            heads,
            "--format",
            "json",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: Value = serde_json::from_slice(&o.stdout).unwrap();
        for t in v["episodes"][0]["targets"].as_array().unwrap() {
            let name = t["target"].as_str().unwrap();
            let want = f.means(name, key).unwrap();
            assert_eq!(t["faithfulness"]["key"], key);
            assert_eq!(t["faithfulness"]["gap"].as_f64(), Some(want.gap));
            assert_eq!(t["faithfulness"]["rank"].as_i64(), want.rank);
        }
    }
    let o = run(&["summary", &file(), "--method", "raw", "--format", "csv"]);
    let csv = String::from_utf8(o.stdout).unwrap();
    let mut lines = csv.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let row: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = head
        .iter()
        .position(|h| *h == "action.faithfulness.gap")
        .unwrap();
    let gap: f64 = row[col].parse().unwrap();
    assert_eq!(gap, f.means("action", "raw").unwrap().gap);
    let o = run(&["summary", &file()]);
    let text = String::from_utf8(o.stdout).unwrap();
    let rank = f.means("action", "chefer_mean").unwrap().rank.unwrap();
    assert!(
        text.contains(&format!(
            "faithfulness (knockout, action_spread): rank {rank} gap"
        )),
        "{text}"
    );
    // The default map (chefer, heads mean) has its numbers too.
    let o = run(&["summary", &file(), "--format", "json"]);
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["episodes"][0]["targets"][0]["faithfulness"].is_object());
}

/// `--strategy` and `--measure` pick the summary's faithfulness numbers, and every format says
/// which: the table in words, the JSON and the CSV in fields of their own.
#[test]
fn summary_takes_the_strategy_and_measure_and_says_them() {
    let ep = episode::open_one(&file()).unwrap();
    let f = ep.faithfulness.as_ref().unwrap();
    let mut changed = 0;
    for (st, meas) in [
        ("mean_token", "target_spread"),
        ("mean_frame", "action_spread"),
        ("knockout", "target_relative"),
    ] {
        let sel = FaithSel::new(st, "action", meas);
        let want = f.means_in(&sel, "raw").unwrap();
        let dflt = f.means("action", "raw").unwrap();
        changed += usize::from(want.rank != dflt.rank || want.gap != dflt.gap);
        let args = [
            "summary",
            &file(),
            "--method",
            "raw",
            "--strategy",
            st,
            "--measure",
            meas,
        ];
        let o = run(&[&args[..], &["--format", "json"]].concat());
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: Value = serde_json::from_slice(&o.stdout).unwrap();
        let t = &v["episodes"][0]["targets"][0];
        assert_eq!(t["target"], "action");
        assert_eq!(t["faithfulness"]["strategy"], st);
        assert_eq!(t["faithfulness"]["measure"], meas);
        assert_eq!(t["faithfulness"]["gap"].as_f64(), Some(want.gap));
        assert_eq!(t["faithfulness"]["rank"].as_i64(), want.rank);
        let o = run(&args);
        let text = String::from_utf8(o.stdout).unwrap();
        assert!(
            text.contains(&format!(
                "faithfulness ({st}, {meas}): rank {} gap",
                want.rank.unwrap()
            )),
            "{text}"
        );
        let o = run(&[&args[..], &["--format", "csv"]].concat());
        let csv = String::from_utf8(o.stdout).unwrap();
        let mut lines = csv.lines();
        let head: Vec<&str> = lines.next().unwrap().split(',').collect();
        let row: Vec<&str> = lines.next().unwrap().split(',').collect();
        let col = |name: &str| head.iter().position(|h| *h == name).unwrap();
        assert_eq!(row[col("action.faithfulness.strategy")], st);
        assert_eq!(row[col("action.faithfulness.measure")], meas);
        let gap: f64 = row[col("action.faithfulness.gap")].parse().unwrap();
        assert_eq!(gap, want.gap);
    }
    assert!(
        changed > 0,
        "the fixture's numbers differ between strategies"
    );
    // A strategy the file lacks: an error naming what it has; exit 1, nothing summarised.
    let o = run(&["summary", &file(), "--strategy", "ablation"]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("no strategy \"ablation\"")
            && err.contains("knockout, mean_token, mean_frame"),
        "{err}"
    );
    // A version 1 file has one strategy.
    let o = run(&["summary", &file_v1(), "--strategy", "mean_token"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("(it has: knockout)"));
}

/// `Faithfulness::choose` makes a strategy or measure the default every view reads, keeping
/// the others' cyclic order; `choose_next` cycles through all of them.
#[test]
fn choosing_the_default_strategy_and_measure() {
    let mut ep = episode::open_one(&file()).unwrap();
    let f = ep.faithfulness.as_mut().unwrap();
    let before = f
        .ranking_in(&FaithSel::new("mean_frame", "action", "target_spread"))
        .to_vec();
    f.choose(FaithAxis::Strategy, "mean_frame").unwrap();
    f.choose(FaithAxis::Measure, "target_spread").unwrap();
    assert_eq!(f.strategies, ["mean_frame", "knockout", "mean_token"]);
    assert_eq!(
        f.default_sel("action"),
        FaithSel::new("mean_frame", "action", "target_spread")
    );
    assert_eq!(f.ranking("action"), &before[..]);
    let e = f.choose(FaithAxis::Measure, "nope").unwrap_err();
    assert!(
        e.contains("no measure \"nope\"") && e.contains("action_spread"),
        "{e}"
    );
    let mut seen = vec![f.strategies[0].clone()];
    for _ in 0..3 {
        seen.push(f.choose_next(FaithAxis::Strategy).unwrap().to_string());
    }
    assert_eq!(seen, ["mean_frame", "knockout", "mean_token", "mean_frame"]);
    let t = FaithTarget::load(&ep, "action").unwrap();
    assert_eq!(t.sel.strategy, "mean_frame");
    let mut v1 = episode::open_one(&file_v1()).unwrap();
    assert_eq!(
        v1.faithfulness
            .as_mut()
            .unwrap()
            .choose_next(FaithAxis::Strategy),
        None
    );
}

mod app {
    use super::*;
    use attnscope::analysis::views::format;
    use common::harness::{app, keys, screen, settle, text};

    fn open(w: u16, h: u16) -> attnscope::tui::App {
        let ep = episode::open_one(&file()).unwrap();
        let mut a = app(vec![ep], w, h);
        keys(&mut a, "<enter>");
        settle(&mut a);
        a
    }

    /// The comparison ranks the methods' panels by the file's ranking (mean gap over the
    /// episode), ends with the Shapley values as one more map, and under them the step's
    /// curves panel ranks the methods by the step's gap, with its numbers.
    #[test]
    fn the_comparison_ranks_the_maps_and_shows_the_steps_curves() {
        let ep = episode::open_one(&file()).unwrap();
        let f = ep.faithfulness.as_ref().unwrap();
        for (w, h) in [(120, 40), (200, 60)] {
            let mut a = open(w, h);
            keys(&mut a, "cll");
            settle(&mut a);
            let s = text(&a);
            // Titles in rank order, the map of each rank being that method.
            let mut at = 0;
            for (rank, key) in f.ranking("action").iter().enumerate() {
                let p = params_of(key);
                if p.heads != Heads::Mean {
                    continue; // the comparison shows the header's head weighting
                }
                let m = f.means("action", key).unwrap();
                let n = f.ranking("action").len();
                // The standing in the one label function the figures use.
                let standing = format::standing(Some(rank + 1), n, m.gap, false);
                assert!(standing.starts_with(&format!("#{}/{n} gap ", rank + 1)));
                let title = format!("{standing} {}·mean", p.method.name());
                let pos = s
                    .find(&title)
                    .unwrap_or_else(|| panic!("{title:?} in\n{s}"));
                assert!(pos >= at, "{title} out of order");
                at = pos;
            }
            let truth = f.means("action", SHAPLEY).unwrap();
            let truth = format::standing(None, 0, truth.gap, true);
            assert!(truth.starts_with("ground truth gap "), "{truth}");
            assert!(s.contains(&format!("{truth} shapley·mean")), "{s}");
            // The step's table: the methods by this step's gap.
            let st = FaithTarget::load(&ep, "action").unwrap().step(2);
            assert!(
                s.contains("faithfulness action · knockout · action_spread"),
                "{s}"
            );
            assert!(s.contains("step 2 · deletion curves · 4 tokens"), "{s}");
            let mut at = 0;
            // The rows the panel has room for (the rest: "+N more rows").
            for (i, m) in st.ranked().iter().enumerate().take(8) {
                let row = format!(
                    "{:>2} {:<15}{:>7.3}{:>7.3}",
                    i + 1,
                    m.key,
                    m.gap,
                    m.deletion_area
                );
                let pos = s.find(&row).unwrap_or_else(|| panic!("{row:?} in\n{s}"));
                assert!(pos > at);
                at = pos;
            }
            // The references close the table, where it has room for them (else it says how
            // many rows it left out, and F shows them all).
            assert!(
                (s.contains("random (mean)") && s.contains("exact")) || s.contains("more rows (F"),
                "{s}"
            );
            snap("compare_faith", &a);
        }
    }

    /// The screen labels what a figure labels with the same function: the share plot's axis
    /// is the view model's words on screen and in the share figure
    /// (`ShareLines::axis_label`), a heatmap's colour scale ends are `format::number` of the
    /// view model's range as the heatmap figure's colour bar (`figure::fmt_tick`), the
    /// comparison's standings are `format::standing`, the deletion figure's legend's function.
    #[test]
    fn the_screen_and_the_figures_label_alike() {
        let ep = episode::open_one(&file()).unwrap();
        let mut a = open(200, 60);
        keys(&mut a, "ll");
        settle(&mut a);
        let s = text(&a);
        let params = a.choice().params;
        let lines = a.shares_of("action", params).expect("the share lines");
        let fig = attnscope::export::share_figure(&ep, lines, 2);
        let axis = lines.axis_label();
        assert!(fig.y_desc.contains(&axis), "{} / {axis}", fig.y_desc);
        assert!(
            s.contains(&format!("FiLM: grad×input · {axis}")),
            "{axis} in\n{s}"
        );
        // The heatmap's scale row: its range's ends as the figure's colour bar writes them.
        let heat = a.heatmap("action", params).expect("the heatmap");
        let hfig =
            attnscope::export::heatmap_figure(&ep, heat, 2, attnscope::export::ramp::VIRIDIS);
        assert_eq!(hfig.range, heat.range);
        let (lo, hi) = heat.range;
        let span = (hi - lo).abs();
        for v in [lo, hi] {
            assert_eq!(
                attnscope::export::figure::fmt_tick(v, span),
                format::number(v)
            );
        }
        let scale = format!("{:>6} ", format::number(lo));
        let row = s
            .lines()
            .find(|l| l.contains(&scale) && l.contains("per step"))
            .unwrap_or_else(|| panic!("a scale row in\n{s}"));
        assert!(
            row.contains(&format!(" {}  per step", format::number(hi))),
            "{row}"
        );
        // The comparison's panels: each standing as `format::standing` words it.
        keys(&mut a, "c");
        settle(&mut a);
        let s = text(&a);
        let f = ep.faithfulness.as_ref().unwrap();
        let ranking = f.ranking("action");
        for key in ranking.iter().filter(|k| params_of(k).heads == Heads::Mean) {
            let m = f.means("action", key).unwrap();
            let rank = m.rank.map(|r| r as usize);
            let want = format::standing(rank, ranking.len(), m.gap, false);
            assert!(s.contains(&want), "{want:?} in\n{s}");
        }
    }

    /// S and D: the comparison's ranking, its panels' standings and the step's panel under the
    /// next strategy and measure, each said in the panel's title and the status line.
    #[test]
    fn s_and_d_pick_the_strategy_and_measure_on_screen() {
        let ep = episode::open_one(&file()).unwrap();
        let f = ep.faithfulness.as_ref().unwrap();
        let mut a = open(120, 40);
        keys(&mut a, "cll");
        settle(&mut a);
        assert!(text(&a).contains("faithfulness action · knockout · action_spread"));
        keys(&mut a, "S");
        settle(&mut a);
        let s = text(&a);
        assert!(
            s.contains("faithfulness action · mean_token · action_spread"),
            "{s}"
        );
        assert!(
            s.contains("faithfulness by action_spread, mean_token"),
            "{s}"
        );
        keys(&mut a, "D");
        settle(&mut a);
        let s = text(&a);
        assert!(
            s.contains("faithfulness action · mean_token · target_spread"),
            "{s}"
        );
        // The heatmaps' standings are the chosen strategy's and measure's.
        let sel = FaithSel::new("mean_token", "action", "target_spread");
        let ranking = f.ranking_in(&sel);
        let m = f.means_in(&sel, &ranking[0]).unwrap();
        let p = params_of(&ranking[0]);
        if p.heads == Heads::Mean {
            let want = format::standing(Some(1), ranking.len(), m.gap, false);
            assert!(
                s.contains(&format!("{want} {}·mean", p.method.name())),
                "{want} in\n{s}"
            );
        }
        // The step's rows: that strategy's numbers.
        let mut chosen = ep.clone();
        let cf = chosen.faithfulness.as_mut().unwrap();
        cf.choose(FaithAxis::Strategy, "mean_token").unwrap();
        cf.choose(FaithAxis::Measure, "target_spread").unwrap();
        let st = FaithTarget::load(&chosen, "action").unwrap().step(2);
        let top = st.ranked()[0];
        let row = format!("{:>2} {:<15}{:>7.3}", 1, top.key, top.gap);
        assert!(s.contains(&row), "{row:?} in\n{s}");
        // Round: knockout again after mean_frame.
        keys(&mut a, "SS");
        settle(&mut a);
        assert!(text(&a).contains("faithfulness action · knockout · target_spread"));
    }

    /// F shows the panel alone (where the heatmaps leave no room, at 80x24), and back.
    #[test]
    fn f_shows_the_faithfulness_panel_alone() {
        let mut a = open(80, 24);
        keys(&mut a, "c");
        settle(&mut a);
        let s = text(&a);
        assert!(
            s.contains("#1/13 gap") && !s.contains("at this step"),
            "{s}"
        );
        keys(&mut a, "F");
        settle(&mut a);
        let s = text(&a);
        assert!(
            s.contains("at this step") && !s.contains("#1/13 gap"),
            "{s}"
        );
        snap("faith_full", &a);
        keys(&mut a, "F");
        assert!(text(&a).contains("#1/13 gap"));
        // From the inspector, F goes straight to it.
        keys(&mut a, "<esc>F");
        settle(&mut a);
        assert!(text(&a).contains("at this step"));
    }

    /// A start layer the evaluation did not use: the panel says its numbers are not of the
    /// map on screen.
    #[test]
    fn parameters_the_evaluation_did_not_use_are_said() {
        let mut a = open(120, 40);
        keys(&mut a, "}F");
        settle(&mut a);
        let s = text(&a);
        assert!(s.contains("not evaluated at start layer 1"), "{s}");
    }

    /// The modality panel has the FiLM share as a line of its own, "lang via FiLM", with the
    /// step's value from steps/film/<target>/share.
    #[test]
    fn the_modality_panel_has_lang_via_film() {
        let ep = episode::open_one(&file()).unwrap();
        let film = faith::film_share(&ep, "action").unwrap();
        let mut a = open(120, 40);
        keys(&mut a, "lll");
        settle(&mut a);
        let s = text(&a);
        let line = s
            .lines()
            .find(|l| l.contains("lang via FiLM"))
            .unwrap_or_else(|| panic!("{s}"));
        let want = attnscope::analysis::views::format::number(film[3]);
        assert!(line.contains(&want), "{line} / {want}");
        assert!(s.contains("FiLM: grad×input"));
    }

    /// An episode without the group: F says how to make one.
    #[test]
    fn without_an_evaluation_f_says_how_to_make_one() {
        let ep = episode::open_one(&format!(
            "{}/tests/fixtures/spatial/spatial.h5",
            env!("CARGO_MANIFEST_DIR")
        ))
        .unwrap();
        let mut a = app(vec![ep], 120, 40);
        keys(&mut a, "<enter>F");
        settle(&mut a);
        let s = text(&a);
        assert!(s.contains("no faithfulness evaluation"), "{s}");
        let _ = screen(&a);
    }

    fn snap(name: &str, a: &attnscope::tui::App) {
        let (w, h) = (a.area().width, a.area().height);
        insta::assert_snapshot!(format!("{name}_{w}x{h}"), screen(a));
    }
}

/// Export writes the step's curves figure per target and the step's table in its text and
/// JSON, the numbers the file holds.
#[test]
fn export_writes_the_curves_and_the_table() {
    let dir = std::env::temp_dir().join(format!("attnscope-faith-export-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let o = run(&[
        "export",
        &file(),
        "--step",
        "2",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ep = episode::open_one(&file()).unwrap();
    let st = FaithTarget::load(&ep, "action").unwrap().step(2);
    // The figure: every method's line is drawn (its legend colour appears in the plot).
    let img = image::open(dir.join("faithfulness_action_step0002.png"))
        .unwrap()
        .to_rgb8();
    assert!(img.width() >= 900 && img.height() >= 400);
    let plot_w = img.width() - 190;
    for (d, m) in st.methods.iter().enumerate() {
        // Lines hidden under an identical curve drawn later are not required to show.
        let hidden = st.methods[d + 1..].iter().any(|o| o.deletion == m.deletion);
        if hidden {
            continue;
        }
        let c = attnscope::export::ramp::line_colour(d);
        let n = img
            .enumerate_pixels()
            .filter(|(x, _, p)| *x < plot_w && p.0 == [c.0, c.1, c.2])
            .count();
        assert!(n > 50, "{}: {n} pixels of its colour", m.key);
    }
    let json: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("step0002.json")).unwrap()).unwrap();
    let f = &json["faithfulness"][0];
    assert_eq!(f["target"], "action");
    let raw = f["methods"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["key"] == "raw")
        .unwrap();
    assert_eq!(raw["gap"].as_f64(), Some(st.method("raw").unwrap().gap));
    let text = std::fs::read_to_string(dir.join("step0002.txt")).unwrap();
    let first = st.ranked()[0];
    assert!(
        text.contains(&format!(
            "1     {:<20} {:>10.6}",
            first.key, first.deletion_area
        )),
        "{text}"
    );
    assert!(text.contains("shapley values (exact)"));
    assert!(
        text.contains("## faithfulness of action (strategy knockout, measure action_spread:"),
        "{text}"
    );
    // The Shapley values are a readout row of the step, as `relevancy --method shapley`.
    assert!(text
        .lines()
        .any(|l| l.starts_with("action             shapley")));
    let _ = std::fs::remove_dir_all(&dir);
    // --strategy / --measure: the step's table and figure are theirs, and say so.
    let o = run(&[
        "export",
        &file(),
        "--step",
        "2",
        "--strategy",
        "mean_frame",
        "--measure",
        "target_spread",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut chosen = ep.clone();
    let cf = chosen.faithfulness.as_mut().unwrap();
    cf.choose(FaithAxis::Strategy, "mean_frame").unwrap();
    cf.choose(FaithAxis::Measure, "target_spread").unwrap();
    let st = FaithTarget::load(&chosen, "action").unwrap().step(2);
    let fig = attnscope::export::faithfulness_figure(&chosen, &st);
    assert!(
        fig.title.contains("mean_frame, target_spread"),
        "{}",
        fig.title
    );
    assert!(
        fig.y_desc.starts_with("target_spread: |y_k - y_0| / s_y"),
        "{}",
        fig.y_desc
    );
    assert!(fig.x_desc.contains("replaced"), "{}", fig.x_desc);
    let text = std::fs::read_to_string(dir.join("step0002.txt")).unwrap();
    assert!(
        text.contains("## faithfulness of action (strategy mean_frame, measure target_spread:"),
        "{text}"
    );
    let first = st.ranked()[0];
    assert!(
        text.contains(&format!(
            "1     {:<20} {:>10.6}",
            first.key, first.deletion_area
        )),
        "{text}"
    );
    let _ = std::fs::remove_dir_all(&dir);
    // One the file lacks, or a file without an evaluation: a usage error naming it.
    let o = run(&[
        "export",
        &file(),
        "--strategy",
        "ablation",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no strategy \"ablation\""));
    let spatial = format!(
        "{}/tests/fixtures/spatial/spatial.h5",
        env!("CARGO_MANIFEST_DIR")
    );
    let o = run(&[
        "export",
        &spatial,
        "--measure",
        "target_spread",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no faithfulness group"));
    assert!(!dir.exists());
}

/// The figure's legend words each map's standing with the one label function the screen uses
/// (`views::format::standing`): the step's rank out of the step's ranked maps and its gap, the
/// Shapley values as the ground truth; the random orders' area by `format::number`.
#[test]
fn the_deletion_figure_labels_come_from_the_format_module() {
    use attnscope::analysis::views::format;
    let ep = episode::open_one(&file()).unwrap();
    let st = FaithTarget::load(&ep, "action").unwrap().step(3);
    let fig = attnscope::export::faithfulness_figure(&ep, &st);
    let ranked = st.ranked();
    assert!(ranked.len() > 2, "{}", ranked.len());
    for (i, m) in ranked.iter().enumerate() {
        let want = format!(
            "{} {}",
            m.key,
            format::standing(Some(i + 1), ranked.len(), m.gap, false)
        );
        assert!(fig.names.contains(&want), "{want:?} not in {:?}", fig.names);
        assert!(want.contains(&format!("#{}/{} gap ", i + 1, ranked.len())));
    }
    let sh = st.method(SHAPLEY).unwrap();
    let truth = format!("{SHAPLEY} ground truth {}", format::gap_label(sh.gap));
    assert!(
        fig.names.contains(&truth),
        "{truth:?} not in {:?}",
        fig.names
    );
    let r = st.random.as_ref().unwrap();
    let random = format!("random (mean) area {}", format::number(r.area_mean));
    assert_eq!(fig.names.last(), Some(&random));
}

/// The share plot's axis is said in the figure as the view model words it
/// (`ShareLines::axis_label`, which the screen's panel title takes too).
#[test]
fn the_share_figure_says_the_axis_of_the_view_model() {
    let ep = episode::open_one(&file()).unwrap();
    let tl = analysis::timeline(&ep, "action", &Params::default(), |_, _| true)
        .unwrap()
        .unwrap();
    let film = faith::film_share(&ep, "action").unwrap();
    let lines = analysis::views::ShareLines::new(&ep, &tl)
        .unwrap()
        .with_film(Some(film));
    let fig = attnscope::export::share_figure(&ep, &lines, 2);
    let axis = lines.axis_label();
    assert!(axis.starts_with("axis ") && axis.contains('–'), "{axis}");
    assert_eq!(fig.y_desc, format!("share of the readout row ({axis})"));
}

/// The study over a directory (`attnscope faithfulness DIR --format json`) against the recorder's
/// own study of the same files (python/attnscope_recorder/faith/study.py, written apart, drawing
/// the same bootstrap resamples): every cell's mean, interval, counts and rank, the strategies'
/// Kendall's tau, the sanity check's cells.
#[test]
fn the_study_agrees_with_the_recorders_study() {
    let dir = format!(
        "{}/tests/fixtures/faithfulness/study",
        env!("CARGO_MANIFEST_DIR")
    );
    let o = run(&["faithfulness", &dir, "--format", "json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rust: Value = serde_json::from_slice(&o.stdout).unwrap();
    let script = format!(
        "import json, sys\nsys.path.insert(0, {:?})\nfrom attnscope_recorder.faith import study\n\
         print(json.dumps(study.study([{dir:?}])))\n",
        format!("{}/python", env!("CARGO_MANIFEST_DIR"))
    );
    let py = Command::new(python::python())
        .args(["-c", &script])
        .output()
        .unwrap();
    assert!(
        py.status.success(),
        "{}",
        String::from_utf8_lossy(&py.stderr)
    );
    // Python writes NaN as NaN; serde_json reads it as no number: compare as text first.
    let text = String::from_utf8(py.stdout).unwrap().replace("NaN", "null");
    let want: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(rust["episodes"], 4);
    assert_eq!(rust["episodes"], want["episodes"]);
    assert_eq!(rust["tasks"], want["tasks"]);
    assert_eq!(rust["strategies"], want["strategies"]);
    let num = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
    let same = |a: &Value, b: &Value, what: &str| {
        let (x, y) = (num(a), num(b));
        assert!(
            (x.is_nan() && y.is_nan()) || (x - y).abs() <= 1e-12 * (1.0 + y.abs()),
            "{what}: {x} vs {y}"
        );
    };
    let key = |c: &Value| {
        format!(
            "{}/{}/{}/{}/{}",
            c["strategy"], c["target"], c["measure"], c["key"], c["scope"]
        )
    };
    let cells = rust["cells"].as_array().unwrap();
    let wcells = want["cells"].as_array().unwrap();
    assert_eq!(cells.len(), wcells.len());
    assert!(cells.len() >= 2 * 2 * 4 * 14 * 3, "{}", cells.len());
    for w in wcells {
        let k = key(w);
        let c = cells
            .iter()
            .find(|c| key(c) == k)
            .unwrap_or_else(|| panic!("{k}"));
        for stat in [
            "gap",
            "deletion_area",
            "vs_random",
            "spearman",
            "gap_min",
            "gap_max",
        ] {
            for part in ["mean", "lo", "hi"] {
                same(
                    &c[stat][part],
                    &w[stat][part],
                    &format!("{k} {stat} {part}"),
                );
            }
            assert_eq!(c[stat]["n"], w[stat]["n"], "{k} {stat}");
        }
        for field in ["episodes", "tie_steps", "steps", "rank"] {
            assert_eq!(c[field], w[field], "{k} {field}");
        }
    }
    let ag = rust["agreement"].as_array().unwrap();
    let wag = want["agreement"].as_array().unwrap();
    assert_eq!(ag.len(), wag.len());
    for (a, w) in ag.iter().zip(wag) {
        assert_eq!(
            (&a["a"], &a["b"], &a["target"]),
            (&w["a"], &w["b"], &w["target"])
        );
        same(&a["tau"], &w["tau"], "tau");
        for part in ["mean", "lo", "hi"] {
            same(
                &a["tau_episodes"][part],
                &w["tau_episodes"][part],
                "tau_episodes",
            );
        }
    }
    assert_eq!(
        rust["sanity"].as_array().unwrap().len(),
        want["sanity"].as_array().unwrap().len()
    );
    assert!(!rust["sanity"].as_array().unwrap().is_empty());
    // The table says what the files' default measure is, and what holds across strategies.
    let o = run(&["faithfulness", &dir]);
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(
        text.contains("faithfulness study: 4 episodes (study_task0: 2, study_task1: 2)"),
        "{text}"
    );
    assert!(
        text.contains("measure action_spread") && text.contains("holds across strategies"),
        "{text}"
    );
    assert!(
        text.contains("Kendall's tau knockout vs mean_token") && text.contains("sanity check"),
        "{text}"
    );
    // A step is one episode's: refused for a study.
    let o = run(&["faithfulness", &dir, "--step", "1"]);
    assert_eq!(o.status.code(), Some(2));
}
