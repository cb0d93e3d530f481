//! `attnscope print`: the inspector's screen once, plain when asked (or not a terminal), with
//! truecolor SGR sequences when asked, the same characters either way.

use std::process::Command;

fn print(args: &[&str], envs: &[(&str, &str)]) -> (Option<i32>, String, String) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_attnscope"));
    c.arg("print").args(args);
    for (k, v) in envs {
        c.env(k, v);
    }
    let o = c.output().expect("run attnscope");
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[path = "common/fixtures.rs"]
mod fixtures;
use fixtures::episode as fixture;

/// Removes SGR sequences.
fn strip(s: &str) -> String {
    let mut out = String::new();
    let mut it = s.chars().peekable();
    while let Some(c) = it.next() {
        if c == '\x1b' && it.peek() == Some(&'[') {
            for d in it.by_ref() {
                if d == 'm' {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

#[test]
fn plain_print_is_the_screen_at_the_step() {
    let f = fixture("baku_small.h5");
    let (code, out, err) = print(
        &[&f, "--step", "5", "--width", "140", "--height", "44"],
        &[],
    );
    assert_eq!(code, Some(0), "{err}");
    // Not a terminal: no escapes at all.
    assert!(!out.contains('\x1b'), "escapes in plain output");
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), 44);
    assert!(lines.iter().all(|l| l.chars().count() <= 140));
    assert!(out.contains("step    5/11"), "{out}");
    assert!(out.contains("KITCHEN_SCENE3_turn_on_the_stove"));
    assert!(out.contains("action_features"));
    assert!(out.contains("modality relevance"));
    // Without colour the heatmap is drawn as a glyph ramp: its legend shows.
    assert!(out.contains(".::-=+*##%@"), "{out}");
}

#[test]
fn colour_print_has_truecolor_and_the_same_characters() {
    let f = fixture("baku_small.h5");
    let args = [&f[..], "--step", "5", "--width", "140", "--height", "44"];
    let (code, coloured, _) = print(
        &[&args[..], &["--color", "always", "--theme", "viridis"]].concat(),
        &[("COLORTERM", "truecolor")],
    );
    assert_eq!(code, Some(0));
    assert!(coloured.contains("\x1b[0;38;2;"), "no truecolor sequences");
    assert!(
        coloured.lines().all(|l| l.ends_with("\x1b[0m")),
        "lines end reset"
    );
    let c = strip(&coloured);
    let lines: Vec<&str> = c.lines().collect();
    assert_eq!(lines.len(), 44);
    assert!(lines.iter().all(|l| l.chars().count() <= 140));
    assert!(c.contains("step    5/11"));
    // The heatmap rows are coloured cells: backgrounds in truecolor on the token rows.
    let lang_row = coloured
        .lines()
        .find(|l| strip(l).contains("          lang "))
        .expect("the heatmap's lang row");
    assert!(lang_row.matches(";48;2;").count() >= 5, "{lang_row:?}");
    // 256 colours where COLORTERM does not say truecolor.
    let (_, c256, _) = print(
        &[&args[..], &["--color", "always"]].concat(),
        &[("COLORTERM", "")],
    );
    assert!(
        c256.contains(";38;5;") && !c256.contains("38;2;"),
        "expected 256-colour SGR"
    );
}

#[test]
fn print_of_a_demo_and_bad_requests() {
    let demo = format!(
        "{}#demo_1",
        fixture("KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5")
    );
    let (code, out, err) = print(
        &[&demo, "--step", "3", "--width", "120", "--height", "40"],
        &[],
    );
    assert_eq!(code, Some(0), "{err}");
    assert!(out.contains("put the black bowl on the plate"), "{out}");
    assert!(out.contains("step    3/10"), "{out}");
    let (code, _, err) = print(&[&fixture("baku_small.h5"), "--step", "99"], &[]);
    assert_eq!(code, Some(2));
    assert!(
        err.contains("step 99 out of range (valid: 0..=11)"),
        "{err}"
    );
    let (code, _, err) = print(&[&fixture("../bad/truncated.h5")], &[]);
    assert_eq!(code, Some(1));
    assert!(err.contains("truncated"), "{err}");
}

/// `--method` and `--heads` set the screen's parameters (as the app's own action), so the
/// heatmaps and the header show the map asked for.
#[test]
fn print_shows_the_method_and_heads_asked_for() {
    let f = fixture("baku_small.h5");
    let (code, out, err) = print(
        &[
            &f, "--step", "5", "--width", "140", "--height", "44", "--method", "rollout",
            "--heads", "max",
        ],
        &[],
    );
    assert_eq!(code, Some(0), "{err}");
    assert!(out.contains("action → rollout·max"), "{out}");
    assert!(out.contains("action_features → rollout·max"), "{out}");
    assert!(out.contains("method rollout"), "{out}");
}
