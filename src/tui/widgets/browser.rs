//! The episode browser: the catalog of what was opened (task, steps, success, kind); Enter
//! opens one; filter by text and by success.

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::text::{Line, Span};

use super::util::{panel, put};
use crate::analysis::views::format::{self, completeness_line, completeness_mark, fit, fit_middle};
use crate::episode::Episode;
use crate::tui::layout::{browser_capacity, browser_first_row};
use crate::tui::theme::Theme;

/// What the browser draws besides the entries.
pub struct BrowserProps<'a> {
    /// The selected row (an index into `visible`).
    pub selected: usize,
    pub filter: &'a str,
    /// Typing into the filter (its cursor shows).
    pub editing: bool,
    /// The success filter's name.
    pub success: &'a str,
    /// The entries that pass the filters, in order.
    pub visible: &'a [usize],
}

/// Draws the browser: the episodes that pass the filters, then the files that did not open
/// (`unreadable`: path and why), which cannot be opened.
pub fn draw(
    buf: &mut Buffer,
    area: Rect,
    th: &Theme,
    entries: &[Episode],
    unreadable: &[(String, String)],
    b: &BrowserProps,
) {
    // Files are named relative to the directory they share (said in the title): the part of a
    // path that tells them apart gets the column.
    let dir = common_dir(entries.iter().map(|e| e.address.as_str()));
    let title = Line::from(vec![
        Span::styled(" episodes ", th.bold()),
        Span::styled(
            if dir.is_empty() {
                String::new()
            } else {
                format!("in {} ", fit_middle(dir, (area.width as usize / 2).max(8)))
            },
            th.dim(),
        ),
    ]);
    let first = browser_first_row(area, b.selected, b.visible.len());
    let cap = browser_capacity(area);
    // Rows that do not fit are said (they scroll with the selection).
    let rows = if b.visible.len() > cap {
        format!(
            "rows {}–{} of {}, j/k · ",
            first + 1,
            (first + cap).min(b.visible.len()),
            b.visible.len()
        )
    } else {
        String::new()
    };
    let right = Line::from(Span::styled(
        if unreadable.is_empty() {
            format!("{rows}{}/{} shown ", b.visible.len(), entries.len())
        } else {
            format!(
                "{rows}{}/{} shown · {} unreadable ",
                b.visible.len(),
                entries.len(),
                unreadable.len()
            )
        },
        if rows.is_empty() { th.dim() } else { th.warn() },
    ));
    let inner = panel(buf, area, th, title, Some(right), true);
    if inner.width == 0 || inner.height < 2 {
        return;
    }
    let w = inner.width as usize;
    // A reward column where some episode has one (a LeRobot dataset's `next.reward`, summed).
    let rewards = entries.iter().any(|e| e.meta("reward").is_some());
    let reward_w = if rewards { 8 } else { 0 };
    let file_w = w.saturating_sub(4 + 12 + 34 + 7 + 10 + 5 + reward_w).max(8);
    let header = format!(
        "{:>3} {:<12} {:<34} {:>6} {}{:<9} {}",
        "#",
        "kind",
        "task",
        "steps",
        if rewards {
            format!("{:>7} ", "reward")
        } else {
            String::new()
        },
        "outcome",
        "file"
    );
    put(buf, inner, inner.x, inner.y, &header, th.dim());
    for (row, &i) in b.visible.iter().enumerate().skip(first).take(cap) {
        let e = &entries[i];
        let y = inner.y + 1 + (row - first) as u16;
        let outcome = e.succeeded();
        // A recording still being written has not failed yet: not reached so far.
        let running = e.is_live() && outcome != Some(true);
        let succ = if running {
            "… running".to_string()
        } else {
            format!(
                "{} {}",
                format::outcome_mark(outcome),
                format::outcome(outcome)
            )
        };
        let sst = match outcome {
            _ if running => th.dim(),
            Some(true) => th.good(),
            Some(false) => th.bad(),
            None => th.dim(),
        };
        let task = e
            .task_name()
            .or_else(|| e.language_instruction())
            .unwrap_or_else(|| "—".into());
        // A recording that stopped short, or is being written, is marked before its task.
        let task = match completeness_mark(e) {
            "" => task,
            mark => format!("{mark} {task}"),
        };
        let style = if row == b.selected {
            th.selected()
        } else {
            th.text()
        };
        let line = format!(
            "{:>3} {:<12} {:<34} {:>6} ",
            i,
            e.kind.as_str(),
            fit(&task, 34),
            e.steps
        );
        let mut x = put(buf, inner, inner.x, y, &line, style);
        if rewards {
            let r = e
                .meta("reward")
                .map(|v| match v {
                    crate::episode::MetaValue::Float(f) => format::number(*f),
                    other => other.to_string(),
                })
                .unwrap_or_else(|| "—".into());
            x = put(buf, inner, x, y, &format!("{:>7} ", fit(&r, 7)), style);
        }
        let x = put(buf, inner, x, y, &format!("{succ:<9} "), style.patch(sst));
        // Cut in the middle: the end of an address (`#demo_12`) tells entries apart.
        let name = e.address.strip_prefix(dir).unwrap_or(&e.address);
        let mut x = put(buf, inner, x, y, &fit_middle(name, file_w), style);
        if row == b.selected {
            while x < inner.right() {
                x = put(buf, inner, x, y, " ", style);
            }
        }
    }
    // The files that did not open, after the episodes, in the rows left.
    let used = b.visible.len().saturating_sub(first).min(cap);
    for (k, (path, why)) in unreadable.iter().enumerate() {
        if used + k >= cap {
            break;
        }
        let y = inner.y + 1 + (used + k) as u16;
        let x = put(buf, inner, inner.x, y, "  ✗ unreadable  ", th.bad());
        let rest = inner.right().saturating_sub(x) as usize;
        let text = format!("{}: {why}", fit_middle(path, rest / 2));
        put(buf, inner, x, y, &fit(&text, rest), th.dim());
    }
    if b.visible.is_empty() && unreadable.is_empty() {
        put(
            buf,
            inner,
            inner.x,
            inner.y + 1,
            if entries.is_empty() {
                "nothing was opened"
            } else {
                "no episode passes the filters"
            },
            th.dim(),
        );
    }
    let y = inner.bottom() - 1;
    let cursor = if b.editing { "_" } else { "" };
    let filter = format!("filter: {}{}   success: {}   ", b.filter, cursor, b.success);
    let x = put(
        buf,
        inner,
        inner.x,
        y,
        &filter,
        if b.editing { th.warn() } else { th.dim() },
    );
    // The selected recording, where it did not finish: why (instead of the keys' reminder).
    let selected = b.visible.get(b.selected).map(|&i| &entries[i]);
    match selected.and_then(|e| completeness_line(e).map(|l| (e, l))) {
        Some((e, line)) => {
            let room = inner.right().saturating_sub(x) as usize;
            let text = format!("{} complete: {line}", completeness_mark(e));
            let st = if e.is_live() { th.good() } else { th.warn() };
            put(buf, inner, x, y, &fit(&text, room), st);
        }
        None => {
            put(
                buf,
                inner,
                x,
                y,
                "(/ text, f success, enter open)",
                th.dim(),
            );
        }
    }
}

