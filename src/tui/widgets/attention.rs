//! The plain attention screen's matrix: the N×N attention of the current step for one layer and one head
//! (or the head mean), token labels on both axes; and a layers × heads grid of small maps.

use ndarray::Array2;
use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::style::Style;
use ratatui::text::{Line, Span};

use super::util::{cell, panel, put};
use crate::analysis::views::format::{fit, number};
use crate::analysis::views::{AttentionMatrix, StackInfo};
use crate::tui::state::MapsState;
use crate::tui::theme::Theme;

/// The first `n` of `labels`, numbered past them.
fn cut(labels: &[String], n: usize) -> Vec<String> {
    (0..n)
        .map(|i| labels.get(i).cloned().unwrap_or_else(|| i.to_string()))
        .collect()
}

/// What the attention screens draw.
pub struct AttentionProps<'a> {
    /// The layers x heads grid (else one map).
    pub grid: bool,
    pub stack: Option<&'a StackInfo>,
    /// The stack's index in the episode's stacks, and how many there are.
    pub stack_index: usize,
    pub stacks: usize,
    pub layer: usize,
    /// `None`: the head mean.
    pub head: Option<usize>,
    pub step: usize,
    pub maps: Option<&'a MapsState>,
}

/// A matrix binned down (by max) to at most (rows, cols) cells.
pub fn binned(m: &Array2<f64>, rows: usize, cols: usize) -> (Array2<f64>, usize, usize) {
    let (r, c) = m.dim();
    let br = r.div_ceil(rows.max(1)).max(1);
    let bc = c.div_ceil(cols.max(1)).max(1);
    if br == 1 && bc == 1 {
        return (m.clone(), 1, 1);
    }
    let mut out = Array2::from_elem((r.div_ceil(br), c.div_ceil(bc)), f64::NEG_INFINITY);
    for ((i, j), &v) in m.indexed_iter() {
        let o = &mut out[[i / br, j / bc]];
        if v.is_nan() || o.is_nan() {
            *o = f64::NAN;
        } else {
            *o = o.max(v);
        }
    }
    (out, br, bc)
}

pub fn draw(buf: &mut Buffer, area: Rect, th: &Theme, p: &AttentionProps) {
    let Some(info) = p.stack else { return };
    let (layers, heads) = (info.layers, info.heads);
    let head_name = match p.head {
        Some(h) => format!("head {h}/{}", heads.saturating_sub(1)),
        None => "head mean".to_string(),
    };
    let stack = if p.stacks > 1 {
        format!(
            "{} ({}/{}, v: next) · ",
            info.stack.name(),
            p.stack_index + 1,
            p.stacks
        )
    } else {
        String::new()
    };
    let title = if p.grid {
        Line::from(vec![
            Span::styled(" attention: layers × heads ", th.bold()),
            Span::styled(stack, th.accent()),
            Span::styled(format!("step {} ", p.step), th.dim()),
        ])
    } else {
        Line::from(vec![
            Span::styled(" attention ", th.bold()),
            Span::styled(
                format!(
                    "{stack}layer {}/{} · {head_name} ",
                    p.layer,
                    layers.saturating_sub(1)
                ),
                th.accent(),
            ),
            Span::styled(format!("step {} ", p.step), th.dim()),
        ])
    };
    let right = Line::from(Span::styled("row = query, column = key ", th.dim()));
    let inner = panel(buf, area, th, title, Some(right), true);
    if inner.width == 0 {
        return;
    }
    let all = match p.maps {
        Some(MapsState::Ready(m)) => m,
        Some(MapsState::Failed(e)) => {
            super::util::paragraph(buf, inner, &[(format!("cannot read: {e}"), th.warn())]);
            return;
        }
        _ => {
            put(buf, inner, inner.x, inner.y, "reading the step…", th.warn());
            return;
        }
    };
    let maps = match all.maps.get(p.stack_index) {
        Some(m) if !m.is_empty() => m,
        _ => {
            put(buf, inner, inner.x, inner.y, "no layers", th.dim());
            return;
        }
    };
    if p.grid {
        draw_grid(buf, inner, th, p, maps);
        return;
    }
    let l = p.layer.min(maps.len() - 1);
    let row = &maps[l];
    let h = p.head.unwrap_or(row.len() - 1).min(row.len() - 1);
    draw_matrix(buf, inner, th, &row[h]);
}

