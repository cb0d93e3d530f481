//! Camera frames of the current step, every camera of the episode, through ratatui-image.
//! Frames are decoded and encoded off the UI thread; this only draws what is ready.

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::text::{Line, Span};
use ratatui::widgets::Widget;
use ratatui_image::Image;

use super::util::{fit, panel, put};
use crate::tui::state::FrameState;
use crate::tui::theme::Theme;

/// One camera's place in the panel and its frame.
pub struct CameraSlot<'a> {
    /// `agentview 128×128`.
    pub label: String,
    /// The image area (the label goes on the row above).
    pub rect: Rect,
    pub state: Option<&'a FrameState>,
}

/// What the camera panel draws.
pub struct CameraProps<'a> {
    pub step: usize,
    /// The graphics in use (`halfblocks`, `kitty`, ...).
    pub graphics: &'a str,
    /// Whether frames can be drawn at all.
    pub has_graphics: bool,
    pub overlay: bool,
    pub focused: bool,
    pub cameras: Vec<CameraSlot<'a>>,
}

pub fn draw(buf: &mut Buffer, area: Rect, th: &Theme, p: &CameraProps) {
    let title = Line::from(vec![
        Span::styled(" cameras ", th.bold()),
        Span::styled(format!("step {} ", p.step), th.dim()),
    ]);
    let right = Line::from(Span::styled(
        format!(
            "{}{} ",
            p.graphics,
            if p.overlay { " · overlay" } else { "" }
        ),
        th.dim(),
    ));
    let inner = panel(buf, area, th, title, Some(right), p.focused);
    if inner.width == 0 {
        return;
    }
    let screen_bottom = buf.area.bottom();
    for cam in &p.cameras {
        let r = cam.rect;
        put(
            buf,
            inner,
            r.x,
            r.y.saturating_sub(1),
            &fit(&cam.label, r.width as usize),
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
        if !p.has_graphics {
            put(buf, r, r.x, r.y, "graphics off", th.dim());
            continue;
        }
        match cam.state {
            Some(FrameState::Ready(proto)) => Image::new(proto).render(r, buf),
            Some(FrameState::Failed(e)) => {
                super::util::paragraph(buf, r, &[(e.clone(), th.warn())]);
            }
            _ => {
                put(buf, r, r.x, r.y, "decoding…", th.dim());
            }
        }
    }
}
