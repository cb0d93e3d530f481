//! What the terminal can show, decided once at start from every answer it gives and from the
//! environment: the image protocol (sixel, kitty or iTerm2 where the terminal says it can,
//! halfblocks otherwise), the cell size in pixels that images are sized by, and the colour
//! depth (24-bit, the 256-colour palette, 16 colours, none). Each decision keeps its reason;
//! the camera panel shows the protocol's, the help all of them.
//!
//! - [`answers`]: the query and a parser of the answers;
//! - [`decide`]: the decisions, pure functions of the environment and the answers;
//! - here: the I/O (the query with a timeout, the window size, tmux's options) and the
//!   [`Report`].

pub mod answers;
pub mod decide;

use std::io::{self, IsTerminal, Write};
use std::time::{Duration, Instant};

use ratatui_image::picker::{Picker, ProtocolType};
use ratatui_image::FontSize;

pub use answers::{Answers, Ask};
pub use decide::{CellSource, Env, Multiplexer, Reason, Winsize, DEFAULT_CELL};

use super::terminal::Graphics;
use super::theme::ColorDepth;

/// How long the terminal may take to answer the start-up query.
pub const QUERY_TIMEOUT: Duration = Duration::from_millis(400);

/// What the command line asked for.
#[derive(Debug, Clone, Default)]
pub struct Options {
    pub graphics: Graphics,
    /// `--color-depth` (`None`: detect).
    pub depth: Option<ColorDepth>,
    /// A depth configured elsewhere (`ATTNSCOPE_COLOR_DEPTH`, the theme file) and where.
    pub depth_setting: Option<(ColorDepth, String)>,
    /// `--cell-size WxH`.
    pub cell: Option<(u16, u16)>,
}

/// What was decided, and why: for the camera panel and the help.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Report {
    /// `sixel`, `kitty`, `iterm2`, `halfblocks` or `none`.
    pub graphics: String,
    pub graphics_why: Reason,
    /// The cell size images are sized by, and where it came from (pixel protocols only).
    pub cell: Option<((u16, u16), CellSource)>,
    pub depth: ColorDepth,
    pub depth_why: Reason,
    /// What the terminal answered, in a line (`None`: nothing was asked).
    pub answered: Option<String>,
}

impl From<&str> for Report {
    /// A report of a protocol chosen by the caller (tests, `print`).
    fn from(graphics: &str) -> Report {
        Report {
            graphics: graphics.to_string(),
            graphics_why: Reason::new("", "chosen by the caller"),
            cell: None,
            depth: ColorDepth::TrueColor,
            depth_why: Reason::default(),
            answered: None,
        }
    }
}

impl Report {
    /// The camera panel's words: the protocol and, briefly, why (`sixel · DA1 lists sixel`);
    /// a guessed cell size says so.
    pub fn camera_label(&self) -> String {
        let mut s = self.graphics.clone();
        if !self.graphics_why.brief.is_empty() {
            s.push_str(" · ");
            s.push_str(&self.graphics_why.brief);
        }
        if let Some((_, CellSource::Default)) = self.cell {
            s.push_str(" · cell size guessed: --cell-size");
        }
        s
    }

    /// The help's lines: (what, the decision and why).
    pub fn lines(&self) -> Vec<(String, String)> {
        let mut out = vec![(
            "graphics".to_string(),
            format!("{}: {}", self.graphics, self.graphics_why.full),
        )];
        if let Some(((w, h), src)) = self.cell {
            out.push((
                "cell size".into(),
                format!("{w}×{h} px, {}", src.describe()),
            ));
        }
        if !self.depth_why.full.is_empty() {
            out.push((
                "colours".into(),
                format!("{}: {}", self.depth.name(), self.depth_why.full),
            ));
        }
        if let Some(a) = &self.answered {
            out.push(("answers".into(), a.clone()));
        }
        out.push((
            "change".into(),
            "--graphics auto|sixel|kitty|iterm2|halfblocks|none, --cell-size WxH, \
             --color-depth truecolor|256|16 (or ATTNSCOPE_COLOR_DEPTH)"
                .into(),
        ));
        out
    }
}

