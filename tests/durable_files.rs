//! Issue 21: files the recorder's durable writer leaves when its episode did not finish
//! (tests/fixtures/make_durable.py writes them with the recorder's own writer, each from the same
//! seeded steps): each opens with the steps it holds whole (as many as h5py's `readable_steps`
//! counts), each step equal to the finished recording's, says why it stops, and has the
//! targets' warnings the writer would have written.
#![allow(clippy::result_large_err)] // EpisodeError is rich by design (as in the library)

#[path = "common/fixtures.rs"]
mod fixtures;
#[path = "common/python.rs"]
mod python;

use std::path::PathBuf;
use std::process::Command;

use attnscope::episode::{self, Episode, WriterState};

fn fixture(name: &str) -> PathBuf {
    fixtures::path(&format!("durable/{name}"))
}

fn expect() -> serde_json::Value {
    let text = std::fs::read_to_string(fixture("durable.expect.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn open(p: &std::path::Path) -> Episode {
    episode::open_one(&p.to_string_lossy()).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn warnings(ep: &Episode) -> serde_json::Value {
    let mut m = serde_json::Map::new();
    for t in &ep.targets {
        if let Some(w) = &t.warning {
            m.insert(t.name.clone(), w.clone().into());
        }
    }
    m.into()
}

#[test]
fn each_file_opens_with_the_steps_it_holds_whole_and_says_why_it_stops() {
    let ex = expect();
    // Finished: as any file.
    let c = open(&fixture("complete.h5"));
    assert_eq!(c.steps, 14);
    assert!(c.is_complete() && !c.is_live());
    assert_eq!(warnings(&c), ex["complete.h5"]["warnings"]);

    // An exception: the writer's words, its warnings, every step it wrote.
    let s = open(&fixture("stopped.h5"));
    let e = &ex["stopped.h5"];
    assert_eq!(s.steps as u64, e["readable_steps"].as_u64().unwrap());
    let inc = s.incomplete.as_ref().expect("incomplete");
    assert_eq!(inc.stopped.as_deref(), e["stopped"].as_str());
    assert_eq!(inc.last_step, e["last_step"].as_i64());
    assert!(inc.closed && !inc.warnings_recomputed && inc.partial.is_none());
    assert_eq!(warnings(&s), e["warnings"]);
    assert!(inc
        .reason()
        .starts_with("RuntimeError: the simulation diverged at step 9"));

    // Killed inside step 10: 10 whole steps, the dataset that had begun step 10 named, the
    // writer gone (the fixture's process is long dead, or on another machine).
    let k = open(&fixture("killed.h5"));
    let e = &ex["killed.h5"];
    assert_eq!(k.steps as u64, e["readable_steps"].as_u64().unwrap());
    assert_eq!(k.steps, 10);
    let inc = k.incomplete.as_ref().expect("incomplete");
    assert!(inc.stopped.is_none() && !inc.closed && !inc.is_live());
    let w = inc.writer.as_ref().expect("the writer's attrs");
    assert_ne!(w.state, WriterState::Running);
    let (dataset, n) = inc.partial.clone().expect("a step begun");
    assert_eq!(n, 11, "{dataset}");
    assert!(inc
        .reason()
        .starts_with("the writer did not close the file"));
    assert!(inc.warnings_recomputed);
    // Reading past the whole steps is refused, not garbage.
    assert!(k.read_step(10, None).is_err());
    assert!(k.read_frame("agentview", 10).is_err());
    for s in &k.series {
        assert_eq!(
            k.read_series(&s.name).unwrap().data.nrows(),
            10,
            "{}",
            s.name
        );
    }

    // A writer that was not SWMR, killed: HDF5 (and h5py) refuse it as it is.
    assert!(ex["killed_plain.h5"]["h5py"]
        .as_str()
        .unwrap()
        .starts_with("refused"));
    let p = open(&fixture("killed_plain.h5"));
    assert_eq!(p.steps, 6);
    assert!(p
        .incomplete
        .as_ref()
        .is_some_and(|i| i.reason() == "the writer did not close the file"));
}

/// Each step of a file that stopped is the finished recording's step, bit for bit: attention,
/// every target's gradient, frames, series.
#[test]
fn the_steps_that_are_there_equal_the_finished_recording() {
    let c = open(&fixture("complete.h5"));
    for name in ["stopped.h5", "killed.h5"] {
        let ep = open(&fixture(name));
        for s in 0..ep.steps {
            for t in &ep.targets {
                let a = ep.read_step(s, Some(&t.name)).unwrap();
                let b = c.read_step(s, Some(&t.name)).unwrap();
                assert_eq!(a, b, "{name} step {s} target {}", t.name);
            }
            assert_eq!(
                ep.read_frame("agentview", s).unwrap(),
                c.read_frame("agentview", s).unwrap()
            );
        }
        let names: Vec<&str> = ep.targets.iter().map(|t| t.name.as_str()).collect();
        let a = ep.read_steps(0..ep.steps, &names).unwrap();
        let b = c.read_steps(0..ep.steps, &names).unwrap();
        assert_eq!(a, b, "{name}: the block reader");
        for s in &ep.series {
            let a = ep.read_series(&s.name).unwrap();
            let b = c.read_series(&s.name).unwrap();
            assert_eq!(
                a.data,
                b.data.slice(ndarray::s![..ep.steps, ..]),
                "{name}: {}",
                s.name
            );
        }
    }
}

/// Python, for the tests below: NumPy and h5py (the .venv), the recorder's checks module
/// loaded from its file (it needs NumPy only).
fn run_python(code: &str, args: &[&str]) -> String {
    let out = Command::new(python::python())
        .arg("-c")
        .arg(code)
        .args(args)
        .output()
        .expect("python");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

const CHECKS: &str = r#"
import importlib.util, json, sys, h5py, numpy as np
spec = importlib.util.spec_from_file_location("checks", sys.argv[2])
checks = importlib.util.module_from_spec(spec); spec.loader.exec_module(checks)
t = int(sys.argv[3])
with h5py.File(sys.argv[1], "r", swmr=sys.argv[4] == "swmr") as f:
    names = [n.decode() if isinstance(n, bytes) else n for n in f["steps/grad"].attrs["targets"]]
    values = {n: [float(x) for x in f[f"steps/target/{n}"][:t]] for n in names}
    rms = {}
    for n in names:
        r = [float(x) for x in f[f"steps/grad/{n}/rms"][:t]]
        rms[n] = (sum(x * x for x in r) / len(r)) ** 0.5
print(json.dumps(checks.target_warnings(values, rms)))
"#;

fn checks_py() -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("python/attnscope_recorder/checks.py")
        .to_string_lossy()
        .into_owned()
}

/// A file whose writer never wrote the warnings gets them worked out here with the recorder's
/// rules and words: the killed file's equal Python's checks on its 10 steps; the finished file,
/// with its warnings taken out and marked unfinished, gets back the very strings the writer
/// wrote.
#[test]
fn warnings_are_worked_out_as_the_writer_works_them_out() {
    let k = open(&fixture("killed.h5"));
    let want: serde_json::Value = serde_json::from_str(&run_python(
        CHECKS,
        &[
            &fixture("killed.h5").to_string_lossy(),
            &checks_py(),
            "10",
            "swmr",
        ],
    ))
    .unwrap();
    assert_eq!(warnings(&k), want);
    assert!(!want.as_object().unwrap().is_empty());

    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("unmarked.h5");
    std::fs::copy(fixture("complete.h5"), &p).unwrap();
    run_python(
        r#"
import sys, h5py
with h5py.File(sys.argv[1], "r+") as f:
    f["meta"].attrs["complete"] = False
    for t in f["steps/grad"].values():
        if "warning" in t.attrs:
            del t.attrs["warning"]
"#,
        &[&p.to_string_lossy()],
    );
    let u = open(&p);
    assert!(u.incomplete.as_ref().is_some_and(|i| i.warnings_recomputed));
    assert_eq!(warnings(&u), expect()["complete.h5"]["warnings"]);
}

/// A writer in another process extends the file while it is open here: the episode opened
/// before keeps reading its steps (the file changed on disk, by steps added only), and an open
/// after sees the new ones; the writer named in the file is running until it closes it, and
/// the file is then complete.
#[test]
fn a_file_a_writer_extends_is_read_as_it_grows() {
    use std::io::{BufRead, BufReader, Write};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("live.h5");
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/live_writer.py");
    let mut child = Command::new(python::python())
        .arg(&script)
        .arg(&path)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("python");
    let mut stdin = child.stdin.take().unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut said = |cmd: &str| -> String {
        writeln!(stdin, "{cmd}").unwrap();
        stdin.flush().unwrap();
        let mut line = String::new();
        out.read_line(&mut line).unwrap();
        line.trim().to_string()
    };
    assert_eq!(said("steps 5"), "flushed 5");
    let first = open(&path);
    assert_eq!(first.steps, 5);
    assert!(first.is_live(), "{:?}", first.incomplete);
    assert!(first
        .incomplete
        .as_ref()
        .unwrap()
        .reason()
        .starts_with("still being written (pid"));
    let s4 = first.read_step(4, Some("action")).unwrap();
    first.release();
    // `info` and `summary` on it: the steps so far, and that it is being written.
    let bin = env!("CARGO_BIN_EXE_attnscope");
    let info = Command::new(bin)
        .args(["info", "--json"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(info.status.success(), "{info:?}");
    let v: serde_json::Value = serde_json::from_slice(&info.stdout).unwrap();
    let v = if v.is_array() { v[0].clone() } else { v };
    assert_eq!(v["steps"], 5, "{v}");
    assert_eq!(v["completeness"], "live", "{v}");
    assert!(v["incomplete"]["line"]
        .as_str()
        .unwrap()
        .starts_with("no, being written: 5 steps so far (pid"));
    let text = Command::new(bin).arg("info").arg(&path).output().unwrap();
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(
        text.contains("complete      no, being written: 5 steps so far"),
        "{text}"
    );
    let summary = Command::new(bin)
        .arg("summary")
        .arg(&path)
        .output()
        .unwrap();
    assert!(summary.status.success(), "{summary:?}");
    let text = String::from_utf8_lossy(&summary.stdout);
    let row = text
        .lines()
        .find(|l| l.contains("live.h5"))
        .unwrap_or_default();
    assert!(
        row.split_whitespace().nth(1) == Some("5") && row.contains(" live "),
        "{text}"
    );
    assert!(text.contains("1 incomplete (their steps so far)"), "{text}");
    assert_eq!(said("steps 7"), "flushed 12");
    // The episode opened before: its steps, read again after the file grew.
    assert_eq!(first.read_step(4, Some("action")).unwrap(), s4);
    // (HDF5 shares a file open twice in one process, metadata cache and all: a reader lets go of
    // the file before it opens it again, to see what changed.)
    first.release();
    let second = open(&path);
    assert_eq!(second.steps, 12);
    assert_eq!(second.read_step(4, Some("action")).unwrap(), s4);
    second.release();
    assert_eq!(said("close"), "closed 12");
    let _ = child.wait();
    let done = open(&path);
    assert!(done.is_complete(), "{:?}", done.incomplete);
    assert_eq!(done.steps, 12);
    assert_eq!(done.read_step(4, Some("action")).unwrap(), s4);
}
