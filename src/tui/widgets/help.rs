//! The help popup, generated from the keymap: each section lists its key commands.

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::text::{Line, Span};
use ratatui::widgets::{Clear, Widget};

use super::util::{panel, put};
use crate::analysis::views::format::fit;
use crate::tui::keymap::Keymap;
use crate::tui::theme::Theme;

/// The help's lines: (is heading, keys, text), every entry of the keymap's one table.
pub fn lines(keymap: &Keymap) -> Vec<(bool, String, String)> {
    let mut out = Vec::new();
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

/// The rows the help's content takes (it scrolls where the popup has fewer).
pub fn content_rows(keymap: &Keymap) -> usize {
    lines(keymap).len()
}

/// The rows the popup shows on a screen of `screen` (inside its borders).
pub fn capacity(screen: Rect) -> usize {
    crate::tui::layout::help_area(screen)
        .height
        .saturating_sub(2) as usize
}

pub fn draw(buf: &mut Buffer, screen: Rect, th: &Theme, keymap: &Keymap, scroll: u16) {
    let area = crate::tui::layout::help_area(screen);
    Clear.render(area, buf);
    let title = Line::from(Span::styled(" help: every key ", th.bold()));
    let right = Line::from(Span::styled("esc/? close · ↑/↓ scroll ", th.dim()));
    let inner = panel(buf, area, th, title, Some(right), true);
    if inner.width == 0 {
        return;
    }
    let all = lines(keymap);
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
                inner.x + 21,
                y,
                &fit(text, inner.width.saturating_sub(21) as usize),
                th.text(),
            );
        }
    }
}
