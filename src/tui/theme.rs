//! Colour themes (`themes/*.toml`) and the one place colours are converted for the terminal:
//! truecolor where `COLORTERM` says so, the 256-colour palette otherwise, nothing under
//! `NO_COLOR` (the heatmap then draws as a glyph ramp).

use ratatui::style::{Color, Modifier, Style};
use serde::Deserialize;

/// An RGB colour, or the terminal's own (`None`).
pub type Rgb = Option<(u8, u8, u8)>;

/// What the terminal can show.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColorDepth {
    TrueColor,
    Ansi256,
    /// `NO_COLOR`: no colours at all.
    None,
}

impl ColorDepth {
    /// From the environment: `NO_COLOR` (set and non-empty), then `COLORTERM`.
    pub fn from_env() -> ColorDepth {
        Self::from_vars(
            std::env::var("NO_COLOR").ok().as_deref(),
            std::env::var("COLORTERM").ok().as_deref(),
        )
    }
    pub fn from_vars(no_color: Option<&str>, colorterm: Option<&str>) -> ColorDepth {
        if no_color.is_some_and(|s| !s.is_empty()) {
            return ColorDepth::None;
        }
        match colorterm.map(|s| s.to_ascii_lowercase()) {
            Some(s) if s == "truecolor" || s == "24bit" => ColorDepth::TrueColor,
            _ => ColorDepth::Ansi256,
        }
    }
}

/// The built-in themes, by name.
pub const BUILTIN: [(&str, &str); 4] = [
    ("dark", include_str!("../../themes/dark.toml")),
    ("light", include_str!("../../themes/light.toml")),
    ("viridis", include_str!("../../themes/viridis.toml")),
    ("mono", include_str!("../../themes/mono.toml")),
];

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ThemeFile {
    name: String,
    fg: String,
    bg: String,
    dim: String,
    accent: String,
    border: String,
    focus: String,
    select_bg: String,
    success: String,
    failure: String,
    invalid: String,
    warn: String,
    cursor: String,
    palette: Vec<String>,
    ramp: Vec<String>,
    glyphs: Option<String>,
}

/// A theme, resolved for one colour depth.
#[derive(Debug, Clone, PartialEq)]
pub struct Theme {
    pub name: String,
    pub depth: ColorDepth,
    pub fg: Rgb,
    pub bg: Rgb,
    pub dim: Rgb,
    pub accent: Rgb,
    pub border: Rgb,
    pub focus: Rgb,
    pub select_bg: Rgb,
    pub success: Rgb,
    pub failure: Rgb,
    pub invalid: Rgb,
    pub warn: Rgb,
    pub cursor: Rgb,
    pub palette: Vec<Rgb>,
    pub ramp: Vec<Rgb>,
    /// The glyph ramp of a monochrome heatmap, low to high.
    pub glyphs: Option<Vec<char>>,
}

fn parse_rgb(s: &str, field: &str, source: &str) -> Result<Rgb, String> {
    if s == "default" {
        return Ok(None);
    }
    let hex = s.strip_prefix('#').unwrap_or("");
    if hex.len() != 6 || !hex.chars().all(|c| c.is_ascii_hexdigit()) {
        return Err(format!(
            "{source}: {field} = {s:?}: expected \"#rrggbb\" or \"default\""
        ));
    }
    let v = u32::from_str_radix(hex, 16).map_err(|e| format!("{source}: {field}: {e}"))?;
    Ok(Some(((v >> 16) as u8, (v >> 8) as u8, v as u8)))
}

