//! Proprioception and actions: a sparkline per dimension, named from the file, with the
//! current value; the action chunk predicted at the current step as a heat strip per dimension
//! over the chunk; action features as a heat strip of the current step.

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::style::{Modifier, Style};
use ratatui::text::{Line, Span};

use super::util::{cell, panel, put};
use crate::analysis::views::format::{fit, fit_middle, number};
use crate::episode::Series;
use crate::tui::layout::{columns, window};
use crate::tui::state::ColMode;
use crate::tui::theme::Theme;

const NAME_W: usize = 12;
const VALUE_W: u16 = 8;
const BARS: [char; 8] = ['▁', '▂', '▃', '▄', '▅', '▆', '▇', '█'];

/// What the series panel draws.
pub struct SeriesProps<'a> {
    pub series: Vec<&'a Series>,
    pub loading: bool,
    pub errors: &'a [String],
    pub steps: usize,
    pub cursor: usize,
    pub mode: ColMode,
    pub focused: bool,
    /// The first row shown, where there are more rows than room (J/K scroll).
    pub offset: usize,
}

fn finite_range(it: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for x in it.filter(|x| x.is_finite()) {
        lo = lo.min(x);
        hi = hi.max(x);
    }
    if lo > hi {
        (0.0, 1.0)
    } else {
        (lo, hi)
    }
}

