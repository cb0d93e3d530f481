//! An episode as the recorder writes BAKU with history (FORMAT.md `steps/token_mask`), with
//! target values, a recorder warning and an action chunk (`tests/fixtures/history/`, written
//! by `tests/fixtures/make_history_episode.py`).

use std::path::PathBuf;
use std::process::Command;

use attnscope::analysis::views::{Heatmap, Rows};
use attnscope::analysis::{self, Normalisation};
use attnscope::episode::{self, StepAttn};
use attnscope::relevancy::{self, Params};
use ndarray::{Array4, Axis};
use serde_json::Value;

fn file() -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/history/baku_history.h5")
        .to_string_lossy()
        .into_owned()
}

fn run(args: &[&str]) -> Value {
    let o = Command::new(env!("CARGO_BIN_EXE_attnscope"))
        .args(args)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

/// The window fills oldest first: step 0 has lang and the newest group, step 1 two groups,
/// then all three.
#[test]
fn the_token_mask_is_read_and_says_which_tokens_each_step_has() {
    let ep = episode::open_one(&file()).unwrap();
    let n = ep.tokens.as_ref().unwrap().len();
    assert_eq!(n, 13);
    let present = |t: usize| (0..n).filter(|&i| ep.has_token(t, i)).collect::<Vec<_>>();
    assert_eq!(present(0), [0, 9, 10, 11, 12]);
    assert_eq!(present(1), [0, 5, 6, 7, 8, 9, 10, 11, 12]);
    assert_eq!(present(2).len(), 13);
    assert_eq!(
        analysis::token_labels(&ep)[1..5],
        [
            "agentview[-2]",
            "eye_in_hand[-2]",
            "proprio[-2]",
            "action[-2]"
        ]
    );
}

/// FORMAT.md: absent tokens have zero rows and columns, so the relevancy of the full window
/// equals, on the tokens a step has, the relevancy of those tokens alone, and is 0 elsewhere.
#[test]
fn relevancy_over_the_full_window_equals_the_steps_own_tokens_alone() {
    let ep = episode::open_one(&file()).unwrap();
    let n = 13;
    for t in 0..ep.steps {
        let keep: Vec<usize> = (0..n).filter(|&i| ep.has_token(t, i)).collect();
        for method in relevancy::Method::ALL {
            let params = Params {
                method,
                ..Params::default()
            };
            let full = analysis::step_row(&ep, t, "action", &params).unwrap();
            let tensors = ep.read_step(t, Some("action")).unwrap();
            let cut = |a: &StepAttn| -> Array4<f64> {
                let StepAttn::SelfAttn(a) = a else { panic!() };
                a.select(Axis(2), &keep).select(Axis(3), &keep)
            };
            let (a, g) = (cut(&tensors.attn), cut(tensors.grad.as_ref().unwrap()));
            let mut own =
                relevancy::self_attn_row(a.view(), Some(g.view()), &params, keep.len() - 1)
                    .unwrap();
            own[keep.len() - 1] = 0.0;
            for i in 0..n {
                let want = keep
                    .iter()
                    .position(|&k| k == i)
                    .map(|j| own[j])
                    .unwrap_or(0.0);
                assert!(
                    (full[i] - want).abs() <= 1e-12 * want.abs().max(1.0),
                    "step {t} {} token {i}: {} vs {want}",
                    method.name(),
                    full[i]
                );
            }
        }
    }
}

#[test]
fn the_heatmap_draws_absent_tokens_as_absent() {
    let ep = episode::open_one(&file()).unwrap();
    let timeline = analysis::timeline(&ep, "action", &Params::default(), |_, _| true)
        .unwrap()
        .unwrap();
    let map = Heatmap::new(&ep, &timeline, Normalisation::PerStep, Rows::Tokens);
    assert!(map.is_absent(0, 1) && map.is_absent(1, 4) && !map.is_absent(1, 5));
    assert!(!map.is_absent(0, 0) && !map.is_absent(0, 12));
    assert!((0..13).all(|i| !map.is_absent(3, i)));
}

#[test]
fn info_lists_the_warning_the_target_values_and_the_chunk() {
    let v = run(&["info", &file(), "--json"]);
    let e = &v[0];
    assert_eq!(e["warnings"][0]["target"], "action_features");
    assert!(e["warnings"][0]["warning"]
        .as_str()
        .unwrap()
        .starts_with("constant over the episode"));
    let series = e["series"].as_array().unwrap();
    let find = |name: &str| series.iter().find(|s| s["name"] == name).cloned();
    let chunk = find("action_chunk").expect("action_chunk listed");
    assert_eq!(
        (chunk["rows"].as_u64(), chunk["width"].as_u64()),
        (Some(10), Some(7))
    );
    assert_eq!(find("target/action").unwrap()["width"], 1);
    let ep = episode::open_one(&file()).unwrap();
    let s = ep.read_series("target/action_features").unwrap();
    assert!(s.data.iter().all(|&x| x == 16.0));
    let chunk = ep.read_series("action_chunk").unwrap();
    assert_eq!(chunk.data.dim(), (6, 70));
    assert_eq!(
        chunk.info.columns[6], "gripper",
        "the executed action's names"
    );
}

#[test]
fn relevancy_json_names_the_absent_tokens_and_the_text_dashes_them() {
    let v = run(&["relevancy", &file(), "--json", "--step", "0", "--step", "3"]);
    assert_eq!(
        v["steps"][0]["absent"],
        serde_json::json!([1, 2, 3, 4, 5, 6, 7, 8])
    );
    assert!(v["steps"][1].get("absent").is_none());
    let o = Command::new(env!("CARGO_BIN_EXE_attnscope"))
        .args(["relevancy", &file(), "--step", "0"])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    let row = text.lines().last().unwrap();
    assert_eq!(
        row.split_whitespace().filter(|c| *c == "-").count(),
        8,
        "{text}"
    );
}
