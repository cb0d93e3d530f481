//! The inspect screen: a heatmap per main target, the share plot of the focused one, the
//! cameras (with relevancy laid over the frames on request), the episode panel and the series;
//! for an episode without attention, a notice and the series.

use ratatui::buffer::Buffer;
use ratatui::text::{Line, Span};

use super::{heatmap_props, Ctx, Need};
use crate::analysis;
use crate::analysis::views::{self, OverlayScale, OverlaySource};
use crate::episode::Episode;
use crate::tui::action::Action;
use crate::tui::keymap::Section;
use crate::tui::layout::Areas;
use crate::tui::state::{FrameState, Panel, SeriesState, TimelineState};
use crate::tui::widgets::util::put;
use crate::tui::widgets::{camera, episode, heatmap, series, shares};
use crate::tui::worker::{FrameKey, OverlaySpec};

/// The key sections that work on the inspect screen, in lookup order.
pub const SECTIONS: &[Section] = &[
    Section::Steps,
    Section::Relevancy,
    Section::Camera,
    Section::Global,
];

/// How many steps ahead of the cursor frames are decoded.
pub const PREFETCH: usize = 6;

/// What is laid over the frames.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Overlay {
    pub on: bool,
    /// An index into [`views::overlay::sources`].
    pub source: usize,
    pub scale: OverlayScale,
}

impl Default for Overlay {
    fn default() -> Self {
        Overlay {
            on: false,
            source: 0,
            scale: OverlayScale::CameraMax,
        }
    }
}

/// The inspect screen's own state (the heatmaps' choices and the focus are the app's, shared
/// with the other screens).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Inspect {
    pub overlay: Overlay,
}

/// How the camera panel draws frames.
pub struct Graphics<'a> {
    /// `halfblocks`, `kitty`, ..., `none`, and briefly why.
    pub name: &'a str,
    /// Whether frames can be drawn at all.
    pub on: bool,
}

impl Inspect {
    /// A newly opened episode starts with the overlay off.
    pub fn opened(&mut self) {
        self.overlay.on = false;
    }

    /// The `camera` section's actions: the overlay on and off, its source, its scale.
    pub fn update(&mut self, action: &Action, ep: &Episode) {
        let o = &mut self.overlay;
        match action {
            Action::OverlayToggle => o.on = !o.on,
            Action::OverlayNext => {
                let n = views::overlay::sources(ep).len();
                o.source = (o.source + 1) % n.max(1);
                o.on = true;
            }
            Action::OverlayScale => {
                o.scale = o.scale.toggled();
                o.on = true;
            }
            _ => {}
        }
    }

    /// What the overlay lays over the frames now (`None` while it is off).
    pub fn overlay_source(&self, ep: &Episode) -> Option<OverlaySource> {
        if !self.overlay.on {
            return None;
        }
        let all = views::overlay::sources(ep);
        (!all.is_empty()).then(|| all[self.overlay.source % all.len()])
    }

    /// What the frame jobs lay over the frames now: the focused target's overlay of the chosen
    /// source and scale, which the worker computes per camera and step through
    /// [`views::frame_overlay`] (the figures' function). `None` while the overlay is off, and
    /// for patch tokens until the target's timeline is ready.
    pub fn overlay_spec(&self, ctx: &Ctx) -> Option<OverlaySpec> {
        let source = self.overlay_source(ctx.episode)?;
        let target = ctx.focused_target()?;
        let timeline = ctx.ready_timeline(&target).cloned();
        if source == OverlaySource::Patches && timeline.is_none() {
            return None;
        }
        Some(OverlaySpec {
            source,
            scale: self.overlay.scale,
            target,
            timeline,
            ramp: ctx.theme.ramp.clone(),
        })
    }

    /// The key of a camera's frame at the cursor, at the size the layout gives it.
    pub fn frame_key(&self, ctx: &Ctx, camera: &str, cols: u16, rows: u16) -> FrameKey {
        FrameKey {
            camera: camera.to_string(),
            step: ctx.step,
            cols,
            rows,
            overlay: self.overlay_spec(ctx).map(|o| o.id()).unwrap_or(0),
        }
    }

