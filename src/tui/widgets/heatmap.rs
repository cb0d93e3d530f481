//! A relevancy heatmap: rows = tokens (or groups of them), columns = steps, each cell coloured
//! by the readout row's relevancy at that step; the current step marked; a colour scale with
//! its numeric range. Longer episodes than the panel is wide scroll with the cursor or are
//! binned (the title says which).

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::text::{Line, Span};

use super::util::{bar, cell, fit, num, panel, put};
use crate::analysis::views::heatmap::GROUP_ABOVE;
use crate::analysis::views::{Heatmap, Rows};
use crate::analysis::Normalisation;
use crate::relevancy::Params;
use crate::tui::layout::{columns, heatmap_grid, ColMode, Columns, LABEL_W};
use crate::tui::state::TimelineState;
use crate::tui::theme::Theme;

/// The value of one cell: the mean of the finite values of its steps (NaN: none valid).
pub fn cell_value(d: &Heatmap, cols: &Columns, c: usize, row: usize) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    for s in cols.steps_of(c) {
        if s >= d.values.nrows() || row >= d.values.ncols() {
            continue;
        }
        let v = d.values[[s, row]];
        if v.is_finite() {
            sum += v;
            n += 1;
        }
    }
    if n == 0 {
        f64::NAN
    } else {
        sum / n as f64
    }
}

/// Whether row `row` is absent at every step of column `c` (padding, a masked token).
pub fn is_absent(d: &Heatmap, cols: &Columns, c: usize, row: usize) -> bool {
    d.present.is_some()
        && cols
            .steps_of(c)
            .filter(|&s| s < d.steps())
            .all(|s| d.is_absent(s, row))
}

/// What a heatmap panel draws.
pub struct HeatmapProps<'a> {
    pub title: String,
    /// The recorder's warning on the target (a degenerate target), shown as a mark in the title
    /// (the episode panel has the words).
    pub warned: bool,
    pub params: Params,
    pub norm: Normalisation,
    pub state: Option<&'a TimelineState>,
    pub data: Option<&'a Heatmap>,
    pub steps: usize,
    pub cursor: usize,
    pub mode: ColMode,
    pub focused: bool,
    pub every_token: bool,
}

