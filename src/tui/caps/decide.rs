//! The decisions, from the environment and the answers: pure functions, each with the reason
//! it gives (a short one for the camera panel, a full one for the help).

use ratatui_image::picker::ProtocolType;

use super::answers::Answers;
use crate::tui::terminal::Graphics;
use crate::tui::theme::ColorDepth;

/// A decision's reason: a few words, and a sentence.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Reason {
    pub brief: String,
    pub full: String,
}

impl Reason {
    pub fn new(brief: impl Into<String>, full: impl Into<String>) -> Reason {
        Reason {
            brief: brief.into(),
            full: full.into(),
        }
    }
}

/// The terminal multiplexer the app runs in, if any.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Multiplexer {
    #[default]
    None,
    /// tmux: queries and images go through its passthrough.
    Tmux,
    /// GNU screen: no images through it.
    Screen,
}

/// Environment variables that name a terminal known to draw 24-bit colour.
pub const TRUECOLOR_VARS: [&str; 7] = [
    "KITTY_WINDOW_ID",
    "WEZTERM_EXECUTABLE",
    "KONSOLE_VERSION",
    "WT_SESSION",
    "ALACRITTY_WINDOW_ID",
    "ITERM_SESSION_ID",
    "GHOSTTY_RESOURCES_DIR",
];

/// What the environment says about the terminal.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Env {
    pub term: String,
    pub colorterm: String,
    pub term_program: String,
    pub lc_terminal: String,
    /// `NO_COLOR` set and not empty.
    pub no_color: bool,
    pub multiplexer: Multiplexer,
    /// `VTE_VERSION` (GNOME Terminal, Tilix, ...): 24-bit colour from 3600 on.
    pub vte_version: Option<u32>,
    /// Which of [`TRUECOLOR_VARS`] are set.
    pub known: Vec<&'static str>,
}

impl Env {
    /// The process's environment.
    pub fn from_process() -> Env {
        Env::from_lookup(|k| std::env::var(k).ok())
    }

    /// From a lookup of variables (tests give their own).
    pub fn from_lookup(var: impl Fn(&str) -> Option<String>) -> Env {
        let get = |k: &str| var(k).unwrap_or_default();
        let term = get("TERM");
        let term_program = get("TERM_PROGRAM");
        // The rule ratatui-image wraps images for tmux by: the query must agree with it.
        let multiplexer = if term.starts_with("tmux") || term_program == "tmux" {
            Multiplexer::Tmux
        } else if var("STY").is_some_and(|s| !s.is_empty()) || term.starts_with("screen") {
            Multiplexer::Screen
        } else {
            Multiplexer::None
        };
        Env {
            colorterm: get("COLORTERM"),
            lc_terminal: get("LC_TERMINAL"),
            no_color: var("NO_COLOR").is_some_and(|s| !s.is_empty()),
            vte_version: var("VTE_VERSION").and_then(|v| v.trim().parse().ok()),
            known: TRUECOLOR_VARS
                .into_iter()
                .filter(|k| var(k).is_some_and(|s| !s.is_empty()))
                .collect(),
            term,
            term_program,
            multiplexer,
        }
    }

    fn wezterm(&self) -> bool {
        self.known.contains(&"WEZTERM_EXECUTABLE") || self.term_program.contains("WezTerm")
    }

    fn konsole(&self) -> bool {
        self.known.contains(&"KONSOLE_VERSION")
    }

    /// A terminal that draws iTerm2's inline images, by name (ratatui-image's list).
    fn iterm2_by_name(&self) -> Option<String> {
        const PROGRAMS: [&str; 9] = [
            "iTerm",
            "WezTerm",
            "mintty",
            "vscode",
            "Tabby",
            "Hyper",
            "rio",
            "Bobcat",
            "WarpTerminal",
        ];
        if PROGRAMS.iter().any(|p| self.term_program.contains(p)) {
            return Some(format!("TERM_PROGRAM={}", self.term_program));
        }
        if self.lc_terminal.contains("iTerm") {
            return Some(format!("LC_TERMINAL={}", self.lc_terminal));
        }
        // Inside tmux TERM_PROGRAM is tmux's: the terminals' own variables still say.
        for k in ["ITERM_SESSION_ID", "WEZTERM_EXECUTABLE"] {
            if self.known.contains(&k) {
                return Some(format!("{k} is set"));
            }
        }
        None
    }
}

