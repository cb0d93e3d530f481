//! Keys: each section of the app lists its own key commands (gitui-style), and that one table
//! drives the key lookup, the key bar and the help popup, so they never disagree. Input that
//! is not one key (digits of a jump, typed text, clicks) is listed in the same table as a fixed
//! entry. A user keymap file (TOML) overrides only the actions it lists:
//!
//! ```toml
//! [steps]
//! step-next = ["right", "n"]
//! play-pause = "p"
//! ```

use std::fmt;

use crossterm::event::{KeyCode, KeyEvent, KeyModifiers};
use serde::{Deserialize, Serialize};

use super::action::Action;

/// A section of the keymap: a part of the app with key commands of its own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Section {
    Global,
    /// Stepping through the episode.
    Steps,
    Relevancy,
    Camera,
    Attention,
    Browser,
    Help,
}

impl Section {
    pub const ALL: [Section; 7] = [
        Section::Global,
        Section::Steps,
        Section::Relevancy,
        Section::Camera,
        Section::Attention,
        Section::Browser,
        Section::Help,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Section::Global => "global",
            Section::Steps => "steps",
            Section::Relevancy => "relevancy",
            Section::Camera => "camera",
            Section::Attention => "attention",
            Section::Browser => "browser",
            Section::Help => "help",
        }
    }
    pub fn parse(s: &str) -> Option<Section> {
        // `timeline` was the section's name before it was `steps`.
        let s = if s == "timeline" { "steps" } else { s };
        Section::ALL.into_iter().find(|c| c.name() == s)
    }
}

/// One key with its modifiers. Shift is part of a character (`H`), not a modifier.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Key {
    pub code: KeyCode,
    pub mods: KeyModifiers,
}

impl Key {
    pub const fn plain(code: KeyCode) -> Key {
        Key {
            code,
            mods: KeyModifiers::NONE,
        }
    }
    pub const fn ch(c: char) -> Key {
        Key::plain(KeyCode::Char(c))
    }
    /// `q`, `Q`, `?`, `space`, `esc`, `enter`, `tab`, `backtab`, `left`, `right`, `up`, `down`,
    /// `pgup`, `pgdn`, `home`, `end`, `f1`..`f12`, with `ctrl-` / `alt-` prefixes.
    pub fn parse(s: &str) -> Option<Key> {
        let mut mods = KeyModifiers::NONE;
        let mut rest = s;
        loop {
            let lower = rest.to_ascii_lowercase();
            if rest.len() > 5 && lower.starts_with("ctrl-") {
                mods |= KeyModifiers::CONTROL;
                rest = &rest[5..];
            } else if rest.len() > 4 && lower.starts_with("alt-") {
                mods |= KeyModifiers::ALT;
                rest = &rest[4..];
            } else {
                break;
            }
        }
        let code = match rest.to_ascii_lowercase().as_str() {
            "space" => KeyCode::Char(' '),
            "esc" | "escape" => KeyCode::Esc,
            "enter" | "return" => KeyCode::Enter,
            "tab" => KeyCode::Tab,
            "backtab" | "shift-tab" => KeyCode::BackTab,
            "left" => KeyCode::Left,
            "right" => KeyCode::Right,
            "up" => KeyCode::Up,
            "down" => KeyCode::Down,
            "pgup" | "pageup" => KeyCode::PageUp,
            "pgdn" | "pagedown" => KeyCode::PageDown,
            "home" => KeyCode::Home,
            "end" => KeyCode::End,
            "backspace" => KeyCode::Backspace,
            "delete" | "del" => KeyCode::Delete,
            f if f.len() >= 2 && f.starts_with('f') && f[1..].parse::<u8>().is_ok() => {
                let n: u8 = f[1..].parse().ok()?;
                if !(1..=12).contains(&n) {
                    return None;
                }
                KeyCode::F(n)
            }
            _ => {
                let mut chars = rest.chars();
                let c = chars.next()?;
                if chars.next().is_some() {
                    return None;
                }
                KeyCode::Char(c)
            }
        };
        Some(Key { code, mods })
    }
    /// Whether a key event is this key.
    pub fn matches(&self, ev: &KeyEvent) -> bool {
        let relevant = KeyModifiers::CONTROL | KeyModifiers::ALT;
        let ev_mods = ev.modifiers & relevant;
        match (self.code, ev.code) {
            // crossterm reports shift-tab as BackTab (sometimes with SHIFT).
            (KeyCode::BackTab, KeyCode::BackTab) => ev_mods == self.mods,
            (KeyCode::Char(a), KeyCode::Char(b)) => {
                let same = if self.mods.contains(KeyModifiers::CONTROL) {
                    a.eq_ignore_ascii_case(&b)
                } else {
                    a == b
                };
                same && ev_mods == self.mods
            }
            (a, b) => a == b && ev_mods == self.mods,
        }
    }
}

