//! `draw(&App, frame)`: reads the state, changes nothing.

use std::sync::atomic::{AtomicBool, Ordering};

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Widget};
use ratatui::Frame;

use super::app::{App, Panel, TlState, View, MIN_SIZE};
use super::layout::{self, Areas};
use super::widgets::util::{fit, put};
use super::widgets::{
    attention, browser, camera, heatmap, help, keybar, meta, modality, series, timeline,
};

/// A test hook: `ATTNSCOPE_TEST_PANIC=draw` in the environment of `attnscope open` makes
/// drawing panic once the step has left 0 (the first screen draws normally), so that the
/// end-to-end tests can check the panic hook restores the terminal. Read once when the app
/// starts; nothing else looks at it.
pub const TEST_PANIC_VAR: &str = "ATTNSCOPE_TEST_PANIC";

static TEST_PANIC: AtomicBool = AtomicBool::new(false);

/// Arms (or disarms) the [`TEST_PANIC_VAR`] hook.
pub fn arm_test_panic(on: bool) {
    TEST_PANIC.store(on, Ordering::Relaxed);
}

pub fn draw(app: &App, frame: &mut Frame) {
    if app.step > 0 && TEST_PANIC.load(Ordering::Relaxed) {
        panic!(
            "{TEST_PANIC_VAR}=draw: a panic injected while drawing step {}",
            app.step
        );
    }
    let area = frame.area();
    draw_buffer(app, area, frame.buffer_mut());
}

/// Colours that did not come through the theme (halfblock camera frames are true colour):
/// converted to the terminal's depth, so a 256-colour or NO_COLOR terminal gets what it can show.
fn convert_colours(app: &App, area: Rect, buf: &mut Buffer) {
    let depth = app.theme.depth;
    if depth == super::theme::ColorDepth::TrueColor {
        return;
    }
    let conv = |c: ratatui::style::Color| match c {
        ratatui::style::Color::Rgb(r, g, b) => app.theme.color(Some((r, g, b))),
        other => other,
    };
    for y in area.y..area.y + area.height {
        for x in area.x..area.x + area.width {
            if let Some(cell) = buf.cell_mut((x, y)) {
                cell.fg = conv(cell.fg);
                cell.bg = conv(cell.bg);
            }
        }
    }
}

/// Draws the whole screen into a buffer.
pub fn draw_buffer(app: &App, area: Rect, buf: &mut Buffer) {
    draw_screen(app, area, buf);
    convert_colours(app, area, buf);
}

fn draw_screen(app: &App, area: Rect, buf: &mut Buffer) {
    let th = &app.theme;
    Block::new().style(th.text()).render(area, buf);
    let areas = layout::compute(app, area);
    if areas.too_small {
        let (w, h, (mw, mh)) = (area.width, area.height, MIN_SIZE);
        // The longest wording that fits: a tiny terminal still reads "too small".
        let msg = [
            format!("terminal too small: {w}×{h}, attnscope needs {mw}×{mh}"),
            format!("too small: {w}×{h}, needs {mw}×{mh}"),
            format!("too small: {w}×{h}"),
            "too small".to_string(),
        ]
        .into_iter()
        .find(|m| m.chars().count() <= w as usize)
        .unwrap_or_else(|| "too small".to_string());
        let y = area.y + area.height / 2;
        let x = area.x + area.width.saturating_sub(msg.chars().count() as u16) / 2;
        put(buf, area, x, y, &msg, th.warn());
        return;
    }
    header(buf, &areas, app);
    if let Some(r) = areas.browser {
        browser::draw(buf, r, app);
    }
    match app.view {
        View::Inspect | View::Compare => heatmaps(buf, &areas, app),
        _ => {}
    }
    if let Some(r) = areas.notice {
        let ep = app.episode();
        let inner = super::widgets::util::panel(
            buf,
            r,
            th,
            Line::from(Span::styled(" relevancy ", th.bold())),
            None,
            false,
        );
        let kind = ep.map(|e| e.kind.as_str()).unwrap_or("");
        put(
            buf,
            inner,
            inner.x,
            inner.y,
            &format!("no attention in this episode ({kind}): nothing to explain"),
            th.dim(),
        );
        put(
            buf,
            inner,
            inner.x,
            inner.y + 1,
            "frames, series and metadata below follow the step",
            th.dim(),
        );
    }
    if let Some(r) = areas.modality {
        let targets = app.main_targets();
        let ti = if app.focus == Panel::HeatB && targets.len() > 1 {
            1
        } else {
            0
        };
        let target = targets.get(ti).cloned().unwrap_or_default();
        let status = match app.timeline_state(&target, app.params) {
            Some(TlState::Failed(e)) => Some(format!("cannot compute: {e}")),
            Some(TlState::Computing { done, total }) => Some(format!("computing… {done}/{total}")),
            _ => None,
        };
        modality::draw(
            buf,
            r,
            th,
            &modality::ModalityView {
                target: format!(
                    "{target} · {}·{}",
                    app.params.method.name(),
                    app.params.heads.name()
                ),
                shares: app.shares_of(&target, app.params),
                status,
                cursor: app.step,
                focused: app.focus == Panel::Modality,
            },
        );
    }
    if let Some(r) = areas.camera_panel {
        camera::draw(buf, r, &areas.cameras, app);
    }
    if let Some(r) = areas.meta {
        meta::draw(buf, r, app);
    }
    if let Some(r) = areas.series {
        let ep = app.episode();
        let addr = ep.map(|e| e.address.clone()).unwrap_or_default();
        let list: Vec<_> = app
            .series
            .get(&addr)
            .map(|v| v.iter().collect())
            .unwrap_or_default();
        let loading = app.series.get(&addr).is_some_and(|v| v.is_empty())
            && !app.series_errors.contains_key(&addr);
        let errors = app
            .series_errors
            .get(&addr)
            .map(|v| v.as_slice())
            .unwrap_or(&[]);
        series::draw(
            buf,
            r,
            th,
            &series::SeriesView {
                series: list,
                loading,
                errors,
                steps: ep.map(|e| e.steps).unwrap_or(0),
                cursor: app.step,
                mode: app.col_mode,
                focused: app.focus == Panel::Series,
            },
        );
    }
    if let Some(r) = areas.attention {
        attention::draw(buf, r, app);
    }
    if let Some(r) = areas.timeline {
        timeline::draw(buf, r, app);
    }
    keybar::draw(buf, areas.keybar, app);
    if app.help {
        help::draw(buf, area, app);
    }
}