    /// The main targets' timelines; with graphics, the frames of the cursor and
    /// [`PREFETCH`] steps ahead, with their overlay.
    pub fn needs(&self, ctx: &Ctx, areas: &Areas, graphics: bool) -> Vec<Need> {
        let params = ctx.choice.params;
        let mut out: Vec<Need> = ctx
            .main_targets()
            .into_iter()
            .map(|target| Need::Timeline {
                pair: false,
                target,
                params,
            })
            .collect();
        let ep = ctx.episode;
        if !graphics || ep.cameras.is_empty() {
            return out;
        }
        let overlay = self.overlay_spec(ctx);
        let id = overlay.as_ref().map(OverlaySpec::id).unwrap_or(0);
        for (camera, r) in &areas.cameras {
            if r.width == 0 || r.height == 0 {
                continue;
            }
            for s in ctx.step..(ctx.step + 1 + PREFETCH).min(ep.steps) {
                let key = FrameKey {
                    camera: camera.clone(),
                    step: s,
                    cols: r.width,
                    rows: r.height,
                    overlay: id,
                };
                out.push(Need::Frame(key, overlay.clone()));
            }
        }
        out
    }

    pub fn draw(&self, buf: &mut Buffer, areas: &Areas, ctx: &Ctx, graphics: &Graphics) {
        draw_heatmaps(buf, areas, ctx);
        if let Some(r) = areas.notice {
            draw_notice(buf, r, ctx);
        }
        let focused = ctx.focused_target();
        if let Some(r) = areas.shares {
            draw_shares(buf, r, ctx, focused.as_deref().unwrap_or_default());
        }
        if let Some(r) = areas.camera_panel {
            self.draw_cameras(buf, r, areas, ctx, graphics);
        }
        if let Some(r) = areas.episode {
            episode::draw(buf, r, ctx.theme, &episode_props(ctx));
        }
        if let Some(r) = areas.series {
            draw_series(buf, r, ctx);
        }
    }

    fn draw_cameras(
        &self,
        buf: &mut Buffer,
        r: ratatui::layout::Rect,
        areas: &Areas,
        ctx: &Ctx,
        graphics: &Graphics,
    ) {
        let ep = ctx.episode;
        let source = self.overlay_source(ep);
        let ready = ctx
            .focused_target()
            .and_then(|t| ctx.ready_timeline(&t))
            .is_some();
        let cameras = areas
            .cameras
            .iter()
            .map(|(name, rect)| {
                let key = self.frame_key(ctx, name, rect.width, rect.height);
                let state = ctx.cache.and_then(|c| c.frames.get(&key));
                // The overlay is on and this camera's frame has none: why, beside its name.
                let bare = matches!(state, Some(FrameState::Ready(f)) if !f.overlaid);
                camera::CameraSlot {
                    label: match ep.camera(name) {
                        Some(c) => format!("{name} {}×{}", c.width, c.height),
                        None => name.clone(),
                    },
                    rect: *rect,
                    state,
                    note: match source {
                        Some(src) if bare && ready => Some(match src {
                            OverlaySource::Patches => "no patch tokens".to_string(),
                            // The panel's title names the source; a map that is 0 everywhere
                            // says why instead of being drawn.
                            OverlaySource::Spatial(m) => ctx
                                .focused_target()
                                .and_then(|t| views::spatial_zero_why(ep, m, &t, name, ctx.step))
                                .unwrap_or_else(|| "no map".to_string()),
                        }),
                        _ => None,
                    },
                }
            })
            .collect();
        camera::draw(
            buf,
            r,
            ctx.theme,
            &camera::CameraProps {
                step: ctx.step,
                graphics: graphics.name,
                has_graphics: graphics.on,
                overlay: source.map(|s| format!("{} · {}", s.name(), self.overlay.scale.name())),
                focused: ctx.choice.focus == Panel::Cameras,
                cameras,
            },
        );
    }
}

