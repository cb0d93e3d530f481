//! The start-up query and the terminal's answers: what is asked (one burst, ending with a
//! device status report that every terminal answers) and a parser for what comes back, byte
//! by byte, in any order, with anything else (keys typed meanwhile) skipped.
//!
//! Asked, for the graphics: the kitty graphics query (`ESC _ G i=31,a=q ... ESC \`), the
//! primary device attributes (`CSI c`: `4` among them is sixel), the cell size (`CSI 16 t`:
//! `CSI 6 ; h ; w t`) and the text area in pixels (`CSI 14 t`: `CSI 4 ; h ; w t`). For the
//! colours: a 24-bit colour set and read back (`CSI 38;2;1;2;3 m`, then DECRQSS `DCS $ q m ST`:
//! a terminal that keeps the colour answers with `38:2` or `38;2`, one that maps it to its
//! palette with `38;5`), and XTGETTCAP for the `RGB` and `Tc` capabilities. Always: the
//! terminal's name and version (XTVERSION, `CSI > 0 q`) and, last, `CSI 5 n`.
//!
//! Inside tmux the whole query goes through tmux's passthrough (`ESC P tmux; ... ESC \`, its
//! escapes doubled) to the terminal tmux runs in, which answers; tmux hands the answers back.

/// What to ask.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ask {
    /// The image protocols and the cell size.
    pub graphics: bool,
    /// Whether 24-bit colour is kept.
    pub colour: bool,
}

/// What the terminal answered.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Answers {
    /// The primary device attributes (`CSI ? 63 ; 1 ; 4 ; ... c`).
    pub attributes: Option<Vec<u32>>,
    /// The kitty graphics query: `Some(true)` for `OK`, `Some(false)` for an error.
    pub kitty: Option<bool>,
    /// The cell size in pixels, width x height (`CSI 16 t`).
    pub cell: Option<(u16, u16)>,
    /// The text area in pixels, width x height (`CSI 14 t`).
    pub text_area: Option<(u16, u16)>,
    /// XTVERSION: the terminal's name and version (`XTerm(379)`, `tmux 3.3a`, `kitty(0.35.2)`).
    pub version: Option<String>,
    /// DECRQSS of the SGR after a 24-bit colour was set: whether it came back as one.
    pub direct_colour: Option<bool>,
    /// XTGETTCAP `RGB` or `Tc`: whether the terminal says it has either.
    pub rgb_cap: Option<bool>,
    /// The device status report came: everything asked before it was answered or never will be.
    pub status: bool,
}

impl Answers {
    /// Whether the device attributes list sixel graphics (`4`).
    pub fn sixel(&self) -> bool {
        self.attributes.as_ref().is_some_and(|a| a.contains(&4))
    }

    /// Whether anything at all was answered.
    pub fn any(&self) -> bool {
        self.status
            || self.attributes.is_some()
            || self.kitty.is_some()
            || self.cell.is_some()
            || self.text_area.is_some()
            || self.version.is_some()
            || self.direct_colour.is_some()
            || self.rgb_cap.is_some()
    }
}

