//! The share plot: the share of each input group (lang, agentview, eye_in_hand,
//! proprio, ...) of the readout row, a braille line per group, the current step marked.

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::style::Style;
use ratatui::text::{Line, Span};

use super::util::{cell, panel, put};
use crate::analysis::views::format::{fit, number};
use crate::analysis::views::{shares, ShareLines};
use crate::tui::theme::Theme;

/// The legend: a mark, the group's name (13) and its value at the step (7), then the y axis's
/// labels (5, right-aligned).
const LEGEND_W: u16 = 30;
/// Without colours the lines are told apart by a glyph each.
const MONO_MARKS: [char; 8] = ['●', '○', '◆', '◇', '▲', '△', '■', '□'];

/// A braille canvas: 2 x 4 dots per cell, a colour per cell.
pub struct Braille {
    pub w: usize,
    pub h: usize,
    bits: Vec<u8>,
    color: Vec<Option<usize>>,
}

impl Braille {
    pub fn new(w: usize, h: usize) -> Braille {
        Braille {
            w,
            h,
            bits: vec![0; w * h],
            color: vec![None; w * h],
        }
    }
    pub fn dot(&mut self, x: i64, y: i64, series: usize) {
        if x < 0 || y < 0 {
            return;
        }
        let (x, y) = (x as usize, y as usize);
        let (cx, cy) = (x / 2, y / 4);
        if cx >= self.w || cy >= self.h {
            return;
        }
        const BITS: [[u8; 4]; 2] = [[0x01, 0x02, 0x04, 0x40], [0x08, 0x10, 0x20, 0x80]];
        self.bits[cy * self.w + cx] |= BITS[x % 2][y % 4];
        self.color[cy * self.w + cx] = Some(series);
    }
    pub fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), series: usize) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        for _ in 0..4096 {
            self.dot(x, y, series);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }
    /// The character and series of a cell.
    pub fn at(&self, cx: usize, cy: usize) -> Option<(char, usize)> {
        let i = cy * self.w + cx;
        let b = *self.bits.get(i)?;
        if b == 0 {
            return None;
        }
        Some((char::from_u32(0x2800 + b as u32)?, self.color[i]?))
    }
}

/// Plots series (each `values[t]` in [lo, hi], NaN = gap) over steps into a braille canvas.
pub fn plot(series: &[Vec<f64>], w: usize, h: usize, lo: f64, hi: f64) -> Braille {
    plot_over(series, None, w, h, lo, hi)
}

/// [`plot`] over an x axis of `steps` steps (`None`: each series' own length), so that plots of
/// episodes of different lengths put a step at the same column.
pub fn plot_over(
    series: &[Vec<f64>],
    steps: Option<usize>,
    w: usize,
    h: usize,
    lo: f64,
    hi: f64,
) -> Braille {
    let mut c = Braille::new(w, h);
    let xd = (2 * w).saturating_sub(1) as f64;
    let yd = (4 * h).saturating_sub(1) as f64;
    let span = if hi > lo { hi - lo } else { 1.0 };
    for (si, vals) in series.iter().enumerate() {
        let n = steps.unwrap_or(vals.len()).max(vals.len());
        let mut prev: Option<(i64, i64)> = None;
        for (t, &v) in vals.iter().enumerate() {
            if !v.is_finite() {
                prev = None;
                continue;
            }
            let x = if n <= 1 {
                0.0
            } else {
                t as f64 / (n - 1) as f64 * xd
            };
            let y = (1.0 - ((v - lo) / span).clamp(0.0, 1.0)) * yd;
            let p = (x.round() as i64, y.round() as i64);
            match prev {
                Some(q) => c.line(q, p, si),
                None => c.dot(p.0, p.1, si),
            }
            prev = Some(p);
        }
    }
    c
}

/// The cell column of a step in a plot of `w` cells over `n` steps.
pub fn column_of(step: usize, n: usize, w: usize) -> usize {
    if n <= 1 || w == 0 {
        return 0;
    }
    let xd = (2 * w).saturating_sub(1) as f64;
    ((step as f64 / (n - 1) as f64 * xd).round() as usize / 2).min(w - 1)
}

/// What the share plot draws.
pub struct SharesProps<'a> {
    pub target: String,
    pub shares: Option<&'a ShareLines>,
    pub status: Option<String>,
    pub cursor: usize,
    pub focused: bool,
    /// An axis shared with another plot (the pair screen's A and B); `None`: the data's own.
    pub axis: Option<SharedAxis>,
}

/// The x extent (steps) and y range of a plot drawn beside another, so both read alike.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SharedAxis {
    pub steps: usize,
    pub range: (f64, f64),
}