impl Theme {
    /// A theme from TOML text; `source` names it in errors.
    pub fn from_toml(text: &str, source: &str, depth: ColorDepth) -> Result<Theme, String> {
        let f: ThemeFile =
            toml::from_str(text).map_err(|e| format!("{source}: not a theme file: {e}"))?;
        let c = |s: &str, field: &str| parse_rgb(s, field, source);
        let list = |v: &[String], field: &str| -> Result<Vec<Rgb>, String> {
            let out = v
                .iter()
                .map(|s| c(s, field))
                .collect::<Result<Vec<_>, _>>()?;
            if out.is_empty() {
                return Err(format!("{source}: {field} must list at least one colour"));
            }
            Ok(out)
        };
        let glyphs = f.glyphs.map(|g| g.chars().collect::<Vec<_>>());
        if glyphs.as_ref().is_some_and(|g| g.len() < 2) {
            return Err(format!("{source}: glyphs needs at least two characters"));
        }
        let mut t = Theme {
            name: f.name,
            depth,
            fg: c(&f.fg, "fg")?,
            bg: c(&f.bg, "bg")?,
            dim: c(&f.dim, "dim")?,
            accent: c(&f.accent, "accent")?,
            border: c(&f.border, "border")?,
            focus: c(&f.focus, "focus")?,
            select_bg: c(&f.select_bg, "select_bg")?,
            success: c(&f.success, "success")?,
            failure: c(&f.failure, "failure")?,
            invalid: c(&f.invalid, "invalid")?,
            warn: c(&f.warn, "warn")?,
            cursor: c(&f.cursor, "cursor")?,
            palette: list(&f.palette, "palette")?,
            ramp: list(&f.ramp, "ramp")?,
            glyphs,
        };
        if depth == ColorDepth::None && t.glyphs.is_none() {
            t.glyphs = Some(" .:-=+*#%@".chars().collect());
        }
        Ok(t)
    }

    /// A built-in theme by name.
    pub fn builtin(name: &str, depth: ColorDepth) -> Option<Theme> {
        BUILTIN
            .iter()
            .find(|(n, _)| *n == name)
            .and_then(|(n, text)| Theme::from_toml(text, &format!("themes/{n}.toml"), depth).ok())
    }

    /// A theme by name (built-in) or by path to a TOML file. Config, not episode data: the
    /// only file this module reads.
    pub fn resolve(name_or_path: &str, depth: ColorDepth) -> Result<Theme, String> {
        if let Some(t) = Theme::builtin(name_or_path, depth) {
            return Ok(t);
        }
        let p = std::path::Path::new(name_or_path);
        if p.extension().is_some_and(|e| e == "toml") || p.exists() {
            let text = std::fs::read_to_string(p)
                .map_err(|e| format!("{name_or_path}: cannot read the theme: {e}"))?;
            return Theme::from_toml(&text, name_or_path, depth);
        }
        Err(format!(
            "unknown theme {name_or_path:?}: built-in themes are {}, or give a path to a .toml file",
            BUILTIN.map(|(n, _)| n).join(", ")
        ))
    }

    /// Converts a theme colour for the terminal: the one place this happens.
    pub fn color(&self, c: Rgb) -> Color {
        match (self.depth, c) {
            (ColorDepth::None, _) | (_, None) => Color::Reset,
            (ColorDepth::TrueColor, Some((r, g, b))) => Color::Rgb(r, g, b),
            (ColorDepth::Ansi256, Some((r, g, b))) => Color::Indexed(to_ansi256(r, g, b)),
        }
    }

    /// Whether the heatmap is drawn with glyphs instead of colours.
    pub fn glyph_mode(&self) -> bool {
        self.glyphs.is_some()
    }

    /// Whether there are no colours to tell things apart (use modifiers instead).
    pub fn monochrome(&self) -> bool {
        self.depth == ColorDepth::None || (self.ramp.iter().all(|c| c.is_none()))
    }

    /// The ramp colour of a value in [0, 1] (clamped), interpolated between the stops.
    pub fn ramp_rgb(&self, v: f64) -> Rgb {
        ramp_rgb_of(&self.ramp, v)
    }

    pub fn ramp_color(&self, v: f64) -> Color {
        self.color(self.ramp_rgb(v))
    }

