//! The real binary in tmux on a recording still being written (FORMAT.md, "Recordings that
//! stopped"): a writer in another process (tests/fixtures/live_writer.py, the recorder's own
//! durable writer) adds steps while `attnscope open` shows the file; the steps appear without a
//! key, the status line says `recording: step N`, and when the writer closes the file it is read
//! again as complete. Skipped (with a message) where tmux is not installed, except under CI.

#[path = "common/python.rs"]
mod python;
#[path = "common/tmux.rs"]
mod tmux;

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::time::Instant;

use tmux::{shell, Tmux};

/// The last step the scrubber shows (` step    0/11 ` says 11), if it is on screen.
fn last_step(pane: &str) -> Option<usize> {
    let rest = pane.lines().find_map(|l| l.strip_prefix(" step "))?;
    let slash = rest.find('/')?;
    rest[slash + 1..].split_whitespace().next()?.parse().ok()
}

/// The steps the first heatmap's `label` row shows, from a pane captured with its colours: its
/// cells drawn with a background colour over the width of the cursor's column (`┃` cells; each
/// step is as wide while the steps fit the panel).
fn heatmap_cells(colours: &str, label: &str) -> usize {
    let Some(line) = colours.lines().find(|l| l.contains(&format!(" {label} "))) else {
        return 0;
    };
    let at = line.find(&format!(" {label} ")).unwrap() + label.len() + 2;
    let (mut bg, mut n, mut cursor, mut rest) = (false, 0, 0, &line[at..]);
    while let Some(c) = rest.chars().next() {
        if let Some(sgr) = rest.strip_prefix("\x1b[") {
            let end = sgr.find('m').unwrap_or(sgr.len());
            for code in sgr[..end].split(';').collect::<Vec<_>>().windows(2) {
                if code[0] == "48" && (code[1] == "5" || code[1] == "2") {
                    bg = true;
                }
            }
            if sgr[..end].split(';').any(|c| c == "49" || c == "0") && !sgr[..end].contains("48;") {
                bg = false;
            }
            rest = &sgr[(end + 1).min(sgr.len())..];
            continue;
        }
        if c == '│' {
            break;
        }
        if bg {
            n += 1;
            cursor += usize::from(c == '┃');
        }
        rest = &rest[c.len_utf8()..];
    }
    if cursor == 0 || n % cursor != 0 {
        return 0;
    }
    n / cursor
}

/// Waits (10 s at most) for the first heatmap's `label` row to show `n` steps; the pane with
/// its colours.
fn wait_heatmap(t: &Tmux, label: &str, n: usize) -> String {
    let start = Instant::now();
    loop {
        let pane = t.capture_colours();
        if heatmap_cells(&pane, label) == n {
            return pane;
        }
        if start.elapsed().as_secs() >= 10 {
            panic!(
                "the heatmap's {label} row shows {} steps, not {n}:\n{pane}",
                heatmap_cells(&pane, label)
            );
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
}

#[test]
fn the_inspector_follows_a_recording_as_it_is_written() {
    if !tmux::available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("live.h5");
    let script = tmux::root().join("tests/fixtures/live_writer.py");
    let mut child = Command::new(python::python())
        .arg(&script)
        .arg(&path)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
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
    assert_eq!(said("steps 3"), "flushed 3");
    let t = Tmux::start("e2e-live", 120, 40, &shell());
    t.command(&format!(
        "'{}' open --graphics none '{}'; echo EXIT=$?",
        tmux::bin(),
        path.display()
    ));
    let pane = t.wait_until("the scrubber at 3 steps", |p| last_step(p) == Some(2));
    assert!(pane.contains("step    0/"), "{pane}");
    // The heatmap: a column a step.
    wait_heatmap(&t, "lang", 3);
    // Steps the writer adds appear without a key: the scrubber grows, the status says so.
    let mut waits = Vec::new();
    for (add, total) in [(5, 8), (4, 12), (6, 18)] {
        assert_eq!(said(&format!("steps {add}")), format!("flushed {total}"));
        let flushed = Instant::now();
        let pane = t.wait_until(&format!("the scrubber at {total} steps"), |p| {
            last_step(p) == Some(total - 1)
        });
        waits.push(flushed.elapsed().as_secs_f64());
        assert!(
            pane.contains(&format!("recording: step {}", total - 1)),
            "{pane}"
        );
        // The cursor stays where it was (step 0), the episode panel says it is being written.
        assert!(pane.contains("step    0/"), "{pane}");
        assert!(pane.contains("being written"), "{pane}");
        // The heatmaps extend: a coloured column for each step.
        wait_heatmap(&t, "lang", total);
        wait_heatmap(&t, "agentview", total);
    }
    eprintln!("new steps on screen after the writer's flush: {waits:.2?} s");
    // At the last step, the cursor follows the new steps.
    t.send(&["End"]);
    t.wait_for("step   17/17");
    assert_eq!(said("steps 2"), "flushed 20");
    t.wait_for("step   19/19");
    // The writer closes the file: it is read again, complete.
    assert_eq!(said("close"), "closed 20");
    let _ = child.wait();
    let pane = t.wait_for("recording finished: 20 steps, complete");
    assert!(!pane.contains("being written"), "{pane}");
    t.send(&["q"]);
    let pane = t.wait_until("the exit status", |p| tmux::exit_code(p).is_some());
    assert_eq!(tmux::exit_code(&pane), Some(0), "{pane}");
    t.assert_shell_usable();
}

/// The browser row of `name`, if it is on screen.
fn browser_row<'a>(pane: &'a str, name: &str) -> Option<&'a str> {
    pane.lines().find(|l| l.contains(name))
}

