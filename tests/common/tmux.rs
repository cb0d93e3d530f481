//! The real binary in tmux, for the end-to-end tests (the approach of tests/e2e_tmux.rs): a
//! detached session of a fixed size on a server of its own, keys in with send-keys, the
//! screen out with capture-pane, polling with a deadline. The server is killed when the value
//! is dropped, failures included. Include with `#[path = "common/tmux.rs"] mod tmux;`.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::{Command, Output};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

/// How long the screen may take to answer. A deadline, not a measurement: generous for a
/// loaded machine.
pub const DEADLINE: Duration = Duration::from_secs(30);

/// The prompt of the shells the tests start.
pub const PROMPT: &str = "e2e$ ";

pub fn available() -> bool {
    let ok = Command::new("tmux")
        .arg("-V")
        .output()
        .is_ok_and(|o| o.status.success());
    // Under CI a missing tmux is a failure: scripts/test installs it.
    assert!(
        ok || std::env::var_os("CI").is_none(),
        "tmux is not installed (scripts/test installs it)"
    );
    if !ok {
        eprintln!("skipping: tmux is not installed");
    }
    ok
}

pub fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_attnscope")
}

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A small BAKU-like fixture: 12 steps, two cameras.
pub fn fixture() -> String {
    root()
        .join("tests/fixtures/episodes/baku_small.h5")
        .display()
        .to_string()
}

/// A shell command that runs `sh` with the test prompt and a plain xterm TERM.
pub fn shell() -> String {
    format!("env PS1='{PROMPT}' TERM=xterm-256color sh")
}

pub struct Tmux {
    pub socket: String,
}

impl Tmux {
    /// A server of its own (named after the test and the process) with one session `e2e` of
    /// `w` x `h` cells, no status line, running `command`; waits for the prompt.
    pub fn start(name: &str, w: u16, h: u16, command: &str) -> Tmux {
        let t = Tmux {
            socket: format!("attnscope-{name}-{}", std::process::id()),
        };
        let _ = t.run(&["kill-server"]);
        let (w, h) = (w.to_string(), h.to_string());
        let o = t.run(&[
            "new-session",
            "-d",
            "-s",
            "e2e",
            "-x",
            &w,
            "-y",
            &h,
            command,
            ";",
            "set-option",
            "-g",
            "status",
            "off",
        ]);
        assert!(o.status.success(), "tmux new-session: {o:?}");
        t.wait_for(PROMPT.trim_end());
        t
    }

    pub fn run(&self, args: &[&str]) -> Output {
        Command::new("tmux")
            .arg("-L")
            .arg(&self.socket)
            .arg("-f")
            .arg("/dev/null")
            .args(args)
            .output()
            .expect("tmux runs")
    }

    /// Keys by tmux name (`Enter`, `Escape`, `Left`, `PPage`, ...) or text.
    pub fn send(&self, keys: &[&str]) {
        let mut args = vec!["send-keys", "-t", "e2e"];
        args.extend_from_slice(keys);
        let o = self.run(&args);
        assert!(o.status.success(), "tmux send-keys {keys:?}: {o:?}");
    }

    /// Text typed as is (no key names).
    pub fn type_text(&self, text: &str) {
        let o = self.run(&["send-keys", "-t", "e2e", "-l", text]);
        assert!(o.status.success(), "tmux send-keys -l {text:?}: {o:?}");
    }

    /// A command line typed into the shell and entered.
    pub fn command(&self, line: &str) {
        self.type_text(line);
        self.send(&["Enter"]);
    }

    pub fn capture(&self) -> String {
        let o = self.run(&["capture-pane", "-p", "-t", "e2e"]);
        String::from_utf8_lossy(&o.stdout).into_owned()
    }

    /// The pane with its colours and attributes (`capture-pane -e`: SGR escapes).
    pub fn capture_colours(&self) -> String {
        let o = self.run(&["capture-pane", "-p", "-e", "-t", "e2e"]);
        String::from_utf8_lossy(&o.stdout).into_owned()
    }

    /// A tmux format of the pane (`#{alternate_on}`, `#{cursor_flag}`, ...).
    pub fn format(&self, f: &str) -> String {
        let o = self.run(&["display-message", "-p", "-t", "e2e", f]);
        String::from_utf8_lossy(&o.stdout).trim().to_string()
    }