/// One matrix with its labels on both axes (numbered past them) and a colour scale up to its
/// largest probability.
pub fn draw_matrix(buf: &mut Buffer, inner: Rect, th: &Theme, am: &AttentionMatrix) {
    let m = &am.values;
    let row_labels = &cut(&am.rows, m.nrows());
    let col_labels = &cut(&am.cols, m.ncols());
    let lw = row_labels
        .iter()
        .map(|s| s.chars().count())
        .max()
        .unwrap_or(1)
        .clamp(3, 16) as u16;
    let header_h = col_labels
        .iter()
        .map(|s| s.chars().count())
        .max()
        .unwrap_or(1)
        .clamp(1, 10) as u16;
    let gx = inner.x + lw + 1;
    let gy = inner.y + header_h;
    let avail_w = inner.right().saturating_sub(gx) as usize;
    let avail_h = inner.bottom().saturating_sub(gy + 1) as usize;
    if avail_w == 0 || avail_h == 0 {
        return;
    }
    let (b, br, bc) = binned(m, avail_h, avail_w);
    let (r, c) = b.dim();
    let chh = (avail_h / r.max(1)).clamp(1, 4) as u16;
    let cw = (avail_w / c.max(1)).clamp(1, (2 * chh as usize).max(6)) as u16;
    let mx = am.max;
    // Column labels, vertical, one character per row.
    for j in 0..c {
        let label = if bc == 1 {
            col_labels.get(j).cloned().unwrap_or_default()
        } else {
            format!("{}", j * bc)
        };
        let x = gx + j as u16 * cw + cw / 2;
        for (k, ch) in label.chars().take(header_h as usize).enumerate() {
            cell(buf, inner, x, inner.y + k as u16, ch, th.dim());
        }
    }
    for i in 0..r {
        let y = gy + i as u16 * chh;
        let label = if br == 1 {
            row_labels.get(i).cloned().unwrap_or_default()
        } else {
            format!("{}", i * br)
        };
        put(
            buf,
            inner,
            inner.x,
            y,
            &format!("{:>w$}", fit(&label, lw as usize), w = lw as usize),
            th.text(),
        );
        for j in 0..c {
            let v = b[[i, j]];
            let v = if v.is_finite() { v / mx } else { v };
            let (ch, st) = th.heat_cell(v);
            for dy in 0..chh {
                for dx in 0..cw {
                    cell(buf, inner, gx + j as u16 * cw + dx, y + dy, ch, st);
                }
            }
            // The probability itself, where the cell has room for it.
            if cw >= 5 && br == 1 && bc == 1 && !th.glyph_mode() {
                let p = b[[i, j]];
                let text = if p.is_finite() {
                    format!("{p:.2}")
                } else {
                    "nan".into()
                };
                let fg = if v.is_finite() && v >= 0.55 {
                    ratatui::style::Color::Black
                } else {
                    ratatui::style::Color::White
                };
                put(
                    buf,
                    inner,
                    gx + j as u16 * cw + 1,
                    y + chh / 2,
                    &text,
                    st.fg(fg),
                );
            }
        }
    }
    let y = (gy + r as u16 * chh).min(inner.bottom().saturating_sub(1));
    let mut x = put(
        buf,
        inner,
        inner.x,
        y,
        &format!("{:>w$} ", "0", w = lw as usize),
        th.dim(),
    );
    for i in 0..10u16 {
        let (ch, st) = th.heat_cell(i as f64 / 9.0);
        cell(buf, inner, x, y, ch, st);
        x += 1;
    }
    let note = if br > 1 || bc > 1 {
        format!(" {}   binned ({}×{} per cell, max)", number(mx), br, bc)
    } else {
        format!(" {}", number(mx))
    };
    put(buf, inner, x, y, &note, th.dim());
}

