//! Screen geometry, in one place: where every panel goes, from the terminal size and a few
//! facts of what is shown ([`Shape`]), and the geometry inside panels that both drawing and
//! mouse hit-testing need (a heatmap's columns, the scrubber's bar, the browser's rows), so a
//! click lands where the eye sees it. Pure functions of small inputs: nothing here sees the app.

use ratatui::layout::Rect;

pub use super::state::ColMode;
use super::state::{Panel, Screen};

/// Below this the app says the terminal is too small.
pub const MIN_SIZE: (u16, u16) = (80, 24);

/// Rows a heatmap panel needs besides its rows: borders and the scale.
pub const HEATMAP_CHROME: u16 = 3;
/// The width of a heatmap's row labels.
pub const LABEL_W: u16 = 14;
/// The fewest rows the faithfulness panel is shown under the heatmaps in (F shows it alone).
pub const FAITH_MIN_H: u16 = 8;
/// The narrowest a heatmap panel of the comparison screen is made.
pub const COMPARE_MIN_W: u16 = 40;

/// The rectangles of one screen.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Areas {
    pub too_small: bool,
    pub header: Rect,
    pub keybar: Rect,
    pub scrubber: Option<Rect>,
    /// Heatmap panels (with borders): inspect: the main targets; compare: one per method.
    pub heatmaps: Vec<(Option<Panel>, Rect)>,
    pub shares: Option<Rect>,
    pub series: Option<Rect>,
    /// The episode panel.
    pub episode: Option<Rect>,
    pub camera_panel: Option<Rect>,
    /// Each camera's image area (inside the camera panel, under its name).
    pub cameras: Vec<(String, Rect)>,
    pub notice: Option<Rect>,
    pub browser: Option<Rect>,
    pub attention: Option<Rect>,
    /// The pair screen's share plots: the open episode's, then its pair's (their heatmaps are
    /// `heatmaps[0]` and `heatmaps[1]`).
    pub pair_shares: Vec<Rect>,
    /// The comparison screen's faithfulness panel (the step's curves and ranking).
    pub faith: Option<Rect>,
    /// Panels that take focus on a click.
    pub panels: Vec<(Panel, Rect)>,
}

fn rows(r: Rect, y: u16, h: u16) -> Rect {
    let y = y.min(r.bottom());
    Rect::new(r.x, y, r.width, h.min(r.bottom().saturating_sub(y)))
}

/// What the layout needs to know of what is shown: the screen, and for it the counts and
/// flags that size its panels. The app fills it ([`super::app::App::shape`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Shape {
    pub screen: Screen,
    /// The open episode has attention (else the inspect screen shows a notice and the series).
    pub attention: bool,
    /// The cameras' names, in the episode's order.
    pub cameras: Vec<String>,
    /// Something can be laid over the frames: the camera panel keeps a row for its scale.
    pub overlay_row: bool,
    /// The inspect screen's heatmaps (the main targets).
    pub targets: usize,
    /// The rows a heatmap has (tokens or groups), before a timeline exists.
    pub heat_rows: usize,
    /// The comparison screen's panels (one per method).
    pub methods: usize,
    /// The comparison's target has a faithfulness evaluation; and it is shown alone (F).
    pub faith: bool,
    pub faith_alone: bool,
}