pub fn draw(buf: &mut Buffer, area: Rect, theme: &Theme, v: &HeatmapProps) {
    let grid = heatmap_grid(area);
    let cols = columns(v.steps, grid.width, v.cursor, v.mode);
    let mode_label = if cols.bin > 1 {
        format!("binned ×{} ", cols.bin)
    } else if cols.count < v.steps {
        format!(
            "scroll {}–{}/{} ",
            cols.start,
            cols.start + cols.count.saturating_sub(1),
            v.steps
        )
    } else {
        format!("{} steps ", v.steps)
    };
    let mut title = vec![
        Span::styled(format!(" {} ", v.title), theme.bold()),
        Span::styled(
            format!("{}·{} ", v.params.method.name(), v.params.heads.name()),
            theme.accent(),
        ),
    ];
    if v.warned {
        title.push(Span::styled("⚠ degenerate target ", theme.warn()));
    }
    let title = Line::from(title);
    let right = Line::from(Span::styled(mode_label, theme.dim()));
    let inner = panel(buf, area, theme, title, Some(right), v.focused);
    if inner.width == 0 || inner.height == 0 {
        return;
    }
    let data = match (v.state, v.data) {
        (_, Some(d)) => d,
        (Some(TimelineState::Failed(e)), _) => {
            put(buf, inner, inner.x, inner.y, "cannot compute:", theme.bad());
            super::util::paragraph(
                buf,
                Rect::new(
                    inner.x,
                    inner.y + 1,
                    inner.width,
                    inner.height.saturating_sub(1),
                ),
                &[(e.clone(), theme.warn())],
            );
            return;
        }
        (Some(TimelineState::Computing { done, total }), _) => {
            let w = inner.width.saturating_sub(30).clamp(4, 30) as usize;
            put(
                buf,
                inner,
                inner.x,
                inner.y,
                &format!("computing… {done}/{total} {}", bar(*done, *total, w)),
                theme.warn(),
            );
            return;
        }
        _ => {
            put(
                buf,
                inner,
                inner.x,
                inner.y,
                "computing… (queued)",
                theme.warn(),
            );
            return;
        }
    };

    // Step marker row.
    put(buf, inner, inner.x, inner.y, "step", theme.dim());
    let cur_col = cols.column_of(v.cursor);
    if let Some(c) = cur_col {
        let x = grid.x + c as u16 * cols.cell_w;
        for dx in 0..cols.cell_w {
            cell(buf, inner, x + dx, inner.y, '▼', theme.cursor());
        }
    }
    let step_label = format!("{}", v.cursor);
    if let Some(c) = cur_col {
        let x = grid.x + c as u16 * cols.cell_w + cols.cell_w;
        if x + step_label.len() as u16 + 1 < grid.right() {
            put(buf, inner, x + 1, inner.y, &step_label, theme.cursor());
        } else if x > grid.x + step_label.len() as u16 + 1 {
            put(
                buf,
                inner,
                x - cols.cell_w - step_label.len() as u16 - 1,
                inner.y,
                &step_label,
                theme.cursor(),
            );
        }
    }

    // Token rows.
    let nrows = data.labels.len();
    let avail = grid.height.saturating_sub(1) as usize;
    let shown = nrows.min(avail);
    for r in 0..shown {
        let y = grid.y + 1 + r as u16;
        let mut label = data.labels[r].clone();
        if r + 1 == shown && shown < nrows {
            label = format!("+{} more", nrows - shown + 1);
        }
        let lstyle = if data.readout_row.get(r).copied().unwrap_or(false) {
            theme.dim()
        } else {
            theme.text()
        };
        put(
            buf,
            inner,
            inner.x,
            y,
            &format!(
                "{:>w$}",
                fit(&label, LABEL_W as usize),
                w = LABEL_W as usize
            ),
            lstyle,
        );
        if r + 1 == shown && shown < nrows {
            continue;
        }
        let readout = data.readout_row.get(r).copied().unwrap_or(false);
        for c in 0..cols.count {
            let x = grid.x + c as u16 * cols.cell_w;
            if is_absent(data, &cols, c, r) {
                for dx in 0..cols.cell_w {
                    cell(buf, grid, x + dx, y, ' ', theme.text());
                }
                continue;
            }
            let val = cell_value(data, &cols, c, r);
            let (mut ch, style) = theme.heat_cell(val);
            if readout && val.is_finite() {
                ch = '·';
            }
            let style = if readout && !theme.glyph_mode() {
                style.fg(theme.color(theme.dim))
            } else {
                style
            };
            for dx in 0..cols.cell_w {
                cell(buf, grid, x + dx, y, ch, style);
            }
        }
    }

    // Scale row.
    let y = inner.bottom() - 1;
    if y > inner.y {
        let (lo, hi) = data.range;
        let mut x = put(
            buf,
            inner,
            inner.x,
            y,
            &format!("{:>w$} ", num(lo), w = 6),
            theme.dim(),
        );
        let n = 12u16.min(inner.right().saturating_sub(x + 30)).max(4);
        for i in 0..n {
            let f = i as f64 / (n - 1).max(1) as f64;
            let (ch, st) = theme.heat_cell(f);
            cell(buf, inner, x, y, ch, st);
            x += 1;
        }
        let norm = match v.norm {
            Normalisation::PerStep => "per step",
            Normalisation::PerEpisode => "per episode",
        };
        let mut text = format!(" {}  {norm}", num(hi));
        if data.rows == Rows::Groups {
            text.push_str("  grouped (e: expand)");
        } else if v.every_token && nrows > GROUP_ABOVE {
            text.push_str("  expanded");
        }
        if !data.invalid.is_empty() {
            text.push_str(&format!("  × {} invalid", data.invalid.len()));
        }
        put(buf, inner, x, y, &text, theme.dim());
    }
}
