//! The comparison screen's faithfulness panel: at the current step, each method's deletion
//! curve (the output's deviation as its most relevant tokens are removed) and the random
//! orders' mean, and beside them the methods ranked by this step's gap with their agreement
//! with the Shapley values.

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::style::Style;
use ratatui::text::{Line, Span};

use super::shares::plot;
use super::util::{cell, panel, put};
use crate::analysis::faith::{FaithStep, SHAPLEY};
use crate::analysis::views::format::{fit, number as label};
use crate::tui::theme::Theme;

/// The ranking table's width.
const TABLE_W: u16 = 42;
/// Narrower than this, the chart is left out (and the panel says so).
const CHART_MIN_W: u16 = 16;

/// What the faithfulness panel draws.
pub struct FaithProps<'a> {
    pub target: String,
    /// The step's numbers, once read.
    pub step: Option<&'a FaithStep>,
    /// Why there are none (reading, not evaluated, an error).
    pub status: Option<String>,
    /// The method keys in the episode's order: each keeps its line colour (the random mean
    /// takes the next).
    pub keys: Vec<String>,
    /// The key of the map the header's parameters show, to mark its row.
    pub current: Option<String>,
    /// Where the header's parameters are not the evaluated ones: which, in words.
    pub note: Option<String>,
    pub focused: bool,
}

fn number(x: f64) -> String {
    if x.is_finite() {
        format!("{x:>7.3}")
    } else {
        format!("{:>7}", "—")
    }
}