/// The cell size assumed when nothing reports it.
pub const DEFAULT_CELL: (u16, u16) = (8, 16);

/// Where the cell size came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CellSource {
    /// `--cell-size`.
    Flag,
    /// The terminal's cell-size report (`CSI 16 t`).
    CellReport,
    /// The terminal's text-area report (`CSI 14 t`) over the window's columns and rows.
    TextArea,
    /// The pixel fields of the window-size ioctl (TIOCGWINSZ).
    WindowSize,
    /// Nothing reported it: [`DEFAULT_CELL`].
    Default,
}

impl CellSource {
    pub fn describe(self) -> &'static str {
        match self {
            CellSource::Flag => "from --cell-size",
            CellSource::CellReport => "from the terminal's cell-size report (CSI 16 t)",
            CellSource::TextArea => "from the terminal's text-area report (CSI 14 t)",
            CellSource::WindowSize => "from the window size's pixel fields (TIOCGWINSZ)",
            CellSource::Default => "a guess: nothing reported it (correct it with --cell-size WxH)",
        }
    }
}

/// The window-size ioctl's answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Winsize {
    pub cols: u16,
    pub rows: u16,
    pub xpixel: u16,
    pub ypixel: u16,
}

/// Whether a cell size is one a terminal can have.
fn plausible((w, h): (u16, u16)) -> bool {
    (2..=200).contains(&w) && (4..=400).contains(&h)
}

/// The cell size in pixels and where it came from: `--cell-size`, else the terminal's cell
/// report, its text-area report over the window's cells (not inside tmux: the area is the
/// outer terminal's, the cells the pane's), the window size's pixel fields, or
/// [`DEFAULT_CELL`].
pub fn cell_size(
    flag: Option<(u16, u16)>,
    answers: Option<&Answers>,
    winsize: Option<Winsize>,
    env: &Env,
) -> ((u16, u16), CellSource) {
    if let Some(c) = flag {
        return (c, CellSource::Flag);
    }
    if let Some(c) = answers.and_then(|a| a.cell).filter(|&c| plausible(c)) {
        return (c, CellSource::CellReport);
    }
    let ws = winsize.filter(|w| w.cols > 0 && w.rows > 0);
    if env.multiplexer != Multiplexer::Tmux {
        if let (Some((pw, ph)), Some(ws)) = (answers.and_then(|a| a.text_area), ws) {
            let c = (pw / ws.cols, ph / ws.rows);
            if plausible(c) {
                return (c, CellSource::TextArea);
            }
        }
    }
    if let Some(ws) = ws {
        let c = (ws.xpixel / ws.cols, ws.ypixel / ws.rows);
        if plausible(c) {
            return (c, CellSource::WindowSize);
        }
    }
    (DEFAULT_CELL, CellSource::Default)
}

