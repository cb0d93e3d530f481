//! PNG, SVG and text renderings of the view models the inspector's screens draw, for scripts
//! and papers.
//!
//! Every figure is drawn from a view model of [`crate::analysis::views`] (heatmap, share lines,
//! patch overlay, attention matrix) and the step files from a [`StepReport`]: a figure and the
//! terminal app's screen never disagree. Library code: it prints nothing and returns the paths it wrote. The terminal app
//! calls [`export_step`] for its `s` key; the `export` command calls [`export_steps`].
//!
//! Files, named after what they show and the step (`step` zero-padded to at least 4 digits):
//!
//! | file | what |
//! | --- | --- |
//! | `heatmap_<key>_stepNNNN.png` | relevancy, tokens x steps, for each main target |
//! | `modality_<key>_stepNNNN.png` | the share plot: the share of each input group over steps |
//! | `proprio_stepNNNN.png`, `action_stepNNNN.png` | a line per dimension |
//! | `action_chunk_stepNNNN.png` | the chunk predicted at the step, a line per dimension over k |
//! | `frame_<camera>_stepNNNN.png` | the camera frame, upright, scaled up, patch overlay |
//! | `attention_layer<K>_head<H or mean>_stepNNNN.png` | one layer's attention, N x N |
//! | `attention_<stack>_layer<K>_head<H>_stepNNNN.png` | the same per stack of an encoder-decoder (`encoder`, `decoder`, `cross`) |
//! | `stepNNNN.txt`, `stepNNNN.json` | metadata, goal status, readout rows of every target and method (one [`StepReport`], twice) |
//! | `animation_<key>_stepAAAA-BBBB.gif` (or `.mp4`) | [`animation`]: a frame per step of the cameras, the heatmaps and the share plot |
//!
//! `<key>` is `<target>_<method>` for gradient methods (`action_chefer_mean` for chefer, with
//! its head weighting) and `<method>` for raw and rollout, which use no target. With
//! [`FigureFormat::Svg`] or [`FigureFormat::Both`], each figure but the raster frames is written as SVG too.
//!
//! The files of this module: `options` (formats, [`ExportOptions`], [`Progress`]), `error`,
//! `names` (every file stem), `make` (a figure made from each view model), [`figure`] (the
//! figures as data, and how each draws), `write` (PNG/SVG), `steps` (the request checked, the
//! timelines, each step's files); [`animation`] composes a frame per step from the same
//! figures.

pub mod animation;
pub mod ansi;
mod error;
pub mod figure;
pub mod font;
mod make;
mod names;
mod options;
pub mod ramp;
mod steps;
mod write;

pub use crate::analysis::request::DEFAULT_FRAME_MAP;
pub use error::ExportError;
pub use make::{
    attention_figure, chunk_figure, faithfulness_figure, frame_figure, heatmap_figure,
    series_figure, share_figure, spatial_frame_figure,
};
pub use names::{attention_stem, heatmap_stem, relevancy_key, spatial_stem, step_part};
pub use options::{ExportFormat, ExportOptions, FigureFormat, Progress};
pub use steps::{check, chosen_target, export_step, export_steps, heatmap_targets};
pub use write::write_figure;

pub(crate) use make::share_lines;
pub(crate) use names::figure_name;
pub(crate) use steps::{chosen_timeline, timelines};
pub(crate) use write::create_dir;
