//! The episode panel: what the episode is, and the goal status at the current step.

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::style::Style;
use ratatui::text::{Line, Span};

use super::util::{panel, put};
use crate::analysis::views::format::{self, completeness_line, fit};
use crate::episode::Episode;
use crate::tui::theme::Theme;

/// The metadata the fixed rows show.
const KNOWN: [&str; 6] = [
    "env_name",
    "task_name",
    "language_instruction",
    "agent",
    "suite",
    "checkpoint",
];

/// The recorder's attrs of whether the recording finished (FORMAT.md).
const STATUS: [&str; 3] = ["complete", "stopped", "last_step"];

/// What the episode panel draws.
pub struct EpisodeProps<'a> {
    pub episode: &'a Episode,
    pub step: usize,
    pub focused: bool,
    /// The refused steps of the shown timeline: how many, and the first with its reason.
    pub invalid: Option<(usize, usize, String)>,
    /// The first row shown, where there are more rows than room (J/K scroll).
    pub offset: usize,
}

/// One row of the panel: its key, its value (folded to one line), its style.
type Row<'a> = (&'a str, String, Style);

/// Every row the panel would show, in order: the fixed rows, the refused steps, the targets'
/// warnings, the metadata the fixed rows do not show.
fn rows<'a>(th: &Theme, p: &EpisodeProps<'a>) -> Vec<Row<'a>> {
    let ep = p.episode;
    let missing = "—".to_string();
    let m = |k: &str| ep.meta_str(k).unwrap_or_else(|| missing.clone());
    let mut rows: Vec<Row<'a>> = vec![
        ("env", m("env_name"), th.text()),
        ("task", m("task_name"), th.text()),
        ("instr", m("language_instruction"), th.text()),
        (
            "agent",
            format!("{}   suite {}", m("agent"), m("suite")),
            th.text(),
        ),
        ("file", ep.address.clone(), th.dim()),
    ];
    let goal = match &ep.success {
        None => ("unknown (the file does not say)".to_string(), th.dim()),
        Some(s) => match s.get(p.step) {
            Some(true) => ("✓ achieved at this step".to_string(), th.good()),
            Some(false) => ("✗ not achieved at this step".to_string(), th.bad()),
            None => ("—".to_string(), th.dim()),
        },
    };
    rows.push(("goal", goal.0, goal.1));
    rows.push((
        "outcome",
        match ep.succeeded() {
            // `outcome unknown` under its own key: the word alone.
            None => format::outcome(None).to_string(),
            // Still being written: not reached so far.
            Some(false) if ep.is_live() => "not reached so far (being recorded)".to_string(),
            s => format::outcome_line(s, ep.first_success()),
        },
        th.text(),
    ));
    let layout = match ep.layout {
        Some(l) => format!(
            "{} steps · L={} H={} N={} · targets: {}",
            ep.steps,
            l.layers(),
            l.heads(),
            ep.tokens.as_ref().map(|t| t.len()).unwrap_or(0),
            ep.target_names()
        ),
        None => format!("{} steps · no attention", ep.steps),
    };
    rows.push(("data", layout, th.text()));
    // Where another token can be the readout (`,` `.`): which one the maps explain.
    if crate::analysis::readout_choices(ep).len() > 1 {
        if let Some(w) = crate::analysis::readout_words(ep) {
            rows.push(("readout", format!("{w} · , . another"), th.accent()));
        }
    }
    // A recording that did not finish, or is being written: the first row, seen at any size.
    if let Some(line) = completeness_line(ep) {
        let (key, style) = if ep.is_live() {
            ("writing", th.good())
        } else {
            ("complete", th.warn())
        };
        rows.insert(0, (key, line, style));
    }
    if let Some((n, s, why)) = &p.invalid {
        rows.push((
            "invalid",
            format!("{n} steps; step {s}: {why}"),
            th.invalid(),
        ));
    }
    for t in &ep.targets {
        if let Some(w) = &t.warning {
            rows.push(("⚠ target", format!("{}: {w}", t.name), th.warn()));
        }
    }
    for (k, v) in &ep.meta {
        // (`complete`, `stopped`, `last_step`: said on the row above)
        if !KNOWN.contains(&k.as_str()) && !STATUS.contains(&k.as_str()) {
            rows.push(("", format!("{k} = {v}"), th.dim()));
        }
    }
    // Long values (LIBERO's bddl_file_content) are folded to their first line.
    rows.into_iter()
        .map(|(k, v, st)| (k, format::fold(&v), st))
        .collect()
}

/// The rows the panel's content takes (it scrolls where the panel has fewer).
pub fn content_rows(th: &Theme, p: &EpisodeProps) -> usize {
    rows(th, p).len()
}

/// The rows the panel shows in `area` (inside its borders).
pub fn capacity(area: Rect) -> usize {
    area.height.saturating_sub(2) as usize
}

pub fn draw(buf: &mut Buffer, area: Rect, th: &Theme, p: &EpisodeProps) {
    let ep = p.episode;
    let title = Line::from(Span::styled(" episode ", th.bold()));
    let right = Line::from(Span::styled(format!("{} ", ep.kind.as_str()), th.dim()));
    let inner = panel(buf, area, th, title, Some(right), p.focused);
    if inner.width == 0 {
        return;
    }
    let rows = rows(th, p);
    let win = crate::tui::layout::window(rows.len(), inner.height as usize, p.offset);
    if let Some(h) = win.hint("J/K") {
        put(
            buf,
            inner,
            inner.x,
            inner.y + win.shown as u16,
            &format!("  {h}"),
            th.warn(),
        );
    }
    let bottom = inner.y + win.shown as u16;
    let mut y = inner.y;
    let vw = inner.width.saturating_sub(9) as usize;
    for (k, v, st) in rows.into_iter().skip(win.first).take(win.shown) {
        if y >= bottom {
            break;
        }
        put(buf, inner, inner.x, y, &format!("{k:<8}"), th.dim());
        // The instruction may take two lines.
        if k == "instr" && v.chars().count() > vw && y + 1 < bottom && vw > 0 {
            let first: String = v.chars().take(vw).collect();
            let rest: String = v.chars().skip(vw).collect();
            put(buf, inner, inner.x + 9, y, &first, st);
            y += 1;
            put(buf, inner, inner.x + 9, y, &fit(&rest, vw), st);
        } else {
            put(buf, inner, inner.x + 9, y, &fit(&v, vw), st);
        }
        y += 1;
    }
}