/// The image protocol (`None`: no images) and why.
pub fn protocol(
    choice: Graphics,
    env: &Env,
    answers: Option<&Answers>,
    tty: bool,
) -> (Option<ProtocolType>, Reason) {
    let forced = |p: ProtocolType, name: &str| {
        (
            Some(p),
            Reason::new(
                format!("--graphics {name}"),
                format!("asked for with --graphics {name}"),
            ),
        )
    };
    match choice {
        Graphics::None => {
            return (
                None,
                Reason::new("--graphics none", "no images: --graphics none"),
            )
        }
        Graphics::Halfblocks => return forced(ProtocolType::Halfblocks, "halfblocks"),
        Graphics::Kitty => return forced(ProtocolType::Kitty, "kitty"),
        Graphics::Sixel => return forced(ProtocolType::Sixel, "sixel"),
        Graphics::Iterm2 => return forced(ProtocolType::Iterm2, "iterm2"),
        Graphics::Auto => {}
    }
    let half =
        |brief: &str, full: String| (Some(ProtocolType::Halfblocks), Reason::new(brief, full));
    if !tty {
        return half(
            "not a terminal",
            "stdin or stdout is not a terminal: nothing to ask".into(),
        );
    }
    if env.multiplexer == Multiplexer::Screen {
        return half(
            "GNU screen",
            "attnscope sends no images through GNU screen (screen does not place them, and \
             its DCS passthrough takes an image only cut into short pieces)"
                .into(),
        );
    }
    let tmux = env.multiplexer == Multiplexer::Tmux;
    let answered = answers.filter(|a| a.any());
    let Some(a) = answered else {
        if let Some(by) = env.iterm2_by_name().filter(|_| !env.konsole()) {
            return (
                Some(ProtocolType::Iterm2),
                Reason::new(
                    "iTerm2 by name",
                    format!("no answer, but {by} names a terminal with iTerm2 images"),
                ),
            );
        }
        return if tmux {
            half(
                "tmux: no answer",
                "the terminal tmux runs in did not answer through tmux's passthrough within \
                 the timeout (tmux 3.3 and later pass it only with allow-passthrough on, \
                 which attnscope sets for its pane; a detached session has no terminal)"
                    .into(),
            )
        } else {
            half(
                "no answer",
                "the terminal answered no query within the timeout".into(),
            )
        };
    };
    let via = if tmux {
        " (through tmux's passthrough)"
    } else {
        ""
    };
    let version = a.version.clone().unwrap_or_default();
    // ratatui-image's exceptions: WezTerm draws iTerm2's images better than its sixel and
    // kitty; Konsole's sixel and kitty draw wrongly.
    let wezterm = env.wezterm() || version.starts_with("WezTerm");
    let konsole = env.konsole() || version.starts_with("Konsole");
    if !wezterm && !konsole {
        if a.kitty == Some(true) {
            return (
                Some(ProtocolType::Kitty),
                Reason::new(
                    "kitty graphics",
                    format!("the terminal answered the kitty graphics query with OK{via}"),
                ),
            );
        }
        if a.sixel() {
            return (
                Some(ProtocolType::Sixel),
                Reason::new(
                    "DA1 lists sixel",
                    format!("the terminal's device attributes (DA1) list sixel graphics{via}"),
                ),
            );
        }
    }
    let by_version = ["iTerm2", "WezTerm", "mintty"]
        .iter()
        .any(|n| version.starts_with(n))
        .then(|| format!("its XTVERSION answer ({version})"));
    if let Some(by) = env.iterm2_by_name().or(by_version).filter(|_| !konsole) {
        return (
            Some(ProtocolType::Iterm2),
            Reason::new(
                "iTerm2 by name",
                format!("{by} names a terminal with iTerm2 images"),
            ),
        );
    }
    if konsole {
        return half(
            "Konsole",
            "Konsole: its sixel and kitty images draw wrongly (ratatui-image's notes)".into(),
        );
    }
    half(
        "no image protocol",
        format!(
            "the terminal answered{via}, with neither sixel (DA1) nor kitty graphics, and is \
             not known for iTerm2 images"
        ),
    )
}

/// The colour depth and why. `flag`: `--color-depth`; `setting`: the configured depth and where
/// it was set (`ATTNSCOPE_COLOR_DEPTH`, the theme file); `tmux_rgb`: whether tmux's client
/// terminal has tmux's `RGB` feature (`None`: not in tmux, or no client to ask).
pub fn colour_depth(
    flag: Option<ColorDepth>,
    setting: Option<(ColorDepth, String)>,
    env: &Env,
    answers: Option<&Answers>,
    tmux_rgb: Option<bool>,
) -> (ColorDepth, Reason) {
    settled_depth(flag, setting, env, answers, tmux_rgb)
        .unwrap_or_else(|| fallback_depth(env, answers))
}

/// Whether the colour depth is settled without the terminal's answers (then nothing need be
/// asked for it).
pub fn depth_settled(
    flag: Option<ColorDepth>,
    setting: Option<(ColorDepth, String)>,
    env: &Env,
    tmux_rgb: Option<bool>,
) -> bool {
    settled_depth(flag, setting, env, None, tmux_rgb).is_some()
}