pub fn compute(shape: &Shape, area: Rect) -> Areas {
    let mut a = Areas::default();
    if area.width < MIN_SIZE.0 || area.height < MIN_SIZE.1 {
        a.too_small = true;
        return a;
    }
    let w = area.width;
    let h = area.height;
    a.header = Rect::new(area.x, area.y, w, 1);
    a.keybar = Rect::new(area.x, area.bottom() - 1, w, 1);
    let screen = shape.screen;
    if screen == Screen::Browser {
        let body = Rect::new(area.x, area.y + 1, w, h - 2);
        a.browser = Some(body);
        return a;
    }
    let scrubber = Rect::new(area.x, area.bottom() - 2, w, 1);
    a.scrubber = Some(scrubber);
    let body = Rect::new(area.x, area.y + 1, w, h - 3);
    match screen {
        Screen::Browser => {}
        Screen::Inspect => inspect(shape, body, &mut a),
        Screen::Compare => {
            // With a faithfulness evaluation of the target: its panel alone (F), or under the
            // heatmaps where they leave room.
            let faith = shape.faith;
            if faith && shape.faith_alone {
                a.faith = Some(body);
                return a;
            }
            // The methods side by side where the width allows, in rows otherwise: every
            // method on screen, as many token rows as fit (the rest scroll). With an
            // evaluation, its panel keeps a third of the height (at least FAITH_MIN_H rows)
            // however many methods there are: the ranking is what the screen is for.
            let n = shape.methods.max(1) as u16;
            let per_row = (body.width / COMPARE_MIN_W).clamp(1, n);
            let nrows = n.div_ceil(per_row);
            let need = heat_rows(shape) + HEATMAP_CHROME;
            let reserve = if faith {
                (body.height / 3).max(FAITH_MIN_H).min(body.height)
            } else {
                0
            };
            let room = (body.height - reserve).max(nrows.saturating_mul(HEATMAP_CHROME + 1));
            let h = (room / nrows).min(need).max(HEATMAP_CHROME + 1);
            let w = body.width / per_row;
            for i in 0..n {
                let (r, c) = (i / per_row, i % per_row);
                let x = body.x + c * w;
                let width = if c + 1 == per_row {
                    body.right() - x
                } else {
                    w
                };
                let rect = Rect::new(x, body.y + r * h, width, h).intersection(body);
                if rect.height > 0 {
                    a.heatmaps.push((None, rect));
                }
            }
            let used = (nrows * h).min(body.height);
            let left = body.height - used;
            if faith && left >= FAITH_MIN_H {
                a.faith = Some(Rect::new(body.x, body.y + used, body.width, left.min(24)));
            }
        }
        Screen::Attention | Screen::Grid => {
            a.attention = Some(body);
        }
        Screen::Pair => {
            // Two columns, the open episode left and its pair right: each the focused target's
            // heatmap over its shares, so a step reads across.
            let half = body.width / 2;
            let need = heat_rows(shape) + HEATMAP_CHROME;
            let heat_h = need
                .min(body.height.saturating_sub(6))
                .max(HEATMAP_CHROME + 1);
            for (i, x) in [body.x, body.x + half].into_iter().enumerate() {
                let w = if i == 0 { half } else { body.right() - x };
                let heat = Rect::new(x, body.y + 1, w, heat_h).intersection(body);
                let sy = heat.bottom();
                let shares = Rect::new(x, sy, w, body.bottom().saturating_sub(sy));
                a.heatmaps.push((None, heat));
                a.pair_shares.push(shares);
            }
        }
    }
    a
}

/// The rows a heatmap panel's tokens (or groups) take, at least one.
fn heat_rows(shape: &Shape) -> u16 {
    shape.heat_rows.clamp(1, u16::MAX as usize) as u16
}

