//! The terminal side of hardening, with the real binary in tmux: a terminal that answers no
//! capability query, a tiny terminal and a resize storm, a panic injected while drawing, and
//! the signals that end the app. Each ends with the shell usable: the normal screen, the
//! cursor shown, no mouse reporting, typed text echoed and run. Skipped where tmux is missing.

#[path = "common/tmux.rs"]
mod tmux;

use std::process::Command;
use std::time::Instant;

use tmux::{alive, bin, exit_code, fixture, shell, Tmux};

/// The app's command line, followed by its exit status (`EXIT=<n>`).
fn open_cmd(env: &str, graphics: &str) -> String {
    format!(
        "{env}'{}' open --graphics {graphics} '{}'; echo EXIT=$?",
        bin(),
        fixture()
    )
}

/// The app with `--graphics auto` in a pane whose terminal answers no query
/// (`tests/e2e/noanswer.py`, logging what it drops to `log`), at its first screen.
fn open_unanswered(name: &str, log: &std::path::Path) -> Tmux {
    let proxy = tmux::root().join("tests/e2e/noanswer.py");
    // Not inside tmux as far as the app can tell: no tmux passthrough either.
    let cmd = format!(
        "env -u TMUX -u TERM_PROGRAM TERM=xterm-256color python3 '{}' '{}' -- {}",
        proxy.display(),
        log.display(),
        shell()
    );
    let t = Tmux::start(name, 120, 40, &cmd);
    t.command(&open_cmd("", "auto"));
    t.wait_until("the first screen, with halfblocks", |p| {
        p.contains("step    0/") && p.contains("halfblocks")
    });
    t
}

fn wait_exit(t: &Tmux) -> (i32, String) {
    let pane = t.wait_until("the app to exit (EXIT=<n>)", |p| exit_code(p).is_some());
    (exit_code(&pane).unwrap(), pane)
}

/// The pane runs a shell inside `tests/e2e/noanswer.py`, a pty of its own that drops every
/// query the app writes (device attributes, status and window reports, the kitty graphics
/// query) before tmux sees it: nothing ever answers. `--graphics auto` must fall back to
/// halfblocks within the query's timeout, draw, answer keys, and leave the tty as it found it
/// (the query library leaves echo off when nothing answers; the app restores it).
#[test]
fn a_terminal_that_answers_no_query_gets_halfblocks_and_its_tty_back() {
    if !tmux::available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("dropped.log");
    let t = open_unanswered("noanswer", &log);
    let first = t.capture();
    assert!(first.contains("modality relevance"), "{first}");
    let dropped = std::fs::read_to_string(&log).unwrap();
    for q in ["\\x1b_G", "\\x1b[c", "\\x1b[5n"] {
        assert!(
            dropped.lines().any(|l| l.starts_with(q)),
            "the app did not ask {q}; dropped: {dropped}"
        );
    }
    t.send(&["l"]);
    t.wait_for("step    1/");
    t.send(&["q"]);
    let (code, pane) = wait_exit(&t);
    assert_eq!(code, 0, "{pane}");
    assert!(!pane.contains("modality relevance"), "{pane}");
    t.assert_shell_usable();
}

