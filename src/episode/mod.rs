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
//! - [`catalog`]: a directory, recursively, as a list of episodes.
//!
//! Readers know nothing of relevancy or the terminal.

pub mod bakudata;
pub mod catalog;
pub mod chunks;
pub mod error;
pub mod format;
pub mod hdf5file;
pub mod libero;
pub mod limits;
pub mod pickle;
pub mod pytree;
pub mod tree;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use ndarray::{Array2, Array3, Array4, ArrayD, ArrayView4};

pub use error::EpisodeError;

/// What kind of file an episode came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Kind {
    /// An attnscope episode file (HDF5 or pickle).
    Episode,
    /// One `data/demo_<i>` of a LIBERO / robomimic demonstration file.
    LiberoDemo,
    /// One demonstration of a BAKU data pickle (`generate_libero.py`), `FILE.pkl#demo_<i>`.
    BakuDemo,
}

impl Kind {
    pub fn as_str(self) -> &'static str {
        match self {
            Kind::Episode => "episode",
            Kind::LiberoDemo => "libero-demo",
            Kind::BakuDemo => "baku-demo",
        }
    }
}

/// A metadata value, as stored in an attribute.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(untagged)]
pub enum MetaValue {
    Str(String),
    Int(i64),
    Float(f64),
    Bool(bool),
    /// Anything else (arrays of numbers or strings), shown verbatim.
    Other(String),
}

impl std::fmt::Display for MetaValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            MetaValue::Str(s) | MetaValue::Other(s) => f.write_str(s),
            MetaValue::Int(i) => write!(f, "{i}"),
            MetaValue::Float(x) => write!(f, "{x}"),
            MetaValue::Bool(b) => write!(f, "{b}"),
        }
    }
}

/// The input modality of a token (FORMAT.md `/tokens/modality`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Modality {
    Lang,
    Image,
    Proprio,
    Action,
    Other,
}

impl Modality {
    pub fn parse(s: &str) -> Option<Modality> {
        Some(match s {
            "lang" => Modality::Lang,
            "image" => Modality::Image,
            "proprio" => Modality::Proprio,
            "action" => Modality::Action,
            "other" => Modality::Other,
            _ => return None,
        })
    }
    pub fn as_str(self) -> &'static str {
        match self {
            Modality::Lang => "lang",
            Modality::Image => "image",
            Modality::Proprio => "proprio",
            Modality::Action => "action",
            Modality::Other => "other",
        }
    }
}

/// The N tokens of the attention sequence (`/tokens`).
#[derive(Debug, Clone, PartialEq)]
pub struct Tokens {
    pub label: Vec<String>,
    pub modality: Vec<Modality>,
    /// The camera an image token comes from, `""` otherwise.
    pub camera: Vec<String>,
    /// (row, col) in the camera's patch grid, `None` for non-patch tokens.
    pub patch: Vec<Option<(usize, usize)>>,
    pub patch_grid: Option<(usize, usize)>,
    pub step_offset: Vec<i64>,
    /// The token whose row is explained.
    pub readout: usize,
    /// `causal`, `none`, or absent.
    pub mask: Option<String>,
}

impl Tokens {
    pub fn len(&self) -> usize {
        self.label.len()
    }
    pub fn is_empty(&self) -> bool {
        self.label.is_empty()
    }
}

/// The decoder queries of an encoder-decoder model (`/tokens/decoder`).
#[derive(Debug, Clone, PartialEq)]
pub struct DecoderTokens {
    pub label: Vec<String>,
    pub readout: usize,
}

/// The shape of the attention an episode carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// `steps/attn/self` [T, L, H, N, N].
    SelfAttn {
        layers: usize,
        heads: usize,
        n: usize,
    },
    /// `steps/attn/encoder` [T, Le, H, N, N], `decoder` [T, Ld, H, Q, Q], `cross` [T, Ld, H, Q, N].
    EncDec {
        enc_layers: usize,
        dec_layers: usize,
        heads: usize,
        n: usize,
        q: usize,
    },
}

impl Layout {
    /// The number of layers (encoder + decoder for an encoder-decoder model).
    pub fn layers(&self) -> usize {
        match *self {
            Layout::SelfAttn { layers, .. } => layers,
            Layout::EncDec {
                enc_layers,
                dec_layers,
                ..
            } => enc_layers + dec_layers,
        }
    }
    pub fn heads(&self) -> usize {
        match *self {
            Layout::SelfAttn { heads, .. } | Layout::EncDec { heads, .. } => heads,
        }
    }
}

