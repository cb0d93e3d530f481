//! The scrub bar: the step, the environment step, playback, success and invalid steps along
//! the episode; a click jumps.

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;

use super::util::{cell, put};
use crate::tui::app::App;

const PREFIX: u16 = 34;
const SUFFIX: u16 = 14;

/// The cells of the bar itself.
pub fn bar_rect(r: Rect) -> Rect {
    let x = r.x + PREFIX.min(r.width);
    let w = r.right().saturating_sub(SUFFIX).saturating_sub(x);
    Rect::new(x, r.y, w, r.height.min(1))
}

/// The step at column `x` of the bar.
pub fn step_at(r: Rect, steps: usize, x: u16) -> Option<usize> {
    let b = bar_rect(r);
    if steps == 0 || b.width == 0 || x < b.x || x >= b.right() {
        return None;
    }
    let f = (x - b.x) as f64 / (b.width.saturating_sub(1)).max(1) as f64;
    Some(((f * (steps - 1) as f64).round() as usize).min(steps - 1))
}

fn col_of(b: Rect, steps: usize, s: usize) -> u16 {
    if steps <= 1 {
        return b.x;
    }
    b.x + ((s as f64 / (steps - 1) as f64) * (b.width.saturating_sub(1)) as f64).round() as u16
}

pub fn draw(buf: &mut Buffer, r: Rect, app: &App) {
    let th = &app.theme;
    let Some(ep) = app.episode() else { return };
    let steps = ep.steps;
    let t = ep.t.get(app.step).copied().unwrap_or(app.step as i64);
    let play = if app.playing { "▶" } else { "‖" };
    let prefix = format!(
        " step {:>4}/{:<4} t={:<5} {} {:>2}/s",
        app.step,
        steps.saturating_sub(1),
        t,
        play,
        app.playing_rate()
    );
    put(buf, r, r.x, r.y, &prefix, th.bold());
    let b = bar_rect(r);
    if b.width == 0 {
        return;
    }
    cell(buf, r, b.x.saturating_sub(1), r.y, '▕', th.dim());
    for x in b.x..b.right() {
        cell(buf, r, x, r.y, '─', th.dim());
    }
    if steps > 0 {
        if let Some(succ) = &ep.success {
            for (s, &ok) in succ.iter().enumerate() {
                if ok {
                    let end = if s + 1 < steps {
                        col_of(b, steps, s + 1)
                    } else {
                        col_of(b, steps, s) + 1
                    };
                    for x in col_of(b, steps, s)..end.max(col_of(b, steps, s) + 1) {
                        cell(buf, r, x, r.y, '━', th.good());
                    }
                }
            }
        }
        // Invalid steps of the first main target's timeline.
        if let Some(target) = app.main_targets().first() {
            if let Some(crate::tui::app::TlState::Ready(tl)) =
                app.timeline_state(target, app.params)
            {
                for (s, _) in &tl.invalid {
                    cell(buf, r, col_of(b, steps, *s), r.y, '×', th.invalid());
                }
            }
        }
        for x in b.x..col_of(b, steps, app.step) {
            let c = buf.cell((x, r.y)).map(|c| c.symbol().to_string());
            if c.as_deref() == Some("─") {
                cell(buf, r, x, r.y, '━', th.accent());
            }
        }
        cell(buf, r, col_of(b, steps, app.step), r.y, '●', th.cursor());
    }
    cell(buf, r, b.right(), r.y, '▏', th.dim());
    let suffix = if app.jump.is_empty() {
        match ep.first_success() {
            Some(s) => format!(" success@{s}"),
            None => String::new(),
        }
    } else {
        format!(" go to: {}_", app.jump)
    };
    put(buf, r, b.right() + 1, r.y, &suffix, th.warn());
}