/// 20 x 6 and 1 x 1: the app says it is too small (as much of it as fits), then a storm of
/// resizes, tiny ones among them, with keys in between; afterwards it draws at full size,
/// answers keys and quits cleanly.
#[test]
fn a_tiny_terminal_and_a_resize_storm() {
    if !tmux::available() {
        return;
    }
    let t = Tmux::start("tiny", 20, 6, &shell());
    t.command(&open_cmd("", "halfblocks"));
    t.wait_for("too small: 20×6");
    let pid = t.wait_app_pid();

    t.resize(1, 1);
    assert_eq!(t.size(), (1, 1));
    t.wait_until("a 1 x 1 screen", |p| p.trim() == "t");
    t.resize(79, 24);
    t.wait_for("terminal too small: 79×24, attnscope needs 80×24");
    t.resize(80, 24);
    t.wait_for("step    0/");

    // A seeded storm: 80 sizes from 1 x 1 to 200 x 60, a third of them tiny, as fast as tmux
    // takes them, with steps and view changes in between.
    let mut seed: u64 = 0x5eed_0007;
    let mut rand = move |n: u64| {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (seed >> 33) % n
    };
    let keys = ["l", "h", "a", "c", "Escape", "L", "?", "?"];
    for i in 0..80 {
        let (w, h) = if i % 3 == 0 {
            (1 + rand(4) as u16, 1 + rand(3) as u16)
        } else {
            (1 + rand(200) as u16, 1 + rand(60) as u16)
        };
        t.resize(w, h);
        if i % 4 == 0 {
            // Escape only after a key that opened a sub-view: at the top it would quit.
            let k = keys[rand(keys.len() as u64) as usize];
            if k == "Escape" {
                t.send(&["c"]);
            }
            t.send(&[k]);
        }
    }
    assert!(
        t.app_pid() == Some(pid),
        "the app died in the storm:\n{}",
        t.capture()
    );
    t.resize(120, 40);
    // Whatever the storm left open, back to the inspector at step 0, then one step on.
    t.send(&["c"]);
    t.wait_for("compare ·");
    t.send(&["Escape"]);
    t.wait_for("inspect ·");
    t.send(&["g"]);
    t.wait_for("step    0/");
    t.send(&["l"]);
    let pane = t.wait_for("step    1/");
    assert!(pane.contains("modality relevance"), "{pane}");
    t.send(&["q"]);
    let (code, pane) = wait_exit(&t);
    assert_eq!(code, 0, "{pane}");
    t.assert_shell_usable();
}

/// `ATTNSCOPE_TEST_PANIC=draw` makes drawing panic once the step leaves 0. The panic hook
/// restores the terminal before the message prints: the message is on the normal screen,
/// not written over afterwards, and the exit status is Rust's 101.
#[test]
fn a_panic_while_drawing_restores_the_terminal_and_prints_the_message() {
    if !tmux::available() {
        return;
    }
    let t = Tmux::start("panic", 120, 40, &shell());
    t.command(&open_cmd("ATTNSCOPE_TEST_PANIC=draw ", "halfblocks"));
    t.wait_for("step    0/");
    assert_eq!(t.format("#{alternate_on}"), "1");
    t.send(&["l"]);
    let (code, pane) = wait_exit(&t);
    assert_eq!(code, 101, "{pane}");
    assert!(!pane.contains("modality relevance"), "{pane}");
    let lines: Vec<&str> = pane.lines().collect();
    let msg = lines
        .iter()
        .position(|l| {
            l.contains("ATTNSCOPE_TEST_PANIC=draw: a panic injected while drawing step 1")
        })
        .unwrap_or_else(|| panic!("no panic message:\n{pane}"));
    assert!(
        lines[..=msg].iter().any(|l| l.contains("panicked at")),
        "{pane}"
    );
    let exit = lines.iter().rposition(|l| l.starts_with("EXIT=")).unwrap();
    assert!(
        msg < exit,
        "the message comes before the shell's next line:\n{pane}"
    );
    t.assert_shell_usable();
}

/// `kill -TERM`, `-HUP` and `-INT` of the app: it restores the terminal, says why it ended
/// and exits with 128 + the signal, as a shell reports a killed process.
#[test]
fn signals_restore_the_terminal() {
    if !tmux::available() {
        return;
    }
    let t = Tmux::start("signals", 120, 40, &shell());
    for (sig, code) in [("TERM", 143), ("HUP", 129), ("INT", 130)] {
        t.command("printf '\\033[H\\033[2J'");
        t.wait_gone("EXIT=");
        t.command(&open_cmd("", "halfblocks"));
        t.wait_for("step    0/");
        let pid = t.wait_app_pid();
        let k = Command::new("kill")
            .arg(format!("-{sig}"))
            .arg(pid.to_string())
            .status()
            .unwrap();
        assert!(k.success());
        let (got, pane) = wait_exit(&t);
        assert_eq!(got, code, "SIG{sig}:\n{pane}");
        assert!(
            pane.contains(&format!("attnscope: terminated by SIG{sig}")),
            "{pane}"
        );
        assert!(!pane.contains("modality relevance"), "{pane}");
        t.assert_shell_usable();
    }
}