/// A scalar target whose gradient with respect to the attention was recorded.
#[derive(Debug, Clone, PartialEq)]
pub struct Target {
    pub name: String,
    pub description: Option<String>,
    /// The recorder's word that the target is degenerate over the episode (constant, or its
    /// gradients far below another target's): attr `warning` of its group.
    pub warning: Option<String>,
}

/// Where a camera's row 0 is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Origin {
    Upper,
    Lower,
}

/// A camera with frames under `/frames/<name>`.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub name: String,
    pub height: usize,
    pub width: usize,
    /// 3 for RGB, 1 for greyscale.
    pub channels: usize,
    pub origin: Origin,
}

/// A per-step series: `[T, D]` numbers with a name per column, or `[T, K, D]` (a chunk of `K`
/// rows per step: `action_chunk`).
#[derive(Debug, Clone, PartialEq)]
pub struct SeriesInfo {
    /// `proprio`, `action`, `action_features`, `reward`, `success`, `action_chunk`,
    /// `target/<name>` (a target's value), ...
    pub name: String,
    /// Columns per row.
    pub width: usize,
    /// Rows per step: 1, or the `K` of a chunk.
    pub rows: usize,
    /// Column names from the file (attr `names`), or `name[i]` where the file has none.
    pub columns: Vec<String>,
}

impl SeriesInfo {
    /// A plain `[T, D]` series.
    pub fn plain(name: impl Into<String>, columns: Vec<String>) -> SeriesInfo {
        SeriesInfo {
            name: name.into(),
            width: columns.len(),
            rows: 1,
            columns,
        }
    }
}

/// A series read whole: `data[t, d]` (`data[t, k * width + d]` for a chunk).
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub info: SeriesInfo,
    pub data: Array2<f64>,
}

/// One frame, upright (row 0 at the top), `[H, W, C]` with C = 1 or 3.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub camera: String,
    pub step: usize,
    pub pixels: Array3<u8>,
}

/// The attention (or its gradient) of one step, in the layout of the episode, as f64.
#[derive(Debug, Clone, PartialEq)]
pub enum StepAttn {
    /// [L, H, N, N]
    SelfAttn(Array4<f64>),
    /// [Le, H, N, N], [Ld, H, Q, Q], [Ld, H, Q, N]
    EncDec {
        encoder: Array4<f64>,
        decoder: Array4<f64>,
        cross: Array4<f64>,
    },
}

/// One step's tensors: the attention, and the gradient of the requested target.
#[derive(Debug, Clone, PartialEq)]
pub struct StepTensors {
    pub step: usize,
    /// The number of valid tokens at this step (`n_tokens`; N where the file has none). The
    /// arrays are already cut to it: padding never leaves the reader.
    pub n_tokens: usize,
    /// The tokens this step has, where some are absent in between (`token_mask`): the arrays
    /// still hold every token (zeros at the absent ones), and relevancy is computed over these.
    pub present: Option<Vec<usize>>,
    pub attn: StepAttn,
    pub grad: Option<StepAttn>,
}

/// Floats in the width the file stores them: float16 and float32 as f32 (float16 widened
/// exactly), float64 as f64.
#[derive(Debug, Clone, PartialEq)]
pub enum Floats {
    F32(Vec<f32>),
    F64(Vec<f64>),
}

