//! Proprioception and actions: a sparkline per dimension, named from the file, with the
//! current value; the action chunk predicted at the current step as a heat strip per dimension
//! over the chunk; action features as a heat strip of the current step.

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::style::{Modifier, Style};
use ratatui::text::{Line, Span};

use super::util::{cell, fit, num, panel, put};
use crate::episode::Series;
use crate::tui::layout::{columns, ColMode};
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

pub fn draw(buf: &mut Buffer, area: Rect, theme: &Theme, v: &SeriesProps) {
    let title = Line::from(Span::styled(" proprio & actions ", theme.bold()));
    let right = Line::from(Span::styled(format!("step {} ", v.cursor), theme.dim()));
    let inner = panel(buf, area, theme, title, Some(right), v.focused);
    if inner.width == 0 || inner.height == 0 {
        return;
    }
    let mut y = inner.y;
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
    let order = |s: &&Series| match s.info.name.as_str() {
        "proprio" => 0,
        "action" => 1,
        "action_chunk" => 2,
        "action_features" => 3,
        _ => 4,
    };
    let mut list = v.series.clone();
    list.sort_by_key(order);
    let mut color_i = 0;
    for s in list {
        if y >= inner.bottom() {
            break;
        }
        if s.info.name == "success" {
            continue;
        }
        let t = v.cursor.min(s.data.nrows().saturating_sub(1));
        if s.info.name == "action_features" {
            // Heat strip: the D features of the current step.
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
            y += 1;
            continue;
        }
        if s.info.rows > 1 {
            y = chunk(buf, inner, theme, s, t, spark_x, y);
            continue;
        }
        // Header of the series.
        put(
            buf,
            inner,
            inner.x,
            y,
            &format!("{} [{}]", s.info.name, s.info.width),
            theme.accent(),
        );
        y += 1;
        for d in 0..s.data.ncols() {
            if y >= inner.bottom() {
                break;
            }
            if y + 1 == inner.bottom() && d + 1 < s.data.ncols() {
                put(
                    buf,
                    inner,
                    inner.x,
                    y,
                    &format!("  +{} more", s.data.ncols() - d),
                    theme.dim(),
                );
                y += 1;
                break;
            }
            let name = s
                .info
                .columns
                .get(d)
                .cloned()
                .unwrap_or_else(|| format!("{}[{d}]", s.info.name));
            put(buf, inner, inner.x, y, &fit(&name, NAME_W), theme.text());
            let col = s.data.column(d);
            let (lo, hi) = finite_range(col.iter().copied());
            let color = Style::new().fg(theme.line(color_i));
            color_i += 1;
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
                &format!("{:>w$}", num(val), w = VALUE_W as usize),
                theme.text(),
            );
            y += 1;
        }
    }
}

/// The chunk of `K` actions predicted at step `t`: a row per action dimension, a cell per
/// chunk row (0 = this step), coloured over the dimension's range in the whole series, the
/// first row's value at the end. Returns the next free row.
fn chunk(
    buf: &mut Buffer,
    inner: Rect,
    theme: &Theme,
    s: &Series,
    t: usize,
    spark_x: u16,
    mut y: u16,
) -> u16 {
    let (k, w) = (s.info.rows, s.info.width);
    put(
        buf,
        inner,
        inner.x,
        y,
        &format!(
            "{} [{k}×{w}] predicted at this step, k = 0..{}",
            s.info.name,
            k - 1
        ),
        theme.accent(),
    );
    y += 1;
    let avail = inner.right().saturating_sub(spark_x + VALUE_W + 1) as usize;
    let cell_w = (avail / k.max(1)).clamp(1, 3) as u16;
    for d in 0..w {
        if y >= inner.bottom() {
            break;
        }
        if y + 1 == inner.bottom() && d + 1 < w {
            put(
                buf,
                inner,
                inner.x,
                y,
                &format!("  +{} more", w - d),
                theme.dim(),
            );
            return y + 1;
        }
        let name = s
            .info
            .columns
            .get(d)
            .cloned()
            .unwrap_or_else(|| format!("[{d}]"));
        put(buf, inner, inner.x, y, &fit(&name, NAME_W), theme.text());
        let (lo, hi) = finite_range(
            (0..s.data.nrows()).flat_map(|r| (0..k).map(move |j| s.data[[r, j * w + d]])),
        );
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
            &format!("{:>w$}", num(first), w = VALUE_W as usize),
            theme.text(),
        );
        y += 1;
    }
    y
}