fn inspect(shape: &Shape, body: Rect, a: &mut Areas) {
    let has_attn = shape.attention;
    let left_w = (body.width as u32 * 3 / 5) as u16;
    let left = Rect::new(body.x, body.y, left_w, body.height);
    let right = Rect::new(body.x + left_w, body.y, body.width - left_w, body.height);

    // Right column: cameras, metadata (and series when there is no attention).
    let ncam = shape.cameras.len() as u16;
    let mut y = right.y;
    if let Some(cw) = right.width.saturating_sub(2).checked_div(ncam) {
        let cw = cw.max(1);
        // Halfblock cells are about twice as tall as wide: a square frame of cw columns
        // takes cw/2 rows.
        let img_rows = (cw / 2).max(3);
        let max_h = (body.height as u32 * 45 / 100) as u16;
        let panel_h = (img_rows + 3).min(max_h).max(5);
        let panel = rows(right, y, panel_h);
        a.camera_panel = Some(panel);
        a.panels.push((Panel::Cameras, panel));
        // Borders, the cameras' names and, where there is something to lay over the frames,
        // a row for the overlay's colour scale.
        let scale_row = shape.overlay_row as u16;
        let img_h = panel.height.saturating_sub(3 + scale_row);
        for (i, cam) in shape.cameras.iter().enumerate() {
            let x = panel.x + 1 + i as u16 * cw;
            let width = if i as u16 == ncam - 1 {
                panel.right().saturating_sub(1).saturating_sub(x)
            } else {
                cw.saturating_sub(1)
            };
            a.cameras
                .push((cam.clone(), Rect::new(x, panel.y + 2, width, img_h)));
        }
        y += panel.height;
    }
    let remaining = right.bottom().saturating_sub(y);
    if has_attn {
        let meta_h = 12.min(remaining / 2).max(remaining.min(6));
        let meta = rows(right, y, meta_h);
        a.episode = Some(meta);
        a.panels.push((Panel::Episode, meta));
        y += meta.height;
        let series = rows(right, y, right.bottom().saturating_sub(y));
        if series.height >= 3 {
            a.series = Some(series);
            a.panels.push((Panel::Series, series));
        }
    } else {
        let meta = rows(right, y, remaining);
        a.episode = Some(meta);
        a.panels.push((Panel::Episode, meta));
    }

    // Left column: heatmaps and modality shares, or a notice and the series.
    if has_attn {
        let ntargets = shape.targets.max(1) as u16;
        let need = heat_rows(shape) + HEATMAP_CHROME;
        let min_shares = 5;
        let each = ((left.height.saturating_sub(min_shares)) / ntargets)
            .min(need)
            .max(HEATMAP_CHROME + 1);
        let mut y = left.y;
        for i in 0..ntargets {
            let panel = Panel::Heatmap(i as usize);
            let r = rows(left, y, each);
            a.heatmaps.push((Some(panel), r));
            a.panels.push((panel, r));
            y += r.height;
        }
        let m = rows(left, y, left.bottom().saturating_sub(y));
        if m.height >= 3 {
            a.shares = Some(m);
            a.panels.push((Panel::Shares, m));
        }
    } else {
        let notice = rows(left, left.y, 4);
        a.notice = Some(notice);
        let s = rows(left, left.y + 4, left.height.saturating_sub(4));
        a.series = Some(s);
        a.panels.push((Panel::Series, s));
    }
}

// ----- inside a heatmap panel -----

/// Which steps the columns show.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Columns {
    /// The first step shown.
    pub start: usize,
    /// The steps the columns cover from `start` (all of them when fitting).
    pub span: usize,
    /// Cells per column.
    pub cell_w: u16,
    /// Columns shown.
    pub count: usize,
}

impl Columns {
    /// Steps per column at most (1 when every step has its own).
    pub fn bin(&self) -> usize {
        self.span.div_ceil(self.count.max(1)).max(1)
    }
    /// The column of a step, if shown.
    pub fn column_of(&self, step: usize) -> Option<usize> {
        if step < self.start || step >= self.start + self.span || self.count == 0 {
            return None;
        }
        Some(((step - self.start) * self.count / self.span.max(1)).min(self.count - 1))
    }
    /// The steps of column `c`: an even share of the span (some columns one step more).
    pub fn steps_of(&self, c: usize) -> std::ops::Range<usize> {
        let n = self.count.max(1);
        let a = self.start + c * self.span / n;
        let b = self.start + (c + 1) * self.span / n;
        a..b.max(a + 1)
    }
}

/// The columns of `steps` steps in `width` cells around the cursor.
pub fn columns(steps: usize, width: u16, cursor: usize, mode: ColMode) -> Columns {
    let width = width as usize;
    if steps == 0 || width == 0 {
        return Columns {
            start: 0,
            span: 0,
            cell_w: 1,
            count: 0,
        };
    }
    if steps <= width {
        return Columns {
            start: 0,
            span: steps,
            cell_w: (width / steps).clamp(1, 3) as u16,
            count: steps,
        };
    }
    match mode {
        ColMode::Zoom => Columns {
            start: cursor.saturating_sub(width / 2).min(steps - width),
            span: width,
            cell_w: 1,
            count: width,
        },
        ColMode::Fit => Columns {
            start: 0,
            span: steps,
            cell_w: 1,
            count: width,
        },
    }
}