pub fn draw(buf: &mut Buffer, area: Rect, theme: &Theme, v: &FaithProps) {
    let mut spans = vec![
        Span::styled(" faithfulness ", theme.bold()),
        Span::styled(format!("{} ", v.target), theme.accent()),
    ];
    // What the ranking is in: the removal strategy and the measure of the curves.
    if let Some(s) = v.step {
        spans.push(Span::styled(
            format!("· {} · {} ", s.strategy, s.measure),
            theme.dim(),
        ));
    }
    let title = Line::from(spans);
    let right = Line::from(Span::styled(
        match v.step {
            Some(s) => format!(
                "step {} · deletion curves · {} tokens ",
                s.step, s.n_removable
            ),
            None => "deletion curves ".to_string(),
        },
        theme.dim(),
    ));
    let inner = panel(buf, area, theme, title, Some(right), v.focused);
    if inner.width == 0 || inner.height == 0 {
        return;
    }
    let Some(st) = v.step else {
        put(
            buf,
            inner,
            inner.x,
            inner.y,
            v.status.as_deref().unwrap_or("reading…"),
            theme.warn(),
        );
        return;
    };
    // The methods in line colours; the two references in the text's own: Shapley bright,
    // random dim.
    let random_colour = theme.dim();
    let shapley_colour = theme.bold();
    let colour_of = |i: usize| match v.keys.get(i) {
        None => random_colour,
        Some(k) if k == SHAPLEY => shapley_colour,
        Some(_) => Style::new().fg(theme.line(i)),
    };
    let colour =
        |key: &str| colour_of(v.keys.iter().position(|k| k == key).unwrap_or(v.keys.len()));
    // The table on the right (all of the panel where it is narrow).
    let chart_w = inner.width.saturating_sub(TABLE_W + 1);
    let show_chart = chart_w >= CHART_MIN_W && !theme.monochrome();
    let tx = if show_chart {
        inner.right().saturating_sub(TABLE_W)
    } else {
        inner.x
    };
    let table = Rect::new(tx, inner.y, inner.right() - tx, inner.height);
    let mut lines: Vec<(String, Style, Option<Style>)> = Vec::new();
    lines.push((
        format!(
            "    {:<15}{:>7}{:>7}{:>7}",
            "at this step", "gap", "del", "ρ"
        ),
        theme.dim(),
        None,
    ));
    for (i, m) in st.ranked().into_iter().enumerate() {
        let mark = if v.current.as_deref() == Some(m.key.as_str()) {
            "▸"
        } else {
            " "
        };
        lines.push((
            format!(
                "{mark}{:>2} {:<15}{}{}{}",
                i + 1,
                fit(&m.key, 15),
                number(m.gap),
                number(m.deletion_area),
                number(m.spearman)
            ),
            theme.text(),
            Some(colour(&m.key)),
        ));
    }
    if let Some(r) = &st.random {
        lines.push((
            format!(
                "    {:<15}{:>7}{}  ±{:.3}",
                "random (mean)",
                "",
                number(r.area_mean),
                r.area_std
            ),
            theme.dim(),
            Some(random_colour),
        ));
    }
    if let (Some(sh), Some(m)) = (&st.shapley, st.method(SHAPLEY)) {
        lines.push((
            format!(
                "    {:<15}{}{}  {}",
                "shapley",
                number(m.gap),
                number(m.deletion_area),
                if sh.exact { "exact" } else { "sampled" }
            ),
            theme.dim(),
            Some(colour(SHAPLEY)),
        ));
    }
    if let Some(n) = &v.note {
        lines.push((format!("this map: {n}"), theme.warn(), None));
    }
    if st.zero_rows > 0 {
        lines.push((
            format!(
                "⚠ {} attention rows left all zero by a knockout: these numbers rest on them",
                st.zero_rows
            ),
            theme.warn(),
            None,
        ));
    }
    if !show_chart {
        lines.push((
            if theme.monochrome() {
                "curves: a colour theme draws them".to_string()
            } else {
                "curves: a wider terminal draws them (F: this panel alone)".to_string()
            },
            theme.dim(),
            None,
        ));
    }
    let shown = (table.height as usize).min(lines.len());
    for (row, (text, style, mark)) in lines.iter().take(shown).enumerate() {
        let y = table.y + row as u16;
        put(buf, table, table.x + 1, y, text, *style);
        if let Some(m) = mark {
            cell(buf, table, table.x, y, '■', *m);
        }
    }
    if shown < lines.len() {
        let y = table.bottom().saturating_sub(1);
        put(
            buf,
            table,
            table.x + 1,
            y,
            // Padded to the table's width: the row drawn there before is covered whole.
            &format!(
                "{:<w$}",
                format!(
                    "+{} more rows (F: this panel alone)",
                    lines.len() - shown + 1
                ),
                w = table.width.saturating_sub(1) as usize
            ),
            theme.warn(),
        );
    }
    if !show_chart {
        return;
    }
    // The chart: x = tokens knocked out (0..M), y = deviation (0..the largest value).
    let axis_w = 6u16;
    let cx = inner.x + axis_w;
    let w = chart_w.saturating_sub(axis_w) as usize;
    let h = inner.height.saturating_sub(1) as usize;
    if w < 4 || h < 2 {
        return;
    }
    let mut series: Vec<Vec<f64>> = vec![Vec::new(); v.keys.len() + 1];
    for m in &st.methods {
        if let Some(i) = v.keys.iter().position(|k| *k == m.key) {
            series[i] = m.deletion.clone();
        }
    }
    if let Some(r) = &st.random {
        series[v.keys.len()] = r.deletion_mean.clone();
    }
    let hi = series
        .iter()
        .flatten()
        .filter(|x| x.is_finite())
        .fold(0.0f64, |a, &b| a.max(b));
    let hi = if hi > 0.0 { hi } else { 1.0 };
    let canvas = plot(&series, w, h, 0.0, hi);
    for cy in 0..h {
        for cxx in 0..w {
            if let Some((ch, s)) = canvas.at(cxx, cy) {
                let style = colour_of(s);
                cell(buf, inner, cx + cxx as u16, inner.y + cy as u16, ch, style);
            }
        }
    }
    put(buf, inner, inner.x, inner.y, &label(hi), theme.dim());
    put(
        buf,
        inner,
        inner.x,
        inner.y + h as u16 - 1,
        "0",
        theme.dim(),
    );
    let y = inner.y + h as u16;
    put(buf, inner, cx, y, "0", theme.dim());
    let label = format!("{} removed", st.n_removable);
    put(
        buf,
        inner,
        (cx + w as u16).saturating_sub(label.chars().count() as u16),
        y,
        &label,
        theme.dim(),
    );
}