impl fmt::Display for Key {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.mods.contains(KeyModifiers::CONTROL) {
            f.write_str("ctrl-")?;
        }
        if self.mods.contains(KeyModifiers::ALT) {
            f.write_str("alt-")?;
        }
        match self.code {
            KeyCode::Char(' ') => f.write_str("space"),
            KeyCode::Char(c) => write!(f, "{c}"),
            KeyCode::Esc => f.write_str("esc"),
            KeyCode::Enter => f.write_str("enter"),
            KeyCode::Tab => f.write_str("tab"),
            KeyCode::BackTab => f.write_str("shift-tab"),
            KeyCode::Left => f.write_str("←"),
            KeyCode::Right => f.write_str("→"),
            KeyCode::Up => f.write_str("↑"),
            KeyCode::Down => f.write_str("↓"),
            KeyCode::PageUp => f.write_str("pgup"),
            KeyCode::PageDown => f.write_str("pgdn"),
            KeyCode::Home => f.write_str("home"),
            KeyCode::End => f.write_str("end"),
            KeyCode::Backspace => f.write_str("backspace"),
            KeyCode::Delete => f.write_str("del"),
            KeyCode::F(n) => write!(f, "f{n}"),
            other => write!(f, "{other:?}"),
        }
    }
}

/// One key command of a section.
#[derive(Debug, Clone, PartialEq)]
pub struct Binding {
    pub action: Action,
    pub keys: Vec<Key>,
    /// What it does, for the help popup.
    pub help: &'static str,
    /// A short label for the key bar; `None`: help only.
    pub bar: Option<&'static str>,
    /// Input that is not a key of `keys` (digits, typed text, clicks), as the help shows it;
    /// such an entry cannot be rebound.
    pub fixed: Option<&'static str>,
}

impl Binding {
    /// The keys as the help and the key bar show them: `←/h`.
    pub fn keys_label(&self) -> String {
        if let Some(f) = self.fixed {
            return f.to_string();
        }
        self.keys
            .iter()
            .map(|k| k.to_string())
            .collect::<Vec<_>>()
            .join("/")
    }
}

/// Every section's key commands.
#[derive(Debug, Clone, PartialEq)]
pub struct Keymap {
    pub sections: Vec<(Section, Vec<Binding>)>,
}

fn keys(spec: &[&str]) -> Vec<Key> {
    spec.iter().filter_map(|s| Key::parse(s)).collect()
}