/// The directory (ending in `/`) every address lies under, or `""`: `/d/a.h5` and `/d/e/b.h5`
/// share `/d/`.
pub fn common_dir<'a>(mut addresses: impl Iterator<Item = &'a str>) -> &'a str {
    let Some(first) = addresses.next() else {
        return "";
    };
    let dir_of = |a: &'a str| -> &'a str {
        let path = a.split_once('#').map_or(a, |(p, _)| p);
        path.rfind('/').map_or("", |i| &path[..=i])
    };
    let mut dir = dir_of(first);
    for a in addresses {
        let d = dir_of(a);
        let same = dir
            .char_indices()
            .zip(d.chars())
            .take_while(|((_, x), y)| x == y)
            .last()
            .map_or(0, |((i, c), _)| i + c.len_utf8());
        dir = dir[..same].rfind('/').map_or("", |i| &dir[..=i]);
    }
    dir
}

#[cfg(test)]
mod tests {
    use super::common_dir;

    #[test]
    fn the_common_directory_ends_at_a_separator() {
        assert_eq!(common_dir(["/d/a.h5", "/d/e/b.h5"].into_iter()), "/d/");
        assert_eq!(common_dir(["/d/ab.h5", "/d/ac.h5"].into_iter()), "/d/");
        assert_eq!(
            common_dir(["/d/x#demo_1", "/d/x#demo_2"].into_iter()),
            "/d/"
        );
        assert_eq!(common_dir(["/dx/a", "/dy/b"].into_iter()), "/");
        assert_eq!(common_dir(["a.h5", "/d/b.h5"].into_iter()), "");
        assert_eq!(common_dir(["/d/é/a", "/d/é/b"].into_iter()), "/d/é/");
        assert_eq!(common_dir(std::iter::empty()), "");
    }
}