pub fn draw(buf: &mut Buffer, area: Rect, theme: &Theme, v: &SharesProps) {
    let title = Line::from(vec![
        Span::styled(" modality relevance ", theme.bold()),
        Span::styled(format!("{} ", v.target), theme.accent()),
    ]);
    let right = Line::from(Span::styled(
        match v.shares {
            Some(sh) => {
                // The view model's words for its axis (the figure's), or for the one shared.
                let axis = match v.axis {
                    Some(a) => shares::axis_label(a.range),
                    None => sh.axis_label(),
                };
                let note = sh
                    .note
                    .as_ref()
                    .map(|n| format!("{n} · "))
                    .unwrap_or_default();
                if sh.film.is_some() {
                    format!("{note}shares · FiLM: grad×input · {axis} ")
                } else {
                    format!("{note}share of the readout row · {axis} ")
                }
            }
            None => "share of the readout row ".to_string(),
        },
        theme.dim(),
    ));
    let inner = panel(buf, area, theme, title, Some(right), v.focused);
    if inner.width == 0 || inner.height == 0 {
        return;
    }
    let Some(sh) = v.shares else {
        // Wrapped: a message of why there are no shares is said whole.
        let status = v.status.as_deref().unwrap_or("computing…").to_string();
        super::util::paragraph(buf, inner, &[(status, theme.warn())]);
        return;
    };
    let t = v.cursor.min(sh.values.nrows().saturating_sub(1));
    // The groups' shares, and the FiLM share where the file has it.
    let (names, values) = sh.lines();
    let win = crate::tui::layout::window(names.len(), inner.height as usize, 0);
    if win.below > 0 {
        let y = inner.y + win.shown as u16;
        put(
            buf,
            inner,
            inner.x,
            y,
            &format!("+{} more groups", win.below),
            theme.warn(),
        );
    }
    for (g, name) in names.iter().enumerate().take(win.shown) {
        let y = inner.y + g as u16;
        let val = values.get((t, g)).copied().unwrap_or(f64::NAN);
        let mark = if theme.monochrome() {
            MONO_MARKS[g % MONO_MARKS.len()]
        } else {
            '■'
        };
        cell(buf, inner, inner.x, y, mark, Style::new().fg(theme.line(g)));
        put(
            buf,
            inner,
            inner.x + 2,
            y,
            &format!("{:<13} {:>7}", fit(name, 13), number(val)),
            theme.text(),
        );
    }
    let cx = inner.x + LEGEND_W.min(inner.width);
    let w = inner.right().saturating_sub(cx) as usize;
    let h = inner.height.saturating_sub(1) as usize;
    if w < 4 || h < 1 {
        return;
    }
    // The y axis spans the data's range (said at its ends), not 0..1.
    let (lo, hi) = v.axis.map_or_else(|| sh.y_range(), |a| a.range);
    // Right-aligned against the plot, a column apart.
    for (y, v) in [(inner.y, hi), (inner.y + h as u16 - 1, lo)] {
        let label = number(v);
        let x = cx.saturating_sub(1 + label.chars().count() as u16);
        put(buf, inner, x, y, &label, theme.dim());
    }
    let series: Vec<Vec<f64>> = (0..names.len())
        .map(|g| values.column(g).to_vec())
        .collect();
    let rows = values.nrows();
    // The x axis: the data's steps, or the shared axis's (where the cursor may be past the
    // data's end: it is drawn where the step falls, the legend holding the last step's values).
    let (n, cursor) = match v.axis {
        Some(a) => (
            a.steps.max(rows),
            v.cursor.min(a.steps.max(rows).saturating_sub(1)),
        ),
        None => (rows, t),
    };
    let cur = column_of(cursor, n, w);
    if theme.monochrome() {
        // One glyph per series and column, at the column's mean.
        for cxx in 0..w {
            let x = cx + cxx as u16;
            if cxx == cur {
                for cy in 0..h {
                    cell(buf, inner, x, inner.y + cy as u16, '┊', theme.cursor());
                }
            }
            for (g, vals) in series.iter().enumerate() {
                let (a, b) = if n <= w {
                    let s = ((cxx * n.saturating_sub(1)) as f64 / (w - 1).max(1) as f64).round()
                        as usize;
                    (s, s + 1)
                } else {
                    (cxx * n / w, ((cxx + 1) * n / w).max(cxx * n / w + 1))
                };
                let (mut sum, mut k) = (0.0, 0);
                for v in vals[a.min(rows)..b.min(rows)]
                    .iter()
                    .filter(|v| v.is_finite())
                {
                    sum += v;
                    k += 1;
                }
                if k == 0 {
                    continue;
                }
                let v = ((sum / k as f64 - lo) / (hi - lo)).clamp(0.0, 1.0);
                let cy = ((1.0 - v) * (h - 1) as f64).round() as u16;
                cell(
                    buf,
                    inner,
                    x,
                    inner.y + cy,
                    MONO_MARKS[g % MONO_MARKS.len()],
                    theme.text(),
                );
            }
        }
    } else {
        let canvas = plot_over(&series, Some(n), w, h, lo, hi);
        draw_canvas(buf, inner, theme, &canvas, cx, w, h, cur);
    }
    draw_axis(buf, inner, theme, cx, w, h, n, cursor, cur);
}

#[allow(clippy::too_many_arguments)]
fn draw_canvas(
    buf: &mut Buffer,
    inner: Rect,
    theme: &Theme,
    canvas: &Braille,
    cx: u16,
    w: usize,
    h: usize,
    cur: usize,
) {
    for cy in 0..h {
        for cxx in 0..w {
            let x = cx + cxx as u16;
            let y = inner.y + cy as u16;
            match canvas.at(cxx, cy) {
                Some((ch, s)) => cell(buf, inner, x, y, ch, Style::new().fg(theme.line(s))),
                None if cxx == cur => cell(buf, inner, x, y, '┊', theme.cursor()),
                None => {}
            }
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn draw_axis(
    buf: &mut Buffer,
    inner: Rect,
    theme: &Theme,
    cx: u16,
    w: usize,
    h: usize,
    n: usize,
    t: usize,
    cur: usize,
) {
    let y = inner.y + h as u16;
    put(buf, inner, cx, y, "0", theme.dim());
    let last = format!("{}", n.saturating_sub(1));
    put(
        buf,
        inner,
        (cx + w as u16).saturating_sub(last.len() as u16),
        y,
        &last,
        theme.dim(),
    );
    let mark = format!("▲{t}");
    let mx = (cx + cur as u16).min((cx + w as u16).saturating_sub(mark.chars().count() as u16));
    put(buf, inner, mx, y, &mark, theme.cursor());
}