/// The detection's outcome: the picker that encodes frames (`None`: no images), the report,
/// and whether a query went out and was not answered in time (its answer may still come, as
/// input: see [`super::terminal::ReplyFilter`]).
#[derive(Debug, Clone)]
pub struct Detected {
    pub picker: Option<Picker>,
    pub report: Report,
    pub unanswered: bool,
}

/// A picker for `protocol` with images sized by `cell`.
pub fn picker(protocol: ProtocolType, cell: (u16, u16)) -> Picker {
    // The constructor without a query (deprecated for `from_query_stdio`, which drops the
    // protocol the terminal named when it does not report its cell size: the reason for
    // this module). It notes tmux (the images then go through its passthrough).
    #[allow(deprecated)]
    let mut p = Picker::from_fontsize(FontSize::new(cell.0, cell.1));
    p.set_protocol_type(protocol);
    p
}

fn protocol_name(p: ProtocolType) -> &'static str {
    match p {
        ProtocolType::Halfblocks => "halfblocks",
        ProtocolType::Sixel => "sixel",
        ProtocolType::Kitty => "kitty",
        ProtocolType::Iterm2 => "iterm2",
    }
}

/// Whether tmux's client terminal has tmux's `RGB` feature (`None`: not in tmux, or tmux has
/// no client to say, as in a detached session).
pub fn tmux_rgb(env: &Env) -> Option<bool> {
    if env.multiplexer != Multiplexer::Tmux || std::env::var_os("TMUX").is_none() {
        return None;
    }
    let out = run_briefly(&["display-message", "-p", "#{client_termfeatures}"])?;
    let features = out.trim();
    if features.is_empty() {
        return None;
    }
    Some(features.split(',').any(|f| f == "RGB"))
}

/// A tmux command's output, if it ends within a second.
fn run_briefly(args: &[&str]) -> Option<String> {
    let mut child = std::process::Command::new("tmux")
        .args(args)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .ok()?;
    let deadline = Instant::now() + Duration::from_secs(1);
    loop {
        match child.try_wait() {
            Ok(Some(status)) => {
                let mut out = String::new();
                if let Some(mut o) = child.stdout.take() {
                    let _ = io::Read::read_to_string(&mut o, &mut out);
                }
                return status.success().then_some(out);
            }
            Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(5)),
            _ => {
                let _ = child.kill();
                let _ = child.wait();
                return None;
            }
        }
    }
}

/// The window size (TIOCGWINSZ on stdout).
pub fn winsize() -> Option<Winsize> {
    let w = rustix::termios::tcgetwinsize(rustix::stdio::stdout()).ok()?;
    Some(Winsize {
        cols: w.ws_col,
        rows: w.ws_row,
        xpixel: w.ws_xpixel,
        ypixel: w.ws_ypixel,
    })
}

/// Sends the query and reads the answers until the device status report or `timeout`.
/// Stdin and stdout must be the terminal, and nothing else may read stdin meanwhile.
pub fn ask_terminal(ask: Ask, tmux: bool, timeout: Duration) -> Answers {
    // The query sets no modes; raw mode (no echo, no line editing) keeps the answers from
    // showing and lets them through at once. crossterm saves the modes and puts them back.
    let raw = crossterm::terminal::enable_raw_mode().is_ok();
    let mut parser = answers::Parser::new();
    let mut out = io::stdout();
    if out
        .write_all(&answers::query(ask, tmux))
        .and_then(|_| out.flush())
        .is_ok()
    {
        let stdin = rustix::stdio::stdin();
        let deadline = Instant::now() + timeout;
        let mut buf = [0u8; 1024];
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            let ts = rustix::event::Timespec {
                tv_sec: left.as_secs() as _,
                tv_nsec: left.subsec_nanos() as _,
            };
            let mut fds = [rustix::event::PollFd::new(
                &stdin,
                rustix::event::PollFlags::IN,
            )];
            match rustix::event::poll(&mut fds, Some(&ts)) {
                Ok(0) => break,
                Ok(_) => {}
                Err(rustix::io::Errno::INTR) => continue,
                Err(_) => break,
            }
            if !fds[0].revents().contains(rustix::event::PollFlags::IN) {
                break;
            }
            match rustix::io::read(stdin, &mut buf) {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    if parser.feed(&buf[..n]) {
                        break;
                    }
                }
            }
        }
    }
    if raw {
        let _ = crossterm::terminal::disable_raw_mode();
    }
    parser.answers
}