/// The depth where something says it (the flag, the setting, `NO_COLOR`, tmux, screen, the
/// environment, an answer saying 24-bit); `None`: only the fallbacks are left.
fn settled_depth(
    flag: Option<ColorDepth>,
    setting: Option<(ColorDepth, String)>,
    env: &Env,
    answers: Option<&Answers>,
    tmux_rgb: Option<bool>,
) -> Option<(ColorDepth, Reason)> {
    use ColorDepth as D;
    if let Some(d) = flag {
        return Some((
            d,
            Reason::new(
                format!("--color-depth {}", d.name()),
                format!("asked for with --color-depth {}", d.name()),
            ),
        ));
    }
    if let Some((d, by)) = setting {
        return Some((
            d,
            Reason::new(by.clone(), format!("set to {} by {by}", d.name())),
        ));
    }
    if env.no_color {
        return Some((
            D::None,
            Reason::new("NO_COLOR", "NO_COLOR is set: no colours"),
        ));
    }
    if env.multiplexer == Multiplexer::Tmux {
        match tmux_rgb {
            Some(true) => {
                return Some((
                    D::TrueColor,
                    Reason::new(
                        "tmux: RGB",
                        "tmux's client terminal has tmux's RGB feature: tmux passes 24-bit \
                         colour on",
                    ),
                ))
            }
            Some(false) => {
                return Some((
                    D::Ansi256,
                    Reason::new(
                        "tmux: no RGB",
                        "tmux's client terminal lacks tmux's RGB feature, so tmux would draw \
                         24-bit colour in the 256-colour palette itself: attnscope maps to the \
                         palette perceptually instead (give tmux the feature: set -as \
                         terminal-features ',TERM*:RGB')",
                    ),
                ))
            }
            None => {}
        }
    }
    if env.multiplexer == Multiplexer::Screen {
        let d = if env.term.contains("256") {
            D::Ansi256
        } else {
            D::Ansi16
        };
        return Some((
            d,
            Reason::new(
                "GNU screen",
                format!(
                    "GNU screen 4 has no 24-bit colour: {} by its TERM={}",
                    d.name(),
                    env.term
                ),
            ),
        ));
    }
    let ct = env.colorterm.to_ascii_lowercase();
    if ct == "truecolor" || ct == "24bit" {
        return Some((
            D::TrueColor,
            Reason::new(
                format!("COLORTERM={}", env.colorterm),
                format!("COLORTERM={} says 24-bit colour", env.colorterm),
            ),
        ));
    }
    let term = env.term.as_str();
    if ["-direct", "-truecolor", "-24bit"]
        .iter()
        .any(|s| term.ends_with(s))
    {
        return Some((
            D::TrueColor,
            Reason::new(
                format!("TERM={term}"),
                format!("TERM={term} names a 24-bit colour terminal"),
            ),
        ));
    }
    if let Some(a) = answers {
        if a.direct_colour == Some(true) {
            return Some((
                D::TrueColor,
                Reason::new(
                    "DECRQSS: 24-bit",
                    "the terminal kept a 24-bit colour it was given (read back with DECRQSS)",
                ),
            ));
        }
        if a.rgb_cap == Some(true) {
            return Some((
                D::TrueColor,
                Reason::new(
                    "XTGETTCAP RGB",
                    "the terminal reports the RGB or Tc capability (XTGETTCAP)",
                ),
            ));
        }
        if let Some(v) = a.version.as_deref().filter(|v| truecolor_version(v)) {
            return Some((
                D::TrueColor,
                Reason::new(
                    format!("XTVERSION {v}"),
                    format!("the terminal names itself {v} (XTVERSION), which draws 24-bit colour"),
                ),
            ));
        }
    }
    if let Some(k) = env.known.first() {
        return Some((
            D::TrueColor,
            Reason::new(
                format!("{k} set"),
                format!("{k} is set: a terminal that draws 24-bit colour"),
            ),
        ));
    }
    if env.vte_version.is_some_and(|v| v >= 3600) {
        return Some((
            D::TrueColor,
            Reason::new(
                "VTE terminal",
                "VTE_VERSION is 3600 or later: a VTE terminal draws 24-bit colour",
            ),
        ));
    }
    const PROGRAMS: [&str; 7] = [
        "iTerm.app",
        "WezTerm",
        "vscode",
        "ghostty",
        "Hyper",
        "Tabby",
        "WarpTerminal",
    ];
    if PROGRAMS.contains(&env.term_program.as_str()) {
        return Some((
            D::TrueColor,
            Reason::new(
                format!("TERM_PROGRAM={}", env.term_program),
                format!(
                    "TERM_PROGRAM={} names a terminal that draws 24-bit colour",
                    env.term_program
                ),
            ),
        ));
    }
    const TERMS: [&str; 6] = [
        "xterm-kitty",
        "alacritty",
        "foot",
        "wezterm",
        "xterm-ghostty",
        "contour",
    ];
    if TERMS
        .iter()
        .any(|t| term == *t || term.starts_with(&format!("{t}-")))
    {
        return Some((
            D::TrueColor,
            Reason::new(
                format!("TERM={term}"),
                format!("TERM={term} names a terminal that draws 24-bit colour"),
            ),
        ));
    }
    None
}

