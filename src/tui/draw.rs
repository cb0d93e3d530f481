//! `draw(&App, frame)`: reads the state, changes nothing. The frame every screen shares (the
//! header, the scrubber, the key bar, the help over it) is drawn here; the screen shown
//! draws the rest from what it reads (`screens::Ctx`), turning it into each widget's props.
//! Neither the screens nor the widgets see the app.

use std::sync::atomic::{AtomicBool, Ordering};

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::widgets::{Block, Widget};
use ratatui::Frame;

use super::app::App;
use super::layout::{self, Areas, MIN_SIZE};
use super::screens::inspect::Graphics;
use super::state::Screen;
use super::widgets::util::put;
use super::widgets::{keybar, scrubber};
use crate::analysis::views::format::fit;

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
    if app.step() > 0 && TEST_PANIC.load(Ordering::Relaxed) {
        panic!(
            "{TEST_PANIC_VAR}=draw: a panic injected while drawing step {}",
            app.step()
        );
    }
    let area = frame.area();
    draw_buffer(app, area, frame.buffer_mut());
}

/// Colours that did not come through the theme (none should: halfblock frames come in the
/// terminal's colours, see [`super::picture`]): converted to the terminal's depth, so a
/// 256-colour or NO_COLOR terminal gets what it can show.
fn convert_colours(app: &App, area: Rect, buf: &mut Buffer) {
    let th = app.theme();
    let depth = th.depth;
    if depth == super::theme::ColorDepth::TrueColor {
        return;
    }
    let conv = |c: ratatui::style::Color| match c {
        ratatui::style::Color::Rgb(r, g, b) => th.color(Some((r, g, b))),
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
    let th = app.theme();
    Block::new().style(th.text()).render(area, buf);
    let areas = layout::compute(&app.shape(), area);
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
    match (app.screen(), app.ctx()) {
        (Screen::Browser, _) | (_, None) => {
            app.browser()
                .draw(buf, &areas, th, app.entries(), app.unreadable())
        }
        (Screen::Inspect, Some(ctx)) => {
            let label = app.terminal().camera_label();
            let graphics = Graphics {
                name: &label,
                on: app.has_graphics(),
            };
            app.inspect().draw(buf, &areas, &ctx, &graphics);
        }
        (Screen::Compare, Some(ctx)) => app.compare().draw(buf, &areas, &ctx),
        (s @ (Screen::Attention | Screen::Grid), Some(ctx)) => {
            app.attention().draw(buf, &areas, &ctx, s == Screen::Grid)
        }
        (Screen::Pair, Some(a)) => {
            if let Some(b) = app.pair_ctx() {
                app.pair_screen().draw(buf, &areas, &a, &b);
            }
        }
    }
    scrub(buf, &areas, app);
    keybar::draw(
        buf,
        areas.keybar,
        th,
        &keybar::KeybarProps {
            entries: app.key_bar(),
            status: app.status(),
        },
    );
    app.help()
        .draw(buf, area, th, app.keymap(), &app.terminal().lines());
}

/// The scrubber under every screen but the browser.
fn scrub(buf: &mut Buffer, areas: &Areas, app: &App) {
    let (Some(r), Some(ep)) = (areas.scrubber, app.episode()) else {
        return;
    };
    let step = app.step();
    let p = app.playback();
    let shown = app
        .focused_target()
        .and_then(|t| app.ready_timeline(&t).cloned());
    scrubber::draw(
        buf,
        r,
        app.theme(),
        &scrubber::ScrubberProps {
            steps: ep.steps.max(app.last_step() + 1),
            step,
            t: ep.t.get(step).copied().unwrap_or(step as i64),
            playing: p.playing,
            rate: p.rate(),
            success: ep.success.as_deref(),
            first_success: ep.first_success(),
            invalid: shown
                .map(|timeline| timeline.invalid.iter().map(|(s, _)| *s).collect())
                .unwrap_or_default(),
            jump: &p.jump,
        },
    );
}

fn header(buf: &mut Buffer, areas: &Areas, app: &App) {
    let th = app.theme();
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
        Some(ep) if app.screen() != Screen::Browser => {
            let task = ep
                .task_name()
                .or_else(|| ep.language_instruction())
                .unwrap_or_else(|| ep.address.clone());
            format!("{} · {}", app.screen().name(), task)
        }
        _ => format!("browser · {} episodes", app.entries().len()),
    };
    let c = app.choice();
    // The map in the view model's words (the figures' subtitle).
    let right = format!(
        " {} · norm {} · {} ",
        crate::analysis::views::describe_params(&c.params),
        c.norm.name(),
        c.columns.name()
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
