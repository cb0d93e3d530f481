//! The figures, as data plus a drawing over any plotters backend (bitmap for PNG, SVG).
//!
//! A figure holds only numbers that [`crate::analysis`] computed; drawing them never changes
//! them. Grid figures (heatmap, attention matrix) lay out their cells with [`Grid`], which is
//! public so tests can find a cell's pixel.

use ndarray::{Array2, Array3};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::FontTransform;

use super::font::FAMILY;
use super::ramp::{self, Ramp, Rgb};
use crate::analysis::views::{
    self,
    format::{number, Cut},
};

/// What a drawing returns.
pub type DrawResult<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// Something that draws itself on a plotters drawing area of its own size.
pub trait Figure {
    /// Width and height in pixels.
    fn size(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB>;
    /// Whether the figure has an SVG rendering (raster figures do not).
    fn has_svg(&self) -> bool {
        true
    }
}

fn col(c: Rgb) -> RGBColor {
    RGBColor(c.0, c.1, c.2)
}

const INK: RGBColor = RGBColor(ramp::INK.0, ramp::INK.1, ramp::INK.2);

fn text(size: f64) -> TextStyle<'static> {
    TextStyle::from((FAMILY, size).into_font()).color(&INK)
}

fn text_at(size: f64, h: HPos, v: VPos) -> TextStyle<'static> {
    text(size).pos(Pos::new(h, v))
}

/// The width of a text in pixels, by the shipped font (an estimate where it cannot be measured).
pub(crate) fn text_width(s: &str, size: f64) -> i32 {
    (FAMILY, size)
        .into_font()
        .box_size(s)
        .map(|(w, _)| w as i32)
        .unwrap_or((s.chars().count() as f64 * size * 0.6) as i32)
}

/// `s` cut at the end with `…` so that it is at most `room` pixels wide at `size`: the one
/// text fitter ([`views::format::fit_with`]), measured in the shipped font's pixels.
pub fn fit_text(s: &str, size: f64, room: i32) -> String {
    fit_pixels(s, size, room, Cut::End)
}

/// [`fit_text`], cut where `cut` says.
pub fn fit_pixels(s: &str, size: f64, room: i32, cut: Cut) -> String {
    super::font::ensure();
    let room = room.max(0) as usize;
    views::format::fit_with(s, room, cut, |t| text_width(t, size).max(0) as usize)
}

/// A tick label on an axis that spans `span`: [`number`], except that a value within
/// `span * 1e-9` of zero is `0`. Tick positions are sums of float steps, so the tick at zero
/// is often `-2.2e-16` or `5.6e-17`, which [`number`] alone would print in exponent form.
pub fn fmt_tick(x: f64, span: f64) -> String {
    if x.is_finite() && span.is_finite() && x.abs() <= span.abs() * 1e-9 {
        return "0".into();
    }
    number(x)
}

/// Cells of a grid figure: `cols` x `rows` cells in the pixel rectangle at `(x0, y0)` of size
/// `w` x `h`. Cell `(c, r)` spans `x0 + c*w/cols .. x0 + (c+1)*w/cols` (and likewise in y).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Grid {
    pub x0: i32,
    pub y0: i32,
    pub w: i32,
    pub h: i32,
    pub cols: usize,
    pub rows: usize,
}

impl Grid {
    /// The pixel rectangle of a cell: `(x_start, y_start, x_end, y_end)`, ends excluded.
    pub fn cell(&self, c: usize, r: usize) -> (i32, i32, i32, i32) {
        let cols = self.cols.max(1) as i64;
        let rows = self.rows.max(1) as i64;
        let xs = self.x0 + (c as i64 * self.w as i64 / cols) as i32;
        let xe = self.x0 + ((c as i64 + 1) * self.w as i64 / cols) as i32;
        let ys = self.y0 + (r as i64 * self.h as i64 / rows) as i32;
        let ye = self.y0 + ((r as i64 + 1) * self.h as i64 / rows) as i32;
        (xs, ys, xe.max(xs + 1), ye.max(ys + 1))
    }
    /// The centre pixel of a cell.
    pub fn centre(&self, c: usize, r: usize) -> (i32, i32) {
        let (xs, ys, xe, ye) = self.cell(c, r);
        ((xs + xe - 1) / 2, (ys + ye - 1) / 2)
    }
    fn col_centre(&self, c: usize) -> i32 {
        let (xs, _, xe, _) = self.cell(c, 0);
        (xs + xe - 1) / 2
    }
    fn row_centre(&self, r: usize) -> i32 {
        let (_, ys, _, ye) = self.cell(0, r);
        (ys + ye - 1) / 2
    }
}

