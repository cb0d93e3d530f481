//! The soak: ten thousand seeded random keys to the real binary under tmux, on a large
//! episode (1,000 steps, N = 41 tokens with image patches, L = 8, H = 4, two targets, two
//! 64 x 64 cameras, written by tests/e2e/make_soak_episode.py into a temporary directory).
//! Every ten batches the app must have handled every key so far (a jump shows), be alive,
//! and keep its memory (VmRSS) within a bound set from the first batch; at the end the screen still answers (a jump and a key change the step) and
//! `q` exits cleanly with the shell usable.
//!
//! The keys are the keymap's (stepping, playback, methods, views, browser, filter, help,
//! overlay, reload; not `s`, which exports synchronously and takes seconds a step here), the
//! digits, Enter, Backspace, arrows, PgUp/PgDn, Home/End and random letters; never `q`, `Q`
//! or ctrl-c. Esc quits from the inspector, so it is only ever sent right after `c` or `a`,
//! which open a sub-view from any state (or type into the browser's filter, where Esc only
//! ends the typing). `?` comes in pairs around help-scrolling keys, so that the help popup
//! is closed between batches.

#[path = "common/tmux.rs"]
mod tmux;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use tmux::{alive, bin, exit_code, rss_kib, shell, Tmux};

const KEYS: usize = 10_000;
/// Keys per send-keys call.
const BATCH: usize = 100;
/// The absolute cap on the app's VmRSS, whatever the first batch measured.
const RSS_CAP_KIB: u64 = 1536 * 1024;
/// How much the app may grow past what the first batch left: the timelines it finishes
/// meanwhile (about 2 MiB each here) and the frame and map caches (bounded). Work left queued
/// across reloads grew it by about 4 MiB per thousand keys here.
const RSS_GROWTH_KIB: u64 = 40 * 1024;

fn python() -> PathBuf {
    if let Ok(p) = std::env::var("PYTHON") {
        return PathBuf::from(p);
    }
    let venv = tmux::root().join(".venv/bin/python");
    if venv.exists() {
        venv
    } else {
        PathBuf::from("python3")
    }
}

fn make_episode(dir: &Path) -> PathBuf {
    let out = dir.join("soak.h5");
    let script = tmux::root().join("tests/e2e/make_soak_episode.py");
    let o = Command::new(python())
        .arg(&script)
        .arg(&out)
        .arg("1000")
        .output()
        .expect("python runs");
    assert!(
        o.status.success(),
        "make_soak_episode.py failed (needs h5py: scripts/bootstrap):\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    out
}

/// A small seeded generator (an LCG; no dependency).
struct Rng(u64);

impl Rng {
    fn below(&mut self, n: usize) -> usize {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 33) % n as u64) as usize
    }
    fn pick<'a>(&mut self, from: &[&'a str]) -> &'a str {
        from[self.below(from.len())]
    }
}

/// The keymap's keys (tmux names), without `q`, `s` and Esc.
const KEYMAP: &[&str] = &[
    "h", "l", "Left", "Right", "H", "L", "PPage", "NPage", "g", "G", "Home", "End", "Space", "+",
    "=", "-", "m", "M", "w", "n", "z", "e", "t", "o", "[", "]", "{", "}", "b", "c", "a", "A", "r",
    "Tab", "BTab", "f", "/", "j", "k", "Up", "Down", "Enter", "BSpace",
];
/// Stepping keys, weighted up: most of a session is moving through steps.
const STEPS: &[&str] = &["h", "l", "Left", "Right", "H", "L", "PPage", "NPage"];
const DIGITS: &[&str] = &["0", "1", "2", "3", "4", "5", "6", "7", "8", "9"];
/// Random letters and signs (no `q`/`Q`, no `;`, which tmux takes as a command separator).
const CHARS: &[&str] = &[
    "d", "i", "p", "u", "v", "x", "y", "B", "C", "D", "E", "F", "I", "J", "K", "N", "P", "R", "S",
    "T", "U", "V", "W", "X", "Y", "Z", "1", ".", ",", "'", "#", "!", "_", "*",
];
/// What may follow an Esc in the same read without turning it into something else than
/// alt-<key> or a plain Esc: not `[` or `O` (they open escape sequences), not `?` (an alt-?
/// would leave the help pair unbalanced).
fn after_esc_ok(k: &str) -> bool {
    !matches!(k, "[" | "O" | "?")
}

/// The keys as units that batches never split: single keys, `c Esc` / `a Esc`, and
/// `? ... ?` around help-scrolling keys.
fn units(rng: &mut Rng, keys: usize) -> Vec<Vec<&'static str>> {
    let mut out: Vec<Vec<&str>> = vec![];
    let mut n = 0;
    let mut after_esc = false;
    while n < keys {
        let unit: Vec<&str> = match rng.below(100) {
            0..=34 => vec![rng.pick(STEPS)],
            35..=64 => vec![rng.pick(KEYMAP)],
            // Reloads, weighted up: each drops the work queued for the file as it was.
            65..=69 => vec!["r"],
            70..=79 => vec![rng.pick(DIGITS)],
            80..=89 => vec![rng.pick(CHARS)],
            90..=95 => vec![rng.pick(&["c", "a"]), "Escape"],
            _ => {
                let mut u = vec!["?"];
                for _ in 0..rng.below(4) {
                    u.push(rng.pick(&["j", "k", "Up", "Down"]));
                }
                u.push("?");
                u
            }
        };
        if after_esc && !after_esc_ok(unit[0]) {
            continue;
        }
        after_esc = unit.last() == Some(&"Escape");
        n += unit.len();
        out.push(unit);
    }
    out
}

