//! Where every panel goes, from the terminal size and the app's view. Drawing and mouse
//! hit-testing both use this, so a click lands where the eye sees it.

use ratatui::layout::Rect;

use super::app::{App, Panel, View, MIN_SIZE};
use super::widgets::heatmap;

/// The rectangles of one screen.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Areas {
    pub too_small: bool,
    pub header: Rect,
    pub keybar: Rect,
    pub timeline: Option<Rect>,
    /// Heatmap panels (with borders): inspect: the main targets; compare: one per method.
    pub heatmaps: Vec<(Option<Panel>, Rect)>,
    pub modality: Option<Rect>,
    pub series: Option<Rect>,
    pub meta: Option<Rect>,
    pub camera_panel: Option<Rect>,
    /// Each camera's image area (inside the camera panel, under its name).
    pub cameras: Vec<(String, Rect)>,
    pub notice: Option<Rect>,
    pub browser: Option<Rect>,
    pub attention: Option<Rect>,
    /// Panels that take focus on a click.
    pub panels: Vec<(Panel, Rect)>,
}

fn rows(r: Rect, y: u16, h: u16) -> Rect {
    let y = y.min(r.bottom());
    Rect::new(r.x, y, r.width, h.min(r.bottom().saturating_sub(y)))
}

/// The rows a heatmap of the current episode needs for its tokens (before a timeline exists).
fn heat_rows(app: &App) -> u16 {
    let Some(ep) = app.episode() else { return 1 };
    let Some(t) = ep.tokens.as_ref() else {
        return 1;
    };
    let n = t.len();
    let groups = crate::analysis::token_groups(t).0.len();
    let r = if app.expanded || n <= heatmap::GROUP_ABOVE || groups >= n {
        n
    } else {
        groups
    };
    r.max(1) as u16
}

pub fn compute(app: &App, area: Rect) -> Areas {
    let mut a = Areas::default();
    if area.width < MIN_SIZE.0 || area.height < MIN_SIZE.1 {
        a.too_small = true;
        return a;
    }
    let w = area.width;
    let h = area.height;
    a.header = Rect::new(area.x, area.y, w, 1);
    a.keybar = Rect::new(area.x, area.bottom() - 1, w, 1);
    let view = if app.episode().is_none() {
        View::Browser
    } else {
        app.view
    };
    if view == View::Browser {
        let body = Rect::new(area.x, area.y + 1, w, h - 2);
        a.browser = Some(body);
        return a;
    }
    let timeline = Rect::new(area.x, area.bottom() - 2, w, 1);
    a.timeline = Some(timeline);
    let body = Rect::new(area.x, area.y + 1, w, h - 3);
    match view {
        View::Browser => {}
        View::Inspect => inspect(app, body, &mut a),
        View::Compare => {
            let n = crate::relevancy::Method::ALL.len() as u16;
            let need = heat_rows(app) + heatmap::CHROME;
            let each = (body.height / n).min(need).max(heatmap::CHROME + 1);
            for i in 0..n {
                let r = rows(body, body.y + i * each, each);
                if r.height > 0 {
                    a.heatmaps.push((None, r));
                }
            }
        }
        View::Attention | View::Grid => {
            a.attention = Some(body);
        }
    }
    a
}

fn inspect(app: &App, body: Rect, a: &mut Areas) {
    let Some(ep) = app.episode() else { return };
    let has_attn = ep.layout.is_some();
    let left_w = (body.width as u32 * 3 / 5) as u16;
    let left = Rect::new(body.x, body.y, left_w, body.height);
    let right = Rect::new(body.x + left_w, body.y, body.width - left_w, body.height);

    // Right column: cameras, metadata (and series when there is no attention).
    let ncam = ep.cameras.len() as u16;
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
        a.panels.push((Panel::Camera, panel));
        let img_h = panel.height.saturating_sub(3);
        for (i, cam) in ep.cameras.iter().enumerate() {
            let x = panel.x + 1 + i as u16 * cw;
            let width = if i as u16 == ncam - 1 {
                panel.right().saturating_sub(1).saturating_sub(x)
            } else {
                cw.saturating_sub(1)
            };
            a.cameras
                .push((cam.name.clone(), Rect::new(x, panel.y + 2, width, img_h)));
        }
        y += panel.height;
    }
    let remaining = right.bottom().saturating_sub(y);
    if has_attn {
        let meta_h = 12.min(remaining / 2).max(remaining.min(6));
        let meta = rows(right, y, meta_h);
        a.meta = Some(meta);
        a.panels.push((Panel::Meta, meta));
        y += meta.height;
        let series = rows(right, y, right.bottom().saturating_sub(y));
        if series.height >= 3 {
            a.series = Some(series);
            a.panels.push((Panel::Series, series));
        }
    } else {
        let meta = rows(right, y, remaining);
        a.meta = Some(meta);
        a.panels.push((Panel::Meta, meta));
    }

    // Left column: heatmaps and modality shares, or a notice and the series.
    if has_attn {
        let ntargets = app.main_targets().len().max(1) as u16;
        let need = heat_rows(app) + heatmap::CHROME;
        let min_modality = 7;
        let each = ((left.height.saturating_sub(min_modality)) / ntargets)
            .min(need)
            .max(heatmap::CHROME + 1);
        let mut y = left.y;
        for i in 0..ntargets {
            let panel = if i == 0 { Panel::HeatA } else { Panel::HeatB };
            let r = rows(left, y, each);
            a.heatmaps.push((Some(panel), r));
            a.panels.push((panel, r));
            y += r.height;
        }
        let m = rows(left, y, left.bottom().saturating_sub(y));
        if m.height >= 3 {
            a.modality = Some(m);
            a.panels.push((Panel::Modality, m));
        }
    } else {
        let notice = rows(left, left.y, 4);
        a.notice = Some(notice);
        let s = rows(left, left.y + 4, left.height.saturating_sub(4));
        a.series = Some(s);
        a.panels.push((Panel::Series, s));
    }
}