/// What one grid cell shows.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Cell {
    Value(f64),
    Invalid,
    Padding,
}

fn fill_rect<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    (xs, ys, xe, ye): (i32, i32, i32, i32),
    c: Rgb,
) -> DrawResult<DB> {
    // Filled rectangles end before their second corner (bitmap and SVG alike).
    root.draw(&Rectangle::new([(xs, ys), (xe, ye)], col(c).filled()))
}

/// Grey with diagonal hatching: a number that could not be computed.
fn hatch<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    (xs, ys, xe, ye): (i32, i32, i32, i32),
) -> DrawResult<DB> {
    fill_rect(root, (xs, ys, xe, ye), ramp::INVALID)?;
    let (w, h) = (xe - xs, ye - ys);
    let mut d = -h;
    while d < w {
        let s0 = 0.max(-d);
        let s1 = h.min(w - d);
        if s0 < s1 {
            root.draw(&PathElement::new(
                vec![(xs + d + s0, ys + s0), (xs + d + s1 - 1, ys + s1 - 1)],
                col(ramp::INVALID_HATCH),
            ))?;
        }
        d += 6;
    }
    Ok(())
}

fn draw_cell<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    rect: (i32, i32, i32, i32),
    cell: Cell,
    ramp: &Ramp,
) -> DrawResult<DB> {
    match cell {
        Cell::Value(v) if v.is_finite() => fill_rect(root, rect, ramp.rgb(v)),
        Cell::Value(_) | Cell::Invalid => hatch(root, rect),
        Cell::Padding => fill_rect(root, rect, ramp::PADDING),
    }
}

/// A figure's paper, its title and its subtitle.
fn header<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    subtitle: &str,
) -> DrawResult<DB> {
    root.fill(&col(ramp::PAPER))?;
    root.draw_text(title, &text(16.0), (10, 8))?;
    root.draw_text(subtitle, &text(12.0), (10, 30))?;
    Ok(())
}

/// The outline around a grid of cells.
fn frame<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, g: &Grid) -> DrawResult<DB> {
    root.draw(&Rectangle::new(
        [(g.x0 - 1, g.y0 - 1), (g.x0 + g.w, g.y0 + g.h)],
        col(ramp::INK),
    ))?;
    Ok(())
}

/// The colour bar to the right of a grid of cells.
fn grid_colour_bar<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    g: &Grid,
    range: (f64, f64),
    ramp: &Ramp,
) -> DrawResult<DB> {
    colour_bar(root, (g.x0 + g.w + 18, g.y0, g.h.max(100)), range, ramp)
}

/// A vertical colour bar at `(x, y)` of height `h`, high at the top, with the numeric range.
fn colour_bar<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    (x, y, h): (i32, i32, i32),
    range: (f64, f64),
    ramp: &Ramp,
) -> DrawResult<DB> {
    let w = 14;
    let h = h.max(2);
    for k in 0..h {
        let v = 1.0 - k as f64 / (h - 1) as f64;
        fill_rect(root, (x, y + k, x + w, y + k + 1), ramp.rgb(v))?;
    }
    root.draw(&Rectangle::new(
        [(x, y), (x + w - 1, y + h - 1)],
        col(ramp::INK),
    ))?;
    let (lo, hi) = range;
    let labels = [(y, hi), (y + h / 2, (lo + hi) / 2.0), (y + h - 1, lo)];
    let span = (hi - lo).abs();
    for (py, v) in labels {
        root.draw(&PathElement::new(
            vec![(x + w, py), (x + w + 3, py)],
            col(ramp::INK),
        ))?;
        root.draw_text(
            &fmt_tick(v, span),
            &text_at(11.0, HPos::Left, VPos::Center),
            (x + w + 6, py),
        )?;
    }
    Ok(())
}