/// The depth where nothing says 24-bit colour: the palette the answers or TERM name.
fn fallback_depth(env: &Env, answers: Option<&Answers>) -> (ColorDepth, Reason) {
    use ColorDepth as D;
    let term = env.term.as_str();
    if answers.is_some_and(|a| a.direct_colour == Some(false)) {
        return (
            D::Ansi256,
            Reason::new(
                "DECRQSS: palette",
                "the terminal turned a 24-bit colour into a palette colour (read back with \
                 DECRQSS): the 256-colour palette, mapped perceptually",
            ),
        );
    }
    let base = term.split('-').next().unwrap_or_default();
    if term.contains("256") {
        return (
            D::Ansi256,
            Reason::new(
                format!("TERM={term}"),
                format!(
                    "TERM={term} and nothing says 24-bit colour (COLORTERM unset, no answer \
                     saying so): the 256-colour palette, mapped perceptually"
                ),
            ),
        );
    }
    if term.ends_with("-16color")
        || term.ends_with("-color")
        || term.ends_with("-8color")
        || [
            "linux", "vt100", "vt102", "vt220", "ansi", "cons25", "rxvt", "dumb",
        ]
        .contains(&base)
            && !term.contains("256")
    {
        return (
            D::Ansi16,
            Reason::new(
                format!("TERM={term}"),
                format!("TERM={term} has 16 colours or fewer"),
            ),
        );
    }
    (
        D::Ansi256,
        Reason::new(
            "no 24-bit sign",
            "nothing says 24-bit colour (COLORTERM unset, TERM plain, no answer saying so): \
             the 256-colour palette, mapped perceptually",
        ),
    )
}