/// Batches of about [`BATCH`] keys, whole units each.
fn batches(units: Vec<Vec<&'static str>>) -> Vec<Vec<&'static str>> {
    let mut out = vec![];
    let mut cur: Vec<&str> = vec![];
    for u in units {
        cur.extend(u);
        if cur.len() >= BATCH {
            out.push(std::mem::take(&mut cur));
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

/// From any state the random keys leave (help closed): end typing or a pending jump (Enter),
/// open the comparison view (`c`, a view with the timeline), jump to `step` and wait for it.
/// Seeing the step proves every key before was handled.
fn sync_at(t: &Tmux, step: usize) -> String {
    t.send(&["Enter"]);
    t.send(&["c"]);
    let digits: Vec<String> = step.to_string().chars().map(|c| c.to_string()).collect();
    let mut keys: Vec<&str> = digits.iter().map(|s| s.as_str()).collect();
    keys.push("Enter");
    t.send(&keys);
    t.wait_for(&format!("step {step:>4}/"))
}

#[test]
fn ten_thousand_random_keys_on_a_large_episode() {
    if !tmux::available() {
        return;
    }
    let started = Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let file = make_episode(dir.path());
    let generated = started.elapsed();
    let t = Tmux::start("soak", 120, 40, &shell());
    t.command(&format!(
        "cd '{}' && '{}' open --graphics halfblocks --out '{}' '{}'; echo EXIT=$?",
        dir.path().display(),
        bin(),
        dir.path().join("saved").display(),
        file.display()
    ));
    t.wait_for("step    0/");
    let pid = t.wait_app_pid();
    let rss_start = rss_kib(pid).unwrap();

    let mut rng = Rng(0x5eed_50a4);
    // SOAK_KEYS: a longer run by hand (the test's bound and checks stay the same).
    let keys = std::env::var("SOAK_KEYS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(KEYS);
    let batches = batches(units(&mut rng, keys));
    let sent: usize = batches.iter().map(|b| b.len()).sum();
    assert!(sent >= keys);
    let mut bound = RSS_CAP_KIB;
    let mut first = 0;
    let mut peak = 0;
    for (i, b) in batches.iter().enumerate() {
        let mut args = vec!["--"];
        args.extend_from_slice(b);
        t.send(&args);
        if i == 0 {
            // The first batch handled, then the bound: what it left plus a margin, at most
            // three times that, capped.
            sync_at(&t, 500);
            first = rss_kib(pid).unwrap();
            bound = (first + RSS_GROWTH_KIB).min(3 * first).min(RSS_CAP_KIB);
        }
        if i % 10 == 9 || i + 1 == batches.len() {
            // Wait until the app has handled every key so far: the memory is measured at a
            // known point, and the screen answers.
            sync_at(&t, 100 + rng.below(800));
            assert!(
                alive(pid) && t.app_pid() == Some(pid),
                "the app died after batch {i}:\n{}",
                t.capture()
            );
            let rss = rss_kib(pid).unwrap();
            peak = peak.max(rss);
            eprintln!(
                "soak: batch {:>3}/{}  {:>6} keys  VmRSS {:>7} KiB  {:>5.1}s",
                i + 1,
                batches.len(),
                batches[..=i].iter().map(|b| b.len()).sum::<usize>(),
                rss,
                started.elapsed().as_secs_f64()
            );
            assert!(
                rss <= bound,
                "VmRSS {rss} KiB after batch {i} is past the bound {bound} KiB \
                 (start {rss_start} KiB, after the first batch {first} KiB)"
            );
        }
    }
    let sent_at = started.elapsed();
    // Everything handled; the screen answers: a jump, then one step on.
    sync_at(&t, 123);
    let handled_at = started.elapsed();
    t.send(&["l"]);
    t.wait_for("step  124/");
    let rss_end = rss_kib(pid).unwrap();
    peak = peak.max(rss_end);
    assert!(
        rss_end <= bound,
        "VmRSS {rss_end} KiB at the end, bound {bound} KiB"
    );
    t.send(&["Escape"]);
    t.wait_for("inspect ·");
    t.send(&["q"]);
    let pane = t.wait_until("the app to exit", |p| exit_code(p).is_some());
    assert_eq!(exit_code(&pane), Some(0), "{pane}");
    assert!(!pane.contains("panicked"), "{pane}");
    t.assert_shell_usable();
    eprintln!(
        "soak: {sent} keys in {} batches; episode written in {:.1}s, keys sent by {:.1}s, \
         handled by {:.1}s, total {:.1}s; VmRSS start {rss_start} KiB, after the first batch \
         {first} KiB, peak {peak} KiB, end {rss_end} KiB, bound {bound} KiB",
        batches.len(),
        generated.as_secs_f64(),
        sent_at.as_secs_f64(),
        handled_at.as_secs_f64(),
        started.elapsed().as_secs_f64()
    );
}
