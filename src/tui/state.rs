//! The app's state, in groups: the [`Screen`] and [`Panel`]s, the [`Playback`], the
//! [`ViewParams`] (what the maps show), the browser's and help's state, and one
//! [`EpisodeCache`] per episode. `App` (in `app`) holds them; widgets draw from parts of them.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

use super::worker::{FrameImage, FrameKey, StepMaps};
use crate::analysis::views::{AttentionChoice, Heatmap, Rows, ShareLines};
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
    /// The modality plot (shares).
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

/// Success filter of the browser.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SuccessFilter {
    All,
    Success,
    Failure,
}

impl SuccessFilter {
    pub fn name(self) -> &'static str {
        match self {
            SuccessFilter::All => "all",
            SuccessFilter::Success => "success",
            SuccessFilter::Failure => "failure",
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

/// What the app holds of one episode; forgetting the episode drops it whole.
#[derive(Debug, Default)]
pub struct EpisodeCache {
    pub timelines: HashMap<TimelineKey, TimelineState>,
    /// The heatmaps of each ready timeline, per normalisation and kind of rows.
    pub heatmaps: HashMap<(TimelineKey, Normalisation, Rows), Heatmap>,
    pub shares: HashMap<TimelineKey, ShareLines>,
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

/// Browser state.
#[derive(Debug, Clone)]
pub struct BrowserState {
    pub selected: usize,
    pub filter: String,
    /// Typing into the filter: keys are text.
    pub editing: bool,
    pub success: SuccessFilter,
    /// Indices into the entries that pass the filters.
    pub visible: Vec<usize>,
    /// Picking the episode to pair the open one with: Enter pairs instead of opening.
    pub picking: bool,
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

/// What the maps show: the relevancy parameters and the views' choices.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewParams {
    pub params: Params,
    pub norm: Normalisation,
    pub columns: ColMode,
    /// Every token a row, never grouped.
    pub every_token: bool,
    pub overlay: bool,
    /// What the overlay lays over the frames: an index into `views::overlay::sources`.
    pub overlay_source: usize,
    pub overlay_scale: crate::analysis::views::OverlayScale,
    /// The main target of the comparison screen.
    pub compare_target: usize,
    /// The comparison screen shows its faithfulness panel alone.
    pub faith_full: bool,
    /// The stack of the attention screens (index into [`views::stacks`]).
    pub stack: usize,
    pub attention: AttentionChoice,
    /// The first row shown of a panel's list that is longer than the panel (token rows of a
    /// heatmap, the series); the comparison screen's panels share `Heatmap(0)`'s.
    pub scroll: HashMap<Panel, usize>,
}

impl Default for ViewParams {
    fn default() -> Self {
        ViewParams {
            params: Params::default(),
            norm: Normalisation::PerStep,
            columns: ColMode::Fit,
            every_token: false,
            overlay: false,
            overlay_source: 0,
            overlay_scale: crate::analysis::views::OverlayScale::CameraMax,
            compare_target: 0,
            faith_full: false,
            stack: 0,
            attention: AttentionChoice::default(),
            scroll: HashMap::new(),
        }
    }
}

/// The help popup.
#[derive(Debug, Clone, Default)]
pub struct HelpState {
    pub open: bool,
    pub scroll: u16,
}
