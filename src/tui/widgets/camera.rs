//! Camera frames of the current step, every camera of the episode, through ratatui-image.
//! Frames are decoded and encoded off the UI thread; this only draws what is ready.

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::text::{Line, Span};

use super::util::{panel, put};
use crate::analysis::views::format::fit;
use crate::tui::state::FrameState;
use crate::tui::theme::Theme;

/// One camera's place in the panel and its frame.
pub struct CameraSlot<'a> {
    /// `agentview 128×128`.
    pub label: String,
    /// The image area (the label goes on the row above).
    pub rect: Rect,
    pub state: Option<&'a FrameState>,
    /// Why the overlay is not on this camera's frame, where it is on and is not.
    pub note: Option<String>,
}

/// What the camera panel draws.
pub struct CameraProps<'a> {
    pub step: usize,
    /// The graphics in use and briefly why (`sixel · DA1 lists sixel`, `halfblocks · no
    /// answer`): the help says it in full.
    pub graphics: &'a str,
    /// Whether frames can be drawn at all.
    pub has_graphics: bool,
    /// What the overlay lays over the frames (`grad_x_act · camera max`), while it is on.
    pub overlay: Option<String>,
    pub focused: bool,
    pub cameras: Vec<CameraSlot<'a>>,
}

pub fn draw(buf: &mut Buffer, area: Rect, th: &Theme, p: &CameraProps) {
    let title = Line::from(vec![
        Span::styled(" cameras ", th.bold()),
        Span::styled(format!("step {} ", p.step), th.dim()),
    ]);
    let right = Line::from(Span::styled(
        match &p.overlay {
            Some(o) => format!("overlay {o} "),
            None => format!("{} ", p.graphics),
        },
        th.dim(),
    ));
    let inner = panel(buf, area, th, title, Some(right), p.focused);
    if inner.width == 0 {
        return;
    }
    let screen_bottom = buf.area.bottom();
    for cam in &p.cameras {
        let r = cam.rect;
        let label_row = Rect::new(r.x, r.y.saturating_sub(1), r.width, 1);
        // With a note, the name alone (not the size) leaves room for it.
        let label = match &cam.note {
            Some(_) => cam.label.split(' ').next().unwrap_or_default().to_string(),
            None => cam.label.clone(),
        };
        let x = put(
            buf,
            label_row,
            r.x,
            label_row.y,
            &fit(&label, r.width as usize),
            th.accent(),
        );
        // Why this frame has no overlay, beside its name.
        if let Some(n) = &cam.note {
            put(
                buf,
                label_row,
                x,
                label_row.y,
                &format!(" · {n}"),
                th.warn(),
            );
        }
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
        draw_frame(buf, r, th, cam);
    }
    // The overlay's colour scale, on the panel's last row.
    if p.overlay.is_some() && inner.height > 2 {
        let y = inner.bottom() - 1;
        let mut x = put(buf, inner, inner.x, y, "0 ", th.dim());
        for i in 0..10u16 {
            let (ch, st) = th.heat_cell(i as f64 / 9.0);
            super::util::cell(buf, inner, x, y, ch, st);
            x += 1;
        }
        put(buf, inner, x, y, " 1 (over the map's max)", th.dim());
    }
}

/// One camera's frame (or why it has none).
fn draw_frame(buf: &mut Buffer, r: Rect, th: &Theme, cam: &CameraSlot) {
    if r.width == 0 || r.height == 0 {
        return;
    }
    {
        match cam.state {
            Some(FrameState::Ready(frame)) => frame.picture.render(r, buf),
            Some(FrameState::Failed(e)) => {
                super::util::paragraph(buf, r, &[(e.clone(), th.warn())]);
            }
            _ => {
                put(buf, r, r.x, r.y, "decoding…", th.dim());
            }
        }
    }
}