impl Default for Keymap {
    fn default() -> Self {
        use Action as A;
        let b = |action, k: &[&str], help, bar| Binding {
            action,
            keys: keys(k),
            help,
            bar,
            fixed: None,
        };
        let fixed = |action, input, help| Binding {
            action,
            keys: Vec::new(),
            help,
            bar: None,
            fixed: Some(input),
        };
        Keymap {
            sections: vec![
                (
                    Section::Global,
                    vec![
                        b(
                            A::Quit,
                            &["q"],
                            "quit (inside the help: close it)",
                            Some("quit"),
                        ),
                        b(
                            A::Back,
                            &["esc"],
                            "back: close the help, leave a screen, clear the filter",
                            None,
                        ),
                        b(A::Help, &["?"], "help: every key", Some("help")),
                        b(
                            A::Save,
                            &["s"],
                            "save the current screen's figures",
                            Some("save"),
                        ),
                        b(
                            A::Reload,
                            &["r"],
                            "reload the episode from its file",
                            Some("reload"),
                        ),
                        b(A::FocusNext, &["tab"], "focus the next panel", None),
                        b(A::FocusPrev, &["backtab"], "focus the previous panel", None),
                        b(A::Browser, &["b"], "episode browser", Some("browse")),
                        b(
                            A::Compare,
                            &["c"],
                            "compare methods side by side",
                            Some("compare"),
                        ),
                        b(
                            A::Attention,
                            &["a"],
                            "plain attention of one layer",
                            Some("attn"),
                        ),
                        b(A::Grid, &["A"], "layers x heads grid of attention", None),
                        b(
                            A::Pair,
                            &["p"],
                            "pair with another episode: both side by side, by step",
                            Some("pair"),
                        ),
                        b(
                            A::RowsDown,
                            &["J"],
                            "scroll the focused panel's rows down (or the help)",
                            None,
                        ),
                        b(
                            A::RowsUp,
                            &["K"],
                            "scroll the focused panel's rows up",
                            None,
                        ),
                        fixed(A::QuitNow, "ctrl-c", "quit, always"),
                        fixed(
                            A::Focus(crate::tui::state::Panel::Scrubber),
                            "click",
                            "focus a panel",
                        ),
                    ],
                ),
                (
                    Section::Steps,
                    vec![
                        b(A::StepPrev, &["left", "h"], "one step back", Some("step")),
                        b(A::StepNext, &["right", "l"], "one step on", None),
                        b(A::StepBack10, &["H", "pgup"], "ten steps back", None),
                        b(A::StepForward10, &["L", "pgdn"], "ten steps on", None),
                        b(A::First, &["home", "g"], "first step", None),
                        b(A::Last, &["end", "G"], "last step", None),
                        b(A::PlayPause, &["space"], "play / pause", Some("play")),
                        b(A::Faster, &["+", "="], "play faster", None),
                        b(A::Slower, &["-"], "play slower", None),
                        b(A::FirstSuccess, &["f"], "jump to the first success", None),
                        b(
                            A::NextChange,
                            &[">"],
                            "next step where the readout row changes most (top tenth)",
                            Some("change"),
                        ),
                        b(A::PrevChange, &["<"], "previous such step", None),
                        fixed(A::Digit(0), "0-9 enter", "jump to a step"),
                        fixed(
                            A::ClickStep(0, None),
                            "click",
                            "jump (scrubber, heatmap column)",
                        ),
                    ],
                ),
                (
                    Section::Relevancy,
                    vec![
                        b(
                            A::MethodNext,
                            &["m"],
                            "next relevancy method",
                            Some("method"),
                        ),
                        b(A::MethodPrev, &["M"], "previous relevancy method", None),
                        b(A::HeadsNext, &["w"], "next head weighting", Some("heads")),
                        b(
                            A::NormToggle,
                            &["n"],
                            "normalise per step / per episode",
                            Some("norm"),
                        ),
                        b(A::BinToggle, &["z"], "long episodes: scroll / bin", None),
                        b(A::ExpandToggle, &["e"], "expand / group tokens", None),
                        b(
                            A::SinksToggle,
                            &["x"],
                            "attention sinks out (renormalised) / back",
                            None,
                        ),
                        b(
                            A::ReadoutNext,
                            &["."],
                            "readout: the next token of the action chunk",
                            None,
                        ),
                        b(A::ReadoutPrev, &[","], "readout: the previous one", None),
                        b(
                            A::TargetNext,
                            &["t"],
                            "next target (comparison screen)",
                            None,
                        ),
                        b(
                            A::StartLayerNext,
                            &["}"],
                            "chefer, rollouts: start one layer later",
                            None,
                        ),
                        b(A::StartLayerPrev, &["{"], "start one layer earlier", None),
                        b(
                            A::FusionNext,
                            &["u"],
                            "rollout: head fusion mean / max / min",
                            None,
                        ),
                        b(A::MethodLayerNext, &["]"], "raw, gradcam: next layer", None),
                        b(
                            A::MethodLayerPrev,
                            &["["],
                            "raw, gradcam: previous layer",
                            None,
                        ),
                        b(
                            A::FaithToggle,
                            &["F"],
                            "faithfulness: the step's deletion curves and ranking alone / with \
                             the comparison's heatmaps",
                            Some("faith"),
                        ),
                        b(
                            A::FaithStrategyNext,
                            &["S"],
                            "faithfulness: the next removal strategy (knockout, mean_token, \
                             mean_frame) ranks the methods",
                            None,
                        ),
                        b(
                            A::FaithMeasureNext,
                            &["D"],
                            "faithfulness: the next deviation measure (action_spread, \
                             target_spread, ...)",
                            None,
                        ),
                    ],
                ),
                (
                    Section::Camera,
                    vec![
                        b(
                            A::OverlayToggle,
                            &["o"],
                            "lay relevancy over the frames (patch tokens, image-space maps)",
                            Some("overlay"),
                        ),
                        b(
                            A::OverlayNext,
                            &["O"],
                            "next overlay: patches, grad_x_act, gradcam, input_x_grad",
                            None,
                        ),
                        b(
                            A::OverlayScale,
                            &["i"],
                            "overlay: each camera's own maximum / scaled by its share",
                            None,
                        ),
                    ],
                ),
                (
                    Section::Attention,
                    vec![
                        b(A::LayerPrev, &["["], "previous layer", Some("layer")),
                        b(A::LayerNext, &["]"], "next layer", None),
                        b(
                            A::HeadPrev,
                            &["{"],
                            "previous head (or the mean)",
                            Some("head"),
                        ),
                        b(A::HeadNext, &["}"], "next head (or the mean)", None),
                        b(
                            A::StackNext,
                            &["v"],
                            "next stack (encoder, decoder, cross)",
                            None,
                        ),
                        b(A::OpenMap, &["enter"], "grid: open the selected map", None),
                    ],
                ),
                (
                    Section::Browser,
                    vec![
                        b(A::Up, &["up", "k"], "select the previous episode", None),
                        b(A::Down, &["down", "j"], "select the next episode", None),
                        b(
                            A::Open,
                            &["enter"],
                            "open the selected episode",
                            Some("open"),
                        ),
                        b(A::Filter, &["/"], "filter by text", Some("filter")),
                        b(
                            A::SuccessFilter,
                            &["f"],
                            "filter by success: all / success / failure",
                            Some("success"),
                        ),
                        fixed(
                            A::Type(' '),
                            "text enter",
                            "while filtering: the filter, enter ends",
                        ),
                        fixed(A::Select(0), "click", "select an episode"),
                    ],
                ),
                (
                    Section::Help,
                    vec![
                        b(A::ScrollUp, &["up", "k"], "scroll up", Some("scroll")),
                        b(A::ScrollDown, &["down", "j"], "scroll down", None),
                    ],
                ),
            ],
        }
    }
}

