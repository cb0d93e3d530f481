//! What can change the app: one serde enum the keymap file names (kebab-case). Typed text,
//! digits of a jump, mouse clicks, time, resizes and the worker threads' answers are actions
//! too (internal, `#[serde(skip)]`: no keymap file names them), so that `App::update` is the
//! one way the state changes.

use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::state::Panel;
use super::worker::Done;
use super::SaveError;
use crate::relevancy::Params;

/// Everything that changes the app. The keymap file names the input ones, e.g.
/// `step-next = ["right", "l"]`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Action {
    // global
    Quit,
    /// Close a popup, leave a sub-screen, clear a filter; never quits (q does).
    Back,
    Help,
    Save,
    Reload,
    FocusNext,
    FocusPrev,
    Browser,
    Compare,
    Attention,
    Grid,
    /// Pair the open episode with another (the other of two, or pick one in the browser):
    /// both side by side, aligned by step.
    Pair,
    /// Scroll the focused panel's list (token rows, series) or the help.
    RowsUp,
    RowsDown,
    // timeline
    StepPrev,
    StepNext,
    StepBack10,
    StepForward10,
    First,
    Last,
    PlayPause,
    Faster,
    Slower,
    /// The first step after which the goal is achieved.
    FirstSuccess,
    /// The next (previous) step where the readout row changes most.
    NextChange,
    PrevChange,
    // relevancy
    MethodNext,
    MethodPrev,
    HeadsNext,
    NormToggle,
    BinToggle,
    ExpandToggle,
    /// The attention sinks left out of the heatmaps and shares (renormalised), or back.
    SinksToggle,
    /// Another token as the readout: the next (previous) of the file's readout and the action
    /// chunk's tokens.
    ReadoutNext,
    ReadoutPrev,
    TargetNext,
    /// Chefer and the rollouts: start one layer later (earlier).
    StartLayerNext,
    StartLayerPrev,
    /// Rollout's head fusion: mean, max, min.
    FusionNext,
    /// Raw and Grad-CAM: the layer.
    MethodLayerNext,
    MethodLayerPrev,
    /// The comparison screen's faithfulness panel alone, or with the heatmaps.
    FaithToggle,
    /// The faithfulness numbers under the next removal strategy (knockout, mean_token,
    /// mean_frame) or the next deviation measure, where the file has several.
    FaithStrategyNext,
    FaithMeasureNext,
    // camera
    OverlayToggle,
    /// The next thing to lay over the frames: patch tokens, each method of image-space maps.
    OverlayNext,
    /// Each camera's map over its own maximum, or scaled by the camera's share.
    OverlayScale,
    // attention screens
    StackNext,
    LayerPrev,
    LayerNext,
    HeadPrev,
    HeadNext,
    /// The grid's selected map in the attention screen.
    OpenMap,
    // browser
    Up,
    Down,
    Open,
    Filter,
    SuccessFilter,
    // help
    ScrollUp,
    ScrollDown,
    // internal: not in a keymap file
    /// ctrl-c: quit from anywhere, at once.
    #[serde(skip)]
    QuitNow,
    /// A character typed into the browser's filter.
    #[serde(skip)]
    Type(char),
    /// Backspace in the filter.
    #[serde(skip)]
    Erase,
    /// Enter or Esc in the filter: typing ends.
    #[serde(skip)]
    EndTyping,
    /// A digit of a step to jump to.
    #[serde(skip)]
    Digit(u8),
    /// Enter after digits: jump.
    #[serde(skip)]
    JumpCommit,
    /// Backspace after digits.
    #[serde(skip)]
    JumpErase,
    /// A click on the scrubber or a heatmap column: the step, and the panel to focus.
    #[serde(skip)]
    ClickStep(usize, Option<Panel>),
    /// A click on a panel.
    #[serde(skip)]
    Focus(Panel),
    /// A click on a browser row (an index into the visible rows).
    #[serde(skip)]
    Select(usize),
    /// The relevancy parameters, all at once (`attnscope print --method --heads`).
    #[serde(skip)]
    SetParams(Params),
    /// Time passes: playback moves on, the status line expires, the open file is checked.
    #[serde(skip)]
    Tick(Instant),
    /// The terminal's new size (columns, rows).
    #[serde(skip)]
    Resize(u16, u16),
    /// A worker thread's answer (a timeline, its progress, a step's maps, a frame, ...).
    #[serde(skip)]
    Done(Answer),
    /// The save in flight answered: the files written, or why not.
    #[serde(skip)]
    Saved(Result<String, SaveError>),
}

