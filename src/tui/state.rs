//! The state the screens share, in groups: the [`Screen`] and [`Panel`]s, the [`Playback`],
//! the [`Choice`] (what the maps show, the focus, the rows scrolled), and one [`EpisodeCache`]
//! per episode. `App` (in `app`) holds them, and each screen's own state (in `screens`);
//! widgets draw from parts of them.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

use super::worker::{FrameImage, FrameKey, StepMaps};
use crate::analysis::views::{Heatmap, Rows, ShareLines};
use crate::analysis::{Normalisation, Timeline};
use crate::episode::Series;
use crate::relevancy::Params;

/// The screens.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Screen {
    #[default]
    Browser,
    Inspect,
    Compare,
    Attention,
    Grid,
    /// Two episodes side by side (the open one and its pair), aligned by step.
    Pair,
}

impl Screen {
    pub fn name(self) -> &'static str {
        match self {
            Screen::Browser => "browser",
            Screen::Inspect => "inspect",
            Screen::Compare => "compare",
            Screen::Attention => "attention",
            Screen::Grid => "grid",
            Screen::Pair => "pair",
        }
    }
}

/// The panels of the inspect screen, in focus order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Panel {
    /// The heatmap of the i-th main target.
    Heatmap(usize),
    /// The share plot.
    Shares,
    Cameras,
    Episode,
    Series,
    /// The scrub bar.
    Scrubber,
}

impl Panel {
    pub const ORDER: [Panel; 7] = [
        Panel::Heatmap(0),
        Panel::Heatmap(1),
        Panel::Shares,
        Panel::Cameras,
        Panel::Episode,
        Panel::Series,
        Panel::Scrubber,
    ];
}

/// How a long episode fits a heatmap panel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ColMode {
    /// The whole episode: several steps per column (their mean) where it is longer than the
    /// panel is wide. The default.
    Fit,
    /// One column per step; the window follows the cursor.
    Zoom,
}

impl ColMode {
    pub fn name(self) -> &'static str {
        match self {
            ColMode::Fit => "fit",
            ColMode::Zoom => "zoom",
        }
    }
    pub fn toggled(self) -> ColMode {
        match self {
            ColMode::Fit => ColMode::Zoom,
            ColMode::Zoom => ColMode::Fit,
        }
    }
}

/// Where a timeline stands.
#[derive(Debug, Clone)]
pub enum TimelineState {
    Queued,
    Computing { done: usize, total: usize },
    Ready(Arc<Timeline>),
    Failed(String),
}

/// A frame's state.
#[derive(Clone)]
pub enum FrameState {
    Pending,
    Ready(Arc<FrameImage>),
    Failed(String),
}

impl std::fmt::Debug for FrameState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FrameState::Pending => f.write_str("Pending"),
            FrameState::Ready(_) => f.write_str("Ready"),
            FrameState::Failed(e) => write!(f, "Failed({e:?})"),
        }
    }
}

/// One step's attention maps.
#[derive(Debug, Clone)]
pub enum MapsState {
    Pending,
    Ready(Arc<StepMaps>),
    Failed(String),
}

/// An episode's series.
#[derive(Debug, Clone, Default)]
pub enum SeriesState {
    #[default]
    Loading,
    Ready {
        series: Vec<Series>,
        errors: Vec<String>,
    },
}

/// A timeline of an episode: its target and parameters.
pub type TimelineKey = (String, Params);

/// The episode's attention sinks ([`crate::analysis::sinks`]) and its heatmaps and shares with
/// them left out, renormalised, per timeline.
#[derive(Debug)]
pub struct SinksOut {
    /// The sinks' token indices, or why there is no report.
    pub tokens: Result<Vec<usize>, String>,
    pub labels: Vec<String>,
    pub heatmaps: HashMap<(TimelineKey, Normalisation, Rows), Heatmap>,
    pub shares: HashMap<TimelineKey, ShareLines>,
}

/// What the app holds of one episode; forgetting the episode drops it whole.
#[derive(Debug, Default)]
pub struct EpisodeCache {
    pub timelines: HashMap<TimelineKey, TimelineState>,
    /// The heatmaps of each ready timeline, per normalisation and kind of rows.
    pub heatmaps: HashMap<(TimelineKey, Normalisation, Rows), Heatmap>,
    pub shares: HashMap<TimelineKey, ShareLines>,
    /// The sink report and the heatmaps and shares without the sinks (once asked for).
    pub sinks: Option<SinksOut>,
    pub series: SeriesState,
    /// The faithfulness evaluation and FiLM shares (`None` until read, with the series).
    pub faith: Option<std::sync::Arc<crate::analysis::faith::EpisodeFaith>>,
    /// Per step.
    pub maps: HashMap<usize, MapsState>,
    pub frames: HashMap<FrameKey, FrameState>,
    /// The file's size and modification time when the app opened the episode, to tell when it
    /// changes on disk.
    pub stamp: Option<(u64, Option<std::time::SystemTime>)>,
}

/// Where the cursor is and how it moves.
#[derive(Debug, Clone)]
pub struct Playback {
    pub step: usize,
    /// Digits typed for a jump (`25` then Enter).
    pub jump: String,
    pub playing: bool,
    /// An index into [`RATES`].
    pub rate: usize,
    pub(crate) anchor: Option<(Instant, usize)>,
}

impl Playback {
    pub fn rate(&self) -> f64 {
        RATES[self.rate.min(RATES.len() - 1)]
    }
}

/// Playback rates, steps per second.
pub const RATES: [f64; 7] = [1.0, 2.0, 5.0, 10.0, 15.0, 20.0, 30.0];

/// What the user chose, shared by the screens: the relevancy parameters, how the heatmaps
/// show them, the focused panel and the rows scrolled.
#[derive(Debug, Clone, PartialEq)]
pub struct Choice {
    pub params: Params,
    pub norm: Normalisation,
    pub columns: ColMode,
    /// Every token a row, never grouped.
    pub every_token: bool,
    /// The attention sinks left out of the heatmaps and shares, renormalised (`x`).
    pub sinks_out: bool,
    /// The focused panel: its heatmap's target is the one the share plot, the overlay, the
    /// scrubber and the pair screen follow.
    pub focus: Panel,
    /// The first row shown of a panel's list that is longer than the panel (token rows of a
    /// heatmap, the series, the episode panel); the comparison and pair screens' heatmaps
    /// share `Heatmap(0)`'s.
    pub scroll: HashMap<Panel, usize>,
}

impl Default for Choice {
    fn default() -> Self {
        Choice {
            params: Params::default(),
            norm: Normalisation::PerStep,
            columns: ColMode::Fit,
            every_token: false,
            sinks_out: false,
            focus: Panel::Heatmap(0),
            scroll: HashMap::new(),
        }
    }
}

impl Choice {
    /// The first row shown of a panel's list.
    pub fn scroll_of(&self, panel: Panel) -> usize {
        self.scroll.get(&panel).copied().unwrap_or(0)
    }
}
