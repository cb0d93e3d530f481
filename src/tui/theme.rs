//! Colour themes (`themes/*.toml`) and the one place colours are converted for the terminal:
//! 24-bit where the terminal draws it, else the 256-colour palette or the 16 colours, each
//! colour the nearest entry in CIELAB ([`crate::analysis::palette`]), nothing under
//! `NO_COLOR` (the heatmap then draws as a glyph ramp). Which depth: [`super::caps`].

use ratatui::style::{Color, Modifier, Style};
use serde::Deserialize;

use crate::analysis::palette::{self, Palette};

/// An RGB colour, or the terminal's own (`None`).
pub type Rgb = Option<(u8, u8, u8)>;

/// What the terminal can show (`--color-depth`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum ColorDepth {
    /// 24-bit colour.
    #[value(name = "truecolor", alias = "24bit")]
    TrueColor,
    /// The xterm 256-colour palette (its cube and greys).
    #[value(name = "256")]
    Ansi256,
    /// The 16 ANSI colours.
    #[value(name = "16")]
    Ansi16,
    /// `NO_COLOR`: no colours at all.
    #[value(name = "none")]
    None,
}

impl ColorDepth {
    /// The name `--color-depth` and the theme's `color_depth` take.
    pub fn name(self) -> &'static str {
        match self {
            ColorDepth::TrueColor => "truecolor",
            ColorDepth::Ansi256 => "256",
            ColorDepth::Ansi16 => "16",
            ColorDepth::None => "none",
        }
    }

    /// From a name: `truecolor` (or `24bit`), `256`, `16`, `none`.
    pub fn parse(s: &str) -> Option<ColorDepth> {
        match s.trim().to_ascii_lowercase().as_str() {
            "truecolor" | "24bit" | "24-bit" => Some(ColorDepth::TrueColor),
            "256" => Some(ColorDepth::Ansi256),
            "16" => Some(ColorDepth::Ansi16),
            "none" => Some(ColorDepth::None),
            _ => None,
        }
    }

    /// The palette colours are mapped to (`None`: 24-bit, or no colours).
    pub fn palette(self) -> Option<Palette> {
        match self {
            ColorDepth::Ansi256 => Some(Palette::Xterm256),
            ColorDepth::Ansi16 => Some(Palette::Ansi16),
            ColorDepth::TrueColor | ColorDepth::None => None,
        }
    }

    /// From the environment alone: [`super::caps::depth_from_env`] without a flag or a
    /// setting.
    pub fn from_env() -> ColorDepth {
        super::caps::depth_from_env(None, None, true).0
    }

    /// From `NO_COLOR` and `COLORTERM` only (the rule before the terminal was asked).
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

/// A theme file: every field optional, the ones it leaves out taken from [`BASE`].
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ThemeFile {
    name: Option<String>,
    fg: Option<String>,
    bg: Option<String>,
    dim: Option<String>,
    accent: Option<String>,
    border: Option<String>,
    focus: Option<String>,
    select_bg: Option<String>,
    success: Option<String>,
    failure: Option<String>,
    invalid: Option<String>,
    warn: Option<String>,
    cursor: Option<String>,
    palette: Option<Vec<String>>,
    ramp: Option<Vec<String>>,
    glyphs: Option<String>,
    /// The colour depth to draw in (`auto`, `truecolor`, `256`, `16`, `none`), for a terminal
    /// whose depth attnscope gets wrong.
    color_depth: Option<String>,
}

/// The built-in theme a theme file's missing fields come from.
pub const BASE: &str = "dark";

impl ThemeFile {
    /// This file, with what it leaves out taken from `base` (the glyph ramp only where the
    /// file gives one: it switches the heatmap to glyphs).
    fn over(self, base: ThemeFile) -> ThemeFile {
        ThemeFile {
            name: self.name.or(base.name),
            fg: self.fg.or(base.fg),
            bg: self.bg.or(base.bg),
            dim: self.dim.or(base.dim),
            accent: self.accent.or(base.accent),
            border: self.border.or(base.border),
            focus: self.focus.or(base.focus),
            select_bg: self.select_bg.or(base.select_bg),
            success: self.success.or(base.success),
            failure: self.failure.or(base.failure),
            invalid: self.invalid.or(base.invalid),
            warn: self.warn.or(base.warn),
            cursor: self.cursor.or(base.cursor),
            palette: self.palette.or(base.palette),
            ramp: self.ramp.or(base.ramp),
            glyphs: self.glyphs,
            color_depth: self.color_depth,
        }
    }
}