/// A step spacing for tick labels at least `min_px` apart over `n` steps in `w` pixels.
fn tick_every(n: usize, w: i32, min_px: i32) -> usize {
    let per = w as f64 / n.max(1) as f64;
    for k in [
        1usize, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000,
    ] {
        if per * k as f64 >= min_px as f64 {
            return k;
        }
    }
    (n / 10).max(1)
}

/// The relevancy heatmap of one target: tokens (rows) x steps (columns).
#[derive(Debug, Clone, PartialEq)]
pub struct HeatmapFig {
    pub title: String,
    pub subtitle: String,
    /// Row labels, token order, top to bottom.
    pub labels: Vec<String>,
    /// [T, N], normalised to [0, 1]; NaN for an invalid step.
    pub values: Array2<f64>,
    /// What 0 and 1 stand for.
    pub range: (f64, f64),
    /// Which rows exist at each step, [T, R] (`None`: all of them); the others are drawn as
    /// padding.
    pub present: Option<Array2<bool>>,
    /// The step marked.
    pub step: usize,
    pub ramp: Ramp,
}

/// The width of a heatmap figure.
pub const HEAT_W: i32 = 960;
const TOP: i32 = 58;

/// The height of a heatmap row: tall enough for a label on every row up to
/// [`LABEL_EVERY_ROW_UP_TO`] rows; above that the rows share 1,320 pixels and the labels are
/// thinned.
fn row_height(n: usize) -> i32 {
    match n {
        0..=20 => 24,
        21..=60 => 14,
        61..=LABEL_EVERY_ROW_UP_TO => 11,
        _ => (1320 / n.max(1) as i32).max(2),
    }
}

/// Up to this many rows, a heatmap figure labels every row.
pub const LABEL_EVERY_ROW_UP_TO: usize = 120;

/// The font size of a heatmap's row labels, for rows `row_h` pixels tall.
fn row_label_size(row_h: i32) -> f64 {
    if row_h >= 14 {
        12.0
    } else {
        10.0
    }
}

fn label_column(labels: &[String]) -> i32 {
    let w = labels
        .iter()
        .map(|l| text_width(l, 12.0))
        .max()
        .unwrap_or(0);
    (w + 14).clamp(40, 260)
}

impl HeatmapFig {
    /// Where the cells are: columns are steps, rows tokens.
    pub fn grid(&self) -> Grid {
        let x0 = 10 + label_column(&self.labels);
        let n = self.labels.len();
        Grid {
            x0,
            y0: TOP,
            w: HEAT_W - x0 - 100,
            h: row_height(n) * n.max(1) as i32,
            cols: self.values.nrows(),
            rows: n,
        }
    }
    fn cell_of(&self, t: usize, i: usize) -> Cell {
        if self
            .present
            .as_ref()
            .and_then(|p| p.get([t, i]))
            .is_some_and(|&x| !x)
        {
            return Cell::Padding;
        }
        match self.values.get([t, i]) {
            Some(v) if v.is_nan() => Cell::Invalid,
            Some(&v) => Cell::Value(v),
            None => Cell::Padding,
        }
    }
}

impl Figure for HeatmapFig {
    fn size(&self) -> (u32, u32) {
        let g = self.grid();
        (HEAT_W as u32, (g.y0 + g.h.max(100) + 56) as u32)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        header(root, &self.title, &self.subtitle)?;
        let g = self.grid();
        let (t_n, n) = (g.cols, g.rows);
        for t in 0..t_n {
            for i in 0..n {
                draw_cell(root, g.cell(t, i), self.cell_of(t, i), &self.ramp)?;
            }
        }
        // Token labels: every row up to LABEL_EVERY_ROW_UP_TO rows, thinned above so they
        // do not overlap.
        let rh = row_height(n);
        let size = row_label_size(rh);
        let every = if n <= LABEL_EVERY_ROW_UP_TO {
            1
        } else {
            ((12 + rh - 1) / rh).max(1) as usize
        };
        for (i, l) in self.labels.iter().enumerate().step_by(every) {
            root.draw_text(
                l,
                &text_at(size, HPos::Right, VPos::Center),
                (g.x0 - 6, g.row_centre(i)),
            )?;
        }
        // Step ticks.
        let k = tick_every(t_n, g.w, 36);
        let yb = g.y0 + g.h;
        for t in (0..t_n).step_by(k) {
            let x = g.col_centre(t);
            root.draw(&PathElement::new(
                vec![(x, yb), (x, yb + 4)],
                col(ramp::INK),
            ))?;
            root.draw_text(
                &t.to_string(),
                &text_at(11.0, HPos::Center, VPos::Top),
                (x, yb + 6),
            )?;
        }
        root.draw_text(
            "step",
            &text_at(12.0, HPos::Center, VPos::Top),
            (g.x0 + g.w / 2, yb + 24),
        )?;
        frame(root, &g)?;
        // The current step: an outline around its column and a mark above it.
        if self.step < t_n {
            let (xs, _, xe, _) = g.cell(self.step, 0);
            root.draw(&Rectangle::new(
                [(xs - 1, g.y0 - 2), (xe, yb + 1)],
                ShapeStyle::from(col(ramp::MARK)).stroke_width(2),
            ))?;
            let xc = (xs + xe - 1) / 2;
            root.draw(&Polygon::new(
                vec![(xc - 5, g.y0 - 11), (xc + 5, g.y0 - 11), (xc, g.y0 - 4)],
                col(ramp::MARK).filled(),
            ))?;
        }
        grid_colour_bar(root, &g, self.range, &self.ramp)
    }
}