/// What the episode panel draws: the episode at the cursor, the refused steps of the focused
/// target's timeline.
pub fn episode_props<'a>(ctx: &Ctx<'a>) -> episode::EpisodeProps<'a> {
    let timeline = ctx.focused_target().and_then(|t| ctx.ready_timeline(&t));
    let invalid = timeline.and_then(|tl| {
        tl.invalid
            .first()
            .map(|(s, why)| (tl.invalid.len(), *s, why.clone()))
    });
    episode::EpisodeProps {
        episode: ctx.episode,
        step: ctx.step,
        focused: ctx.choice.focus == Panel::Episode,
        invalid,
        offset: ctx.scroll_of(Panel::Episode),
    }
}

/// A heatmap per main target.
fn draw_heatmaps(buf: &mut Buffer, areas: &Areas, ctx: &Ctx) {
    let params = ctx.choice.params;
    let targets = ctx.main_targets();
    // Where another token can be the readout (an action of π0's chunk: `,` `.`), each title
    // says whose row it explains.
    let whose = (analysis::readout_choices(ctx.episode).len() > 1)
        .then(|| analysis::readout(ctx.episode).map(|r| r.label))
        .flatten();
    for ((panel, r), target) in areas.heatmaps.iter().zip(targets.iter()) {
        let title = match (&whose, target.is_empty()) {
            (None, true) => "no target".into(),
            (None, false) => format!("{target} →"),
            (Some(w), true) => format!("{w} →"),
            (Some(w), false) => format!("{w} · {target} →"),
        };
        let focused = Some(ctx.choice.focus) == *panel;
        let p = heatmap::HeatmapProps {
            offset: panel.map(|p| ctx.scroll_of(p)).unwrap_or(0),
            ..heatmap_props(ctx, title, target, params, focused)
        };
        heatmap::draw(buf, *r, ctx.theme, &p);
    }
}

/// An episode without attention: what the screen shows instead of the relevancy.
fn draw_notice(buf: &mut Buffer, r: ratatui::layout::Rect, ctx: &Ctx) {
    let th = ctx.theme;
    let inner = crate::tui::widgets::util::panel(
        buf,
        r,
        th,
        Line::from(Span::styled(" relevancy ", th.bold())),
        None,
        false,
    );
    let kind = ctx.episode.kind.as_str();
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

/// The focused target's share plot.
fn draw_shares(buf: &mut Buffer, r: ratatui::layout::Rect, ctx: &Ctx, target: &str) {
    let params = ctx.choice.params;
    let status = match ctx.timeline_state(target, params) {
        Some(TimelineState::Failed(e)) => Some(format!("cannot compute: {e}")),
        Some(TimelineState::Computing { done, total }) => {
            Some(format!("computing… {done}/{total}"))
        }
        _ => None,
    };
    shares::draw(
        buf,
        r,
        ctx.theme,
        &shares::SharesProps {
            target: format!(
                "{target} · {}·{}",
                params.method.name(),
                params.heads.name()
            ),
            shares: ctx.shares(target, params),
            status,
            cursor: ctx.step,
            focused: ctx.choice.focus == Panel::Shares,
            axis: None,
        },
    );
}

fn draw_series(buf: &mut Buffer, r: ratatui::layout::Rect, ctx: &Ctx) {
    let (list, errors, loading): (Vec<_>, &[String], bool) = match ctx.series() {
        Some(SeriesState::Ready { series, errors }) => (series.iter().collect(), errors, false),
        _ => (Vec::new(), &[], true),
    };
    series::draw(
        buf,
        r,
        ctx.theme,
        &series::SeriesProps {
            series: list,
            loading,
            errors,
            steps: ctx.episode.steps,
            cursor: ctx.step,
            mode: ctx.choice.columns,
            focused: ctx.choice.focus == Panel::Series,
            offset: ctx.scroll_of(Panel::Series),
        },
    );
}
