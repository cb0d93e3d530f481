//! The real binary in tmux: start `attnscope open <fixture>`, send keys, capture the pane,
//! check that the step and the panels change, and that `q` leaves the shell usable.
//! Skipped (with a message) where tmux is not installed, except under CI (`CI` set), where
//! a missing tmux fails: scripts/test installs it.

use std::process::{Command, Output};
use std::time::{Duration, Instant};

struct Tmux {
    socket: String,
}

impl Tmux {
    fn run(&self, args: &[&str]) -> Output {
        Command::new("tmux")
            .arg("-L")
            .arg(&self.socket)
            .arg("-f")
            .arg("/dev/null")
            .args(args)
            .output()
            .expect("tmux runs")
    }
    fn send(&self, keys: &[&str]) {
        let mut args = vec!["send-keys", "-t", "e2e"];
        args.extend_from_slice(keys);
        assert!(self.run(&args).status.success());
    }
    fn capture(&self) -> String {
        let o = self.run(&["capture-pane", "-p", "-t", "e2e"]);
        String::from_utf8_lossy(&o.stdout).into_owned()
    }
    /// Waits until the pane shows `what`, and returns the pane.
    fn wait_for(&self, what: &str) -> String {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let pane = self.capture();
            if pane.contains(what) {
                return pane;
            }
            if Instant::now() > deadline {
                panic!("timed out waiting for {what:?}; the pane shows:\n{pane}");
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Tmux {
    /// Waits until the pane no longer shows `what`.
    fn wait_gone(&self, what: &str) {
        let deadline = Instant::now() + Duration::from_secs(30);
        while self.capture().contains(what) {
            if Instant::now() > deadline {
                panic!(
                    "timed out waiting for {what:?} to go; the pane shows:\n{}",
                    self.capture()
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = self.run(&["kill-server"]);
    }
}

/// Whether tmux can run here; under CI its absence is a failure.
fn have_tmux() -> bool {
    if Command::new("tmux").arg("-V").output().is_ok() {
        return true;
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "tmux is not installed (scripts/test installs it)"
    );
    eprintln!("skipping the tmux end-to-end test: tmux is not installed");
    false
}

/// A shell in a fresh tmux server, waiting at its prompt.
fn shell(w: u16, h: u16) -> Tmux {
    let t = Tmux {
        socket: format!(
            "attnscope-e2e-{}-{}",
            std::process::id(),
            std::thread::current()
                .name()
                .unwrap_or("t")
                .replace(':', "_")
        ),
    };
    let started = t.run(&[
        "new-session",
        "-d",
        "-s",
        "e2e",
        "-x",
        &w.to_string(),
        "-y",
        &h.to_string(),
        "env PS1='e2e$ ' TERM=xterm-256color sh",
    ]);
    assert!(started.status.success(), "{started:?}");
    t.wait_for("e2e$");
    t
}

/// `s` writes the export module's files for the current step into `--out`; `demo` opens the
/// bundled samples.
#[test]
fn s_saves_the_current_step_and_demo_opens_the_samples() {
    if !have_tmux() {
        return;
    }
    let bin = env!("CARGO_BIN_EXE_attnscope");
    let fixture = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/episodes/baku_small.h5"
    );
    let out = tempfile::tempdir().unwrap();
    let t = shell(120, 40);
    t.send(&[
        &format!(
            "'{bin}' open --graphics none --out '{}' '{fixture}'",
            out.path().display()
        ),
        "Enter",
    ]);
    t.wait_for("step    0/");
    t.send(&["7", "Enter"]);
    t.wait_for("step    7/");
    t.send(&["s"]);
    t.wait_for("9 files in");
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
    t.wait_for("e2e$");
    t.send(&[&format!("'{bin}' demo --graphics none"), "Enter"]);
    let pane = t.wait_for("4/4 shown");
    assert!(pane.contains("KITCHEN_SCENE3_turn_on_the_stove"), "{pane}");
    t.send(&["q"]);
    t.wait_for("e2e$");
}

#[test]
fn the_binary_steps_switches_views_and_quits_cleanly() {
    if !have_tmux() {
        return;
    }
    let bin = env!("CARGO_BIN_EXE_attnscope");
    let fixture = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/episodes/baku_small.h5"
    );
    let t = shell(120, 40);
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
    let back = t.wait_for("e2e$");
    assert!(
        !back.contains("modality relevance"),
        "the alternate screen is left: {back}"
    );
    // The shell is usable: it echoes what it is given.
    t.send(&["echo usable-$((40+2))", "Enter"]);
    t.wait_for("usable-42");
}