/// The attention of one layer and head (or the head mean) at one step: query rows x key columns.
#[derive(Debug, Clone, PartialEq)]
pub struct MatrixFig {
    pub title: String,
    pub subtitle: String,
    /// The queries (rows, top to bottom) and the keys (columns, left to right).
    pub row_labels: Vec<String>,
    pub col_labels: Vec<String>,
    /// [Q, K] normalised to [0, 1] (NaN where the file has NaN).
    pub values: Array2<f64>,
    pub range: (f64, f64),
    pub ramp: Ramp,
}

impl MatrixFig {
    fn cell_px(&self) -> i32 {
        let n = self.values.nrows().max(self.values.ncols());
        (480 / n.max(1) as i32).clamp(3, 48)
    }
    /// Where the cells are: columns are keys, rows queries.
    pub fn grid(&self) -> Grid {
        let lab = label_column(&self.row_labels);
        Grid {
            x0: 10 + lab,
            y0: TOP,
            w: self.cell_px() * self.values.ncols() as i32,
            h: self.cell_px() * self.values.nrows() as i32,
            cols: self.values.ncols(),
            rows: self.values.nrows(),
        }
    }
}

impl Figure for MatrixFig {
    fn size(&self) -> (u32, u32) {
        let g = self.grid();
        let lab = label_column(&self.col_labels);
        let w = (g.x0 + g.w + 100).max(text_width(&self.title, 16.0) + 20);
        (w as u32, (g.y0 + g.h.max(100) + lab + 24) as u32)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        header(root, &self.title, &self.subtitle)?;
        let g = self.grid();
        for r in 0..g.rows {
            for c in 0..g.cols {
                let v = self.values[[r, c]];
                let cell = if v.is_finite() {
                    Cell::Value(v)
                } else {
                    Cell::Invalid
                };
                draw_cell(root, g.cell(c, r), cell, &self.ramp)?;
            }
        }
        let every = ((14 + self.cell_px() - 1) / self.cell_px()).max(1) as usize;
        let yb = g.y0 + g.h;
        for (i, l) in self.row_labels.iter().enumerate().step_by(every) {
            if i < g.rows {
                root.draw_text(
                    l,
                    &text_at(12.0, HPos::Right, VPos::Center),
                    (g.x0 - 6, g.row_centre(i)),
                )?;
            }
        }
        for (i, l) in self.col_labels.iter().enumerate().step_by(every) {
            if i < g.cols {
                let style =
                    text_at(12.0, HPos::Left, VPos::Center).transform(FontTransform::Rotate90);
                root.draw_text(l, &style, (g.col_centre(i), yb + 6))?;
            }
        }
        root.draw_text(
            "query (row) \u{2193}  key (column) \u{2192}",
            &text(11.0),
            (10, 44),
        )?;
        frame(root, &g)?;
        grid_colour_bar(root, &g, self.range, &self.ramp)
    }
}

