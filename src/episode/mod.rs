//! The data model and where it comes from.
//!
//! An [`Episode`] knows its metadata, tokens, number of steps, targets, series and cameras from
//! the moment it is opened (metadata only); one step's tensors, one frame or one series are read
//! on demand through its [`Source`]. One module per kind of source:
//!
//! - [`hdf5file`]: the HDF5 episode format of FORMAT.md;
//! - [`pickle`]: a pickle machine that never executes anything, and [`pytree`], the episode
//!   format over the decoded tree;
//! - [`libero`]: LIBERO / robomimic demonstration files (`FILE#demo_<i>`);
//! - [`bakudata`]: BAKU's LIBERO data pickles (`FILE.pkl#demo_<i>`);
//! - [`lerobot`]: LeRobot datasets, v2.0 to v3.0 (`ROOT#episode_<i>`), their video decoded in
//!   Rust;
//! - [`catalog`]: a directory, recursively, as a list of episodes.
//!
//! The model itself is in `model` (what an episode is), `step` (a step's tensors, a block of
//! steps) and `source` (the [`Source`] trait); opening an address in `open`, telling a file's
//! kind by its bytes in `sniff`. Readers know nothing of relevancy or the terminal.

pub mod bakudata;
pub mod catalog;
pub mod checks;
pub mod chunks;
pub mod error;
pub mod format;
pub mod hdf5file;
pub mod lerobot;
pub mod libero;
pub mod limits;
mod model;
mod open;
pub mod pickle;
pub mod pytree;
mod sniff;
mod source;
mod step;
pub mod tree;
mod vfd;
pub mod writer;

use std::path::PathBuf;
use std::sync::Arc;

use ndarray::{Array2, ArrayD};

pub use error::EpisodeError;
/// The faithfulness group's reader (FORMAT.md `/faithfulness`): its metadata and one selection's arrays.
pub use format::faithfulness as faithgroup;
pub use model::{
    Camera, DecoderTokens, ExtraReadouts, FaithAxis, FaithMeans, FaithSel, Faithfulness, Frame,
    Kind, LayerTokens, Layout, LoadReadout, MetaValue, Modality, Origin, Precomputed, ReadoutRows,
    Reduced, ReducedRows, Series, SeriesInfo, SpatialMap, Target, Tokens,
};
pub use open::{open, open_one, split_address, stamp, Stamp};
pub use sniff::{sniff, FileKind};
pub use source::{read_steps_each, Source};
pub use step::{
    pack_cols, pack_layers, BlockData, Floats, StepAttn, StepBlock, StepLayers, StepRef,
    StepTensors,
};

/// One episode: what it is, from metadata only, and a source for the rest.
#[derive(Debug, Clone)]
pub struct Episode {
    /// The file.
    pub path: PathBuf,
    /// How the user addresses it: the path, with `#demo_<i>` for a demonstration.
    pub address: String,
    pub kind: Kind,
    pub file_size: u64,
    /// `/meta` attrs in file order, the known ones and any other.
    pub meta: Vec<(String, MetaValue)>,
    /// `None` for sources without attention (LIBERO demonstrations).
    pub tokens: Option<Tokens>,
    pub decoder_tokens: Option<DecoderTokens>,
    pub layout: Option<Layout>,
    /// In the order of `/steps/grad` attr `targets`, or by name.
    pub targets: Vec<Target>,
    pub steps: usize,
    /// The environment step of each recorded step.
    pub t: Vec<i64>,
    /// Valid tokens per step, where it varies (the rest are padding at the end).
    pub n_tokens: Option<Vec<usize>>,
    /// Which tokens exist at each step, [T, N], where that varies other than at the end
    /// (`steps/token_mask`: BAKU's history window filling up).
    pub token_mask: Option<ndarray::Array2<bool>>,
    pub series: Vec<SeriesInfo>,
    pub cameras: Vec<Camera>,
    /// Names under `/steps/relevancy`.
    pub precomputed: Vec<String>,
    /// The image-space maps under `/steps/spatial` (FORMAT.md): per method, target and camera.
    pub spatial: Vec<SpatialMap>,
    /// The faithfulness evaluation (`/faithfulness`), where the file has one.
    pub faithfulness: Option<Faithfulness>,
    /// Targets with a FiLM attribution (`/steps/film/<target>`).
    pub film: Vec<String>,
    /// The recorder's per-layer, per-token reductions (`/steps/layer_tokens`), where recorded.
    pub layer_tokens: Option<LayerTokens>,
    /// The replay's attributions (`/attribution/<method>/<target>`): per method, its targets.
    pub attributions: Vec<(String, Vec<String>)>,
    /// Goal achieved after each step, where the file says.
    pub success: Option<Vec<bool>>,
    /// Why the recording stops short, where it does: its writer never closed it (killed, or
    /// still writing), or closed it after an exception; `None` for a finished one.
    pub incomplete: Option<Incomplete>,
    /// A reduced recording's rows (`steps/reduced`), where the file has them.
    pub reduced: Option<Reduced>,
    /// The steps whose full tensors the file keeps, where it does not keep every step's
    /// (`steps/kept`; empty: none, a file of reduced rows alone). `None`: every step's.
    pub kept: Option<Vec<usize>>,
    pub source: Arc<dyn Source>,
}

