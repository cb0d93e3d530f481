//! A relevancy heatmap: rows = tokens (or groups of them), columns = steps, each cell coloured
//! by the readout row's relevancy at that step; the current step marked; a colour scale with
//! its numeric range. Longer episodes than the panel is wide scroll with the cursor or are
//! binned (the title says which).

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::text::{Line, Span};

use super::util::{bar, cell, panel, put};
use crate::analysis::views::format::{fit, fit_middle, number};
use crate::analysis::views::heatmap::GROUP_ABOVE;
use crate::analysis::views::{Heatmap, Rows};
use crate::analysis::Normalisation;
use crate::relevancy::Params;
use crate::tui::layout::{columns, heatmap_grid, window, Columns, LABEL_W};
use crate::tui::state::{ColMode, TimelineState};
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
    /// The first token row shown, where there are more rows than room (J/K scroll).
    pub offset: usize,
    /// Why the map is blank, where it is (every value 0).
    pub blank: Option<&'a str>,
}

/// The token (or group) rows of a heatmap (they scroll where the panel has fewer).
pub fn content_rows(d: &Heatmap) -> usize {
    d.labels.len()
}

/// The token rows a heatmap panel of `area` shows (between its title and its scale).
pub fn capacity(area: Rect) -> usize {
    heatmap_grid(area).height as usize
}

pub fn draw(buf: &mut Buffer, area: Rect, theme: &Theme, v: &HeatmapProps) {
    let grid = heatmap_grid(area);
    let cols = columns(v.steps, grid.width, v.cursor, v.mode);
    // What the columns show, in full and short (a narrow panel keeps the bin width or the
    // zoomed range over the key hint).
    let (mode_label, mode_short) = if cols.bin() > 1 {
        (
            format!("step {} · fit ≤{}/col · z: zoom ", v.cursor, cols.bin()),
            format!("≤{}/col ", cols.bin()),
        )
    } else if cols.count < v.steps {
        let range = format!(
            "{}–{}/{}",
            cols.start,
            cols.start + cols.count.saturating_sub(1),
            v.steps
        );
        (
            format!("step {} · zoom {range} · z: fit ", v.cursor),
            format!("{range} "),
        )
    } else {
        (
            format!("step {} of {} ", v.cursor, v.steps),
            format!("{}/{} ", v.cursor, v.steps),
        )
    };
    let mut title = vec![
        Span::styled(format!(" {} ", v.title), theme.bold()),
        Span::styled(
            format!("{}·{} ", v.params.method.name(), v.params.heads.name()),
            theme.accent(),
        ),
    ];
    let used: usize = title.iter().map(|s| s.content.chars().count()).sum();
    let width = (area.width as usize).saturating_sub(5);
    let fits = |extra: usize, label: &str| used + extra + label.chars().count() <= width;
    let words = "⚠ degenerate target ";
    let warn_w = |w: &str| if v.warned { w.chars().count() } else { 0 };
    // The words where the title has room beside the columns' label; else the mark alone (the
    // episode panel has the words) and the short label. The mark stays where the label has no
    // room left (the panel then leaves the label out).
    let (warning, label) = if fits(warn_w(words), &mode_label) {
        (words, mode_label)
    } else if fits(warn_w("⚠ "), &mode_label) {
        ("⚠ ", mode_label)
    } else {
        ("⚠ ", mode_short)
    };
    if v.warned && !warning.is_empty() {
        title.push(Span::styled(warning, theme.warn()));
    }
    let title = Line::from(title);
    let right = Line::from(Span::styled(label, theme.dim()));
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

    // The cursor's column is marked inside the cells (below); its step is in the title.
    let cur_col = cols.column_of(v.cursor);

    // Token rows: a window of them where there are more than room.
    let nrows = data.labels.len();
    let win = window(nrows, grid.height as usize, v.offset);
    for (k, r) in (win.first..win.first + win.shown).enumerate() {
        let y = grid.y + k as u16;
        let readout = data.readout_row.get(r).copied().unwrap_or(false);
        let lstyle = if readout { theme.dim() } else { theme.text() };
        put(
            buf,
            inner,
            inner.x,
            y,
            &format!(
                "{:>w$}",
                fit_middle(&data.labels[r], LABEL_W as usize),
                w = LABEL_W as usize
            ),
            lstyle,
        );
        for c in 0..cols.count {
            let x = grid.x + c as u16 * cols.cell_w;
            // Past the data's last step (the shorter episode of a pair): nothing, not "invalid".
            if is_absent(data, &cols, c, r) || cols.steps_of(c).all(|s| s >= data.steps()) {
                for dx in 0..cols.cell_w {
                    cell(buf, grid, x + dx, y, ' ', theme.text());
                }
                continue;
            }
            let val = cell_value(data, &cols, c, r);
            let (mut ch, mut style) = theme.heat_cell(val);
            if readout && val.is_finite() {
                ch = '·';
            }
            if readout && !theme.glyph_mode() {
                style = style.fg(theme.color(theme.dim));
            }
            // The cursor's column is marked inside the cells, the value's colour kept.
            if Some(c) == cur_col && val.is_finite() {
                if theme.glyph_mode() {
                    style = style.add_modifier(ratatui::style::Modifier::REVERSED);
                } else {
                    ch = '┃';
                    style = style.fg(theme.color(theme.cursor));
                }
            }
            for dx in 0..cols.cell_w {
                cell(buf, grid, x + dx, y, ch, style);
            }
        }
    }
    if let Some(h) = win.hint("J/K") {
        let y = grid.y + win.shown as u16;
        put(
            buf,
            inner,
            inner.x,
            y,
            &format!(
                "{:>w$}",
                fit(&h, LABEL_W as usize + 20),
                w = LABEL_W as usize
            ),
            theme.warn(),
        );
    }
    if let Some(why) = v.blank {
        // Over the (blank) cells: why they are blank, wrapped.
        super::util::paragraph(
            buf,
            Rect::new(
                grid.x,
                grid.y,
                grid.width,
                grid.height.min(win.shown.max(1) as u16),
            ),
            &[(format!("all zero: {why}"), theme.warn())],
        );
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
            &format!("{:>w$} ", number(lo), w = 6),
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
        let mut text = format!(" {}  {norm}", number(hi));
        if data.rows == Rows::Groups {
            text.push_str("  grouped (e: expand)");
        } else if v.every_token && nrows > GROUP_ABOVE {
            text.push_str("  expanded");
        }
        if !data.invalid.is_empty() {
            text.push_str(&format!("  × {} invalid", data.invalid.len()));
        }
        if let Some(note) = &data.note {
            text.push_str(&format!("  {note}"));
        }
        put(buf, inner, x, y, &text, theme.dim());
    }
}