/// Lines over steps: one per column of `data` (a modality share, a proprio or action dimension).
#[derive(Debug, Clone, PartialEq)]
pub struct LinesFig {
    pub title: String,
    /// What the x axis counts: `step`, or `k (steps ahead)` for a chunk.
    pub x_desc: &'static str,
    pub y_desc: String,
    pub names: Vec<String>,
    /// [T, D]; NaN breaks a line.
    pub data: Array2<f64>,
    pub step: usize,
    /// Steps drawn as grey bands (invalid).
    pub invalid: Vec<usize>,
    /// A fixed y range (shares: 0..1); `None`: the data's.
    pub y_range: Option<(f64, f64)>,
}

/// The legend's width, at least; wider where a name needs it, up to [`LEGEND_MAX_W`].
const LEGEND_W: u32 = 190;
/// The legend's widest: a longer name is cut (`fit_text`).
const LEGEND_MAX_W: u32 = 420;
/// The plot's width beside the legend.
const PLOT_W: u32 = 770;

impl LinesFig {
    /// The legend's width: its longest entry's (the line sample, the name at 12 px, a margin),
    /// at least [`LEGEND_W`], at most [`LEGEND_MAX_W`], so that no name is cut that fits.
    fn legend_w(&self) -> u32 {
        super::font::ensure();
        let step = format!("{} {}", self.x_desc, self.step);
        let widest = self
            .names
            .iter()
            .chain((self.step < self.data.nrows()).then_some(&step))
            .map(|n| text_width(n, 12.0).max(0) as u32)
            .max()
            .unwrap_or(0);
        (32 + widest + 10).clamp(LEGEND_W, LEGEND_MAX_W)
    }

    fn y_range(&self) -> (f64, f64) {
        if let Some(r) = self.y_range {
            return r;
        }
        let (lo, hi) = self
            .data
            .iter()
            .filter(|x| x.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                (a.min(x), b.max(x))
            });
        if !lo.is_finite() {
            (0.0, 1.0)
        } else if hi - lo < 1e-12 {
            (lo - 0.5, hi + 0.5)
        } else {
            let pad = (hi - lo) * 0.05;
            (lo - pad, hi + pad)
        }
    }
}

impl Figure for LinesFig {
    fn size(&self) -> (u32, u32) {
        let legend_h = 40 + 18 * self.names.len() as u32;
        (PLOT_W + self.legend_w(), 420u32.max(legend_h))
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        root.fill(&col(ramp::PAPER))?;
        let (w, _) = self.size();
        let legend_w = self.legend_w();
        let (plot, legend) = root.split_horizontally(w - legend_w);
        let t_n = self.data.nrows();
        let (ylo, yhi) = self.y_range();
        let xhi = (t_n as f64 - 0.5).max(0.5);
        // A title longer than the plot is wide is cut at its end (centred, it would lose both).
        let title = fit_text(&self.title, 16.0, (w - legend_w) as i32 - 20);
        let mut chart = ChartBuilder::on(&plot)
            .caption(&title, text(16.0))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(64)
            .build_cartesian_2d(-0.5f64..xhi, ylo..yhi)?;
        chart
            .configure_mesh()
            .x_desc(self.x_desc)
            .y_desc(self.y_desc.as_str())
            .label_style(text(11.0))
            .axis_desc_style(text(12.0))
            .x_label_formatter(&|x| {
                if (x - x.round()).abs() < 1e-9 {
                    format!("{}", x.round() as i64)
                } else {
                    String::new()
                }
            })
            .y_label_formatter(&|y| fmt_tick(*y, yhi - ylo))
            .light_line_style(col(ramp::PAPER))
            .bold_line_style(RGBColor(230, 230, 230))
            .draw()?;
        chart.draw_series(self.invalid.iter().map(|&t| {
            Rectangle::new(
                [(t as f64 - 0.5, ylo), (t as f64 + 0.5, yhi)],
                RGBColor(215, 215, 215).filled(),
            )
        }))?;
        for d in 0..self.data.ncols() {
            let style = ShapeStyle::from(col(ramp::line_colour(d))).stroke_width(2);
            let mut seg: Vec<(f64, f64)> = Vec::new();
            for t in 0..=t_n {
                let v = if t < t_n { self.data[[t, d]] } else { f64::NAN };
                if v.is_finite() {
                    seg.push((t as f64, v));
                } else if !seg.is_empty() {
                    if seg.len() == 1 {
                        chart.draw_series(std::iter::once(Circle::new(
                            seg[0],
                            2,
                            style.filled(),
                        )))?;
                    } else {
                        chart.draw_series(LineSeries::new(seg.drain(..), style))?;
                    }
                    seg.clear();
                }
            }
        }
        if self.step < t_n {
            let s = self.step as f64;
            chart.draw_series(LineSeries::new(
                [(s, ylo), (s, yhi)],
                ShapeStyle::from(col(ramp::MARK)).stroke_width(2),
            ))?;
        }
        // The legend, beside the plot.
        let mut y = 40;
        for (d, name) in self.names.iter().enumerate() {
            let c = col(ramp::line_colour(d));
            legend.draw(&PathElement::new(
                vec![(4, y), (26, y)],
                ShapeStyle::from(c).stroke_width(3),
            ))?;
            let name = fit_text(name, 12.0, legend_w as i32 - 42);
            legend.draw_text(&name, &text_at(12.0, HPos::Left, VPos::Center), (32, y))?;
            y += 18;
        }
        if self.step < t_n {
            legend.draw(&PathElement::new(
                vec![(4, y + 6), (26, y + 6)],
                ShapeStyle::from(col(ramp::MARK)).stroke_width(2),
            ))?;
            legend.draw_text(
                &format!("{} {}", self.x_desc, self.step),
                &text_at(12.0, HPos::Left, VPos::Center),
                (32, y + 6),
            )?;
        }
        Ok(())
    }
}

