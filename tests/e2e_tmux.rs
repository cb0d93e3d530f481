//! The real binary in tmux: start `attnscope open <fixture>`, send keys, capture the pane,
//! check that the step and the panels change, and that `q` leaves the shell usable.
//! Skipped (with a message) where tmux is not installed, except under CI (`CI` set), where
//! a missing tmux fails: scripts/test installs it.

#[path = "common/tmux.rs"]
mod tmux;

use std::time::Duration;

use tmux::{shell, Tmux};

/// The binary on the small BAKU fixture, `s` saving into `out`, at its first screen; the
/// shell prints `EXIT=<status>` when it ends.
fn open_saving_to(name: &str, out: &std::path::Path) -> Tmux {
    let bin = env!("CARGO_BIN_EXE_attnscope");
    let fixture = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/episodes/baku_small.h5"
    );
    let t = start(name, 120, 40);
    t.send(&[
        &format!(
            "'{bin}' open --graphics none --out '{}' '{fixture}'; echo EXIT=$?",
            out.display()
        ),
        "Enter",
    ]);
    t.wait_for("step    0/");
    t
}

/// A shell in a fresh tmux server, waiting at its prompt.
fn start(name: &str, w: u16, h: u16) -> Tmux {
    Tmux::start(name, w, h, &shell())
}

/// `s` writes the export module's files for the current step into `--out`; `demo` opens the
/// bundled samples.
#[test]
fn s_saves_the_current_step_and_demo_opens_the_samples() {
    if !tmux::available() {
        return;
    }
    let bin = env!("CARGO_BIN_EXE_attnscope");
    let out = tempfile::tempdir().unwrap();
    let t = open_saving_to("e2e-save", out.path());
    t.send(&["7", "Enter"]);
    t.wait_for("step    7/");
    t.send(&["s"]);
    t.wait_for("11 files in");
    let mut names: Vec<String> = std::fs::read_dir(out.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert!(names.contains(&"step0007.txt".to_string()), "{names:?}");
    assert!(
        names.contains(&"heatmap_action_chefer_mean_step0007.png".to_string()),
        "{names:?}"
    );
    t.send(&["q"]);
    t.wait_gone("11 files in");
    t.assert_shell_usable();
    t.send(&[&format!("'{bin}' demo --graphics none"), "Enter"]);
    let n = std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/samples"))
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .is_ok_and(|e| e.path().extension().is_some_and(|x| x == "h5"))
        })
        .count();
    let shown = format!("{n}/{n} shown");
    let pane = t.wait_for(&shown);
    assert!(pane.contains("KITCHEN_SCENE3_turn_on_the_stove"), "{pane}");
    // Files are named relative to the directory they share, said in the title: the untrained
    // policy's sample is told apart from the trained one's on the same task by its name.
    assert!(
        pane.contains("episodes in ") && pane.contains("samples/ "),
        "{pane}"
    );
    assert!(pane.contains(" untrained-libero_90-"), "{pane}");
    t.send(&["q"]);
    t.wait_gone(&shown);
    t.assert_shell_usable();
}

#[test]
fn the_binary_steps_switches_views_and_quits_cleanly() {
    if !tmux::available() {
        return;
    }
    let bin = env!("CARGO_BIN_EXE_attnscope");
    let fixture = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/episodes/baku_small.h5"
    );
    let t = start("e2e-main", 120, 40);
    // auto: the graphics query must fall back within its timeout, whatever tmux answers.
    t.send(&[
        &format!("'{bin}' open --graphics auto '{fixture}'"),
        "Enter",
    ]);
    let first = t.wait_for("step    0/");
    assert!(first.contains("attnscope"), "{first}");
    assert!(first.contains("modality relevance"), "{first}");
    assert!(first.contains("method chefer"), "{first}");

    t.send(&["l", "l", "l"]);
    t.wait_for("step    3/");
    // The fixture has 12 steps: ten on stops at the last.
    t.send(&["L"]);
    t.wait_for("step   11/");
    t.send(&["5", "Enter"]);
    t.wait_for("step    5/");

    t.send(&["m"]);
    t.wait_for("method raw");
    t.send(&["a"]);
    let attn = t.wait_for("row = query, column = key");
    assert!(attn.contains("attention"), "{attn}");
    // An escape followed at once by a key reads as alt-key: wait for each to land.
    t.send(&["Escape"]);
    t.wait_for("modality relevance");
    std::thread::sleep(Duration::from_millis(200));
    t.send(&["?"]);
    t.wait_for("help: every key");
    t.send(&["Escape"]);
    t.wait_gone("help: every key");
    std::thread::sleep(Duration::from_millis(200));

    t.send(&["q"]);
    t.wait_gone("modality relevance");
    t.assert_shell_usable();
}

/// `s` then `q` at once: quitting waits for the save, so every file is there and whole.
#[test]
fn quitting_right_after_s_keeps_the_files_whole() {
    if !tmux::available() {
        return;
    }
    let out = tempfile::tempdir().unwrap();
    let t = open_saving_to("e2e-save-quit", out.path());
    t.send(&["s", "q"]);
    let pane = t.wait_for("EXIT=0");
    assert!(!pane.contains("modality relevance"), "{pane}");
    let files: Vec<std::path::PathBuf> = std::fs::read_dir(out.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(files.len(), 11, "{files:?}");
    for f in &files {
        if f.extension().is_some_and(|e| e == "png") {
            image::open(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        } else {
            let text = std::fs::read_to_string(f).unwrap();
            assert!(!text.is_empty(), "{}", f.display());
        }
    }
    t.assert_shell_usable();
}
