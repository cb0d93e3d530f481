//! A relevancy heatmap: rows = tokens (or groups of them), columns = steps, each cell coloured
//! by the readout row's relevancy at that step; the current step marked; a colour scale with
//! its numeric range. Longer episodes than the panel is wide scroll with the cursor or are
//! binned (the title says which).

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::style::Style;
use ratatui::text::{Line, Span};

use super::util::{bar, cell, fit, num, panel, put};
use crate::analysis::Normalisation;
use crate::relevancy::Params;
use crate::tui::app::{HeatData, TlState};
use crate::tui::theme::Theme;

/// More tokens than this are shown grouped (by camera or modality) until expanded.
pub const GROUP_ABOVE: usize = 16;
/// Rows a heatmap panel needs besides its token rows: borders, the step marker, the scale.
pub const CHROME: u16 = 4;
/// The width of the row labels.
pub const LABEL_W: u16 = 14;

/// How a long episode fits the panel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ColMode {
    /// One column per step; the window follows the cursor.
    Scroll,
    /// Several steps per column (their mean).
    Bin,
}

/// Which steps the columns show.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Columns {
    /// The first step shown.
    pub start: usize,
    /// Steps per column.
    pub bin: usize,
    /// Cells per column.
    pub cell_w: u16,
    /// Columns shown.
    pub count: usize,
}

impl Columns {
    /// The column of a step, if shown.
    pub fn column_of(&self, step: usize) -> Option<usize> {
        if step < self.start {
            return None;
        }
        let c = (step - self.start) / self.bin.max(1);
        (c < self.count).then_some(c)
    }
    /// The steps of column `c`.
    pub fn steps_of(&self, c: usize) -> std::ops::Range<usize> {
        let a = self.start + c * self.bin;
        a..a + self.bin
    }
}

pub fn columns(steps: usize, width: u16, cursor: usize, mode: ColMode) -> Columns {
    let width = width as usize;
    if steps == 0 || width == 0 {
        return Columns {
            start: 0,
            bin: 1,
            cell_w: 1,
            count: 0,
        };
    }
    if steps <= width {
        return Columns {
            start: 0,
            bin: 1,
            cell_w: (width / steps).clamp(1, 3) as u16,
            count: steps,
        };
    }
    match mode {
        ColMode::Scroll => Columns {
            start: cursor.saturating_sub(width / 2).min(steps - width),
            bin: 1,
            cell_w: 1,
            count: width,
        },
        ColMode::Bin => {
            let bin = steps.div_ceil(width);
            Columns {
                start: 0,
                bin,
                cell_w: 1,
                count: steps.div_ceil(bin),
            }
        }
    }
}

/// Where the columns are drawn inside a heatmap panel: right of the labels, below the marker
/// row, above the scale row.
pub fn grid_rect(panel: Rect) -> Rect {
    let inner = Rect::new(
        panel.x.saturating_add(1),
        panel.y.saturating_add(1),
        panel.width.saturating_sub(2),
        panel.height.saturating_sub(2),
    );
    let x = inner.x + (LABEL_W + 1).min(inner.width);
    Rect::new(
        x,
        inner.y,
        inner.right().saturating_sub(x),
        inner.height.saturating_sub(1),
    )
}

/// The step under a click at column `x` of the grid.
pub fn step_at(grid: Rect, steps: usize, cursor: usize, mode: ColMode, x: u16) -> Option<usize> {
    if x < grid.x || x >= grid.right() {
        return None;
    }
    let cols = columns(steps, grid.width, cursor, mode);
    let c = ((x - grid.x) / cols.cell_w.max(1)) as usize;
    if c >= cols.count {
        return None;
    }
    Some(cols.steps_of(c).start.min(steps.saturating_sub(1)))
}

/// The value of one cell: the mean of the finite values of its steps (NaN: none valid).
pub fn cell_value(d: &HeatData, cols: &Columns, c: usize, row: usize) -> f64 {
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

/// Whether row `row` is padding at every step of column `c` (`n_tokens`).
pub fn is_padding(d: &HeatData, cols: &Columns, c: usize, row: usize) -> bool {
    match &d.n_tokens {
        None => false,
        Some(n) => cols
            .steps_of(c)
            .filter(|&s| s < n.len())
            .all(|s| row >= n[s]),
    }
}

/// What a heatmap panel shows.
pub struct HeatmapView<'a> {
    pub title: String,
    pub params: Params,
    pub norm: Normalisation,
    pub state: Option<&'a TlState>,
    pub data: Option<&'a HeatData>,
    pub steps: usize,
    pub cursor: usize,
    pub mode: ColMode,
    pub focused: bool,
    pub expanded: bool,
}

pub fn draw(buf: &mut Buffer, area: Rect, theme: &Theme, v: &HeatmapView) {
    let grid = grid_rect(area);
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
    let title = Line::from(vec![
        Span::styled(format!(" {} ", v.title), theme.bold()),
        Span::styled(
            format!("{}·{} ", v.params.method.name(), v.params.heads.name()),
            theme.accent(),
        ),
    ]);
    let right = Line::from(Span::styled(mode_label, theme.dim()));
    let inner = panel(buf, area, theme, title, Some(right), v.focused);
    if inner.width == 0 || inner.height == 0 {
        return;
    }
    let data = match (v.state, v.data) {
        (_, Some(d)) => d,
        (Some(TlState::Failed(e)), _) => {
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
        (Some(TlState::Computing { done, total }), _) => {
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
            if is_padding(data, &cols, c, r) {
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
        if data.grouped {
            text.push_str("  grouped (e: expand)");
        } else if v.expanded && nrows > GROUP_ABOVE {
            text.push_str("  expanded");
        }
        if data.invalid > 0 {
            text.push_str(&format!("  × {} invalid", data.invalid));
        }
        let x = put(buf, inner, x, y, &text, theme.dim());
        let _ = x;
        let _ = Style::new();
    }
}