/// The step count of a browser row (the number before the outcome).
fn row_steps(row: &str) -> Option<usize> {
    let words: Vec<&str> = row.split_whitespace().collect();
    let at = words
        .iter()
        .position(|w| *w == "…" || *w == "✗" || *w == "✓" || *w == "?")?;
    words.get(at.checked_sub(1)?)?.parse().ok()
}

#[test]
fn the_browser_lists_a_recording_being_written_as_it_grows() {
    if !tmux::available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    // Two recordings in the folder: the one the writer extends is not the one selected.
    let done = dir.path().join("a_done.h5");
    let path = dir.path().join("b_live.h5");
    let script = tmux::root().join("tests/fixtures/live_writer.py");
    let st = Command::new(python::python())
        .arg(&script)
        .arg(&done)
        .args(["--every", "0", "--steps", "4"])
        .stdout(Stdio::null())
        .status()
        .expect("python");
    assert!(st.success());
    let mut child = Command::new(python::python())
        .arg(&script)
        .arg(&path)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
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
    assert_eq!(said("steps 3"), "flushed 3");
    let t = Tmux::start("e2e-live-browser", 120, 40, &shell());
    t.command(&format!(
        "'{}' --graphics none '{}'; echo EXIT=$?",
        tmux::bin(),
        dir.path().display()
    ));
    let pane = t.wait_until("the live row at 3 steps", |p| {
        browser_row(p, "b_live.h5").and_then(row_steps) == Some(3)
    });
    let row = browser_row(&pane, "b_live.h5").unwrap();
    // Marked as being written, and no outcome yet.
    assert!(
        row.contains("● live") && row.contains("… running"),
        "{pane}"
    );
    for total in [9, 15] {
        assert_eq!(said("steps 6"), format!("flushed {total}"));
        t.wait_until(&format!("the live row at {total} steps"), |p| {
            browser_row(p, "b_live.h5").and_then(row_steps) == Some(total)
        });
    }
    // The writer closes it: the mark goes, the outcome is the file's.
    assert_eq!(said("close"), "closed 15");
    let _ = child.wait();
    let pane = t.wait_until("the row complete", |p| {
        browser_row(p, "b_live.h5").is_some_and(|r| !r.contains('●') && r.contains("failure"))
    });
    assert_eq!(
        browser_row(&pane, "b_live.h5").and_then(row_steps),
        Some(15)
    );
    t.send(&["q"]);
    let pane = t.wait_until("the exit status", |p| tmux::exit_code(p).is_some());
    assert_eq!(tmux::exit_code(&pane), Some(0), "{pane}");
    t.assert_shell_usable();
}