impl Floats {
    pub fn len(&self) -> usize {
        match self {
            Floats::F32(v) => v.len(),
            Floats::F64(v) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Several consecutive steps read at once: `start..start + n_tokens.len()`.
#[derive(Debug, Clone, PartialEq)]
pub struct StepBlock {
    pub start: usize,
    /// The valid tokens of each step (N where the file has no `n_tokens`).
    pub n_tokens: Vec<usize>,
    /// The tokens each step has, where some are absent in between (`token_mask`): as
    /// [`StepTensors::present`].
    pub present: Vec<Option<Vec<usize>>>,
    pub data: BlockData,
}

/// The tensors of a [`StepBlock`].
#[derive(Debug, Clone, PartialEq)]
pub enum BlockData {
    /// A single-stream model: `attn` [B, L, H, N, N] and the gradient of each target asked
    /// for, in that order, of the same shape; `shape` is [L, H, N, N]. Not cut to
    /// `n_tokens`: [`StepBlock::step`] cuts.
    SelfAttn {
        shape: [usize; 4],
        attn: Floats,
        grads: Vec<Floats>,
    },
    /// Any other layout, step by step as f64, already cut: `grads[target][step]`.
    Steps {
        attn: Vec<StepAttn>,
        grads: Vec<Vec<StepAttn>>,
    },
}

/// One step of a [`StepBlock`], with the gradient of one target (or none), cut to its valid
/// tokens.
#[derive(Debug, Clone)]
pub enum StepRef<'a> {
    F32(ArrayView4<'a, f32>, Option<ArrayView4<'a, f32>>),
    F64(ArrayView4<'a, f64>, Option<ArrayView4<'a, f64>>),
    /// An encoder-decoder step (or a source that reads step by step).
    Tensors(&'a StepAttn, Option<&'a StepAttn>),
}

impl StepBlock {
    /// How many steps the block holds.
    pub fn len(&self) -> usize {
        self.n_tokens.len()
    }
    pub fn is_empty(&self) -> bool {
        self.n_tokens.is_empty()
    }

    /// Step `start + i`, with the gradient of the `target`-th target asked for.
    pub fn step(&self, i: usize, target: Option<usize>) -> StepRef<'_> {
        let nt = self.n_tokens[i];
        match &self.data {
            BlockData::SelfAttn { shape, attn, grads } => match attn {
                Floats::F32(a) => StepRef::F32(
                    step_view(a, i, shape, nt),
                    target.and_then(|t| match grads.get(t) {
                        Some(Floats::F32(g)) => Some(step_view(g, i, shape, nt)),
                        _ => None,
                    }),
                ),
                Floats::F64(a) => StepRef::F64(
                    step_view(a, i, shape, nt),
                    target.and_then(|t| match grads.get(t) {
                        Some(Floats::F64(g)) => Some(step_view(g, i, shape, nt)),
                        _ => None,
                    }),
                ),
            },
            BlockData::Steps { attn, grads } => {
                StepRef::Tensors(&attn[i], target.and_then(|t| grads.get(t)).map(|g| &g[i]))
            }
        }
    }

    /// Step `start + i` as [`StepTensors`] (f64, cut), with the `target`-th gradient.
    pub fn tensors(&self, i: usize, target: Option<usize>) -> StepTensors {
        let widen32 = |v: ArrayView4<f32>| v.mapv(f64::from);
        let (attn, grad) = match self.step(i, target) {
            StepRef::F32(a, g) => (
                StepAttn::SelfAttn(widen32(a)),
                g.map(|g| StepAttn::SelfAttn(widen32(g))),
            ),
            StepRef::F64(a, g) => (
                StepAttn::SelfAttn(a.to_owned()),
                g.map(|g| StepAttn::SelfAttn(g.to_owned())),
            ),
            StepRef::Tensors(a, g) => (a.clone(), g.cloned()),
        };
        StepTensors {
            step: self.start + i,
            n_tokens: self.n_tokens[i],
            present: self.present[i].clone(),
            attn,
            grad,
        }
    }
}

/// Step `i` of a block of `[L, H, N, N]` steps, cut to its `nt` valid tokens.
fn step_view<'a, T>(v: &'a [T], i: usize, shape: &[usize; 4], nt: usize) -> ArrayView4<'a, T> {
    let m: usize = shape.iter().product();
    let v = ArrayView4::from_shape(
        (shape[0], shape[1], shape[2], shape[3]),
        &v[i * m..(i + 1) * m],
    )
    .expect("a block holds whole steps");
    if nt < shape[2] || nt < shape[3] {
        v.slice_move(ndarray::s![.., .., ..nt.min(shape[2]), ..nt.min(shape[3])])
    } else {
        v
    }
}

/// A relevancy computed elsewhere (`steps/relevancy/<name>`): [T, N] or [T, N, N].
#[derive(Debug, Clone, PartialEq)]
pub struct Precomputed {
    pub name: String,
    pub data: ArrayD<f64>,
}