/// The terminal going away under the app (the tmux server killed, as when an ssh connection
/// drops): the app must end, not spin on the dead terminal. Once as the shell's foreground
/// job (SIGHUP comes when the shell dies), once in a session of its own (`setsid`: no
/// signal at all, only its reads see the hang-up).
#[test]
fn the_app_ends_when_its_terminal_goes_away() {
    if !tmux::available() {
        return;
    }
    for (name, prefix) in [("hangup", ""), ("hangup-setsid", "setsid -w ")] {
        let t = Tmux::start(name, 120, 40, &shell());
        t.command(&open_cmd(prefix, "halfblocks"));
        t.wait_for("step    0/");
        let pid = t.wait_app_pid();
        let _ = t.run(&["kill-server"]);
        let deadline = Instant::now() + tmux::DEADLINE;
        while alive(pid) {
            if Instant::now() > deadline {
                let _ = Command::new("kill")
                    .arg("-KILL")
                    .arg(pid.to_string())
                    .status();
                panic!("{name}: the app still runs with its terminal gone");
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
    }
}

/// A burst of keys past the event reader's 1 KiB read (a paste, a held key, a script): all of
/// it is handled without waiting for another key. (crossterm's default mio source is
/// edge-triggered and leaves the rest unread until new input comes.)
#[test]
fn a_burst_of_keys_is_handled_without_another_key() {
    if !tmux::available() {
        return;
    }
    let t = Tmux::start("burst", 120, 40, &shell());
    t.command(&open_cmd("", "halfblocks"));
    t.wait_for("step    0/");
    t.send(&["G"]);
    t.wait_for("step   11/");
    // 700 x Right (3 bytes each), then ten steps back: step 1 once everything is read.
    let mut keys = vec!["Right"; 700];
    keys.push("H");
    t.send(&keys);
    t.wait_for("step    1/");
    t.send(&["q"]);
    let (code, pane) = wait_exit(&t);
    assert_eq!(code, 0, "{pane}");
}

/// A terminal (over a slow link) answers the graphics query after the app gave up waiting: the
/// answers arrive as input in the event loop. They must not be read as keys: kitty's
/// `ESC _Gi=31;OK ESC \` would otherwise jump to the last step (`G`) and start a jump to step
/// 31; an OSC answer ends with BEL. After them a key typed by hand works as ever. The query
/// goes unanswered through `tests/e2e/noanswer.py`; the answers are typed into the pane.
#[test]
fn late_answers_to_the_graphics_query_are_not_keys() {
    if !tmux::available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let t = open_unanswered("late", &dir.path().join("dropped.log"));
    let hex = |s: &[u8]| s.iter().map(|b| format!("{b:02x}")).collect::<Vec<_>>();
    for answer in [
        &b"\x1b_Gi=31;OK\x1b\\"[..],
        &b"\x1b]11;rgb:0000/0000/0000\x07"[..],
        &b"\x1bP1+r544e=787465726d\x1b\\"[..],
    ] {
        let keys = hex(answer);
        let mut args = vec!["send-keys", "-t", "e2e", "-H"];
        args.extend(keys.iter().map(String::as_str));
        let o = t.run(&args);
        assert!(o.status.success(), "tmux send-keys -H: {o:?}");
    }
    // Past the filter's window, so `l` is a key whatever the timing.
    std::thread::sleep(std::time::Duration::from_millis(400));
    t.send(&["l"]);
    let pane = t.wait_for("step    1/");
    assert!(pane.contains("method chefer"), "{pane}");
    t.send(&["q"]);
    let (code, pane) = wait_exit(&t);
    assert_eq!(code, 0, "{pane}");
    t.assert_shell_usable();
}
