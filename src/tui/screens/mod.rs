//! The screens, as components (gitui's components, rerun's view classes): each in a file of
//! its own with its state, the actions it handles (`update`), what it needs from the worker
//! (`needs`) and how it turns what it reads into the widgets' props (`draw`):
//!
//! - [`browser`]: the catalog of episodes, its filters, picking a pair;
//! - [`inspect`]: heatmaps, share plot, cameras (and their overlay), episode panel, series;
//! - [`compare`]: one target under every method, the faithfulness panel;
//! - [`attention`]: one layer and head of a stack, or every layer x head (the grid);
//! - [`pair`]: the open episode and its pair side by side, aligned by step;
//! - [`help`]: the popup of every key, over any screen.
//!
//! A screen never sees the app: it reads a [`Ctx`] (the open episode, what the app holds of
//! it, the cursor and the [`Choice`]), and where an action asks for more than its own state
//! (open an episode, show another screen) its `update` returns an [`Effect`] the app applies.

pub mod attention;
pub mod browser;
pub mod compare;
pub mod help;
pub mod inspect;
pub mod pair;

use std::sync::Arc;

use super::layout::{self, Areas};
use super::state::{Choice, EpisodeCache, Panel, Screen, SeriesState, TimelineState};
use super::theme::Theme;
use super::worker::{FrameKey, OverlaySpec};
use crate::analysis::views::{Heatmap, Rows, ShareLines};
use crate::analysis::{self, Timeline};
use crate::episode::Episode;
use crate::relevancy::Params;

/// What a screen reads of the app: one episode, what the app holds of it, the cursor and the
/// choices. Borrowed, never the app; the pair screen reads one for each of its episodes.
#[derive(Clone, Copy)]
pub struct Ctx<'a> {
    pub episode: &'a Episode,
    pub cache: Option<&'a EpisodeCache>,
    pub step: usize,
    pub choice: &'a Choice,
    pub theme: &'a Theme,
}

impl<'a> Ctx<'a> {
    /// The names of the main targets ([`analysis::main_targets`]).
    pub fn main_targets(&self) -> Vec<String> {
        analysis::main_targets(self.episode)
    }

    /// The target the share plot, the overlay and the scrubber follow: the focused heatmap's.
    pub fn focused_target(&self) -> Option<String> {
        let t = self.main_targets();
        let i = match self.choice.focus {
            Panel::Heatmap(i) if i < t.len() => i,
            _ => 0,
        };
        t.get(i).cloned()
    }

    /// The rows the episode's heatmaps have now.
    pub fn rows(&self) -> Rows {
        Rows::default_for(self.episode, self.choice.every_token)
    }

    pub fn timeline_state(&self, target: &str, params: Params) -> Option<&'a TimelineState> {
        self.cache?.timelines.get(&(target.to_string(), params))
    }

    /// The ready timeline of a target with the chosen parameters.
    pub fn ready_timeline(&self, target: &str) -> Option<&'a Arc<Timeline>> {
        match self.timeline_state(target, self.choice.params)? {
            TimelineState::Ready(timeline) => Some(timeline),
            _ => None,
        }
    }

    /// The heatmap of a timeline, for the chosen normalisation and rows.
    pub fn heatmap(&self, target: &str, params: Params) -> Option<&'a Heatmap> {
        let key = ((target.to_string(), params), self.choice.norm, self.rows());
        match self.sinks_out() {
            Some(s) => s.heatmaps.get(&key),
            None => self.cache?.heatmaps.get(&key),
        }
    }

    pub fn shares(&self, target: &str, params: Params) -> Option<&'a ShareLines> {
        let key = (target.to_string(), params);
        match self.sinks_out() {
            Some(s) => s.shares.get(&key),
            None => self.cache?.shares.get(&key),
        }
    }

    /// The sinks-out heatmaps and shares, where the sinks are left out (`x`) and this episode
    /// has some.
    fn sinks_out(&self) -> Option<&'a super::state::SinksOut> {
        if !self.choice.sinks_out {
            return None;
        }
        self.cache?.sinks.as_ref().filter(|s| s.some().is_some())
    }

    pub fn series(&self) -> Option<&'a SeriesState> {
        self.cache.map(|c| &c.series)
    }

    pub fn scroll_of(&self, panel: Panel) -> usize {
        self.choice.scroll_of(panel)
    }

    /// The same for another episode (the pair screen's B).
    pub fn of(&self, episode: &'a Episode, cache: Option<&'a EpisodeCache>) -> Ctx<'a> {
        Ctx {
            episode,
            cache,
            ..*self
        }
    }
}