/// A recording that did not finish (FORMAT.md, "Recordings that stopped"): what the file says
/// of it and what reading it found.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Incomplete {
    /// The writer's own words (`/meta` attr `stopped`): the exception that ended the episode.
    /// `None`: the writer did not close the file.
    pub stopped: Option<String>,
    /// The last step the writer said it wrote (`/meta` attr `last_step`).
    pub last_step: Option<i64>,
    /// The process that wrote the file, where the file names it (root attrs `writer_*`).
    pub writer: Option<Writer>,
    /// A dataset that holds more steps than the episode's whole ones (a step the writer had
    /// begun): its path and its length along T. The longest such.
    pub partial: Option<(String, usize)>,
    /// The file is shorter than its HDF5 superblock says: (its bytes, the bytes it says).
    pub cut: Option<(u64, u64)>,
    /// The targets' warnings were worked out here, from the steps there are: the writer never
    /// wrote them.
    pub warnings_recomputed: bool,
    /// The writer closed the file (attr `complete` true, or `stopped` written): what is missing
    /// was lost after (the file cut short).
    pub closed: bool,
}

/// The process that writes (or wrote) a file.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Writer {
    pub host: String,
    pub pid: i64,
    /// Whether it still runs, as far as this machine can tell.
    pub state: WriterState,
}

/// Whether the writer of a file still runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum WriterState {
    /// On this machine, and still there (the same process: its boot and start time match).
    Running,
    /// On this machine, and gone.
    Gone,
    /// On another machine: not known here.
    Elsewhere,
}

impl Incomplete {
    /// Whether the file is still being written: its writer runs (on this machine) and has not
    /// said it stopped.
    pub fn is_live(&self) -> bool {
        self.stopped.is_none()
            && self
                .writer
                .as_ref()
                .is_some_and(|w| w.state == WriterState::Running)
    }

    /// Why the steps stop, in a few words: the writer's exception, or what became of it.
    pub fn reason(&self) -> String {
        let mut parts = Vec::new();
        match (&self.stopped, &self.writer) {
            (Some(s), _) => parts.push(s.clone()),
            (None, Some(w)) if w.state == WriterState::Running => {
                parts.push(format!("still being written (pid {} on {})", w.pid, w.host))
            }
            _ if self.closed => {}
            (None, Some(w)) if w.state == WriterState::Elsewhere => parts.push(format!(
                "the writer did not close the file (pid {} on {}: another machine, where it may \
                 still be writing)",
                w.pid, w.host
            )),
            (None, _) => parts.push("the writer did not close the file".to_string()),
        }
        if let Some((have, want)) = self.cut {
            parts.push(format!(
                "the file is cut short ({have} of the {want} bytes its header says)"
            ));
        }
        if parts.is_empty() {
            parts.push("the file holds fewer steps than were written".into());
        }
        parts.join("; ")
    }
}

