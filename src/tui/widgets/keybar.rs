//! The key bar on the last row: the available actions' main keys (from the keymap, through
//! `App::key_bar`), and the status message.

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;

use super::util::put;
use crate::tui::theme::Theme;

/// What the key bar draws.
pub struct KeybarProps<'a> {
    /// (keys, label), in order.
    pub entries: Vec<(String, &'static str)>,
    pub status: Option<&'a str>,
}

pub fn draw(buf: &mut Buffer, r: Rect, th: &Theme, p: &KeybarProps) {
    let mut x = r.x;
    let status_w = p.status.map(|s| s.chars().count() as u16 + 2).unwrap_or(0);
    let limit = r.right().saturating_sub(status_w);
    let clip = Rect::new(r.x, r.y, limit.saturating_sub(r.x), 1);
    for (k, label) in &p.entries {
        let need = (k.chars().count() + label.len() + 3) as u16;
        if x + need > limit {
            break;
        }
        x = put(
            buf,
            clip,
            x,
            r.y,
            &format!(" {k}"),
            th.accent().patch(th.bold()),
        );
        x = put(buf, clip, x, r.y, &format!(" {label} "), th.dim());
    }
    if let Some(s) = p.status {
        let sx = r.right().saturating_sub(status_w);
        put(buf, r, sx, r.y, &format!(" {s} "), th.warn());
    }
}