/// What a screen needs computed or read off the UI thread; the app asks the worker for what
/// it does not hold yet.
#[derive(Debug, Clone)]
pub enum Need {
    /// A timeline of the open episode, or (`pair`) of the episode paired with it.
    Timeline {
        pair: bool,
        target: String,
        params: Params,
    },
    /// Every map of a step (the attention screens).
    StepMaps(usize),
    /// A camera's frame at the size the layout gives it, with what lies over it.
    Frame(FrameKey, Option<OverlaySpec>),
}

/// What a screen's `update` asks of the app beyond its own state.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Effect {
    /// Show this screen.
    Show(Screen),
    /// Open entry `i` in the inspect screen.
    Open(usize),
    /// Pair the open episode with entry `i`.
    PairWith(usize),
    /// Put this on the status line.
    Say(&'static str),
}

/// The panel whose rows J/K scroll on `screen` with `focus`: the focused heatmap, episode
/// panel or series on the inspect screen, the heatmaps (together) on the comparison screen.
pub fn scrolled_panel(screen: Screen, focus: Panel) -> Option<Panel> {
    match (screen, focus) {
        (Screen::Compare, _) => Some(Panel::Heatmap(0)),
        (Screen::Inspect, p @ (Panel::Heatmap(_) | Panel::Series | Panel::Episode)) => Some(p),
        _ => None,
    }
}

/// How far a panel's list can scroll: its rows past what its area shows. Each widget says how
/// many rows its content takes and how many its area shows.
pub fn scroll_max(ctx: &Ctx, areas: &Areas, panel: Panel) -> usize {
    use super::widgets::{episode, heatmap, series};
    let (n, capacity) = match panel {
        Panel::Heatmap(i) => {
            let rect = areas
                .heatmaps
                .iter()
                .find(|(p, _)| *p == Some(Panel::Heatmap(i)) || p.is_none())
                .map(|(_, r)| *r);
            // The heatmap's own rows once it is computed; the episode's before.
            let target = ctx.main_targets().get(i).cloned().unwrap_or_default();
            let n = match ctx.heatmap(&target, ctx.choice.params) {
                Some(d) => heatmap::content_rows(d),
                None => ctx.rows().count(ctx.episode),
            };
            (n, rect.map(heatmap::capacity).unwrap_or(0))
        }
        Panel::Series => {
            let n = match ctx.series() {
                Some(SeriesState::Ready { series, .. }) => {
                    series::content_rows(&series.iter().collect::<Vec<_>>())
                }
                _ => 0,
            };
            (n, areas.series.map(series::capacity).unwrap_or(0))
        }
        Panel::Episode => {
            let p = inspect::episode_props(ctx);
            let n = episode::content_rows(ctx.theme, &p);
            (n, areas.episode.map(episode::capacity).unwrap_or(0))
        }
        _ => return 0,
    };
    layout::window(n, capacity, usize::MAX).first
}

/// The next (or previous) of `all` after `x`, round.
pub fn cycle<T: Copy + PartialEq>(all: &[T], x: T, forward: bool) -> T {
    let n = all.len();
    let i = all.iter().position(|m| *m == x).unwrap_or(0);
    if forward {
        all[(i + 1) % n]
    } else {
        all[(i + n - 1) % n]
    }
}

/// A heatmap panel's props for `target` under `params` in `ctx`: the chosen normalisation,
/// columns and rows, the cursor, the timeline's state and its heatmap once derived.
pub fn heatmap_props<'a>(
    ctx: &Ctx<'a>,
    title: String,
    target: &str,
    params: Params,
    focused: bool,
) -> super::widgets::heatmap::HeatmapProps<'a> {
    let data = ctx.heatmap(target, params);
    super::widgets::heatmap::HeatmapProps {
        title,
        warned: ctx
            .episode
            .target(target)
            .is_some_and(|t| t.warning.is_some()),
        params,
        norm: ctx.choice.norm,
        state: ctx.timeline_state(target, params),
        data,
        steps: ctx.episode.steps,
        cursor: ctx.step,
        mode: ctx.choice.columns,
        focused,
        every_token: ctx.choice.every_token,
        offset: 0,
        blank: data.and_then(|d| d.blank.as_deref()),
    }
}