/// What a file's faithfulness evaluation holds (FORMAT.md `/faithfulness`): per target and
/// method key, the episode's means; the per-step arrays are read on demand.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Faithfulness {
    pub targets: Vec<String>,
    /// The method keys in order (`chefer_mean`, ..., `relevancy/<name>`, `shapley`).
    pub methods: Vec<String>,
    /// Points per curve (K).
    pub points: usize,
    pub random_orders: usize,
    /// What was replayed: a checkpoint, or a random init.
    pub policy: String,
    pub steps_evaluated: usize,
    /// Whether the curves of the action vector (`*_action`) are there.
    pub action: bool,
    /// Per target and method key: the means over the evaluated steps.
    pub means: Vec<FaithMeans>,
    /// Per target: the method keys by decreasing mean gap.
    pub ranking: Vec<(String, Vec<String>)>,
    /// Per target: the random orders' mean area (target value) and its spread.
    pub random: Vec<(String, f64, f64)>,
}

/// One method's means over an episode's evaluated steps, for one target.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize)]
pub struct FaithMeans {
    pub target: String,
    pub key: String,
    pub deletion_area: f64,
    pub insertion_area: f64,
    pub gap: f64,
    pub spearman: f64,
    pub top1: f64,
    /// The same areas of the action vector's deviation (NaN where the file has none).
    pub deletion_area_action: f64,
    pub insertion_area_action: f64,
    pub gap_action: f64,
    /// 1 = the largest mean gap (`shapley` has none).
    pub rank: Option<i64>,
}

impl Faithfulness {
    /// The means of `key` for `target`.
    pub fn means(&self, target: &str, key: &str) -> Option<&FaithMeans> {
        self.means
            .iter()
            .find(|m| m.target == target && m.key == key)
    }
    pub fn ranking(&self, target: &str) -> &[String] {
        self.ranking
            .iter()
            .find(|(t, _)| t == target)
            .map(|(_, r)| r.as_slice())
            .unwrap_or(&[])
    }
    pub fn random(&self, target: &str) -> Option<(f64, f64)> {
        self.random
            .iter()
            .find(|(t, _, _)| t == target)
            .map(|(_, m, s)| (*m, *s))
    }
}

/// An image-space attribution map of one camera for one target by one method, [T, h, w]
/// (`steps/spatial/<method>/<target>/<camera>`: `grad_x_act`, `gradcam`, `input_x_grad`).
#[derive(Debug, Clone, PartialEq)]
pub struct SpatialMap {
    pub method: String,
    pub target: String,
    pub camera: String,
    pub height: usize,
    pub width: usize,
    /// The module whose feature map it is (attr `module`), where the file says.
    pub module: Option<String>,
}

/// How an episode reads what it does not hold: implemented once per kind of source.
pub trait Source: Send + Sync + std::fmt::Debug {
    /// The attention of `step` and, when `target` is given, that target's gradient.
    fn read_step(&self, step: usize, target: Option<&str>) -> Result<StepTensors, EpisodeError>;
    /// Steps `steps` at once, with the gradient of each of `targets` (unknown targets are an
    /// error). The default reads them one by one.
    fn read_steps(
        &self,
        steps: std::ops::Range<usize>,
        targets: &[&str],
    ) -> Result<StepBlock, EpisodeError> {
        read_steps_each(self, steps, targets)
    }
    /// Lets go of what the source holds open (files, caches) until the next read.
    fn close(&self) {}
    /// One frame, flipped upright where the file stores it upside down.
    fn read_frame(&self, camera: &str, step: usize) -> Result<Frame, EpisodeError>;
    /// One whole series (small: [T, D]).
    fn read_series(&self, name: &str) -> Result<Series, EpisodeError>;
    /// A precomputed relevancy.
    fn read_precomputed(&self, name: &str) -> Result<Precomputed, EpisodeError>;
    /// A whole dataset of one of the additive groups a viewer reads as they are (`faithfulness/`,
    /// `steps/film/`), widened to f64. Sources without them have none.
    fn read_array(&self, path: &str) -> Result<ArrayD<f64>, EpisodeError> {
        Err(EpisodeError::Missing {
            path: PathBuf::new(),
            what: format!("dataset '{path}' (this kind of file has none)"),
        })
    }
    /// One step's image-space map (`steps/spatial/<method>/<target>/<camera>`), [h, w], upright
    /// as its frame is shown. Sources without such maps have none.
    fn read_spatial(&self, map: &SpatialMap, step: usize) -> Result<Array2<f64>, EpisodeError> {
        let _ = step;
        Err(EpisodeError::Missing {
            path: PathBuf::new(),
            what: format!(
                "image-space map '{}/{}/{}' (this kind of file has none)",
                map.method, map.target, map.camera
            ),
        })
    }
}

