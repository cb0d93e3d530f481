//! Camera frames of the current step, every camera of the episode, through ratatui-image.
//! Frames are decoded and encoded off the UI thread; this only draws what is ready.

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::text::{Line, Span};
use ratatui::widgets::Widget;
use ratatui_image::Image;

use super::util::{fit, panel, put};
use crate::tui::app::{App, FrameState, Panel};

pub fn draw(buf: &mut Buffer, area: Rect, cams: &[(String, Rect)], app: &App) {
    let th = &app.theme;
    let Some(ep) = app.episode() else { return };
    let title = Line::from(vec![
        Span::styled(" cameras ", th.bold()),
        Span::styled(format!("step {} ", app.step), th.dim()),
    ]);
    let right = Line::from(Span::styled(
        format!(
            "{}{} ",
            app.graphics,
            if app.overlay { " · overlay" } else { "" }
        ),
        th.dim(),
    ));
    let inner = panel(
        buf,
        area,
        th,
        title,
        Some(right),
        app.focus == Panel::Camera,
    );
    if inner.width == 0 {
        return;
    }
    let screen_bottom = buf.area.bottom();
    for (name, r) in cams {
        let cam = ep.camera(name);
        let label = match cam {
            Some(c) => format!("{name} {}×{}", c.width, c.height),
            None => name.clone(),
        };
        put(
            buf,
            inner,
            r.x,
            r.y.saturating_sub(1),
            &fit(&label, r.width as usize),
            th.accent(),
        );
        // Never on the last row of the screen (sixel scrolls there).
        let mut r = r.intersection(inner);
        if r.bottom() >= screen_bottom {
            r.height = screen_bottom.saturating_sub(1).saturating_sub(r.y);
        }
        if r.width == 0 || r.height == 0 {
            continue;
        }
        if !app.has_graphics() {
            put(buf, r, r.x, r.y, "graphics off", th.dim());
            continue;
        }
        match app.frame_state(name, r.width, r.height) {
            Some(FrameState::Ready(p)) => Image::new(p).render(r, buf),
            Some(FrameState::Failed(e)) => {
                super::util::paragraph(buf, r, &[(e.clone(), th.warn())]);
            }
            _ => {
                put(buf, r, r.x, r.y, "decoding…", th.dim());
            }
        }
    }
}