/// A line of what the terminal answered, for the help.
fn describe_answers(a: &Answers) -> String {
    if !a.any() {
        return "none within the timeout".into();
    }
    let mut parts = Vec::new();
    if let Some(v) = &a.version {
        parts.push(v.clone());
    }
    if let Some(attrs) = &a.attributes {
        let list: Vec<String> = attrs.iter().map(|n| n.to_string()).collect();
        parts.push(format!("DA1 {}", list.join(";")));
    }
    match a.kitty {
        Some(true) => parts.push("kitty graphics OK".into()),
        Some(false) => parts.push("kitty graphics refused".into()),
        None => {}
    }
    match a.cell {
        Some((w, h)) => parts.push(format!("cell {w}×{h}")),
        None => parts.push("no cell-size report".into()),
    }
    if let Some((w, h)) = a.text_area {
        parts.push(format!("text area {w}×{h}"));
    }
    match a.direct_colour {
        Some(true) => parts.push("DECRQSS 24-bit".into()),
        Some(false) => parts.push("DECRQSS palette".into()),
        None => {}
    }
    if a.rgb_cap == Some(true) {
        parts.push("XTGETTCAP RGB".into());
    }
    if !a.status {
        parts.push("no status report (timed out)".into());
    }
    parts.join(", ")
}

/// The colour depth without asking the terminal (for `print`, whose output may go to a file
/// and whose late answers would land in the shell): the flag, the setting, `NO_COLOR` (where
/// `honour_no_color`), tmux's client, the environment.
pub fn depth_from_env(
    flag: Option<ColorDepth>,
    setting: Option<(ColorDepth, String)>,
    honour_no_color: bool,
) -> (ColorDepth, Reason) {
    let mut env = Env::from_process();
    env.no_color &= honour_no_color;
    let tmux = if flag.is_none() && setting.is_none() {
        tmux_rgb(&env)
    } else {
        None
    };
    decide::colour_depth(flag, setting, &env, None, tmux)
}

/// Decides everything, asking the terminal what the environment does not say. Must run
/// before anything reads stdin (the event loop) and before the alternate screen.
pub fn detect(opts: &Options) -> Detected {
    let env = Env::from_process();
    let tty = io::stdin().is_terminal() && io::stdout().is_terminal();
    let tmux = env.multiplexer == Multiplexer::Tmux;
    let tmux_rgb = if opts.depth.is_none() && opts.depth_setting.is_none() {
        tmux_rgb(&env)
    } else {
        None
    };
    // The colour depth where the environment settles it; the terminal is asked otherwise
    // (not inside tmux: what tmux draws depends on tmux's client, asked above).
    let depth_open =
        !tmux && !decide::depth_settled(opts.depth, opts.depth_setting.clone(), &env, tmux_rgb);
    // Images need the protocol and the cell size; a forced pixel protocol still needs the
    // cell size, unless given.
    let graphics_open = match opts.graphics {
        Graphics::Auto => tty,
        Graphics::Sixel | Graphics::Kitty | Graphics::Iterm2 => opts.cell.is_none(),
        Graphics::Halfblocks | Graphics::None => false,
    };
    let ask = Ask {
        graphics: graphics_open,
        colour: depth_open,
    };
    let answers = (tty && (ask.graphics || ask.colour)).then(|| {
        if tmux {
            // Let the query and the images through to the terminal tmux runs in (for this
            // pane only), as ratatui-image's own query does.
            let _ = run_briefly(&["set-option", "-p", "allow-passthrough", "on"]);
        }
        ask_terminal(ask, tmux, QUERY_TIMEOUT)
    });
    let unanswered = answers.as_ref().is_some_and(|a| !a.status);
    let (protocol, graphics_why) = decide::protocol(opts.graphics, &env, answers.as_ref(), tty);
    let (depth, depth_why) = decide::colour_depth(
        opts.depth,
        opts.depth_setting.clone(),
        &env,
        answers.as_ref(),
        tmux_rgb,
    );
    let pixels = matches!(
        protocol,
        Some(ProtocolType::Sixel | ProtocolType::Kitty | ProtocolType::Iterm2)
    );
    let (cell, source) = decide::cell_size(opts.cell, answers.as_ref(), winsize(), &env);
    let picker = protocol.map(|p| picker(p, cell));
    Detected {
        picker,
        report: Report {
            graphics: protocol.map(protocol_name).unwrap_or("none").to_string(),
            graphics_why,
            cell: pixels.then_some((cell, source)),
            depth,
            depth_why,
            answered: answers.as_ref().map(describe_answers),
        },
        unanswered,
    }
}