    /// Waits until `ok(pane)` holds, and returns the pane; `what` says what was awaited.
    pub fn wait_until(&self, what: &str, ok: impl Fn(&str) -> bool) -> String {
        let deadline = Instant::now() + DEADLINE;
        loop {
            let pane = self.capture();
            if ok(&pane) {
                return pane;
            }
            if Instant::now() > deadline {
                panic!("timed out waiting for {what}; the pane shows:\n{pane}");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Waits until the pane shows `what`, and returns the pane.
    pub fn wait_for(&self, what: &str) -> String {
        self.wait_until(&format!("{what:?}"), |p| p.contains(what))
    }

    /// Waits until the pane no longer shows `what`.
    pub fn wait_gone(&self, what: &str) -> String {
        self.wait_until(&format!("{what:?} to go"), |p| !p.contains(what))
    }

    /// Resizes the window (and so the pane: one pane, no status line).
    pub fn resize(&self, w: u16, h: u16) {
        let (w, h) = (w.to_string(), h.to_string());
        let o = self.run(&["resize-window", "-t", "e2e", "-x", &w, "-y", &h]);
        assert!(o.status.success(), "tmux resize-window {w}x{h}: {o:?}");
    }

    /// The pane's size as tmux has it.
    pub fn size(&self) -> (u16, u16) {
        let s = self.format("#{pane_width}x#{pane_height}");
        let (w, h) = s.split_once('x').expect("WxH");
        (w.parse().unwrap(), h.parse().unwrap())
    }

    /// The pid of the `attnscope` process running in the pane (a descendant of the pane's
    /// process), if there is one.
    pub fn app_pid(&self) -> Option<u32> {
        let root: u32 = self.format("#{pane_pid}").parse().ok()?;
        descendants(root)
            .into_iter()
            .find(|&p| comm(p).as_deref() == Some("attnscope"))
    }

    /// Waits until the app runs in the pane and returns its pid.
    pub fn wait_app_pid(&self) -> u32 {
        let deadline = Instant::now() + DEADLINE;
        loop {
            if let Some(p) = self.app_pid() {
                return p;
            }
            assert!(Instant::now() < deadline, "the app never started");
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// What a restored terminal looks like from tmux: the normal screen, the cursor shown,
    /// no mouse reporting; and a shell that echoes what is typed and runs it.
    pub fn assert_shell_usable(&self) {
        assert_eq!(
            self.format("#{alternate_on}"),
            "0",
            "still on the alternate screen"
        );
        assert_eq!(self.format("#{cursor_flag}"), "1", "the cursor is hidden");
        assert_eq!(
            self.format("#{mouse_any_flag}#{mouse_button_flag}#{mouse_standard_flag}"),
            "000",
            "mouse reporting is still on"
        );
        // Typed text shows (echo) and the command runs (a cooked tty, a working shell). A
        // number of its own each time, so that an earlier check's output does not count.
        static N: AtomicU32 = AtomicU32::new(1);
        let n = N.fetch_add(1, Ordering::Relaxed);
        let typed = format!("echo usable-$((40+{n}))");
        let output = format!("usable-{}", 40 + n);
        self.command(&typed);
        self.wait_until("the echoed command and its output", |p| {
            p.contains(&format!("{PROMPT}{typed}")) && p.lines().any(|l| l.trim_end() == output)
        });
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        // The app first, by its pid: a test that fails must not leave it running.
        if let Some(pid) = self.app_pid() {
            let _ = Command::new("kill")
                .arg("-KILL")
                .arg(pid.to_string())
                .status();
        }
        let _ = self.run(&["kill-server"]);
    }
}

/// Whether a process runs (exists and is not a zombie).
pub fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|s| {
            let state = s[s.rfind(')')? + 1..]
                .split_whitespace()
                .next()?
                .to_string();
            Some(state != "Z" && state != "X")
        })
        .unwrap_or(false)
}

fn comm(pid: u32) -> Option<String> {
    std::fs::read_to_string(format!("/proc/{pid}/comm"))
        .ok()
        .map(|s| s.trim().to_string())
}

fn ppid(pid: u32) -> Option<u32> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // pid (comm) state ppid ...: comm may hold spaces and parentheses.
    let rest = &stat[stat.rfind(')')? + 1..];
    rest.split_whitespace().nth(1)?.parse().ok()
}

/// Every process below `root`.
pub fn descendants(root: u32) -> Vec<u32> {
    let all: Vec<(u32, u32)> = std::fs::read_dir("/proc")
        .map(|d| {
            d.filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
                .filter_map(|p| Some((p, ppid(p)?)))
                .collect()
        })
        .unwrap_or_default();
    let mut out = vec![];
    let mut frontier = vec![root];
    while let Some(p) = frontier.pop() {
        for &(c, pp) in &all {
            if pp == p && !out.contains(&c) {
                out.push(c);
                frontier.push(c);
            }
        }
    }
    out
}

/// VmRSS of a process, in KiB.
pub fn rss_kib(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find(|l| l.starts_with("VmRSS:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

/// The last `EXIT=<n>` the pane shows (a command line ending in `; echo EXIT=$?`).
pub fn exit_code(pane: &str) -> Option<i32> {
    pane.lines()
        .filter_map(|l| l.trim().strip_prefix("EXIT="))
        .filter_map(|s| s.parse().ok())
        .next_back()
}