    /// The glyph of a value in [0, 1] in glyph mode.
    pub fn ramp_glyph(&self, v: f64) -> char {
        match &self.glyphs {
            Some(g) => {
                let v = if v.is_finite() {
                    v.clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let i = (v * (g.len() - 1) as f64).round() as usize;
                g[i.min(g.len() - 1)]
            }
            None => ' ',
        }
    }

    /// The style of one heatmap cell, and its symbol.
    pub fn heat_cell(&self, v: f64) -> (char, Style) {
        if !v.is_finite() {
            return ('×', Style::new().fg(self.color(self.invalid)));
        }
        if self.glyph_mode() {
            (self.ramp_glyph(v), self.text())
        } else {
            (' ', Style::new().bg(self.ramp_color(v)))
        }
    }

    /// A line colour of the palette.
    pub fn line(&self, i: usize) -> Color {
        self.color(self.palette[i % self.palette.len()])
    }

    pub fn text(&self) -> Style {
        Style::new().fg(self.color(self.fg)).bg(self.color(self.bg))
    }
    pub fn dim(&self) -> Style {
        let s = Style::new().fg(self.color(self.dim));
        if self.monochrome() {
            s.add_modifier(Modifier::DIM)
        } else {
            s
        }
    }
    pub fn accent(&self) -> Style {
        Style::new().fg(self.color(self.accent))
    }
    pub fn bold(&self) -> Style {
        self.text().add_modifier(Modifier::BOLD)
    }
    pub fn border(&self, focused: bool) -> Style {
        if focused {
            Style::new()
                .fg(self.color(self.focus))
                .add_modifier(Modifier::BOLD)
        } else {
            Style::new().fg(self.color(self.border))
        }
    }
    pub fn selected(&self) -> Style {
        if self.monochrome() {
            Style::new().add_modifier(Modifier::REVERSED)
        } else {
            Style::new().bg(self.color(self.select_bg))
        }
    }
    pub fn good(&self) -> Style {
        Style::new().fg(self.color(self.success))
    }
    pub fn bad(&self) -> Style {
        Style::new().fg(self.color(self.failure))
    }
    pub fn warn(&self) -> Style {
        Style::new().fg(self.color(self.warn))
    }
    pub fn invalid(&self) -> Style {
        Style::new().fg(self.color(self.invalid))
    }
    pub fn cursor(&self) -> Style {
        Style::new()
            .fg(self.color(self.cursor))
            .add_modifier(Modifier::BOLD)
    }
}

/// The nearest colour of the xterm 256-colour palette (6x6x6 cube or the grey ramp).
pub fn to_ansi256(r: u8, g: u8, b: u8) -> u8 {
    const LEVELS: [u8; 6] = [0, 95, 135, 175, 215, 255];
    let near = |v: u8| {
        let mut best = 0;
        for (i, &l) in LEVELS.iter().enumerate() {
            if (l as i32 - v as i32).abs() < (LEVELS[best] as i32 - v as i32).abs() {
                best = i;
            }
        }
        best
    };
    let (ri, gi, bi) = (near(r), near(g), near(b));
    let cube = (LEVELS[ri], LEVELS[gi], LEVELS[bi]);
    let dist = |a: (u8, u8, u8)| {
        let d = |x: u8, y: u8| (x as i32 - y as i32).pow(2);
        d(a.0, r) + d(a.1, g) + d(a.2, b)
    };
    let avg = (r as u32 + g as u32 + b as u32) / 3;
    let gi_ = (((avg as i32 - 8).max(0)) / 10).min(23) as u8;
    let grey_v = 8 + 10 * gi_;
    let grey = (grey_v, grey_v, grey_v);
    if dist(grey) < dist(cube) {
        232 + gi_
    } else {
        16 + 36 * ri as u8 + 6 * gi as u8 + bi as u8
    }
}

/// The colour of `v` in [0, 1] on a ramp of stops (a theme's `ramp`).
pub fn ramp_rgb_of(ramp: &[Rgb], v: f64) -> Rgb {
    match ramp.len() {
        0 => None,
        1 => ramp[0],
        n => {
            let (i, f) = crate::analysis::ramp_position(v, n);
            match (ramp[i], ramp[i + 1]) {
                (Some(a), Some(b)) => Some(crate::analysis::ramp_mix(a, b, f)),
                (a, b) => {
                    if f < 0.5 {
                        a
                    } else {
                        b
                    }
                }
            }
        }
    }
}
