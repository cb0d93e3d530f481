//! `draw(&App, frame)`: reads the state, changes nothing. Here the app's state becomes each
//! widget's props; the widgets never see the app.

use std::sync::atomic::{AtomicBool, Ordering};

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Widget};
use ratatui::Frame;

use super::app::App;
use super::layout::{self, Areas, MIN_SIZE};
use super::state::{FrameState, Panel, Screen, SeriesState, TimelineState};
use super::widgets::util::{fit, put};
use super::widgets::{
    attention, browser, camera, heatmap, help, keybar, meta, modality, scrubber, series,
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
    if app.step() > 0 && TEST_PANIC.load(Ordering::Relaxed) {
        panic!(
            "{TEST_PANIC_VAR}=draw: a panic injected while drawing step {}",
            app.step()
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
    let step = app.step();
    if let Some(r) = areas.browser {
        browser::draw(buf, r, th, &app.entries, &app.unreadable, &app.browser);
    }
    if matches!(app.screen_shown(), Screen::Inspect | Screen::Compare) {
        heatmaps(buf, &areas, app);
    }
    if app.screen_shown() == Screen::Pair {
        pair(buf, &areas, app);
    }
    if let Some(r) = areas.faith {
        faith(buf, r, app);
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
    let focused = app.focused_target();
    let params = app.choice.params;
    if let Some(r) = areas.shares {
        let target = focused.clone().unwrap_or_default();
        let status = match app.timeline_state(&target, params) {
            Some(TimelineState::Failed(e)) => Some(format!("cannot compute: {e}")),
            Some(TimelineState::Computing { done, total }) => {
                Some(format!("computing… {done}/{total}"))
            }
            _ => None,
        };
        modality::draw(
            buf,
            r,
            th,
            &modality::ModalityProps {
                target: format!(
                    "{target} · {}·{}",
                    params.method.name(),
                    params.heads.name()
                ),
                shares: app.shares_of(&target, params),
                status,
                cursor: step,
                focused: app.focus == Panel::Shares,
                axis: None,
            },
        );
    }
    let shown_ready = focused.as_deref().and_then(|t| app.ready_timeline(t));
    if let (Some(r), Some(ep)) = (areas.camera_panel, app.episode()) {
        let cameras = areas
            .cameras
            .iter()
            .map(|(name, rect)| {
                let state = app.frame_state(name, rect.width, rect.height);
                // The overlay is on and this camera's frame has none: why, beside its name.
                let bare = matches!(state, Some(FrameState::Ready(f)) if !f.overlaid);
                camera::CameraSlot {
                    label: match ep.camera(name) {
                        Some(c) => format!("{name} {}×{}", c.width, c.height),
                        None => name.clone(),
                    },
                    rect: *rect,
                    state,
                    note: match app.overlay_source() {
                        Some(src) if bare && shown_ready.is_some() => Some(match src {
                            crate::analysis::views::OverlaySource::Patches => {
                                "no patch tokens".to_string()
                            }
                            // The panel's title names the source.
                            crate::analysis::views::OverlaySource::Spatial(_) => {
                                "no map".to_string()
                            }
                        }),
                        _ => None,
                    },
                }
            })
            .collect();
        camera::draw(
            buf,
            r,
            th,
            &camera::CameraProps {
                step,
                graphics: &app.graphics,
                has_graphics: app.has_graphics(),
                overlay: app
                    .overlay_source()
                    .map(|s| format!("{} · {}", s.name(), app.choice.overlay_scale.name())),
                focused: app.focus == Panel::Cameras,
                cameras,
            },
        );
    }
    let shown_timeline = focused.as_deref().and_then(|t| app.ready_timeline(t));
    if let (Some(r), Some(p)) = (areas.meta, app.meta_props()) {
        meta::draw(buf, r, th, &p);
    }
    if let (Some(r), Some(ep)) = (areas.series, app.episode()) {
        let (list, errors, loading): (Vec<_>, &[String], bool) = match app.series_state() {
            Some(SeriesState::Ready { series, errors }) => (series.iter().collect(), errors, false),
            _ => (Vec::new(), &[], true),
        };
        series::draw(
            buf,
            r,
            th,
            &series::SeriesProps {
                series: list,
                loading,
                errors,
                steps: ep.steps,
                cursor: step,
                mode: app.choice.columns,
                focused: app.focus == Panel::Series,
                offset: app.scroll_of(Panel::Series),
            },
        );
    }
    if let Some(r) = areas.attention {
        let stack = app.stack();
        attention::draw(
            buf,
            r,
            th,
            &attention::AttentionProps {
                grid: app.screen_shown() == Screen::Grid,
                stack: stack.as_ref(),
                stack_index: app.choice.stack,
                stacks: app
                    .episode()
                    .map(|e| crate::analysis::views::stacks(e).len())
                    .unwrap_or(0),
                layer: app.attention_layer(),
                head: app.choice.attention.head,
                step,
                maps: app.step_maps(),
            },
        );
    }
    if let (Some(r), Some(ep)) = (areas.scrubber, app.episode()) {
        scrubber::draw(
            buf,
            r,
            th,
            &scrubber::ScrubberProps {
                steps: ep.steps.max(app.last_step() + 1),
                step,
                t: ep.t.get(step).copied().unwrap_or(step as i64),
                playing: app.playback.playing,
                rate: app.playback.rate(),
                success: ep.success.as_deref(),
                first_success: ep.first_success(),
                invalid: shown_timeline
                    .map(|timeline| timeline.invalid.iter().map(|(s, _)| *s).collect())
                    .unwrap_or_default(),
                jump: &app.playback.jump,
            },
        );
    }
    keybar::draw(
        buf,
        areas.keybar,
        th,
        &keybar::KeybarProps {
            entries: app.key_bar(),
            status: app.status.as_deref(),
        },
    );
    if app.help.open {
        help::draw(buf, area, th, &app.keymap, app.help.scroll);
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
        Some(ep) if app.screen_shown() != Screen::Browser => {
            let task = ep
                .task_name()
                .or_else(|| ep.language_instruction())
                .unwrap_or_else(|| ep.address.clone());
            format!("{} · {}", app.screen_shown().name(), task)
        }
        _ => format!("browser · {} episodes", app.entries.len()),
    };
    let c = &app.choice;
    let mut params = format!(
        "method {} · heads {}",
        c.params.method.name(),
        c.params.heads.name()
    );
    let p = &c.params;
    use crate::relevancy::Method as M;
    if p.start_layer != 0 && matches!(p.method, M::Chefer | M::Rollout | M::GradRollout) {
        params += &format!(" · from layer {}", p.start_layer);
    }
    if p.method == M::Rollout && p.fusion != crate::relevancy::Fusion::Mean {
        params += &format!(" · fusion {}", p.fusion.name());
    }
    if matches!(p.method, M::Raw | M::GradCam) && p.layer != -1 {
        params += &format!(" · layer {}", p.layer);
    }
    let right = format!(" {params} · norm {} · {} ", c.norm.name(), c.columns.name());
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
    let c = &app.choice;
    let warned = |target: &str| ep.target(target).is_some_and(|t| t.warning.is_some());
    let props = |title: String, params, focused| heatmap::HeatmapProps {
        title,
        warned: false,
        params,
        norm: c.norm,
        state: None,
        data: None,
        steps: ep.steps,
        cursor: app.step(),
        mode: c.columns,
        focused,
        every_token: c.every_token,
        offset: 0,
        blank: None,
    };
    if app.screen_shown() == Screen::Compare {
        let Some(target) = app.compare_target_name() else {
            return;
        };
        for ((_, r), m) in areas.heatmaps.iter().zip(app.compare_methods()) {
            let params = crate::relevancy::Params {
                method: m,
                ..c.params
            };
            // Ranked by the file's faithfulness evaluation where it has one: the rank and
            // mean gap over the episode (the faithfulness panel has the step's).
            let means = ep.faithfulness.as_ref().and_then(|f| {
                crate::analysis::faith::key_of(&params).and_then(|k| f.means(&target, &k))
            });
            // The rank counts every method x head weighting the file ranked (`#2/7`): the
            // panels of other weightings are not on screen.
            let ranked = ep
                .faithfulness
                .as_ref()
                .map_or(0, |f| f.ranking(&target).len());
            let title = match means {
                Some(_) if m == crate::relevancy::Method::Shapley => "ground truth".to_string(),
                Some(f) => match f.rank {
                    Some(r) if ranked > 0 => format!("#{r}/{ranked} gap {:.3}", f.gap),
                    Some(r) => format!("#{r} gap {:.3}", f.gap),
                    None => format!("gap {:.3}", f.gap),
                },
                None => format!("{} →", if target.is_empty() { "—" } else { &target }),
            };
            let data = app.heatmap(&target, params);
            let p = heatmap::HeatmapProps {
                state: app.timeline_state(&target, params),
                data,
                blank: data.and_then(|d| d.blank.as_deref()),
                offset: app.scroll_of(Panel::Heatmap(0)),
                warned: warned(&target),
                ..props(title, params, m == c.params.method)
            };
            heatmap::draw(buf, *r, th, &p);
        }
        return;
    }
    let targets = app.main_targets();
    for ((panel, r), target) in areas.heatmaps.iter().zip(targets.iter()) {
        let title = if target.is_empty() {
            "no target".into()
        } else {
            format!("{target} →")
        };
        let data = app.heatmap(target, c.params);
        let p = heatmap::HeatmapProps {
            state: app.timeline_state(target, c.params),
            data,
            blank: data.and_then(|d| d.blank.as_deref()),
            offset: panel.map(|p| app.scroll_of(p)).unwrap_or(0),
            warned: warned(target),
            ..props(title, c.params, Some(app.focus) == *panel)
        };
        heatmap::draw(buf, *r, th, &p);
    }
}

/// The comparison's faithfulness panel: the step's deletion curves and ranking.
fn faith(buf: &mut Buffer, r: Rect, app: &App) {
    use crate::analysis::faith::key_of;
    let Some(ep) = app.episode() else { return };
    let target = app.compare_target_name().unwrap_or_default();
    let data = app.faith().map(|f| f.target(&target));
    let step = match data {
        Some(Some(d)) => Some(d.step(app.step())),
        _ => None,
    };
    let status = match data {
        None => Some("reading the evaluation…".to_string()),
        Some(None) => Some(format!(
            "cannot read the evaluation of {target:?}: {}",
            app.faith().map(|f| f.errors.join("; ")).unwrap_or_default()
        )),
        Some(Some(_)) => None,
    };
    let keys = ep
        .faithfulness
        .as_ref()
        .map(|f| f.methods.clone())
        .unwrap_or_default();
    let current = key_of(&app.choice.params);
    let note = match &current {
        None => Some(crate::analysis::faith::not_evaluated(&app.choice.params)),
        Some(_) => None,
    };
    super::widgets::faith::draw(
        buf,
        r,
        &app.theme,
        &super::widgets::faith::FaithProps {
            target,
            step: step.as_ref(),
            status,
            keys,
            current,
            note,
            focused: false,
        },
    );
}

/// The pair screen: the open episode (A) and its pair (B) side by side, the focused target's
/// heatmap over its shares each, one cursor step (B's clamped to its length).
fn pair(buf: &mut Buffer, areas: &Areas, app: &App) {
    let th = &app.theme;
    let (Some(a), Some(b)) = (app.episode(), app.pair_episode()) else {
        return;
    };
    let c = &app.choice;
    let target = app.focused_target().unwrap_or_default();
    let step = app.step();
    let describe = |ep: &crate::episode::Episode| {
        let ok = match ep.succeeded() {
            Some(true) => "success",
            Some(false) => "failure",
            None => "?",
        };
        format!(
            "{} · {ok} · {} steps",
            ep.task_name().unwrap_or_else(|| ep.address.clone()),
            ep.steps
        )
    };
    let sides = [("A", a, false), ("B", b, true)];
    // One x axis for both (the longer episode's steps), one y axis for both plots of shares:
    // a column, a height mean the same step and share on either side.
    let span = a.steps.max(b.steps);
    let range = [
        app.shares_of(&target, c.params),
        app.pair_shares(&target, c.params),
    ]
    .into_iter()
    .flatten()
    .map(|s| s.y_range())
    .reduce(|x, y| (x.0.min(y.0), x.1.max(y.1)));
    let axis = range.map(|range| modality::SharedAxis { steps: span, range });
    for (k, (name, ep, is_pair)) in sides.iter().enumerate() {
        let Some((_, heat)) = areas.heatmaps.get(k) else {
            continue;
        };
        let cursor = step.min(span.saturating_sub(1));
        let line = Rect::new(heat.x, heat.y.saturating_sub(1), heat.width, 1);
        put(
            buf,
            line,
            line.x,
            line.y,
            &fit(&format!(" {name}: {}", describe(ep)), heat.width as usize),
            if k == 0 { th.bold() } else { th.accent() },
        );
        let (state, data, shares) = if *is_pair {
            (
                app.pair_timeline_state(&target, c.params),
                app.pair_heatmap(&target, c.params),
                app.pair_shares(&target, c.params),
            )
        } else {
            (
                app.timeline_state(&target, c.params),
                app.heatmap(&target, c.params),
                app.shares_of(&target, c.params),
            )
        };
        let mut title = format!("{name} · {target} →");
        if ep.steps < span {
            title = format!(
                "{name} · {target} (ends at step {}) →",
                ep.steps.saturating_sub(1)
            );
        }
        heatmap::draw(
            buf,
            *heat,
            th,
            &heatmap::HeatmapProps {
                title,
                warned: ep.target(&target).is_some_and(|t| t.warning.is_some()),
                params: c.params,
                norm: c.norm,
                state,
                data,
                steps: span,
                cursor,
                mode: c.columns,
                focused: k == 0,
                every_token: c.every_token,
                offset: app.scroll_of(Panel::Heatmap(0)),
                blank: data.and_then(|d| d.blank.as_deref()),
            },
        );
        if let Some(r) = areas.pair_shares.get(k) {
            if r.height >= 3 {
                modality::draw(
                    buf,
                    *r,
                    th,
                    &modality::ModalityProps {
                        target: format!("{name} · {target}"),
                        shares,
                        status: None,
                        cursor,
                        focused: false,
                        axis,
                    },
                );
            }
        }
    }
}