/// Two (section, action) pairs one key names at once, and the key.
pub type Clash = ((Section, Action), (Section, Action), Key);

/// Why a keymap file was refused.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct KeymapError(pub String);

impl Keymap {
    /// The bindings of one section.
    pub fn of(&self, c: Section) -> &[Binding] {
        self.sections
            .iter()
            .find(|(k, _)| *k == c)
            .map(|(_, b)| b.as_slice())
            .unwrap_or(&[])
    }

    /// The action a key event names in the first of the `active` sections that binds it.
    pub fn lookup(&self, active: &[Section], ev: &KeyEvent) -> Option<Action> {
        active.iter().find_map(|&c| {
            self.of(c)
                .iter()
                .find(|b| b.keys.iter().any(|k| k.matches(ev)))
                .map(|b| b.action.clone())
        })
    }

    /// The keys bound to an action in a section, for messages.
    pub fn keys_for(&self, c: Section, a: Action) -> String {
        self.of(c)
            .iter()
            .find(|b| b.action == a)
            .map(|b| b.keys_label())
            .unwrap_or_default()
    }

    /// The default keymap with a user file's overrides (`source` names the file in errors).
    pub fn with_overrides(text: &str, source: &str) -> Result<Keymap, KeymapError> {
        let mut km = Keymap::default();
        km.apply(text, source)?;
        Ok(km)
    }

    /// Sections whose keys work at the same time (one set per screen): a key may mean one
    /// action in each set.
    pub const ACTIVE_TOGETHER: [&'static [Section]; 5] = [
        &[Section::Help, Section::Global],
        &[Section::Browser, Section::Global],
        &[
            Section::Steps,
            Section::Relevancy,
            Section::Camera,
            Section::Global,
        ],
        &[Section::Attention, Section::Steps, Section::Global],
        &[Section::Steps, Section::Relevancy, Section::Global],
    ];

    /// Two actions that one key names at the same time, where one of the keys is in `only`
    /// (`None`: any): ((section, action), (section, action), key).
    pub fn clash(&self, only: Option<&[Key]>) -> Option<Clash> {
        for set in Keymap::ACTIVE_TOGETHER {
            let mut seen: Vec<(Key, Section, Action)> = Vec::new();
            for &sec in set {
                for b in self.of(sec).iter().filter(|b| b.fixed.is_none()) {
                    for &k in &b.keys {
                        if let Some((_, s0, a0)) =
                            seen.iter().find(|(k0, _, a0)| *k0 == k && *a0 != b.action)
                        {
                            if only.is_none_or(|o| o.contains(&k)) {
                                return Some(((*s0, a0.clone()), (sec, b.action.clone()), k));
                            }
                        }
                        seen.push((k, sec, b.action.clone()));
                    }
                }
            }
        }
        None
    }

