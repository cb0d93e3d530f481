//! The scrubber: the step, the environment step, playback, success and invalid steps along the
//! episode; a click jumps (see `layout::scrubber_step_at`).

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;

use super::util::{cell, put};
use crate::tui::layout::{scrubber_bar, scrubber_col};
use crate::tui::theme::Theme;

/// What the scrubber draws.
pub struct ScrubberProps<'a> {
    pub steps: usize,
    pub step: usize,
    /// The environment step at the cursor.
    pub t: i64,
    pub playing: bool,
    pub rate: f64,
    /// Goal achieved after each step, where the file says.
    pub success: Option<&'a [bool]>,
    pub first_success: Option<usize>,
    /// Steps the core refused (of the shown timeline).
    pub invalid: Vec<usize>,
    /// Digits typed for a jump.
    pub jump: &'a str,
}

pub fn draw(buf: &mut Buffer, r: Rect, th: &Theme, p: &ScrubberProps) {
    let steps = p.steps;
    let play = if p.playing { "▶" } else { "‖" };
    let prefix = format!(
        " step {:>4}/{:<4} t={:<5} {} {:>2}/s",
        p.step,
        steps.saturating_sub(1),
        p.t,
        play,
        p.rate
    );
    put(buf, r, r.x, r.y, &prefix, th.bold());
    let b = scrubber_bar(r);
    if b.width == 0 {
        return;
    }
    let col = |s: usize| scrubber_col(b, steps, s);
    cell(buf, r, b.x.saturating_sub(1), r.y, '▕', th.dim());
    for x in b.x..b.right() {
        cell(buf, r, x, r.y, '─', th.dim());
    }
    if steps > 0 {
        if let Some(succ) = p.success {
            for (s, &ok) in succ.iter().enumerate() {
                if ok {
                    let end = if s + 1 < steps {
                        col(s + 1)
                    } else {
                        col(s) + 1
                    };
                    for x in col(s)..end.max(col(s) + 1) {
                        cell(buf, r, x, r.y, '━', th.good());
                    }
                }
            }
        }
        for &s in &p.invalid {
            cell(buf, r, col(s), r.y, '×', th.invalid());
        }
        for x in b.x..col(p.step) {
            let c = buf.cell((x, r.y)).map(|c| c.symbol().to_string());
            if c.as_deref() == Some("─") {
                cell(buf, r, x, r.y, '━', th.accent());
            }
        }
        cell(buf, r, col(p.step), r.y, '●', th.cursor());
    }
    cell(buf, r, b.right(), r.y, '▏', th.dim());
    let suffix = if p.jump.is_empty() {
        match p.first_success {
            Some(s) => format!(" success@{s}"),
            None => String::new(),
        }
    } else {
        format!(" go to: {}_", p.jump)
    };
    put(buf, r, b.right() + 1, r.y, &suffix, th.warn());
}
