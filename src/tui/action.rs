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
    /// The name the keymap file uses.
    pub fn name(self) -> String {
        serde_json::to_value(self)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_default()
    }
    pub fn parse(s: &str) -> Option<Action> {
        serde_json::from_value(serde_json::Value::String(s.to_string())).ok()
    }
}