    /// Applies a user keymap: each listed action gets exactly the listed keys; a key the user
    /// gives to one action is taken from the other actions of the same section. A key the file
    /// binds to two actions that work at the same time is refused, with both named.
    pub fn apply(&mut self, text: &str, source: &str) -> Result<(), KeymapError> {
        let table: toml::Table = toml::from_str(text)
            .map_err(|e| KeymapError(format!("{source}: not a keymap TOML file: {e}")))?;
        // What the file itself binds: (section, action, keys).
        let mut user: Vec<(Section, Action, Vec<Key>)> = Vec::new();
        for (section, value) in table {
            let comp = Section::parse(&section).ok_or_else(|| {
                KeymapError(format!(
                    "{source}: unknown section [{section}]; valid: {}",
                    Section::ALL.map(|c| c.name()).join(", ")
                ))
            })?;
            let entries = value.as_table().ok_or_else(|| {
                KeymapError(format!(
                    "{source}: [{section}] must be a table of action = keys"
                ))
            })?;
            for (name, keys) in entries {
                let action = Action::parse(name).ok_or_else(|| {
                    KeymapError(format!(
                        "{source}: [{section}] {name}: unknown action; valid here: {}",
                        self.of(comp)
                            .iter()
                            .map(|b| b.action.name())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ))
                })?;
                let specs: Vec<String> = match keys {
                    toml::Value::String(s) => vec![s.clone()],
                    toml::Value::Array(a) => a
                        .iter()
                        .map(|v| {
                            v.as_str().map(str::to_string).ok_or_else(|| {
                                KeymapError(format!(
                                    "{source}: [{section}] {name}: keys must be strings"
                                ))
                            })
                        })
                        .collect::<Result<_, _>>()?,
                    _ => {
                        return Err(KeymapError(format!(
                            "{source}: [{section}] {name}: expected a key or a list of keys"
                        )))
                    }
                };
                let parsed: Vec<Key> = specs
                    .iter()
                    .map(|s| {
                        Key::parse(s).ok_or_else(|| {
                            KeymapError(format!(
                                "{source}: [{section}] {name}: unknown key {s:?} (e.g. \"q\", \"ctrl-c\", \"left\", \"pgdn\", \"space\")"
                            ))
                        })
                    })
                    .collect::<Result<_, _>>()?;
                let bindings = match self.sections.iter().find(|(c, _)| *c == comp) {
                    Some((_, b)) => b,
                    None => continue,
                };
                if !bindings
                    .iter()
                    .any(|b| b.action == action && b.fixed.is_none())
                {
                    return Err(KeymapError(format!(
                        "{source}: [{section}] {name}: this action belongs to another section"
                    )));
                }
                user.push((comp, action, parsed));
            }
        }
        // Two of the file's own bindings that give one key to two actions working at the same
        // time: refused, both named.
        for (i, (s0, a0, k0)) in user.iter().enumerate() {
            for (s1, a1, k1) in &user[i + 1..] {
                let together = s0 == s1
                    || Keymap::ACTIVE_TOGETHER
                        .iter()
                        .any(|set| set.contains(s0) && set.contains(s1));
                if let Some(k) = k0
                    .iter()
                    .find(|k| k1.contains(k))
                    .filter(|_| together && a0 != a1)
                {
                    return Err(KeymapError(format!(
                        "{source}: {k} is bound to both [{}] {} and [{}] {}: a key names one action",
                        s0.name(),
                        a0.name(),
                        s1.name(),
                        a1.name()
                    )));
                }
            }
        }
        // Each listed action gets exactly its keys; a default binding of the same key to
        // another action that works at the same time loses it.
        for (sec, action, keys) in &user {
            for (s, bindings) in self.sections.iter_mut() {
                let together = *s == *sec
                    || Keymap::ACTIVE_TOGETHER
                        .iter()
                        .any(|set| set.contains(s) && set.contains(sec));
                for b in bindings.iter_mut().filter(|b| b.fixed.is_none()) {
                    if *s == *sec && b.action == *action {
                        b.keys = keys.clone();
                    } else if together {
                        b.keys.retain(|k| !keys.contains(k));
                    }
                }
            }
        }
        Ok(())
    }
}
