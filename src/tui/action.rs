//! What a key can do: one serde enum the keymap file names (kebab-case).

use serde::{Deserialize, Serialize};

/// Everything the app does in response to input. The keymap file names these, e.g.
/// `step-next = ["right", "l"]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Action {
    // global
    Quit,
    /// Close a popup, leave a sub-view, clear a filter; quit at the top.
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
    // relevancy
    MethodNext,
    MethodPrev,
    HeadsNext,
    NormToggle,
    BinToggle,
    ExpandToggle,
    TargetNext,
    // camera
    OverlayToggle,
    // attention view
    LayerPrev,
    LayerNext,
    HeadPrev,
    HeadNext,
    // browser
    Up,
    Down,
    Open,
    Filter,
    SuccessFilter,
    // help
    ScrollUp,
    ScrollDown,
}

impl Action {
    /// Every action with the name the keymap file uses (serde's kebab-case names).
    pub const ALL: [(Action, &'static str); 39] = [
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
        (Action::StepPrev, "step-prev"),
        (Action::StepNext, "step-next"),
        (Action::StepBack10, "step-back10"),
        (Action::StepForward10, "step-forward10"),
        (Action::First, "first"),
        (Action::Last, "last"),
        (Action::PlayPause, "play-pause"),
        (Action::Faster, "faster"),
        (Action::Slower, "slower"),
        (Action::MethodNext, "method-next"),
        (Action::MethodPrev, "method-prev"),
        (Action::HeadsNext, "heads-next"),
        (Action::NormToggle, "norm-toggle"),
        (Action::BinToggle, "bin-toggle"),
        (Action::ExpandToggle, "expand-toggle"),
        (Action::TargetNext, "target-next"),
        (Action::OverlayToggle, "overlay-toggle"),
        (Action::LayerPrev, "layer-prev"),
        (Action::LayerNext, "layer-next"),
        (Action::HeadPrev, "head-prev"),
        (Action::HeadNext, "head-next"),
        (Action::Up, "up"),
        (Action::Down, "down"),
        (Action::Open, "open"),
        (Action::Filter, "filter"),
        (Action::SuccessFilter, "success-filter"),
        (Action::ScrollUp, "scroll-up"),
        (Action::ScrollDown, "scroll-down"),
    ];
    /// The name the keymap file uses.
    pub fn name(self) -> &'static str {
        Action::ALL
            .iter()
            .find(|(a, _)| *a == self)
            .map(|(_, n)| *n)
            .unwrap_or("")
    }
    pub fn parse(s: &str) -> Option<Action> {
        Action::ALL.iter().find(|(_, n)| *n == s).map(|(a, _)| *a)
    }
}