fn base_file() -> ThemeFile {
    let text = BUILTIN
        .iter()
        .find(|(n, _)| *n == BASE)
        .map(|(_, t)| *t)
        .unwrap_or_default();
    toml::from_str(text).unwrap_or_else(|e| panic!("themes/{BASE}.toml does not parse: {e}"))
}

/// The built-in themes' names, for messages.
fn builtin_names() -> String {
    BUILTIN.map(|(n, _)| n).join(", ")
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
    /// The colour depth the theme file asks for (`color_depth`; `None`: detect).
    pub color_depth: Option<ColorDepth>,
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
    /// A theme from TOML text; `source` names it in errors. Fields the text leaves out are
    /// [`BASE`]'s; a theme without a `name` is named after its file.
    pub fn from_toml(text: &str, source: &str, depth: ColorDepth) -> Result<Theme, String> {
        let mut f: ThemeFile =
            toml::from_str(text).map_err(|e| format!("{source}: not a theme file: {e}"))?;
        let own_name = f.name.take();
        let f = f.over(base_file());
        let name = own_name.unwrap_or_else(|| {
            std::path::Path::new(source)
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| source.to_string())
        });
        let c = |s: &Option<String>, field: &str| match s {
            Some(s) => parse_rgb(s, field, source),
            None => Err(format!("{source}: {field} is missing")),
        };
        let list = |v: &Option<Vec<String>>, field: &str| -> Result<Vec<Rgb>, String> {
            let out = v
                .iter()
                .flatten()
                .map(|s| parse_rgb(s, field, source))
                .collect::<Result<Vec<_>, _>>()?;
            if out.is_empty() {
                return Err(format!("{source}: {field} must list at least one colour"));
            }
            Ok(out)
        };
        let glyphs = f.glyphs.as_ref().map(|g| g.chars().collect::<Vec<_>>());
        let color_depth = match f.color_depth.as_deref() {
            None | Some("auto") => None,
            Some(d) => Some(ColorDepth::parse(d).ok_or_else(|| {
                format!("{source}: color_depth = {d:?}: expected auto, truecolor, 256, 16 or none")
            })?),
        };
        if glyphs.as_ref().is_some_and(|g| g.len() < 2) {
            return Err(format!("{source}: glyphs needs at least two characters"));
        }
        let mut t = Theme {
            name,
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
            color_depth,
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
            let text = std::fs::read_to_string(p).map_err(|e| {
                format!(
                    "{name_or_path}: cannot read the theme: {e} (built-in themes are {})",
                    builtin_names()
                )
            })?;
            return Theme::from_toml(&text, name_or_path, depth);
        }
        Err(format!(
            "unknown theme {name_or_path:?}: built-in themes are {}, or give a path to a .toml file",
            builtin_names()
        ))
    }

    /// Converts a theme colour for the terminal: the one place this happens.
    pub fn color(&self, c: Rgb) -> Color {
        match (self.depth, c) {
            (ColorDepth::None, _) | (_, None) => Color::Reset,
            (ColorDepth::TrueColor, Some((r, g, b))) => Color::Rgb(r, g, b),
            (ColorDepth::Ansi256, Some(c)) => {
                Color::Indexed(palette::nearest(Palette::Xterm256, c))
            }
            (ColorDepth::Ansi16, Some(c)) => Color::Indexed(palette::nearest(Palette::Ansi16, c)),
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

/// The nearest colour of the xterm 256-colour palette (its cube or its greys), in CIELAB.
pub fn to_ansi256(r: u8, g: u8, b: u8) -> u8 {
    palette::nearest(Palette::Xterm256, (r, g, b))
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

#[cfg(test)]
mod tests {
    use super::*;

    fn dark() -> Theme {
        Theme::builtin("dark", ColorDepth::TrueColor).unwrap()
    }

    #[test]
    fn every_builtin_theme_defines_every_field() {
        // A built-in theme must not lean on the base: parse each without it.
        for (name, text) in BUILTIN {
            let f: ThemeFile = toml::from_str(text).unwrap();
            let missing: Vec<&str> = [
                ("name", f.name.is_none()),
                ("fg", f.fg.is_none()),
                ("bg", f.bg.is_none()),
                ("dim", f.dim.is_none()),
                ("accent", f.accent.is_none()),
                ("border", f.border.is_none()),
                ("focus", f.focus.is_none()),
                ("select_bg", f.select_bg.is_none()),
                ("success", f.success.is_none()),
                ("failure", f.failure.is_none()),
                ("invalid", f.invalid.is_none()),
                ("warn", f.warn.is_none()),
                ("cursor", f.cursor.is_none()),
                ("palette", f.palette.is_none()),
                ("ramp", f.ramp.is_none()),
            ]
            .into_iter()
            .filter(|(_, m)| *m)
            .map(|(k, _)| k)
            .collect();
            assert!(missing.is_empty(), "themes/{name}.toml lacks {missing:?}");
            assert!(
                Theme::builtin(name, ColorDepth::TrueColor).is_some(),
                "{name}"
            );
        }
    }

    #[test]
    fn a_theme_file_defines_only_what_it_changes() {
        let t = Theme::from_toml(
            "accent = \"#ff0000\"\npalette = [\"#010203\"]\n",
            "/tmp/mine.toml",
            ColorDepth::TrueColor,
        )
        .unwrap();
        assert_eq!(t.accent, Some((0xff, 0, 0)));
        assert_eq!(t.palette, vec![Some((1, 2, 3))]);
        assert_eq!(t.name, "mine", "named after its file");
        let want = Theme {
            name: "mine".into(),
            accent: Some((0xff, 0, 0)),
            palette: vec![Some((1, 2, 3))],
            ..dark()
        };
        assert_eq!(t, want, "everything else is dark's");
        // An empty file is dark under another name.
        let empty = Theme::from_toml("", "x.toml", ColorDepth::TrueColor).unwrap();
        assert_eq!(
            empty,
            Theme {
                name: "x".into(),
                ..dark()
            }
        );
        let named = Theme::from_toml("name = \"sol\"", "x.toml", ColorDepth::TrueColor).unwrap();
        assert_eq!(named.name, "sol");
    }

    #[test]
    fn a_theme_file_is_still_checked() {
        let err =
            Theme::from_toml("acent = \"#ff0000\"", "t.toml", ColorDepth::TrueColor).unwrap_err();
        assert!(
            err.starts_with("t.toml: not a theme file: ") && err.contains("acent"),
            "{err}"
        );
        let err = Theme::from_toml("fg = \"red\"", "t.toml", ColorDepth::TrueColor).unwrap_err();
        assert_eq!(
            err,
            "t.toml: fg = \"red\": expected \"#rrggbb\" or \"default\""
        );
        let err = Theme::from_toml("ramp = []", "t.toml", ColorDepth::TrueColor).unwrap_err();
        assert_eq!(err, "t.toml: ramp must list at least one colour");
    }

    #[test]
    fn a_theme_file_may_set_the_colour_depth() {
        let t = Theme::from_toml("color_depth = \"256\"", "t.toml", ColorDepth::TrueColor).unwrap();
        assert_eq!(t.color_depth, Some(ColorDepth::Ansi256));
        let t =
            Theme::from_toml("color_depth = \"auto\"", "t.toml", ColorDepth::TrueColor).unwrap();
        assert_eq!(t.color_depth, None);
        let err =
            Theme::from_toml("color_depth = \"8\"", "t.toml", ColorDepth::TrueColor).unwrap_err();
        assert_eq!(
            err,
            "t.toml: color_depth = \"8\": expected auto, truecolor, 256, 16 or none"
        );
        // 16 colours: palette indices 0-15.
        let t = Theme::builtin("dark", ColorDepth::Ansi16).unwrap();
        assert!(matches!(t.color(Some((250, 10, 10))), Color::Indexed(9)));
    }

    #[test]
    fn an_unknown_theme_lists_the_builtin_ones() {
        let err = Theme::resolve("solarized", ColorDepth::TrueColor).unwrap_err();
        assert_eq!(
            err,
            "unknown theme \"solarized\": built-in themes are dark, light, viridis, mono, or give \
             a path to a .toml file"
        );
        let err = Theme::resolve("/nonexistent/solarized.toml", ColorDepth::TrueColor).unwrap_err();
        assert!(
            err.contains("cannot read the theme") && err.contains("dark, light, viridis, mono"),
            "{err}"
        );
    }
}