/// Where the cells are drawn inside a heatmap panel: right of the labels, above the scale row;
/// its first row is the first token row shown.
pub fn heatmap_grid(panel: Rect) -> Rect {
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

/// The step under a click at column `x` of a heatmap's grid.
pub fn heatmap_step_at(
    grid: Rect,
    steps: usize,
    cursor: usize,
    mode: ColMode,
    x: u16,
) -> Option<usize> {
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

// ----- the scrubber -----

const SCRUBBER_PREFIX: u16 = 34;
const SCRUBBER_SUFFIX: u16 = 14;

/// The cells of the scrubber's bar.
pub fn scrubber_bar(r: Rect) -> Rect {
    let x = r.x + SCRUBBER_PREFIX.min(r.width);
    let w = r.right().saturating_sub(SCRUBBER_SUFFIX).saturating_sub(x);
    Rect::new(x, r.y, w, r.height.min(1))
}

/// The step at column `x` of the scrubber.
pub fn scrubber_step_at(r: Rect, steps: usize, x: u16) -> Option<usize> {
    let b = scrubber_bar(r);
    if steps == 0 || b.width == 0 || x < b.x || x >= b.right() {
        return None;
    }
    let f = (x - b.x) as f64 / (b.width.saturating_sub(1)).max(1) as f64;
    Some(((f * (steps - 1) as f64).round() as usize).min(steps - 1))
}

/// The column of step `s` on the scrubber's bar `b`.
pub fn scrubber_col(b: Rect, steps: usize, s: usize) -> u16 {
    if steps <= 1 {
        return b.x;
    }
    b.x + ((s as f64 / (steps - 1) as f64) * (b.width.saturating_sub(1)) as f64).round() as u16
}

// ----- the browser -----

/// Rows of episodes that fit the browser panel (border, header and filter line excluded).
pub fn browser_capacity(r: Rect) -> usize {
    r.height.saturating_sub(4) as usize
}

/// The first row shown, so that the selection stays in view.
pub fn browser_first_row(r: Rect, selected: usize, n: usize) -> usize {
    let cap = browser_capacity(r).max(1);
    if selected < cap {
        0
    } else {
        (selected + 1 - cap).min(n.saturating_sub(cap))
    }
}

/// The visible row under a click at screen row `y` of the browser panel `r`.
pub fn browser_row_at(r: Rect, selected: usize, n: usize, y: u16) -> Option<usize> {
    if y < r.y + 2 {
        return None;
    }
    let i = browser_first_row(r, selected, n) + (y - r.y - 2) as usize;
    (i < n).then_some(i)
}

// ----- lists longer than their panel -----

/// The part of a list of `n` rows that a panel of `capacity` rows shows, from `offset`
/// (clamped): the first row shown and how many, and how many are hidden above and below.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    pub first: usize,
    pub shown: usize,
    pub above: usize,
    pub below: usize,
}

/// The window of `n` rows in `capacity` rows from `offset`. When some are hidden, one row of
/// the capacity is kept for the line that says so.
pub fn window(n: usize, capacity: usize, offset: usize) -> Window {
    if n <= capacity {
        return Window {
            first: 0,
            shown: n,
            above: 0,
            below: 0,
        };
    }
    let shown = capacity.saturating_sub(1).max(1).min(n);
    let first = offset.min(n - shown);
    Window {
        first,
        shown,
        above: first,
        below: n - first - shown,
    }
}

impl Window {
    /// `+7 more, J/K` (or with the rows above), where rows are hidden.
    pub fn hint(&self, keys: &str) -> Option<String> {
        match (self.above, self.below) {
            (0, 0) => None,
            (0, b) => Some(format!("+{b} more, {keys}")),
            (a, 0) => Some(format!("{a} above, {keys}")),
            (a, b) => Some(format!("{a} above, +{b} more, {keys}")),
        }
    }
}

/// The help popup's rectangle on a screen.
pub fn help_area(screen: Rect) -> Rect {
    let w = 76.min(screen.width.saturating_sub(4));
    let h = screen.height.saturating_sub(4);
    Rect::new(
        screen.x + (screen.width - w) / 2,
        screen.y + 2,
        w,
        h.min(screen.height.saturating_sub(3)),
    )
}
