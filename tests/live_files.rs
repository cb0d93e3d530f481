//! Issue 13: files a recorder still writes. A file held open by an h5py writer in SWMR mode is
//! read through HDF5's SWMR read mode; the app notices a file that changed on disk by itself.
#![allow(clippy::result_large_err)] // EpisodeError is rich by design (as in the library)

#[path = "common/fixtures.rs"]
mod fixtures;
#[path = "common/python.rs"]
mod python;

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};

/// Writes a 3-step episode with h5py, switches to SWMR mode, says "ready" and holds the file
/// open until its stdin closes.
const WRITER: &str = r#"
import sys, h5py, numpy as np
f = h5py.File(sys.argv[1], "w", libver="latest")
f.attrs["format"] = "attnscope.episode"; f.attrs["format_version"] = 1
t = f.create_group("tokens")
t.create_dataset("label", data=np.array(["lang", "agentview", "action"], dtype=h5py.string_dtype()))
t.attrs["readout"] = 2
a = np.full((3, 1, 1, 3, 3), 1 / 3, np.float32)
f.create_dataset("steps/attn/self", data=a, maxshape=(None, 1, 1, 3, 3), chunks=(1, 1, 1, 3, 3))
f.swmr_mode = True
f.flush()
print("ready", flush=True)
sys.stdin.read()
f.close()
"#;

#[test]
fn a_file_an_h5py_writer_holds_in_swmr_mode_opens() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("live.h5");
    let mut child = Command::new(python::python())
        .args(["-c", WRITER, path.to_str().unwrap()])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("python");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert_eq!(line.trim(), "ready");
    let opened = attnscope::episode::open_one(&path.to_string_lossy());
    let result = opened.and_then(|ep| ep.read_step(2, None).map(|s| (ep.steps, s.n_tokens)));
    drop(child.stdin.take().map(|mut s| s.write_all(b"")));
    let _ = child.wait();
    let (steps, n) = result.expect("a file held open by a SWMR writer is read");
    assert_eq!((steps, n), (3, 3));
}

/// The app polls the open episode's file: a change on disk is said on the status line, before
/// any read fails.
#[test]
fn the_app_says_when_the_open_file_changed_on_disk() {
    use attnscope::tui::{self, AppConfig, ColorDepth, Keymap, Theme};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.h5");
    std::fs::copy(fixtures::path("episodes/baku_small.h5"), &path).unwrap();
    let ep = attnscope::episode::open_one(&path.to_string_lossy()).unwrap();
    let opener = |a: &str| -> Result<Vec<attnscope::episode::Episode>, tui::OpenError> {
        Ok(attnscope::episode::open(a)?)
    };
    let mut a = tui::App::new(
        vec![ep],
        AppConfig {
            theme: Theme::builtin("dark", ColorDepth::TrueColor).unwrap(),
            keymap: Keymap::default(),
            picker: None,
            graphics: "none".into(),
            opener: Box::new(opener),
            saver: Box::new(tui::NoSaver),
            unreadable: Vec::new(),
        },
        ratatui::layout::Rect::new(0, 0, 120, 40),
    );
    let now = std::time::Instant::now();
    a.tick(now + std::time::Duration::from_secs(3));
    assert!(!a.status().unwrap_or("").contains("changed on disk"));
    // Append a byte: size and mtime change.
    std::fs::OpenOptions::new()
        .append(true)
        .open(&path)
        .unwrap()
        .write_all(b"x")
        .unwrap();
    a.tick(now + std::time::Duration::from_secs(6));
    let s = a.status().map(str::to_string).unwrap_or_default();
    assert!(
        s.contains("changed on disk") && s.contains("r to reload"),
        "{s}"
    );
}