/// A camera frame, upright, scaled up by an integer factor (nearest neighbour), with the
/// relevancy of its patch tokens blended over it where there are any.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameFig {
    pub caption: String,
    /// [H, W, C], C = 1 or 3, row 0 at the top.
    pub pixels: Array3<u8>,
    pub scale: usize,
    /// [rows, cols] in [0, 1] (NaN: nothing there) covering the frame, upright: a
    /// `views::FrameOverlay`'s values, resampled to the pixels by nearest cell.
    pub overlay: Option<Array2<f64>>,
    pub ramp: Ramp,
    /// A colour bar under the frame with this label (the overlay's source and scale).
    pub legend: Option<String>,
}

const CAPTION_H: usize = 24;
const LEGEND_H: usize = 30;

impl FrameFig {
    /// The scale that brings a frame of `h` x `w` to about 384 pixels on its longer side.
    pub fn scale_for(h: usize, w: usize) -> usize {
        (384 / h.max(w).max(1)).clamp(1, 64)
    }
    /// The colour of frame pixel `(y, x)` (frame coordinates), overlay blended in.
    pub fn pixel(&self, y: usize, x: usize) -> Rgb {
        let (h, w, c) = self.pixels.dim();
        let p = |k: usize| self.pixels[[y, x, if c >= 3 { k } else { 0 }]];
        let base = (p(0), p(1), p(2));
        let Some(ov) = &self.overlay else {
            return base;
        };
        let (gr, gc) = ov.dim();
        let (r, cc) = (y * gr / h.max(1), x * gc / w.max(1));
        match ov.get([r, cc]) {
            Some(&v) if v.is_finite() => {
                views::overlay::blend(base, self.ramp.rgb(v), views::overlay::ALPHA)
            }
            _ => base,
        }
    }
}

impl FrameFig {
    /// The width the figure is drawn at.
    fn width(&self) -> usize {
        let (_, w, _) = self.pixels.dim();
        let min_w = if self.legend.is_some() { 460 } else { 160 };
        (w * self.scale.max(1)).max(min_w)
    }
    /// Without an overlay, the legend is words (why there is no map: "zero everywhere: ..."),
    /// wrapped to the figure's width, in place of a colour bar.
    fn note_lines(&self) -> Vec<String> {
        let (Some(label), None) = (&self.legend, &self.overlay) else {
            return Vec::new();
        };
        let room = self.width() as i32 - 8;
        let mut lines: Vec<String> = Vec::new();
        let mut cur = String::new();
        for word in label.split(' ') {
            let next = if cur.is_empty() {
                word.to_string()
            } else {
                format!("{cur} {word}")
            };
            if !cur.is_empty() && text_width(&next, 11.0) > room {
                lines.push(std::mem::take(&mut cur));
                cur = word.to_string();
            } else {
                cur = next;
            }
        }
        if !cur.is_empty() {
            lines.push(cur);
        }
        lines
            .into_iter()
            .map(|l| fit_text(&l, 11.0, room))
            .collect()
    }
}