/// A worker thread's answer, as [`Action::Done`] carries it. Answers compare by identity: an
/// answer is equal to itself only.
#[derive(Clone)]
pub struct Answer(Arc<Done>);

impl Answer {
    pub fn new(done: Done) -> Answer {
        Answer(Arc::new(done))
    }
    /// The answer itself (a copy only where the action was cloned).
    pub fn into_inner(self) -> Done {
        Arc::try_unwrap(self.0).unwrap_or_else(|shared| (*shared).clone())
    }
}

impl PartialEq for Answer {
    fn eq(&self, other: &Answer) -> bool {
        Arc::ptr_eq(&self.0, &other.0)
    }
}

impl Eq for Answer {}

impl std::fmt::Debug for Answer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Answer({} for {})", self.0.kind(), self.0.address())
    }
}

impl Action {
    /// Every action with the name the keymap file uses (serde's kebab-case names).
    pub const ALL: [(Action, &'static str); 60] = [
        (Action::Quit, "quit"),
        (Action::Back, "back"),
        (Action::Help, "help"),
        (Action::Save, "save"),
        (Action::Reload, "reload"),
        (Action::FocusNext, "focus-next"),
        (Action::FocusPrev, "focus-prev"),
        (Action::Browser, "browser"),
        (Action::Compare, "compare"),
        (Action::Attention, "attention"),
        (Action::Grid, "grid"),
        (Action::Pair, "pair"),
        (Action::RowsUp, "rows-up"),
        (Action::RowsDown, "rows-down"),
        (Action::StepPrev, "step-prev"),
        (Action::StepNext, "step-next"),
        (Action::StepBack10, "step-back10"),
        (Action::StepForward10, "step-forward10"),
        (Action::First, "first"),
        (Action::Last, "last"),
        (Action::PlayPause, "play-pause"),
        (Action::Faster, "faster"),
        (Action::Slower, "slower"),
        (Action::FirstSuccess, "first-success"),
        (Action::NextChange, "next-change"),
        (Action::PrevChange, "prev-change"),
        (Action::MethodNext, "method-next"),
        (Action::MethodPrev, "method-prev"),
        (Action::HeadsNext, "heads-next"),
        (Action::NormToggle, "norm-toggle"),
        (Action::BinToggle, "bin-toggle"),
        (Action::ExpandToggle, "expand-toggle"),
        (Action::SinksToggle, "sinks-toggle"),
        (Action::ReadoutNext, "readout-next"),
        (Action::ReadoutPrev, "readout-prev"),
        (Action::TargetNext, "target-next"),
        (Action::StartLayerNext, "start-layer-next"),
        (Action::StartLayerPrev, "start-layer-prev"),
        (Action::FusionNext, "fusion-next"),
        (Action::MethodLayerNext, "method-layer-next"),
        (Action::MethodLayerPrev, "method-layer-prev"),
        (Action::FaithToggle, "faith-toggle"),
        (Action::FaithStrategyNext, "faith-strategy-next"),
        (Action::FaithMeasureNext, "faith-measure-next"),
        (Action::OverlayToggle, "overlay-toggle"),
        (Action::OverlayNext, "overlay-next"),
        (Action::OverlayScale, "overlay-scale"),
        (Action::StackNext, "stack-next"),
        (Action::LayerPrev, "layer-prev"),
        (Action::LayerNext, "layer-next"),
        (Action::HeadPrev, "head-prev"),
        (Action::HeadNext, "head-next"),
        (Action::OpenMap, "open-map"),
        (Action::Up, "up"),
        (Action::Down, "down"),
        (Action::Open, "open"),
        (Action::Filter, "filter"),
        (Action::SuccessFilter, "success-filter"),
        (Action::ScrollUp, "scroll-up"),
        (Action::ScrollDown, "scroll-down"),
    ];
    /// The name the keymap file uses.
    pub fn name(&self) -> &'static str {
        Action::ALL
            .iter()
            .find(|(a, _)| a == self)
            .map(|(_, n)| *n)
            .unwrap_or("")
    }
    pub fn parse(s: &str) -> Option<Action> {
        Action::ALL
            .iter()
            .find(|(_, n)| *n == s)
            .map(|(a, _)| a.clone())
    }
    /// The other direction of a pair the key bar shows as one entry (`←/→ step`).
    pub fn pair(&self) -> Option<Action> {
        match self {
            Action::StepPrev => Some(Action::StepNext),
            Action::ScrollUp => Some(Action::ScrollDown),
            Action::NextChange => Some(Action::PrevChange),
            _ => None,
        }
    }
}