fn header(buf: &mut Buffer, areas: &Areas, app: &App) {
    let th = &app.theme;
    let r = areas.header;
    let mut x = put(
        buf,
        r,
        r.x,
        r.y,
        " attnscope ",
        th.accent().patch(th.bold()),
    );
    let what = match app.episode() {
        Some(ep) if app.view != View::Browser => {
            let task = ep
                .task_name()
                .or_else(|| ep.language_instruction())
                .unwrap_or_else(|| ep.address.clone());
            format!("{} · {}", app.view.name(), task)
        }
        _ => format!("browser · {} episodes", app.entries.len()),
    };
    let right = format!(
        " method {} · heads {} · norm {} · {} ",
        app.params.method.name(),
        app.params.heads.name(),
        match app.norm {
            crate::analysis::Normalisation::PerStep => "per-step",
            crate::analysis::Normalisation::PerEpisode => "per-episode",
        },
        match app.col_mode {
            heatmap::ColMode::Scroll => "scroll",
            heatmap::ColMode::Bin => "bin",
        }
    );
    let rw = right.chars().count() as u16;
    let avail = r.right().saturating_sub(x).saturating_sub(rw + 1) as usize;
    x = put(buf, r, x, r.y, &fit(&what, avail), th.bold());
    let _ = x;
    put(
        buf,
        r,
        r.right().saturating_sub(rw),
        r.y,
        &right,
        th.accent(),
    );
}

fn heatmaps(buf: &mut Buffer, areas: &Areas, app: &App) {
    let th = &app.theme;
    let Some(ep) = app.episode() else { return };
    let steps = ep.steps;
    if app.view == View::Compare {
        let Some(target) = app.compare_target_name() else {
            return;
        };
        for ((_, r), m) in areas.heatmaps.iter().zip(crate::relevancy::Method::ALL) {
            let params = crate::relevancy::Params {
                method: m,
                ..app.params
            };
            heatmap::draw(
                buf,
                *r,
                th,
                &heatmap::HeatmapView {
                    title: format!("{} →", if target.is_empty() { "—" } else { &target }),
                    params,
                    norm: app.norm,
                    state: app.timeline_state(&target, params),
                    data: app.heat_data(&target, params),
                    steps,
                    cursor: app.step,
                    mode: app.col_mode,
                    focused: m == app.params.method,
                    expanded: app.expanded,
                },
            );
        }
        return;
    }
    let targets = app.main_targets();
    for ((panel, r), target) in areas.heatmaps.iter().zip(targets.iter()) {
        heatmap::draw(
            buf,
            *r,
            th,
            &heatmap::HeatmapView {
                title: if target.is_empty() {
                    "no target".into()
                } else {
                    format!("{target} →")
                },
                params: app.params,
                norm: app.norm,
                state: app.timeline_state(target, app.params),
                data: app.heat_data(target, app.params),
                steps,
                cursor: app.step,
                mode: app.col_mode,
                focused: Some(app.focus) == *panel,
                expanded: app.expanded,
            },
        );
    }
}