impl Episode {
    /// A metadata value by key.
    pub fn meta(&self, key: &str) -> Option<&MetaValue> {
        self.meta.iter().find(|(k, _)| k == key).map(|(_, v)| v)
    }
    /// A metadata string by key (numbers are formatted).
    pub fn meta_str(&self, key: &str) -> Option<String> {
        self.meta(key).map(|v| v.to_string())
    }
    pub fn task_name(&self) -> Option<String> {
        self.meta_str("task_name")
    }
    pub fn language_instruction(&self) -> Option<String> {
        self.meta_str("language_instruction")
    }
    /// Whether the recording finished (FORMAT.md: `/meta` attr `complete`, true or absent).
    pub fn is_complete(&self) -> bool {
        self.incomplete.is_none()
    }
    /// Whether a writer is still adding steps to the file.
    pub fn is_live(&self) -> bool {
        self.incomplete.as_ref().is_some_and(Incomplete::is_live)
    }
    /// A recording's writer marked gone where its process no longer runs (asked of the system
    /// now); whether it was.
    pub fn notice_writer_gone(&mut self) -> bool {
        let Some(w) = self.incomplete.as_mut().and_then(|i| i.writer.as_mut()) else {
            return false;
        };
        if writer::state(&w.host, w.pid, None, None) == WriterState::Running {
            return false;
        }
        w.state = WriterState::Gone;
        true
    }
    /// Whether the goal was reached at any step (`None` where the file does not say).
    pub fn succeeded(&self) -> Option<bool> {
        self.success.as_ref().map(|s| s.iter().any(|&b| b))
    }
    /// The first step after which the goal was achieved.
    pub fn first_success(&self) -> Option<usize> {
        self.success
            .as_ref()
            .and_then(|s| s.iter().position(|&b| b))
    }
    /// The targets' names, comma-separated, or `none` (for messages).
    pub fn target_names(&self) -> String {
        if self.targets.is_empty() {
            return "none".to_string();
        }
        let names: Vec<&str> = self.targets.iter().map(|t| t.name.as_str()).collect();
        names.join(", ")
    }
    /// Whether token `i` exists at `step` (not padding, not masked out).
    pub fn has_token(&self, step: usize, i: usize) -> bool {
        let within = self
            .n_tokens
            .as_ref()
            .and_then(|v| v.get(step))
            .is_none_or(|&n| i < n);
        let unmasked = self
            .token_mask
            .as_ref()
            .and_then(|m| m.get([step, i]).copied())
            .unwrap_or(true);
        within && unmasked
    }
    /// Whether some token is absent at some step.
    pub fn tokens_vary(&self) -> bool {
        self.n_tokens.is_some() || self.token_mask.is_some()
    }
    pub fn target(&self, name: &str) -> Option<&Target> {
        self.targets.iter().find(|t| t.name == name)
    }
    pub fn series_info(&self, name: &str) -> Option<&SeriesInfo> {
        self.series.iter().find(|s| s.name == name)
    }
    pub fn camera(&self, name: &str) -> Option<&Camera> {
        self.cameras.iter().find(|c| c.name == name)
    }
    pub fn read_step(
        &self,
        step: usize,
        target: Option<&str>,
    ) -> Result<StepTensors, EpisodeError> {
        if step >= self.steps {
            return Err(EpisodeError::StepOutOfRange {
                address: self.address.clone(),
                step,
                steps: self.steps,
            });
        }
        self.need_full(step)?;
        self.source.read_step(step, target)
    }
    /// Step `step` to be read a run of layers at a time, with `target`'s gradient: where the
    /// source reads parts of steps (HDF5 files whose chunks hold a layer or a few, or whole
    /// unfiltered steps) and the step is stored as a single-stream model's. `Ok(None)`: read it
    /// whole ([`Episode::read_steps`]).
    pub fn step_layers(
        &self,
        step: usize,
        target: Option<&str>,
    ) -> Result<Option<StepLayers>, EpisodeError> {
        if step >= self.steps || !self.has_full(step) {
            return Ok(None);
        }
        self.source.step_layers(step, target)
    }
    /// Whether the file keeps the full tensors of `step` (a reduced recording keeps some, or
    /// none).
    pub fn has_full(&self, step: usize) -> bool {
        self.kept
            .as_ref()
            .is_none_or(|k| k.binary_search(&step).is_ok())
    }
    /// Which steps keep their full tensors, in words: `every step`, `none: the file holds its
    /// reduced rows only`, `steps 0, 10, 20, ... (30 of 300)`.
    pub fn kept_words(&self) -> String {
        match &self.kept {
            None => "every step".into(),
            Some(k) if k.is_empty() => "none: the file holds reduced rows only".into(),
            Some(k) => {
                let shown: Vec<String> = k.iter().take(4).map(|s| s.to_string()).collect();
                let more = if k.len() > 4 { ", ..." } else { "" };
                format!(
                    "the file keeps them at steps {}{more} ({} of {})",
                    shown.join(", "),
                    k.len(),
                    self.steps
                )
            }
        }
    }
    /// That `steps` (asked for, none of them keeping its full tensors) have no full tensors, in
    /// words that agree with what the file keeps: `the file keeps no full tensors (it holds
    /// reduced rows only)`, or `step 3 keeps no full tensors (the file keeps them at steps 0,
    /// 10 (2 of 20))`, or `the 5 steps asked for (1 to 9) keep no full tensors (...)`.
    pub fn no_full_words(&self, steps: &[usize]) -> String {
        match &self.kept {
            Some(k) if k.is_empty() => {
                "the file keeps no full tensors (it holds reduced rows only)".into()
            }
            _ => {
                let which = match steps {
                    [s] => format!("step {s} keeps"),
                    [first, .., last] => {
                        format!(
                            "the {} steps asked for ({first} to {last}) keep",
                            steps.len()
                        )
                    }
                    [] => "no step asked for keeps".into(),
                };
                format!("{which} no full tensors ({})", self.kept_words())
            }
        }
    }
    fn need_full(&self, step: usize) -> Result<(), EpisodeError> {
        if self.has_full(step) {
            return Ok(());
        }
        Err(EpisodeError::NotKept {
            address: self.address.clone(),
            step,
            kept: self.kept_words(),
        })
    }
    /// A dataset of `steps/reduced` whole, in its own width: (values, shape).
    pub fn read_reduced(&self, path: &str) -> Result<(Floats, Vec<usize>), EpisodeError> {
        self.source.read_reduced(path)
    }
    /// One step of a dataset of `steps/reduced`, as f64.
    pub fn read_reduced_step(&self, path: &str, step: usize) -> Result<ArrayD<f64>, EpisodeError> {
        if step >= self.steps {
            return Err(EpisodeError::StepOutOfRange {
                address: self.address.clone(),
                step,
                steps: self.steps,
            });
        }
        self.source.read_reduced_step(path, step)
    }
    /// Steps `steps` at once, with the gradient of each of `targets`.
    pub fn read_steps(
        &self,
        steps: std::ops::Range<usize>,
        targets: &[&str],
    ) -> Result<StepBlock, EpisodeError> {
        if steps.end > self.steps {
            return Err(EpisodeError::StepOutOfRange {
                address: self.address.clone(),
                step: steps.end.saturating_sub(1).max(steps.start),
                steps: self.steps,
            });
        }
        for s in steps.clone() {
            self.need_full(s)?;
        }
        self.source.read_steps(steps, targets)
    }
    /// Closes the file (and drops its caches) until the next read: an episode whose work is
    /// done holds nothing open.
    pub fn release(&self) {
        self.source.close();
    }
    pub fn read_frame(&self, camera: &str, step: usize) -> Result<Frame, EpisodeError> {
        if step >= self.steps {
            return Err(EpisodeError::StepOutOfRange {
                address: self.address.clone(),
                step,
                steps: self.steps,
            });
        }
        self.source.read_frame(camera, step)
    }
    pub fn read_series(&self, name: &str) -> Result<Series, EpisodeError> {
        self.source.read_series(name)
    }
    pub fn read_precomputed(&self, name: &str) -> Result<Precomputed, EpisodeError> {
        self.source.read_precomputed(name)
    }
    /// A dataset of the additive groups a viewer reads whole: `faithfulness/`, `attribution/`,
    /// `steps/film/`, the recorder's reductions (`steps/layer_tokens/`) and the recorded action
    /// a version 1 faithfulness group's measures are derived from (`steps/inputs/_action`).
    pub fn read_array(&self, path: &str) -> Result<ArrayD<f64>, EpisodeError> {
        let whole = [
            "faithfulness/",
            "attribution/",
            "steps/film/",
            "steps/layer_tokens/",
        ];
        if !(whole.iter().any(|p| path.starts_with(p)) || path == "steps/inputs/_action") {
            return Err(EpisodeError::BadAddress {
                address: self.address.clone(),
                reason: format!(
                    "'{path}' is not a faithfulness, attribution, FiLM or reduction dataset"
                ),
            });
        }
        self.source.read_array(path)
    }
    /// The image-space maps of a camera (every method and target).
    pub fn spatial_of<'a>(&'a self, camera: &'a str) -> impl Iterator<Item = &'a SpatialMap> {
        self.spatial.iter().filter(move |m| m.camera == camera)
    }
    /// The image-space map of `method`, `target` and `camera`, if the file has it.
    pub fn spatial_map(&self, method: &str, target: &str, camera: &str) -> Option<&SpatialMap> {
        self.spatial
            .iter()
            .find(|m| m.method == method && m.target == target && m.camera == camera)
    }
    /// One step of an image-space map, [h, w], upright.
    pub fn read_spatial(&self, map: &SpatialMap, step: usize) -> Result<Array2<f64>, EpisodeError> {
        if step >= self.steps {
            return Err(EpisodeError::StepOutOfRange {
                address: self.address.clone(),
                step,
                steps: self.steps,
            });
        }
        self.source.read_spatial(map, step)
    }
}

/// A name that lives as long as the program (a precomputed map's, so that a relevancy method
/// can name it and stay `Copy`): each distinct name is stored once.
pub fn intern(name: &str) -> &'static str {
    use std::collections::HashSet;
    use std::sync::{Mutex, OnceLock};
    static NAMES: OnceLock<Mutex<HashSet<&'static str>>> = OnceLock::new();
    let mut set = match NAMES.get_or_init(Default::default).lock() {
        Ok(s) => s,
        Err(poisoned) => poisoned.into_inner(),
    };
    if let Some(&s) = set.get(name) {
        return s;
    }
    let s: &'static str = Box::leak(name.to_string().into_boxed_str());
    set.insert(s);
    s
}