/// Whether an XTVERSION answer names a terminal that draws 24-bit colour.
fn truecolor_version(v: &str) -> bool {
    // xterm draws direct colour from patch 331 on.
    if let Some(n) = v.strip_prefix("XTerm(") {
        return n
            .trim_end_matches(')')
            .parse::<u32>()
            .is_ok_and(|n| n >= 331);
    }
    [
        "kitty",
        "WezTerm",
        "foot",
        "iTerm2",
        "ghostty",
        "contour",
        "mintty",
        "Konsole",
        "Alacritty",
        "rio",
    ]
    .iter()
    .any(|n| v.to_ascii_lowercase().starts_with(&n.to_ascii_lowercase()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tui::caps::answers::Parser;

    fn env(vars: &[(&str, &str)]) -> Env {
        Env::from_lookup(|k| {
            vars.iter()
                .find(|(n, _)| *n == k)
                .map(|(_, v)| v.to_string())
        })
    }

    fn answers(bytes: &[u8]) -> Answers {
        let mut p = Parser::new();
        p.feed(bytes);
        p.answers
    }

    const VT340: &[u8] = b"\x1b[?63;1;2;4;6;9;15;16;22;28c\x1bP1$r0;38:2::1:2:3m\x1b\\\x1bP>|XTerm(379)\x1b\\\x1b[0n";

    /// The case: xterm as a VT340 with its default settings, which refuses the window
    /// reports. Sixel all the same, the cell size from the window size's pixel fields
    /// (xterm's 80x24 of 6x13 cells and its 2-pixel border: 484x316), 24-bit colour from
    /// DECRQSS although COLORTERM is unset.
    #[test]
    fn xterm_vt340_default_settings_gets_sixel_and_truecolor() {
        let e = env(&[("TERM", "xterm")]);
        let a = answers(VT340);
        let (p, why) = protocol(Graphics::Auto, &e, Some(&a), true);
        assert_eq!(p, Some(ProtocolType::Sixel));
        assert_eq!(why.brief, "DA1 lists sixel");
        let ws = Winsize {
            cols: 80,
            rows: 24,
            xpixel: 484,
            ypixel: 316,
        };
        assert_eq!(
            cell_size(None, Some(&a), Some(ws), &e),
            ((6, 13), CellSource::WindowSize)
        );
        let (d, why) = colour_depth(None, None, &e, Some(&a), None);
        assert_eq!(d, ColorDepth::TrueColor);
        assert_eq!(why.brief, "DECRQSS: 24-bit");
    }

    #[test]
    fn the_cell_size_from_each_source() {
        let e = env(&[]);
        let ws = Winsize {
            cols: 100,
            rows: 40,
            xpixel: 0,
            ypixel: 0,
        };
        let a = answers(b"\x1b[6;17;8t\x1b[4;800;1000t");
        assert_eq!(
            cell_size(Some((9, 19)), Some(&a), Some(ws), &e),
            ((9, 19), CellSource::Flag)
        );
        assert_eq!(
            cell_size(None, Some(&a), Some(ws), &e),
            ((8, 17), CellSource::CellReport)
        );
        let a = answers(b"\x1b[4;800;1000t");
        assert_eq!(
            cell_size(None, Some(&a), Some(ws), &e),
            ((10, 20), CellSource::TextArea)
        );
        // In tmux the text area is the outer terminal's: not over the pane's cells.
        let tmux = env(&[("TERM", "tmux-256color")]);
        assert_eq!(
            cell_size(None, Some(&a), Some(ws), &tmux),
            (DEFAULT_CELL, CellSource::Default)
        );
        assert_eq!(
            cell_size(None, None, Some(ws), &e),
            (DEFAULT_CELL, CellSource::Default)
        );
        // An absurd size is no size.
        let ws = Winsize {
            cols: 80,
            rows: 24,
            xpixel: 80,
            ypixel: 24,
        };
        assert_eq!(cell_size(None, None, Some(ws), &e).1, CellSource::Default);
    }

    #[test]
    fn protocols_by_answer_and_name() {
        let e = env(&[("TERM", "xterm-256color")]);
        let none = answers(b"");
        let (p, why) = protocol(Graphics::Auto, &e, Some(&none), true);
        assert_eq!(
            (p, why.brief.as_str()),
            (Some(ProtocolType::Halfblocks), "no answer")
        );
        let (p, why) = protocol(Graphics::Auto, &e, None, true);
        assert_eq!(
            (p, why.brief.as_str()),
            (Some(ProtocolType::Halfblocks), "no answer")
        );
        let plain = answers(b"\x1b[?62;22c\x1b[0n");
        let (p, why) = protocol(Graphics::Auto, &e, Some(&plain), true);
        assert_eq!(
            (p, why.brief.as_str()),
            (Some(ProtocolType::Halfblocks), "no image protocol")
        );
        let kitty = answers(b"\x1b_Gi=31;OK\x1b\\\x1b[?62;4c\x1b[0n");
        assert_eq!(
            protocol(Graphics::Auto, &e, Some(&kitty), true).0,
            Some(ProtocolType::Kitty)
        );
        let wez = env(&[("TERM", "xterm-256color"), ("WEZTERM_EXECUTABLE", "/x")]);
        assert_eq!(
            protocol(Graphics::Auto, &wez, Some(&kitty), true).0,
            Some(ProtocolType::Iterm2)
        );
        let iterm = env(&[("TERM_PROGRAM", "iTerm.app")]);
        assert_eq!(
            protocol(Graphics::Auto, &iterm, Some(&plain), true).0,
            Some(ProtocolType::Iterm2)
        );
        // Forced, off, not a terminal, GNU screen.
        let (p, why) = protocol(Graphics::Sixel, &e, None, true);
        assert_eq!(
            (p, why.brief.as_str()),
            (Some(ProtocolType::Sixel), "--graphics sixel")
        );
        assert_eq!(protocol(Graphics::None, &e, None, true).0, None);
        assert_eq!(
            protocol(Graphics::Auto, &e, Some(&kitty), false).1.brief,
            "not a terminal"
        );
        let screen = env(&[("TERM", "screen-256color"), ("STY", "1.pts-0")]);
        let (p, why) = protocol(Graphics::Auto, &screen, Some(&kitty), true);
        assert_eq!(
            (p, why.brief.as_str()),
            (Some(ProtocolType::Halfblocks), "GNU screen")
        );
        // tmux: the outer terminal's answers, through the passthrough.
        let tmux = env(&[("TERM", "tmux-256color"), ("TERM_PROGRAM", "tmux")]);
        let (p, why) = protocol(Graphics::Auto, &tmux, Some(&answers(VT340)), true);
        assert_eq!(p, Some(ProtocolType::Sixel));
        assert!(why.full.contains("passthrough"), "{why:?}");
        assert_eq!(
            protocol(Graphics::Auto, &tmux, None, true).1.brief,
            "tmux: no answer"
        );
    }

    #[test]
    fn colour_depth_from_each_sign() {
        let d = |vars: &[(&str, &str)], a: Option<&[u8]>, tmux: Option<bool>| {
            let a = a.map(answers);
            colour_depth(None, None, &env(vars), a.as_ref(), tmux)
        };
        let x256 = [("TERM", "xterm-256color")];
        assert_eq!(d(&x256, None, None).0, ColorDepth::Ansi256);
        assert_eq!(
            d(
                &[("TERM", "xterm-256color"), ("COLORTERM", "truecolor")],
                None,
                None
            )
            .0,
            ColorDepth::TrueColor
        );
        assert_eq!(
            d(&[("TERM", "xterm-direct")], None, None).0,
            ColorDepth::TrueColor
        );
        assert_eq!(
            d(&x256, Some(b"\x1bP1+r5463\x1b\\"), None).1.brief,
            "XTGETTCAP RGB"
        );
        assert_eq!(
            d(&x256, Some(b"\x1bP>|kitty(0.35.2)\x1b\\"), None).0,
            ColorDepth::TrueColor
        );
        assert_eq!(
            d(&x256, Some(b"\x1bP>|XTerm(300)\x1b\\"), None).0,
            ColorDepth::Ansi256
        );
        assert_eq!(
            d(&x256, Some(b"\x1bP1$r0;38;5;16m\x1b\\"), None).1.brief,
            "DECRQSS: palette"
        );
        assert_eq!(
            d(&[("TERM", "xterm"), ("VTE_VERSION", "7600")], None, None).0,
            ColorDepth::TrueColor
        );
        assert_eq!(
            d(&[("TERM", "xterm"), ("KITTY_WINDOW_ID", "1")], None, None).0,
            ColorDepth::TrueColor
        );
        assert_eq!(d(&[("TERM", "linux")], None, None).0, ColorDepth::Ansi16);
        assert_eq!(
            d(&[("TERM", "xterm-16color")], None, None).0,
            ColorDepth::Ansi16
        );
        assert_eq!(d(&[("TERM", "xterm")], None, None).0, ColorDepth::Ansi256);
        assert_eq!(
            d(
                &[
                    ("TERM", "xterm"),
                    ("NO_COLOR", "1"),
                    ("COLORTERM", "truecolor")
                ],
                None,
                None
            )
            .0,
            ColorDepth::None
        );
        // tmux: its client's RGB feature decides, whatever the outer terminal says.
        let tmux = [("TERM", "tmux-256color"), ("COLORTERM", "truecolor")];
        assert_eq!(d(&tmux, Some(VT340), Some(false)).0, ColorDepth::Ansi256);
        assert_eq!(d(&tmux, None, Some(true)).0, ColorDepth::TrueColor);
        assert_eq!(d(&tmux, None, None).0, ColorDepth::TrueColor);
        let screen = [
            ("TERM", "screen"),
            ("STY", "1.x"),
            ("COLORTERM", "truecolor"),
        ];
        assert_eq!(d(&screen, None, None).0, ColorDepth::Ansi16);
        // The flag over everything; the setting over NO_COLOR.
        let e = env(&[("NO_COLOR", "1"), ("COLORTERM", "truecolor")]);
        assert_eq!(
            colour_depth(Some(ColorDepth::Ansi16), None, &e, None, None).0,
            ColorDepth::Ansi16
        );
        let (dd, why) = colour_depth(
            None,
            Some((ColorDepth::Ansi256, "ATTNSCOPE_COLOR_DEPTH".into())),
            &e,
            None,
            None,
        );
        assert_eq!(dd, ColorDepth::Ansi256);
        assert_eq!(why.brief, "ATTNSCOPE_COLOR_DEPTH");
    }
}
