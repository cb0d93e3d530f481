//! A text rendering of a buffer that records colours as well as characters, for snapshot
//! tests: the screen's text, then a grid of one style letter per cell, then the legend of the
//! letters (fg, bg, modifiers). TestBackend's own text shows symbols only.

use std::collections::HashMap;
use std::fmt::Write;

use ratatui::buffer::Buffer;
use ratatui::style::{Color, Modifier};

fn color(c: Color) -> String {
    match c {
        Color::Reset => "-".into(),
        Color::Rgb(r, g, b) => format!("#{r:02x}{g:02x}{b:02x}"),
        Color::Indexed(i) => format!("@{i}"),
        other => format!("{other:?}").to_lowercase(),
    }
}

fn modifier(m: Modifier) -> String {
    if m.is_empty() {
        return String::new();
    }
    format!(" {m:?}")
        .replace("Modifier(", "")
        .replace(')', "")
        .replace(" | ", "|")
}

/// The style letters: printable ASCII, then Latin-1 and Greek, then further.
fn letter(i: usize) -> char {
    const ASCII: &str = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789";
    if let Some(c) = ASCII.chars().nth(i) {
        return c;
    }
    let j = (i - ASCII.len()) as u32;
    char::from_u32(0xC0 + j)
        .filter(|_| j < 0x100 - 0xC0)
        .or_else(|| char::from_u32(0x391 + j - (0x100 - 0xC0)))
        .unwrap_or('?')
}

/// The buffer as text + style grid + legend.
pub fn render(buf: &Buffer) -> String {
    let area = buf.area;
    let mut text = String::new();
    let mut grid = String::new();
    let mut ids: HashMap<(Color, Color, Modifier), usize> = HashMap::new();
    let mut legend: Vec<(Color, Color, Modifier)> = Vec::new();
    for y in area.top()..area.bottom() {
        let mut line = String::new();
        let mut styles = String::new();
        let mut skip = 0usize;
        for x in area.left()..area.right() {
            let c = &buf[(x, y)];
            let key = (c.fg, c.bg, c.modifier);
            let id = *ids.entry(key).or_insert_with(|| {
                legend.push(key);
                legend.len() - 1
            });
            styles.push(letter(id));
            if skip > 0 {
                skip -= 1;
                continue;
            }
            let sym = c.symbol();
            // Graphics escape sequences are not text: record them by length.
            if sym.starts_with('\x1b') {
                line.push('¤');
            } else {
                line.push_str(sym);
                let w = unicode_width(sym);
                skip = w.saturating_sub(1);
            }
        }
        let _ = writeln!(text, "{}", line.trim_end());
        let _ = writeln!(grid, "{styles}");
    }
    let mut out = String::new();
    out.push_str(&text);
    out.push_str("---- styles\n");
    out.push_str(&grid);
    out.push_str("---- legend (fg bg modifiers)\n");
    for (i, (fg, bg, m)) in legend.iter().enumerate() {
        let _ = writeln!(
            out,
            "{} {} {}{}",
            letter(i),
            color(*fg),
            color(*bg),
            modifier(*m)
        );
    }
    out
}

/// The text of the buffer only, a line per row, trailing spaces cut.
pub fn text(buf: &Buffer) -> String {
    let area = buf.area;
    let mut out = String::new();
    for y in area.top()..area.bottom() {
        let mut line = String::new();
        for x in area.left()..area.right() {
            line.push_str(buf[(x, y)].symbol());
        }
        out.push_str(line.trim_end());
        out.push('\n');
    }
    out
}

fn unicode_width(s: &str) -> usize {
    // Wide characters (CJK, most emoji) take two cells; everything this app draws takes one.
    s.chars()
        .map(|c| {
            let u = c as u32;
            if (0x1100..=0x115F).contains(&u)
                || (0x2E80..=0xA4CF).contains(&u)
                || (0xAC00..=0xD7A3).contains(&u)
                || (0xF900..=0xFAFF).contains(&u)
                || (0xFE30..=0xFE4F).contains(&u)
                || (0xFF00..=0xFF60).contains(&u)
                || (0x1F300..=0x1FAFF).contains(&u)
            {
                2
            } else {
                1
            }
        })
        .sum::<usize>()
        .max(1)
}