/// One row of the series panel.
#[derive(Debug, Clone, Copy)]
pub enum SeriesRow<'a> {
    /// `proprio [9]`.
    Header(&'a Series),
    /// A sparkline of column `d`, in line colour `colour`.
    Dim(&'a Series, usize, usize),
    /// The action features of the step as one heat strip.
    Features(&'a Series),
    /// `action_chunk [10×7] predicted at this step`.
    ChunkHeader(&'a Series),
    /// Column `d` of the chunk over its `K` rows.
    ChunkDim(&'a Series, usize),
}

/// Every row the panel would show, in order (proprio, action, the chunk, the features, the
/// rest; success is the scrubber's).
pub fn rows<'a>(series: &[&'a Series]) -> Vec<SeriesRow<'a>> {
    let order = |s: &&Series| match s.info.name.as_str() {
        "proprio" => 0,
        "action" => 1,
        "action_chunk" => 2,
        "action_features" => 3,
        _ => 4,
    };
    let mut list = series.to_vec();
    list.sort_by_key(order);
    let mut out = Vec::new();
    let mut colour = 0;
    for s in list {
        match s.info.name.as_str() {
            "success" => {}
            "action_features" => out.push(SeriesRow::Features(s)),
            _ if s.info.rows > 1 => {
                out.push(SeriesRow::ChunkHeader(s));
                out.extend((0..s.info.width).map(|d| SeriesRow::ChunkDim(s, d)));
            }
            _ => {
                out.push(SeriesRow::Header(s));
                for d in 0..s.data.ncols() {
                    out.push(SeriesRow::Dim(s, d, colour));
                    colour += 1;
                }
            }
        }
    }
    out
}

/// The rows the panel's content takes (it scrolls where the panel has fewer).
pub fn content_rows(series: &[&Series]) -> usize {
    rows(series).len()
}

/// The rows the panel shows in `area` (inside its borders).
pub fn capacity(area: Rect) -> usize {
    area.height.saturating_sub(2) as usize
}

pub fn draw(buf: &mut Buffer, area: Rect, theme: &Theme, v: &SeriesProps) {
    let title = Line::from(Span::styled(" proprio & actions ", theme.bold()));
    let right = Line::from(Span::styled(format!("step {} ", v.cursor), theme.dim()));
    let inner = panel(buf, area, theme, title, Some(right), v.focused);
    if inner.width == 0 || inner.height == 0 {
        return;
    }
    if v.series.is_empty() {
        let msg = if v.loading {
            "reading…".to_string()
        } else if let Some(e) = v.errors.first() {
            e.clone()
        } else {
            "no proprio or action series in this episode".to_string()
        };
        super::util::paragraph(buf, inner, &[(msg, theme.dim())]);
        return;
    }
    let spark_x = inner.x + NAME_W as u16 + 1;
    let spark_w = inner.right().saturating_sub(spark_x + VALUE_W + 1);
    let cols = columns(v.steps, spark_w, v.cursor, v.mode);
    let all = rows(&v.series);
    let win = window(all.len(), inner.height as usize, v.offset);
    for (k, row) in all[win.first..win.first + win.shown].iter().enumerate() {
        let y = inner.y + k as u16;
        match *row {
            SeriesRow::Header(s) => {
                put(
                    buf,
                    inner,
                    inner.x,
                    y,
                    &format!("{} [{}]", s.info.name, s.info.width),
                    theme.accent(),
                );
            }
            SeriesRow::Features(s) => features(buf, inner, theme, s, v.cursor, spark_x, y),
            SeriesRow::ChunkHeader(s) => {
                let k = s.info.rows;
                put(
                    buf,
                    inner,
                    inner.x,
                    y,
                    &format!(
                        "{} [{k}×{}] predicted at this step, k = 0..{}",
                        s.info.name,
                        s.info.width,
                        k - 1
                    ),
                    theme.accent(),
                );
            }
            SeriesRow::ChunkDim(s, d) => chunk_dim(buf, inner, theme, s, d, v.cursor, spark_x, y),
            SeriesRow::Dim(s, d, colour) => {
                let t = v.cursor.min(s.data.nrows().saturating_sub(1));
                let name = s
                    .info
                    .columns
                    .get(d)
                    .cloned()
                    .unwrap_or_else(|| format!("{}[{d}]", s.info.name));
                put(
                    buf,
                    inner,
                    inner.x,
                    y,
                    &fit_middle(&name, NAME_W),
                    theme.text(),
                );
                let col = s.data.column(d);
                let (lo, hi) = finite_range(col.iter().copied());
                let color = Style::new().fg(theme.line(colour));
                let cur = cols.column_of(v.cursor);
                for c in 0..cols.count {
                    let (mut sum, mut n) = (0.0, 0);
                    for st in cols.steps_of(c) {
                        if let Some(&x) = col.get(st) {
                            if x.is_finite() {
                                sum += x;
                                n += 1;
                            }
                        }
                    }
                    let ch = if n == 0 {
                        ' '
                    } else {
                        let f = (sum / n as f64 - lo) / (hi - lo).max(1e-12);
                        BARS[((f * 7.0).round() as usize).min(7)]
                    };
                    let style = if Some(c) == cur {
                        theme.cursor().add_modifier(Modifier::REVERSED)
                    } else {
                        color
                    };
                    let x = spark_x + (c as u16) * cols.cell_w;
                    for dx in 0..cols.cell_w {
                        cell(buf, inner, x + dx, y, ch, style);
                    }
                }
                let val = col.get(t).copied().unwrap_or(f64::NAN);
                put(
                    buf,
                    inner,
                    inner.right().saturating_sub(VALUE_W),
                    y,
                    &format!("{:>w$}", number(val), w = VALUE_W as usize),
                    theme.text(),
                );
            }
        }
    }
    if let Some(h) = win.hint("J/K") {
        let y = inner.y + win.shown as u16;
        put(buf, inner, inner.x, y, &format!("  {h}"), theme.warn());
    }
}

/// The action features of step `t` as a heat strip.
fn features(
    buf: &mut Buffer,
    inner: Rect,
    theme: &Theme,
    s: &Series,
    t: usize,
    spark_x: u16,
    y: u16,
) {
    let t = t.min(s.data.nrows().saturating_sub(1));
    put(
        buf,
        inner,
        inner.x,
        y,
        &fit(&format!("features[{}]", s.info.width), NAME_W),
        theme.accent(),
    );
    let (lo, hi) = finite_range(s.data.iter().copied());
    let w = inner.right().saturating_sub(spark_x) as usize;
    let d = s.data.ncols();
    if d > 0 && w > 0 && s.data.nrows() > 0 {
        let per = d.div_ceil(w);
        let cells = d.div_ceil(per);
        for c in 0..cells {
            let (mut sum, mut n) = (0.0, 0);
            for k in c * per..((c + 1) * per).min(d) {
                let x = s.data[[t, k]];
                if x.is_finite() {
                    sum += x;
                    n += 1;
                }
            }
            let val = if n == 0 {
                f64::NAN
            } else {
                (sum / n as f64 - lo) / (hi - lo).max(1e-12)
            };
            let (ch, st) = theme.heat_cell(val);
            cell(buf, inner, spark_x + c as u16, y, ch, st);
        }
    }
}

/// Column `d` of the chunk of `K` actions predicted at step `t`: a cell per chunk row
/// (k = 0 is this step's own), coloured over the column's range in the whole series, the first
/// row's value at the end.
#[allow(clippy::too_many_arguments)]
fn chunk_dim(
    buf: &mut Buffer,
    inner: Rect,
    theme: &Theme,
    s: &Series,
    d: usize,
    t: usize,
    spark_x: u16,
    y: u16,
) {
    let (k, w) = (s.info.rows, s.info.width);
    let t = t.min(s.data.nrows().saturating_sub(1));
    let avail = inner.right().saturating_sub(spark_x + VALUE_W + 1) as usize;
    let cell_w = (avail / k.max(1)).clamp(1, 3) as u16;
    let name = s
        .info
        .columns
        .get(d)
        .cloned()
        .unwrap_or_else(|| format!("[{d}]"));
    put(
        buf,
        inner,
        inner.x,
        y,
        &fit_middle(&name, NAME_W),
        theme.text(),
    );
    let (lo, hi) =
        finite_range((0..s.data.nrows()).flat_map(|r| (0..k).map(move |j| s.data[[r, j * w + d]])));
    for j in 0..k.min(avail) {
        let x = s.data.get([t, j * w + d]).copied().unwrap_or(f64::NAN);
        let (ch, st) = theme.heat_cell((x - lo) / (hi - lo).max(1e-12));
        for dx in 0..cell_w {
            cell(buf, inner, spark_x + j as u16 * cell_w + dx, y, ch, st);
        }
    }
    let first = s.data.get([t, d]).copied().unwrap_or(f64::NAN);
    put(
        buf,
        inner,
        inner.right().saturating_sub(VALUE_W),
        y,
        &format!("{:>w$}", number(first), w = VALUE_W as usize),
        theme.text(),
    );
}
