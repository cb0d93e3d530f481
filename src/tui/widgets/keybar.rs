//! The key bar on the last row: the active components' main keys, from the keymap; and the
//! status message.

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;

use super::util::put;
use crate::tui::app::App;

/// The key bar's entries for the active components: (keys, label).
pub fn entries(app: &App) -> Vec<(String, &'static str)> {
    let mut out = Vec::new();
    for c in app.active_components() {
        for b in app.keymap.of(c) {
            if let Some(label) = b.bar {
                use crate::tui::action::Action as A;
                let needs_episode = matches!(b.action, A::Compare | A::Attention | A::Save);
                let pointless = match app.view {
                    crate::tui::app::View::Browser => {
                        b.action == A::Browser || (needs_episode && app.current.is_none())
                    }
                    _ => false,
                };
                if b.keys.is_empty() || pointless {
                    continue;
                }
                let keys = match b.action {
                    // Show both directions of a pair.
                    crate::tui::action::Action::StepPrev => format!(
                        "{}/{}",
                        b.keys[0],
                        app.keymap
                            .of(c)
                            .iter()
                            .find(|x| x.action == crate::tui::action::Action::StepNext)
                            .and_then(|x| x.keys.first())
                            .map(|k| k.to_string())
                            .unwrap_or_default()
                    ),
                    _ => b.keys[0].to_string(),
                };
                out.push((keys, label));
            }
        }
    }
    out
}

pub fn draw(buf: &mut Buffer, r: Rect, app: &App) {
    let th = &app.theme;
    let mut x = r.x;
    let status_w = app
        .status
        .as_ref()
        .map(|s| s.chars().count() as u16 + 2)
        .unwrap_or(0);
    let limit = r.right().saturating_sub(status_w);
    let clip = Rect::new(r.x, r.y, limit.saturating_sub(r.x), 1);
    for (k, label) in entries(app) {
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
    if let Some(s) = &app.status {
        let sx = r.right().saturating_sub(status_w);
        put(buf, r, sx, r.y, &format!(" {s} "), th.warn());
    }
}