/// Steps `steps` read one by one through [`Source::read_step`], with each target's gradient
/// (the attention read once per step).
pub fn read_steps_each<S: Source + ?Sized>(
    src: &S,
    steps: std::ops::Range<usize>,
    targets: &[&str],
) -> Result<StepBlock, EpisodeError> {
    let mut attn = Vec::with_capacity(steps.len());
    let mut grads: Vec<Vec<StepAttn>> = vec![Vec::with_capacity(steps.len()); targets.len()];
    let mut n_tokens = Vec::with_capacity(steps.len());
    let mut present = Vec::with_capacity(steps.len());
    for s in steps.clone() {
        let mut names = targets.iter();
        let first = src.read_step(s, names.next().copied())?;
        n_tokens.push(first.n_tokens);
        present.push(first.present);
        attn.push(first.attn);
        let mut gs = first.grad.into_iter().chain(
            names
                .map(|name| Ok(src.read_step(s, Some(name))?.grad))
                .collect::<Result<Vec<_>, EpisodeError>>()?
                .into_iter()
                .flatten(),
        );
        for g in grads.iter_mut() {
            g.push(gs.next().expect("a gradient per target asked for"));
        }
    }
    Ok(StepBlock {
        start: steps.start,
        n_tokens,
        present,
        data: BlockData::Steps { attn, grads },
    })
}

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
    /// Goal achieved after each step, where the file says.
    pub success: Option<Vec<bool>>,
    pub source: Arc<dyn Source>,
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
        self.source.read_step(step, target)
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
    /// A dataset of `faithfulness/` or `steps/film/`, whole.
    pub fn read_array(&self, path: &str) -> Result<ArrayD<f64>, EpisodeError> {
        if !(path.starts_with("faithfulness/") || path.starts_with("steps/film/")) {
            return Err(EpisodeError::BadAddress {
                address: self.address.clone(),
                reason: format!("'{path}' is not a faithfulness or FiLM dataset"),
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

/// What a file is on disk now: its size and modification time (`None` where it cannot be
/// read). Compared to tell a file that changed since it was opened.
pub fn stamp(path: &Path) -> Option<(u64, Option<std::time::SystemTime>)> {
    let m = std::fs::metadata(path).ok()?;
    Some((m.len(), m.modified().ok()))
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

/// Opens whatever `address` names: an episode file (HDF5 or pickle), `FILE#demo_<i>`, or a
/// LIBERO demonstration file (every demo in it). Directories go through [`catalog`].
pub fn open(address: &str) -> Result<Vec<Episode>, EpisodeError> {
    let (file, fragment) = split_address(address);
    let path = Path::new(file);
    let kind = sniff(path)?;
    match kind {
        FileKind::Hdf5 => {
            let tree = std::sync::Arc::new(hdf5file::H5Tree::open(path)?);
            if libero::is_demo_tree(tree.as_ref())? {
                libero::open_tree(tree, fragment)
            } else if fragment.is_some() {
                Err(EpisodeError::BadAddress {
                    address: address.to_string(),
                    reason: "only LIBERO demonstration files have #demo_<i> parts".into(),
                })
            } else {
                Ok(vec![hdf5file::open_tree(tree)?])
            }
        }
        FileKind::Pickle => {
            let (root, size) = pytree::load(path).map_err(|e| pickle_failed(path, e))?;
            if bakudata::is_baku_data(&root) {
                return bakudata::open(path, root, fragment, size);
            }
            if !pytree::is_episode(&root) {
                let keys: Vec<String> = root.str_entries().map(|(k, _)| k.to_string()).collect();
                return Err(EpisodeError::NotAnEpisode {
                    path: path.to_path_buf(),
                    reason: format!(
                        "a pickle attnscope reads is an episode tree (FORMAT.md: a dict with \
                         'format' = \"attnscope.episode\") or a BAKU data pickle (a dict with \
                         'observations' and 'actions' lists, as generate_libero.py writes); \
                         this one is a {} with keys [{}]",
                        root.type_name(),
                        keys.join(", ")
                    ),
                });
            }
            if fragment.is_some() {
                return Err(EpisodeError::BadAddress {
                    address: address.to_string(),
                    reason: "an episode pickle holds one episode: it has no #demo_<i> parts".into(),
                });
            }
            Ok(vec![pytree::open_root(path, root, size)?])
        }
    }
}

/// Opens exactly one episode: a file holding one, or `FILE#demo_<i>`.
pub fn open_one(address: &str) -> Result<Episode, EpisodeError> {
    let mut eps = open(address)?;
    match eps.len() {
        1 => Ok(eps.remove(0)),
        0 => Err(EpisodeError::BadAddress {
            address: address.into(),
            reason: "the file holds no episode".into(),
        }),
        n => Err(EpisodeError::BadAddress {
            address: address.into(),
            reason: format!(
                "the file holds {n} episodes: name one, e.g. {}",
                eps[0].address
            ),
        }),
    }
}

/// `FILE#frag` -> (`FILE`, Some(`frag`)). A `#` is only a separator when what follows it names
/// a demo, so paths with `#` in them still open.
pub fn split_address(address: &str) -> (&str, Option<&str>) {
    if let Some(i) = address.rfind('#') {
        let frag = &address[i + 1..];
        if frag.starts_with("demo_") && !Path::new(address).exists() {
            return (&address[..i], Some(frag));
        }
    }
    (address, None)
}

/// What a file's first bytes say it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileKind {
    Hdf5,
    Pickle,
}

/// The HDF5 file signature (at byte 0, or after a user block at 512, 1024, 2048, ...).
const HDF5_SIGNATURE: &[u8; 8] = b"\x89HDF\r\n\x1a\n";

/// What a file's name says it is, by its extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Named {
    Hdf5,
    Pickle,
    Other,
}

fn named(path: &Path) -> Named {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase());
    match ext.as_deref() {
        Some("h5" | "hdf5" | "he5" | "hdf") => Named::Hdf5,
        Some("pkl" | "pickle" | "p" | "pk") => Named::Pickle,
        _ => Named::Other,
    }
}

/// What a file's first bytes are, where they are something known that attnscope does not read
/// (`(it is gzip-compressed data)`); empty when they are nothing known (random bytes).
fn what_the_bytes_are(head: &[u8]) -> String {
    let is = |what: &str| format!(" (it is {what})");
    if head.starts_with(b"\x1f\x8b") {
        is("gzip-compressed data: decompress it first")
    } else if head.starts_with(b"PK\x03\x04") {
        is("a zip archive, such as NumPy's .npz")
    } else if head.starts_with(b"\x93NUMPY") {
        is("a NumPy .npy array")
    } else if head.starts_with(b"\x0e\x03\x13\x01") {
        is("HDF4, which attnscope does not read")
    } else if head.starts_with(b"CDF\x01") || head.starts_with(b"CDF\x02") {
        is("netCDF-3 (classic), which attnscope does not read")
    } else if head.starts_with(b"\x89PNG") {
        is("a PNG image")
    } else if looks_like_text(head) {
        is("text")
    } else {
        String::new()
    }
}

/// Whether bytes read as text: valid UTF-8 (a character cut at the end allowed) without
/// control characters other than tab, CR, LF and FF.
fn looks_like_text(head: &[u8]) -> bool {
    let s = match std::str::from_utf8(head) {
        Ok(s) => s,
        Err(e) if e.error_len().is_none() => {
            std::str::from_utf8(&head[..e.valid_up_to()]).unwrap_or("")
        }
        Err(_) => return false,
    };
    !s.is_empty()
        && s.chars()
            .all(|c| !c.is_control() || matches!(c, '\t' | '\n' | '\r' | '\x0c'))
}

/// The error of a file named as HDF5 (`.h5`, `.hdf5`) without the HDF5 signature.
fn not_hdf5(path: &Path, head: &[u8]) -> EpisodeError {
    EpisodeError::NotWhatItsNameSays {
        path: path.to_path_buf(),
        what: "an HDF5 file",
        reason: format!("no HDF5 signature{}", what_the_bytes_are(head)),
    }
}

/// Tells HDF5 from pickle by the first bytes, and says what else a file is by its name and
/// bytes: an empty file is empty; a file named `.h5`/`.hdf5` without the HDF5 signature is "not
/// an HDF5 file: no HDF5 signature" (even where its first byte happens to be a pickle opcode:
/// a pickle of that name is still tried, and what it says if it fails is the name's error);
/// a `.pkl` that does not start as a pickle is "not a pickle"; anything else is "neither HDF5
/// nor a pickle". Known formats attnscope does not read (gzip, zip, .npy, HDF4, text, ...) are
/// named.
pub fn sniff(path: &Path) -> Result<FileKind, EpisodeError> {
    use std::io::{Read, Seek};
    let mut f = std::fs::File::open(path).map_err(|e| EpisodeError::io(path, e))?;
    let meta = f.metadata().map_err(|e| EpisodeError::io(path, e))?;
    if meta.is_dir() {
        return Err(EpisodeError::NotAnEpisode {
            path: path.to_path_buf(),
            reason: "it is a directory (open it as a catalog)".into(),
        });
    }
    let mut buf = [0u8; 512];
    let mut n = 0;
    while n < buf.len() {
        match f.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(EpisodeError::io(path, e)),
        }
    }
    let head = &buf[..n];
    if n == 0 {
        return Err(EpisodeError::NotAnEpisode {
            path: path.to_path_buf(),
            reason: "the file is empty".into(),
        });
    }
    if head.starts_with(HDF5_SIGNATURE) {
        return Ok(FileKind::Hdf5);
    }
    // HDF5 allows a user block: the signature may sit at 512, 1024, 2048, ...
    let mut off = 512u64;
    while off < meta.len() {
        let mut sig = [0u8; 8];
        if f.seek(std::io::SeekFrom::Start(off)).is_ok()
            && f.read_exact(&mut sig).is_ok()
            && &sig == HDF5_SIGNATURE
        {
            return Ok(FileKind::Hdf5);
        }
        off *= 2;
    }
    let name = named(path);
    if pickle::looks_like_pickle(head) {
        return Ok(FileKind::Pickle);
    }
    Err(match name {
        Named::Hdf5 => not_hdf5(path, head),
        Named::Pickle => EpisodeError::NotWhatItsNameSays {
            path: path.to_path_buf(),
            what: "a pickle",
            reason: format!(
                "it does not start as one (a pickle of protocol 2 to 5 starts with byte 0x80 \
                 and the protocol; this one starts with {}){}",
                hex(&head[..head.len().min(4)]),
                what_the_bytes_are(head)
            ),
        },
        Named::Other => EpisodeError::NotAnEpisode {
            path: path.to_path_buf(),
            reason: format!(
                "it is neither HDF5 nor a pickle{}",
                what_the_bytes_are(head)
            ),
        },
    })
}

/// `0x12 0x34`.
fn hex(b: &[u8]) -> String {
    b.iter()
        .map(|x| format!("0x{x:02x}"))
        .collect::<Vec<_>>()
        .join(" ")
}

/// The error of a file whose bytes started like a pickle and did not decode: the pickle
/// machine's for a file named as a pickle; for a file named as HDF5, that it is not one (the
/// name said what it should be; the bytes only happened to start with a pickle opcode); for
/// any other name, the pickle machine's unless the file is text (a protocol 0 pickle is text
/// too, so text is tried first), when it is "neither HDF5 nor a pickle (it is text)".
fn pickle_failed(path: &Path, e: EpisodeError) -> EpisodeError {
    if !matches!(e, EpisodeError::Pickle { .. }) {
        return e;
    }
    let name = named(path);
    if name == Named::Pickle {
        return e;
    }
    use std::io::Read;
    let mut head = Vec::new();
    let read = std::fs::File::open(path).and_then(|f| f.take(512).read_to_end(&mut head));
    match (read, name) {
        (Err(_), _) => e,
        (Ok(_), Named::Hdf5) => not_hdf5(path, &head),
        (Ok(_), _) if looks_like_text(&head) => EpisodeError::NotAnEpisode {
            path: path.to_path_buf(),
            reason: format!(
                "it is neither HDF5 nor a pickle{}",
                what_the_bytes_are(&head)
            ),
        },
        (Ok(_), _) => e,
    }
}
