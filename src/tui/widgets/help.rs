//! The help popup: what was decided about the terminal (the graphics, the cell size, the
//! colours, each with why), then every key, generated from the keymap: each section lists its
//! key commands.

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::text::{Line, Span};
use ratatui::widgets::{Clear, Widget};

use super::util::{panel, put};
use crate::analysis::views::format::fit;
use crate::tui::keymap::Keymap;
use crate::tui::theme::Theme;

/// Where the text column starts, inside the popup.
const TEXT_X: u16 = 21;

/// Words of `text` in lines of at most `width` characters (a longer word cut).
fn wrap(text: &str, width: usize) -> Vec<String> {
    let width = width.max(10);
    let mut out = Vec::new();
    let mut line = String::new();
    for word in text.split_whitespace() {
        let n = line.chars().count();
        if n > 0 && n + 1 + word.chars().count() > width {
            out.push(std::mem::take(&mut line));
        }
        if !line.is_empty() {
            line.push(' ');
        }
        line.push_str(word);
    }
    if !line.is_empty() || out.is_empty() {
        out.push(line);
    }
    out.into_iter().map(|l| fit(&l, width)).collect()
}

/// The help's lines for a popup `width` cells wide inside: (is heading, keys, text): the
/// terminal's section (its long lines wrapped), then every entry of the keymap's one table.
pub fn lines(
    keymap: &Keymap,
    terminal: &[(String, String)],
    width: u16,
) -> Vec<(bool, String, String)> {
    let mut out = Vec::new();
    if !terminal.is_empty() {
        out.push((true, "terminal".to_string(), String::new()));
        let room = width.saturating_sub(TEXT_X) as usize;
        for (what, text) in terminal {
            for (i, l) in wrap(text, room).into_iter().enumerate() {
                let key = if i == 0 { what.clone() } else { String::new() };
                out.push((false, key, l));
            }
        }
    }
    for (c, bindings) in &keymap.sections {
        out.push((true, c.name().to_string(), String::new()));
        for b in bindings {
            let keys = if b.keys.is_empty() && b.fixed.is_none() {
                "(unbound)".to_string()
            } else {
                b.keys_label()
            };
            let text = match b.fixed {
                Some(_) => b.help.to_string(),
                None => format!("{}  [{}]", b.help, b.action.name()),
            };
            out.push((false, keys, text));
        }
    }
    out
}

/// The rows the help's content takes on a screen of `screen` (it scrolls where the popup has
/// fewer).
pub fn content_rows(keymap: &Keymap, terminal: &[(String, String)], screen: Rect) -> usize {
    lines(keymap, terminal, inner_width(screen)).len()
}

fn inner_width(screen: Rect) -> u16 {
    crate::tui::layout::help_area(screen)
        .width
        .saturating_sub(2)
}

/// The rows the popup shows on a screen of `screen` (inside its borders).
pub fn capacity(screen: Rect) -> usize {
    crate::tui::layout::help_area(screen)
        .height
        .saturating_sub(2) as usize
}

pub fn draw(
    buf: &mut Buffer,
    screen: Rect,
    th: &Theme,
    keymap: &Keymap,
    terminal: &[(String, String)],
    scroll: u16,
) {
    let area = crate::tui::layout::help_area(screen);
    Clear.render(area, buf);
    let title = Line::from(Span::styled(" help: every key ", th.bold()));
    let right = Line::from(Span::styled("esc/? close · ↑/↓ scroll ", th.dim()));
    let inner = panel(buf, area, th, title, Some(right), true);
    if inner.width == 0 {
        return;
    }
    let all = lines(keymap, terminal, inner.width);
    let win = crate::tui::layout::window(all.len(), inner.height as usize, scroll as usize);
    if let Some(h) = win.hint("↑/↓ or j/k") {
        let y = inner.y + win.shown as u16;
        put(buf, inner, inner.x, y, &format!("  {h}"), th.warn());
    }
    for (i, (head, keys, text)) in all.iter().skip(win.first).take(win.shown).enumerate() {
        let y = inner.y + i as u16;
        if *head {
            put(buf, inner, inner.x, y, keys, th.accent().patch(th.bold()));
        } else {
            put(buf, inner, inner.x + 2, y, &fit(keys, 18), th.bold());
            put(
                buf,
                inner,
                inner.x + TEXT_X,
                y,
                &fit(text, inner.width.saturating_sub(TEXT_X) as usize),
                th.text(),
            );
        }
    }
}