/// Parses `--cell-size WxH`.
pub fn parse_cell_size(s: &str) -> Result<(u16, u16), String> {
    let (w, h) = s
        .split_once(['x', 'X', '×'])
        .ok_or_else(|| format!("{s:?}: expected WIDTHxHEIGHT in pixels, e.g. 8x16"))?;
    let n = |v: &str| {
        v.trim()
            .parse::<u16>()
            .ok()
            .filter(|&n| (1..=1000).contains(&n))
    };
    match (n(w), n(h)) {
        (Some(w), Some(h)) => Ok((w, h)),
        _ => Err(format!(
            "{s:?}: expected WIDTHxHEIGHT in pixels, each 1 to 1000, e.g. 8x16"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cell_size_flag() {
        assert_eq!(parse_cell_size("8x16"), Ok((8, 16)));
        assert_eq!(parse_cell_size("10×20"), Ok((10, 20)));
        assert!(parse_cell_size("8").is_err());
        assert!(parse_cell_size("0x16").is_err());
        assert!(parse_cell_size("axb").is_err());
    }

    #[test]
    fn the_report_says_why() {
        let r = Report {
            graphics: "sixel".into(),
            graphics_why: Reason::new("DA1 lists sixel", "the device attributes list sixel"),
            cell: Some(((6, 13), CellSource::WindowSize)),
            depth: ColorDepth::TrueColor,
            depth_why: Reason::new("DECRQSS: 24-bit", "kept a 24-bit colour"),
            answered: Some("XTerm(379)".into()),
        };
        assert_eq!(r.camera_label(), "sixel · DA1 lists sixel");
        let lines = r.lines();
        assert_eq!(lines[0].0, "graphics");
        assert!(
            lines[1].1.starts_with("6×13 px, from the window size"),
            "{lines:?}"
        );
        assert!(lines[2].1.starts_with("truecolor: "), "{lines:?}");
        let guessed = Report {
            cell: Some((DEFAULT_CELL, CellSource::Default)),
            ..r
        };
        assert!(guessed
            .camera_label()
            .ends_with("cell size guessed: --cell-size"));
    }

    /// The colour depth is asked of the terminal only where nothing else settles it.
    #[test]
    fn the_environment_alone_decides_where_it_can() {
        let e = |k: &str, v: &str| {
            let (k, v) = (k.to_string(), v.to_string());
            Env::from_lookup(move |n| (n == k).then(|| v.clone()))
        };
        assert!(!decide::depth_settled(
            None,
            None,
            &e("TERM", "xterm-256color"),
            None
        ));
        assert!(decide::depth_settled(
            None,
            None,
            &e("COLORTERM", "truecolor"),
            None
        ));
        assert!(decide::depth_settled(
            Some(ColorDepth::Ansi16),
            None,
            &e("TERM", "xterm"),
            None
        ));
    }
}
