//! Small drawing helpers that never write outside their rectangle. Numbers and fitted text come
//! from `analysis::views::format`, as the figures' do.

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::style::Style;
use ratatui::text::Line;
use ratatui::widgets::{Block, Widget};

use crate::analysis::views::format::fit;
use crate::tui::theme::Theme;

/// Writes `text` at (x, y), clipped to `clip`. Returns the x after the text.
pub fn put(buf: &mut Buffer, clip: Rect, x: u16, y: u16, text: &str, style: Style) -> u16 {
    let clip = clip.intersection(buf.area);
    if y < clip.y || y >= clip.bottom() || x >= clip.right() || x < clip.x {
        return x;
    }
    let max = (clip.right() - x) as usize;
    let (nx, _) = buf.set_stringn(x, y, text, max, style);
    nx
}

/// Sets one cell, if it lies inside `clip`.
pub fn cell(buf: &mut Buffer, clip: Rect, x: u16, y: u16, ch: char, style: Style) {
    let clip = clip.intersection(buf.area);
    if x >= clip.x && x < clip.right() && y >= clip.y && y < clip.bottom() {
        if let Some(c) = buf.cell_mut((x, y)) {
            c.set_char(ch);
            c.set_style(style);
        }
    }
}

/// A bordered panel with a title; returns the inner area.
pub fn panel(
    buf: &mut Buffer,
    area: Rect,
    theme: &Theme,
    title: Line<'_>,
    right: Option<Line<'_>>,
    focused: bool,
) -> Rect {
    let area = area.intersection(buf.area);
    if area.width < 2 || area.height < 2 {
        return Rect::new(area.x, area.y, 0, 0);
    }
    let title_w = title.width() as u16;
    let b = Block::bordered()
        .border_style(theme.border(focused))
        .style(theme.text())
        .title(title);
    let inner = b.inner(area);
    b.render(area, buf);
    // The right-hand title only where it fits beside the left one (cut, never over it).
    if let Some(r) = right {
        let room = area.width.saturating_sub(title_w + 4) as usize;
        let text: String = r.spans.iter().map(|s| s.content.as_ref()).collect();
        let style = r.spans.first().map(|s| s.style).unwrap_or_default();
        if room >= 6 {
            let shown = fit(&text, room);
            let w = shown.chars().count() as u16;
            let x = area.right().saturating_sub(1 + w);
            put(buf, area, x, area.y, &shown, style);
        }
    }
    inner
}

/// A progress bar of `width` cells.
pub fn bar(done: usize, total: usize, width: usize) -> String {
    let f = if total == 0 {
        0.0
    } else {
        done as f64 / total as f64
    };
    let full = ((f * width as f64).round() as usize).min(width);
    format!("{}{}", "█".repeat(full), "░".repeat(width - full))
}

/// Writes lines of text (wrapped at the width) into an area.
pub fn paragraph(buf: &mut Buffer, area: Rect, lines: &[(String, Style)]) {
    let mut y = area.y;
    for (text, style) in lines {
        let w = area.width.max(1) as usize;
        let chars: Vec<char> = text.chars().collect();
        let mut start = 0;
        loop {
            if y >= area.bottom() {
                return;
            }
            let end = (start + w).min(chars.len());
            let piece: String = chars[start..end].iter().collect();
            put(buf, area, area.x, y, &piece, *style);
            y += 1;
            start = end;
            if start >= chars.len() {
                break;
            }
        }
    }
}
