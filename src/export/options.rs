//! What an export is asked for: its formats, the options the terminal app holds, and where a
//! long export is.

use crate::analysis::views::AttentionChoice;
use crate::analysis::Normalisation;
use crate::relevancy::Params;

use super::animation;
use super::ramp::{self, Ramp};
use super::DEFAULT_FRAME_MAP;

/// Which files a figure is written as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FigureFormat {
    #[default]
    Png,
    Svg,
    Both,
}

impl std::fmt::Display for FigureFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FigureFormat {
    pub const ALL: [FigureFormat; 3] = [FigureFormat::Png, FigureFormat::Svg, FigureFormat::Both];
    pub fn name(self) -> &'static str {
        match self {
            FigureFormat::Png => "png",
            FigureFormat::Svg => "svg",
            FigureFormat::Both => "both",
        }
    }
    pub fn parse(s: &str) -> Option<FigureFormat> {
        FigureFormat::ALL.into_iter().find(|f| f.name() == s)
    }
    pub(super) fn png(self) -> bool {
        matches!(self, FigureFormat::Png | FigureFormat::Both)
    }
    pub(super) fn svg(self) -> bool {
        matches!(self, FigureFormat::Svg | FigureFormat::Both)
    }
}

/// What `export --format` writes: figures per step, or one animation of every step asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExportFormat {
    Figures(FigureFormat),
    Animation(animation::AnimationFormat),
}

impl std::fmt::Display for ExportFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl ExportFormat {
    pub const ALL: [ExportFormat; 5] = [
        ExportFormat::Figures(FigureFormat::Png),
        ExportFormat::Figures(FigureFormat::Svg),
        ExportFormat::Figures(FigureFormat::Both),
        ExportFormat::Animation(animation::AnimationFormat::Gif),
        ExportFormat::Animation(animation::AnimationFormat::Mp4),
    ];
    pub fn name(self) -> &'static str {
        match self {
            ExportFormat::Figures(f) => f.name(),
            ExportFormat::Animation(a) => a.name(),
        }
    }
    pub fn parse(s: &str) -> Option<ExportFormat> {
        ExportFormat::ALL.into_iter().find(|f| f.name() == s)
    }
}

/// What to export: the relevancy parameters and the screens' choices, as the terminal app holds
/// them.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportOptions {
    /// Method, head weighting, fusion, start layer and layer of the relevancy figures.
    pub params: Params,
    /// The target of the share plot and the frame overlay (a heatmap is drawn for it too
    /// when it is not one of the two main targets). `None`: the first target.
    pub target: Option<String>,
    /// The layer and head of the attention figures.
    pub attention: AttentionChoice,
    /// How the heatmaps are normalised (the terminal app's default: per step).
    pub norm: Normalisation,
    pub format: FigureFormat,
    pub ramp: Ramp,
    /// The image-space map (a `steps/spatial/<method>` method) an animation lays over its
    /// camera frames where the file holds it for the chosen target; elsewhere, or with `None`,
    /// the frame carries the patch overlay (patch tokens) or nothing.
    pub frame_map: Option<String>,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            params: Params::default(),
            target: None,
            attention: AttentionChoice::default(),
            norm: Normalisation::PerStep,
            format: FigureFormat::Png,
            ramp: ramp::VIRIDIS,
            frame_map: Some(DEFAULT_FRAME_MAP.to_string()),
        }
    }
}

/// Where a long export is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress<'a> {
    /// Computing the timeline of a target: `done` of `total` steps.
    Timeline {
        target: &'a str,
        done: usize,
        total: usize,
    },
    /// Writing the files of `done` of `total` steps.
    Step { done: usize, total: usize },
    /// A file of `step` that the episode cannot serve and that was not written: `what` (the
    /// figure), `why` (e.g. a reduced recording's step without its full tensors, FORMAT.md
    /// "Reduced steps").
    NotExported {
        step: usize,
        what: &'a str,
        why: &'a str,
    },
}