/// The query's bytes. `tmux`: wrapped in tmux's passthrough.
pub fn query(ask: Ask, tmux: bool) -> Vec<u8> {
    let mut q = String::new();
    if ask.graphics {
        q.push_str("\x1b_Gi=31,s=1,v=1,a=q,t=d,f=24;AAAA\x1b\\");
        q.push_str("\x1b[c");
        q.push_str("\x1b[16t");
        q.push_str("\x1b[14t");
    }
    if ask.colour {
        // Set a 24-bit colour, read the SGR back, reset.
        q.push_str("\x1b[0;38;2;1;2;3m\x1bP$qm\x1b\\\x1b[0m");
        // XTGETTCAP RGB, Tc (hex of the names).
        q.push_str("\x1bP+q524742\x1b\\");
        q.push_str("\x1bP+q5463\x1b\\");
    }
    q.push_str("\x1b[>0q");
    q.push_str("\x1b[5n");
    if tmux {
        let inner = q.replace('\x1b', "\x1b\x1b");
        format!("\x1bPtmux;{inner}\x1b\\").into_bytes()
    } else {
        q.into_bytes()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Ground,
    Esc,
    /// After `ESC [`.
    Csi,
    /// A string: APC (`ESC _`), DCS (`ESC P`) or OSC (`ESC ]`), up to ST or (OSC) BEL.
    Str(u8),
    /// `ESC` inside a string: `\` ends it.
    StrEsc(u8),
}

/// The longest sequence kept; anything longer is dropped (a flood is not an answer).
const MAX_SEQ: usize = 512;

/// Reads answers byte by byte.
#[derive(Debug)]
pub struct Parser {
    state: State,
    buf: Vec<u8>,
    pub answers: Answers,
}

impl Default for Parser {
    fn default() -> Self {
        Parser::new()
    }
}

impl Parser {
    pub fn new() -> Parser {
        Parser {
            state: State::Ground,
            buf: Vec::new(),
            answers: Answers::default(),
        }
    }

    /// Reads `bytes`; `true` once the device status report has come.
    pub fn feed(&mut self, bytes: &[u8]) -> bool {
        for &b in bytes {
            self.push(b);
        }
        self.answers.status
    }

    fn push(&mut self, b: u8) {
        match self.state {
            State::Ground => {
                if b == 0x1b {
                    self.state = State::Esc;
                }
            }
            State::Esc => {
                self.buf.clear();
                self.state = match b {
                    b'[' => State::Csi,
                    b'_' | b'P' | b']' => State::Str(b),
                    0x1b => State::Esc,
                    _ => State::Ground,
                };
            }
            State::Csi => {
                if (0x40..=0x7e).contains(&b) {
                    let params = std::mem::take(&mut self.buf);
                    self.csi(&params, b);
                    self.state = State::Ground;
                } else if b == 0x1b {
                    self.state = State::Esc;
                } else if self.buf.len() < MAX_SEQ {
                    self.buf.push(b);
                } else {
                    self.state = State::Ground;
                }
            }
            State::Str(kind) => {
                if b == 0x1b {
                    self.state = State::StrEsc(kind);
                } else if b == 0x07 && kind == b']' {
                    self.buf.clear();
                    self.state = State::Ground;
                } else if self.buf.len() < MAX_SEQ {
                    self.buf.push(b);
                }
            }
            State::StrEsc(kind) => {
                if b == b'\\' {
                    let body = std::mem::take(&mut self.buf);
                    self.string(kind, &body);
                    self.state = State::Ground;
                } else {
                    // An ESC that does not end the string starts a new sequence.
                    self.state = State::Esc;
                    self.push(b);
                }
            }
        }
    }

    fn csi(&mut self, params: &[u8], fin: u8) {
        let text = String::from_utf8_lossy(params);
        let nums = |s: &str| -> Vec<u32> { s.split(';').filter_map(|p| p.parse().ok()).collect() };
        match fin {
            b'c' => {
                if let Some(rest) = text.strip_prefix('?') {
                    self.answers.attributes = Some(nums(rest));
                }
            }
            b't' => {
                let n = nums(&text);
                if let [kind, h, w] = n[..] {
                    let size = (w > 0 && h > 0 && w <= u16::MAX as u32 && h <= u16::MAX as u32)
                        .then_some((w as u16, h as u16));
                    match kind {
                        6 => self.answers.cell = size.or(self.answers.cell),
                        4 => self.answers.text_area = size.or(self.answers.text_area),
                        _ => {}
                    }
                }
            }
            b'n' if text == "0" || text == "3" => self.answers.status = true,
            _ => {}
        }
    }

    fn string(&mut self, kind: u8, body: &[u8]) {
        let text = String::from_utf8_lossy(body);
        match kind {
            b'_' => {
                if let Some(rest) = text.strip_prefix("Gi=31") {
                    // `Gi=31;OK` or `Gi=31;ENOENT:...` (a key=value list may come first).
                    if let Some((_, msg)) = rest.split_once(';') {
                        self.answers.kitty = Some(msg == "OK");
                    }
                }
            }
            b'P' => {
                if let Some(v) = text.strip_prefix(">|") {
                    self.answers.version = Some(v.trim().to_string());
                } else if let Some(sgr) = text.strip_prefix("1$r") {
                    let direct = sgr.contains("38:2") || sgr.contains("38;2");
                    self.answers.direct_colour = Some(direct);
                } else if text.starts_with("0$r") {
                    self.answers.direct_colour.get_or_insert(false);
                } else if let Some(caps) = text.strip_prefix("1+r") {
                    let names = caps
                        .split(';')
                        .map(|c| c.split('=').next().unwrap_or_default().to_ascii_uppercase());
                    let rgb = names.into_iter().any(|n| n == "524742" || n == "5463");
                    if rgb {
                        self.answers.rgb_cap = Some(true);
                    } else {
                        self.answers.rgb_cap.get_or_insert(false);
                    }
                } else if text.starts_with("0+r") {
                    self.answers.rgb_cap.get_or_insert(false);
                }
            }
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(bytes: &[u8]) -> Answers {
        let mut p = Parser::new();
        // One byte at a time: answers split across reads.
        for b in bytes {
            p.feed(&[*b]);
        }
        p.answers
    }

    /// What Debian's xterm 379 answers as `xterm -ti vt340` with its default settings
    /// (recorded under Xvfb): sixel in the attributes, no window reports, DECRQSS keeping a
    /// 24-bit colour, nothing for XTGETTCAP.
    #[test]
    fn xterm_vt340_with_default_settings() {
        let a = parse(
            b"\x1b[?63;1;2;4;6;9;15;16;22;28c\x1bP1$r0;38:2::1:2:3m\x1b\\\x1bP>|XTerm(379)\x1b\\\x1b[0n",
        );
        assert!(a.sixel());
        assert_eq!(a.kitty, None);
        assert_eq!((a.cell, a.text_area), (None, None));
        assert_eq!(a.version.as_deref(), Some("XTerm(379)"));
        assert_eq!(a.direct_colour, Some(true));
        assert_eq!(a.rgb_cap, None);
        assert!(a.status);
    }

    #[test]
    fn window_reports_and_kitty() {
        let a = parse(
            b"\x1b_Gi=31;OK\x1b\\\x1b[?62;4;22c\x1b[6;17;8t\x1b[4;680;1280t\x1bP1+r524742=382f382f38\x1b\\\x1b[0n",
        );
        assert_eq!(a.kitty, Some(true));
        assert_eq!(a.cell, Some((8, 17)));
        assert_eq!(a.text_area, Some((1280, 680)));
        assert_eq!(a.rgb_cap, Some(true));
        let a = parse(b"\x1b_Gi=31;ENOTSUPPORTED:no\x1b\\\x1bP0+r524742\x1b\\\x1bP0$r\x1b\\");
        assert_eq!(a.kitty, Some(false));
        assert_eq!(a.rgb_cap, Some(false));
        assert_eq!(a.direct_colour, Some(false));
        assert!(!a.status);
    }

    #[test]
    fn a_palette_terminal_and_noise() {
        // Keys typed during the query, an OSC answer ended by BEL, a cursor report, a
        // zero-sized cell report, then the status.
        let a = parse(b"jk\x1b]11;rgb:0000/0000/0000\x07\x1b[12;1R\x1b[6;0;0t\x1bP1$r0;38;5;16m\x1b\\\x1b[?1;2c\x1b[0n");
        assert_eq!(a.direct_colour, Some(false));
        assert_eq!(a.cell, None);
        assert!(!a.sixel());
        assert!(a.status);
        // A flood without an end is not an answer, and the parser survives it.
        let mut p = Parser::new();
        p.feed(b"\x1bP");
        p.feed(&vec![b'x'; 100_000]);
        p.feed(b"\x1b\\\x1b[0n");
        assert!(p.answers.status);
        assert_eq!(p.answers.version, None);
    }

    #[test]
    fn the_query_asks_what_it_should() {
        let q = String::from_utf8(query(
            Ask {
                graphics: true,
                colour: true,
            },
            false,
        ))
        .unwrap();
        for part in [
            "\x1b_G", "\x1b[c", "\x1b[16t", "\x1b[14t", "\x1bP$qm", "\x1b[>0q",
        ] {
            assert!(q.contains(part), "{part:?} in {q:?}");
        }
        assert!(q.ends_with("\x1b[5n"));
        let q = String::from_utf8(query(
            Ask {
                graphics: false,
                colour: false,
            },
            true,
        ))
        .unwrap();
        assert_eq!(q, "\x1bPtmux;\x1b\x1b[>0q\x1b\x1b[5n\x1b\\");
    }
}