impl Figure for FrameFig {
    fn size(&self) -> (u32, u32) {
        let (h, w, _) = self.pixels.dim();
        let s = self.scale.max(1);
        let notes = self.note_lines().len();
        let (legend, min_w) = if notes > 0 {
            (8 + 15 * notes, 460)
        } else if self.legend.is_some() {
            (LEGEND_H, 460)
        } else {
            (0, 160)
        };
        (
            ((w * s).max(min_w)) as u32,
            (h * s + CAPTION_H + legend) as u32,
        )
    }
    fn has_svg(&self) -> bool {
        false
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        root.fill(&col(ramp::PAPER))?;
        root.draw_text(&self.caption, &text(12.0), (4, 5))?;
        let (h, w, _) = self.pixels.dim();
        let s = self.scale.max(1) as i32;
        for y in 0..h {
            for x in 0..w {
                let (x0, y0) = (x as i32 * s, y as i32 * s + CAPTION_H as i32);
                fill_rect(root, (x0, y0, x0 + s, y0 + s), self.pixel(y, x))?;
            }
        }
        let notes = self.note_lines();
        if !notes.is_empty() {
            let y0 = (h as i32) * s + CAPTION_H as i32 + 6;
            for (i, l) in notes.iter().enumerate() {
                root.draw_text(l, &text(11.0), (4, y0 + 15 * i as i32))?;
            }
        } else if let Some(label) = &self.legend {
            // The colour bar: 0 to 1 of the overlay's scale, blended as over the frame.
            let y0 = (h as i32) * s + CAPTION_H as i32 + 6;
            let bar_w = 160;
            for i in 0..bar_w {
                let o = self.ramp.rgb(i as f64 / (bar_w - 1) as f64);
                fill_rect(root, (4 + i, y0, 5 + i, y0 + 12), o)?;
            }
            root.draw_text("0", &text(11.0), (4, y0 + 14))?;
            root.draw_text("1", &text(11.0), (bar_w, y0 + 14))?;
            root.draw_text(label, &text(11.0), (bar_w + 14, y0))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::{fit_text, text_width, Figure, LinesFig, LEGEND_MAX_W, PLOT_W};

    fn lines(names: &[&str]) -> LinesFig {
        LinesFig {
            title: "t".into(),
            x_desc: "step",
            y_desc: "y".into(),
            names: names.iter().map(|n| n.to_string()).collect(),
            data: ndarray::Array2::zeros((3, names.len())),
            step: 1,
            invalid: Vec::new(),
            y_range: None,
        }
    }

    /// The legend is as wide as its longest name needs (the deletion figure's standings), so
    /// no name is cut that fits; short names keep the 960-pixel figure; an absurd name is cut.
    #[test]
    fn the_legend_fits_its_names() {
        assert_eq!(lines(&["lang", "agentview"]).size().0, 960);
        let long = [
            "chefer_gradnorm #5/7 gap -0.0271",
            "shapley ground truth gap 0.0213",
        ];
        let fig = lines(&long);
        let legend = fig.size().0 - PLOT_W;
        assert!(fig.size().0 > 960, "{}", fig.size().0);
        for n in long {
            assert!(text_width(n, 12.0) + 42 <= legend as i32, "{n}: {legend}");
        }
        let absurd = "x".repeat(400);
        assert_eq!(lines(&[&absurd]).size().0, PLOT_W + LEGEND_MAX_W);
    }

    #[test]
    fn fit_text_cuts_to_the_room() {
        assert_eq!(fit_text("short", 12.0, 500), "short");
        let long = "recorder warning: its gradients (RMS 0.00828) are 1234x below ".repeat(4);
        let cut = fit_text(&long, 12.0, 300);
        assert!(cut.ends_with('…') && text_width(&cut, 12.0) <= 300, "{cut}");
        assert!(long.starts_with(cut.trim_end_matches('…')));
        assert!(
            text_width(&fit_text(&long, 12.0, 300), 12.0) > 250,
            "uses the room"
        );
    }
}