/// Draws a matrix into `r` as square pixels: halfblocks (two pixels per cell, one above the
/// other), or one glyph per cell in glyph mode; scaled up to fit, or binned down by max.
pub fn pixel_map(buf: &mut Buffer, r: Rect, th: &Theme, am: &AttentionMatrix) {
    let m = &am.values;
    let mx = am.max;
    // Room for a number in every value: a block per value, its colour, the value over it.
    let (rows, cols) = m.dim();
    if rows > 0 && cols > 0 && r.width as usize / cols >= 5 && r.height as usize >= rows {
        let cw = (r.width as usize / cols).min(8) as u16;
        let chh = (r.height as usize / rows).min(3) as u16;
        for i in 0..rows {
            for j in 0..cols {
                let v = m[[i, j]];
                let f = if v.is_finite() { v / mx } else { v };
                let (x, y) = (r.x + j as u16 * cw, r.y + i as u16 * chh);
                let (bg, fg) = if !v.is_finite() {
                    (th.color(th.invalid), th.color(th.fg))
                } else if th.glyph_mode() {
                    (th.color(None), th.color(th.fg))
                } else {
                    let dark = f < 0.55;
                    (
                        th.ramp_color(f),
                        if dark {
                            ratatui::style::Color::White
                        } else {
                            ratatui::style::Color::Black
                        },
                    )
                };
                let style = Style::new().bg(bg).fg(fg);
                for dy in 0..chh {
                    for dx in 0..cw {
                        cell(buf, r, x + dx, y + dy, ' ', style);
                    }
                }
                let text = if v.is_finite() {
                    format!("{v:.2}")
                } else {
                    "nan".into()
                };
                let text = text.trim_start_matches('0').to_string();
                put(
                    buf,
                    r,
                    x,
                    y + chh / 2,
                    &fit(&text, cw.saturating_sub(1) as usize),
                    style,
                );
            }
        }
        return;
    }
    let glyph = th.glyph_mode();
    let px_w = r.width as usize;
    let px_h = if glyph {
        r.height as usize
    } else {
        2 * r.height as usize
    };
    if px_w == 0 || px_h == 0 || m.is_empty() {
        return;
    }
    let (b, _, _) = binned(m, px_h, px_w);
    let (rows, cols) = b.dim();
    let k = (px_w / cols).min(px_h / rows).max(1);
    // In glyph mode a cell is twice as tall as wide: two columns per value.
    let kx = if glyph {
        (2 * k).min(px_w / cols).max(1)
    } else {
        k
    };
    let val = |py: usize, px: usize| -> Option<f64> {
        let (i, j) = (py / k, px / kx);
        if i >= rows || j >= cols {
            return None;
        }
        let v = b[[i, j]];
        Some(if v.is_finite() { v / mx } else { v })
    };
    for cy in 0..r.height as usize {
        for cx in 0..px_w {
            let x = r.x + cx as u16;
            let y = r.y + cy as u16;
            if glyph {
                if let Some(v) = val(cy, cx) {
                    let (ch, st) = th.heat_cell(v);
                    cell(buf, r, x, y, ch, st);
                }
            } else {
                let top = val(2 * cy, cx);
                let bottom = val(2 * cy + 1, cx);
                match (top, bottom) {
                    (None, None) => {}
                    (t, b) => {
                        let c = |v: Option<f64>| match v {
                            Some(v) if v.is_finite() => th.ramp_color(v),
                            Some(_) => th.color(th.invalid),
                            None => th.color(th.bg),
                        };
                        cell(buf, r, x, y, '▀', Style::new().fg(c(t)).bg(c(b)));
                    }
                }
            }
        }
    }
}

fn draw_grid(
    buf: &mut Buffer,
    inner: Rect,
    th: &Theme,
    p: &AttentionProps,
    maps: &[Vec<AttentionMatrix>],
) {
    let layers = maps.len();
    let cols = maps[0].len().max(1);
    let cell_w = (inner.width as usize / cols).max(4);
    let avail = inner.height.saturating_sub(1) as usize;
    // At least a name row and two map rows a layer; the layers that do not fit scroll with
    // the selection (and are said). Where a slot is wide enough for every value of a map
    // (5 columns each), a layer gets a row per map row, so the values are drawn.
    let (mr, mc) = maps[0].first().map_or((0, 0), |m| m.values.dim());
    let mut cell_h = (avail / layers).max(3);
    if mr > 0 && cell_w.saturating_sub(2) / mc.max(1) >= 5 && cell_h < mr + 1 && avail > mr {
        cell_h = mr + 1;
    }
    let fits = (avail / cell_h).max(1).min(layers);
    let sel_l = p.layer.min(layers - 1);
    let sel_h = p.head.unwrap_or(cols - 1).min(cols - 1);
    let first = sel_l.saturating_sub(fits / 2).min(layers - fits);
    for (k, l) in (first..first + fits).enumerate() {
        for (h, m) in maps[l].iter().enumerate() {
            let x0 = inner.x + (h * cell_w) as u16;
            let y0 = inner.y + (k * cell_h) as u16;
            if y0 >= inner.bottom() || x0 >= inner.right() {
                continue;
            }
            let name = if h + 1 == cols {
                format!("L{l} mean")
            } else {
                format!("L{l} H{h}")
            };
            let sel = l == sel_l && h == sel_h;
            let style = if sel { th.cursor() } else { th.dim() };
            let name = if sel { format!("▶ {name}") } else { name };
            put(buf, inner, x0, y0, &fit(&name, cell_w - 1), style);
            // Below the name, the map; a blank row before the next layer's name where the
            // slot has a row to spare.
            let map_h = if cell_h >= mr + 2 {
                cell_h - 2
            } else {
                cell_h - 1
            };
            let r = Rect::new(x0, y0 + 1, (cell_w - 2) as u16, map_h as u16).intersection(inner);
            pixel_map(buf, r, th, m);
        }
    }
    let y = inner.bottom() - 1;
    let mut foot =
        String::from("each map scaled to its own maximum · [ ] layer · { } head · enter: open");
    if fits < layers {
        foot = format!(
            "layers {first}–{} of {layers} shown ([ ] move) · {foot}",
            first + fits - 1
        );
    }
    put(
        buf,
        inner,
        inner.x,
        y,
        &foot,
        if fits < layers { th.warn() } else { th.dim() },
    );
}
