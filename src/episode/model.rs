//! The data model: what an episode is (its kind, metadata, tokens, layout, targets, cameras,
//! series), and the maps and evaluations a file may hold beside the attention.

use std::sync::Arc;

use ndarray::{Array2, Array3, ArrayD};

use super::EpisodeError;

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
    /// One episode of a LeRobot dataset, `ROOT#episode_<i>`.
    LerobotEpisode,
}

impl Kind {
    pub fn as_str(self) -> &'static str {
        match self {
            Kind::Episode => "episode",
            Kind::LiberoDemo => "libero-demo",
            Kind::BakuDemo => "baku-demo",
            Kind::LerobotEpisode => "lerobot",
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
    /// The position of the token's action in a predicted action chunk (`tokens/chunk_index`: π0's
    /// 50 action tokens, 0 = the first action), -1 for every other token (all -1 where the file
    /// has none).
    pub chunk_index: Vec<i64>,
    /// The token whose row is explained (the file's, or another chosen: `--readout`, the
    /// inspector's `,` and `.`).
    pub readout: usize,
    /// The file's own readout (attr `readout`), whichever is chosen now.
    pub file_readout: usize,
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
    /// The tokens of the predicted action chunk, by their action's position in it
    /// (`chunk_index`); where the file has no chunk index, its action tokens if there are
    /// several. Empty: no chunk.
    pub fn chunk(&self) -> Vec<usize> {
        let mut v: Vec<usize> = (0..self.len())
            .filter(|&i| self.chunk_index.get(i).is_some_and(|&k| k >= 0))
            .collect();
        if v.is_empty() {
            v = (0..self.len())
                .filter(|&i| self.modality[i] == Modality::Action)
                .collect();
            if v.len() < 2 {
                v.clear();
            }
            return v;
        }
        v.sort_by_key(|&i| (self.chunk_index[i], i));
        v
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

/// A relevancy computed elsewhere (`steps/relevancy/<name>`): [T, N] or [T, N, N].
#[derive(Debug, Clone, PartialEq)]
pub struct Precomputed {
    pub name: String,
    pub data: ArrayD<f64>,
}

/// Which of a faithfulness evaluation's numbers: a removal strategy (`knockout`,
/// `mean_token`, `mean_frame`), a target and a measure (`action_spread`, ..., FORMAT.md).
#[derive(Debug, Clone, PartialEq, Eq, Hash, Default, serde::Serialize)]
pub struct FaithSel {
    pub strategy: String,
    pub target: String,
    pub measure: String,
}

/// What a file's faithfulness evaluation holds (FORMAT.md `/faithfulness`, versions 1 and 2):
/// per strategy, target, measure and method key, the episode's means; the per-step arrays are
/// read on demand (`analysis::faith`). A version 1 file has one strategy (`knockout`); its
/// measures are its own relative deviations and the spread measures derived from them.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Faithfulness {
    /// The group's `format_version` (1 or 2).
    pub version: i64,
    pub targets: Vec<String>,
    /// The method keys in order (`chefer_mean`, ..., `relevancy/<name>`, `shapley`).
    pub methods: Vec<String>,
    /// The removal strategies, the default first.
    pub strategies: Vec<String>,
    /// The measures, the default first.
    pub measures: Vec<String>,
    /// Points per curve (K).
    pub points: usize,
    pub random_orders: usize,
    /// What was replayed: a checkpoint, or a random init.
    pub policy: String,
    pub steps_evaluated: usize,
    /// Whether the action's curves are there.
    pub action: bool,
    /// Per strategy, target, measure and method key: the means over the evaluated steps.
    pub means: Vec<FaithMeans>,
    /// Per selection: the method keys by decreasing mean gap.
    pub ranking: Vec<(FaithSel, Vec<String>)>,
    /// Per selection: the random orders' mean deletion area and its spread.
    pub random: Vec<(FaithSel, f64, f64)>,
    /// Per selection: the measure's scale (the episode's spread; NaN for a relative measure)
    /// and its definition.
    pub scales: Vec<(FaithSel, f64, String)>,
    /// The sanity check, where the evaluation ran it: per target, each method's correlation
    /// with the trained map once every layer is random.
    pub sanity: Vec<(String, Vec<(String, f64)>)>,
    /// The methods the sanity check flagged, per target.
    pub sanity_flagged: Vec<(String, Vec<String>)>,
}

/// What `/steps/layer_tokens` holds (FORMAT.md): AttCAT's per-layer gradient x input per
/// target, and the value-vector norms.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LayerTokens {
    /// Targets with `gxi/<target>` [T, L, N].
    pub gxi: Vec<String>,
    /// Whether `value_norm` [T, L, N, N] is there.
    pub value_norm: bool,
}

/// One method's means over an episode's evaluated steps, for one strategy, target and measure.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize)]
pub struct FaithMeans {
    pub strategy: String,
    pub target: String,
    pub measure: String,
    pub key: String,
    pub deletion_area: f64,
    pub insertion_area: f64,
    /// Deletion - insertion: the area between the curves (large: faithful; 0: random).
    pub gap: f64,
    /// Deletion area - the random orders' mean deletion area (> 0: better than random).
    pub vs_random: f64,
    /// The mean over steps of the least and the largest gap over the orders consistent with
    /// each step's row (its ties): equal to `gap` where no row ties; NaN where not known
    /// (version 1 files, whose tie rule chose one order).
    pub gap_min: f64,
    pub gap_max: f64,
    pub spearman: f64,
    pub top1: f64,
    /// Steps whose row tied removable tokens (`None`: not counted, version 1).
    pub tie_steps: Option<i64>,
    /// 1 = the largest mean gap (`shapley` has none).
    pub rank: Option<i64>,
}

impl FaithSel {
    pub fn new(strategy: &str, target: &str, measure: &str) -> FaithSel {
        FaithSel {
            strategy: strategy.into(),
            target: target.into(),
            measure: measure.into(),
        }
    }
}

/// Which removal strategy or measure to make the default (`Faithfulness::choose`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaithAxis {
    Strategy,
    Measure,
}

impl FaithAxis {
    pub fn name(self) -> &'static str {
        match self {
            FaithAxis::Strategy => "strategy",
            FaithAxis::Measure => "measure",
        }
    }
}

impl Faithfulness {
    fn axis_mut(&mut self, axis: FaithAxis) -> &mut Vec<String> {
        match axis {
            FaithAxis::Strategy => &mut self.strategies,
            FaithAxis::Measure => &mut self.measures,
        }
    }

    /// Makes `name` the default strategy or measure (what `default_sel`, `means`, `ranking`
    /// and every view read), keeping the others' cyclic order. Errors list the valid names.
    pub fn choose(&mut self, axis: FaithAxis, name: &str) -> Result<(), String> {
        let v = self.axis_mut(axis);
        match v.iter().position(|s| s == name) {
            Some(i) => {
                v.rotate_left(i);
                Ok(())
            }
            None => Err(format!(
                "no {} {name:?} in its faithfulness group (it has: {})",
                axis.name(),
                v.join(", ")
            )),
        }
    }

    /// The next strategy or measure becomes the default (round); returns it, `None` where
    /// the file has only one.
    pub fn choose_next(&mut self, axis: FaithAxis) -> Option<&str> {
        let v = self.axis_mut(axis);
        if v.len() < 2 {
            return None;
        }
        v.rotate_left(1);
        v.first().map(|s| s.as_str())
    }

    /// The default strategy and measure for `target`.
    pub fn default_sel(&self, target: &str) -> FaithSel {
        FaithSel::new(
            self.strategies.first().map_or("knockout", |s| s.as_str()),
            target,
            self.measures.first().map_or("", |s| s.as_str()),
        )
    }
    /// The means of `key` for `target` under the default strategy and measure.
    pub fn means(&self, target: &str, key: &str) -> Option<&FaithMeans> {
        self.means_in(&self.default_sel(target), key)
    }
    pub fn means_in(&self, sel: &FaithSel, key: &str) -> Option<&FaithMeans> {
        self.means.iter().find(|m| {
            m.target == sel.target
                && m.key == key
                && m.strategy == sel.strategy
                && m.measure == sel.measure
        })
    }
    /// The ranking for `target` under the default strategy and measure.
    pub fn ranking(&self, target: &str) -> &[String] {
        self.ranking_in(&self.default_sel(target))
    }
    pub fn ranking_in(&self, sel: &FaithSel) -> &[String] {
        self.ranking
            .iter()
            .find(|(s, _)| s == sel)
            .map(|(_, r)| r.as_slice())
            .unwrap_or(&[])
    }
    pub fn random(&self, target: &str) -> Option<(f64, f64)> {
        self.random_in(&self.default_sel(target))
    }
    pub fn random_in(&self, sel: &FaithSel) -> Option<(f64, f64)> {
        self.random
            .iter()
            .find(|(s, _, _)| s == sel)
            .map(|(_, m, s)| (*m, *s))
    }
    /// The measure's scale and definition under `sel`.
    pub fn scale_in(&self, sel: &FaithSel) -> Option<(f64, &str)> {
        self.scales
            .iter()
            .find(|(s, _, _)| s == sel)
            .map(|(_, x, d)| (*x, d.as_str()))
    }
}

/// A reduced recording's rows and statistics (FORMAT.md `steps/reduced`): what the recorder kept
/// of each step where the full tensors are too large to keep. The main readout's families are
/// read and checked when the file is opened; another readout's when first asked for
/// ([`Reduced::families`]): a π0 recording holds 4 families for each of 49 extra readouts, and
/// most commands read none of them.
#[derive(Debug, Clone, Default)]
pub struct Reduced {
    /// The main readout (every family at every index), and every readout with rows.
    pub readout: usize,
    pub readouts: Vec<usize>,
    pub layers: usize,
    pub heads: usize,
    /// The targets of the gradient families, in the file's order.
    pub targets: Vec<String>,
    /// The type the rows were computed from (`float16`, ...).
    pub dtype: String,
    /// The `attnscope_core` version that computed them.
    pub core: Option<String>,
    /// The main readout's families of rows.
    pub rows: Vec<ReducedRows>,
    /// Whether it holds the main readout's attention row (`readout/<i>/attention`, [T, L, H, N]).
    pub attention: bool,
    /// Whether it holds the received attention (`received`, [T, L, N]).
    pub received: bool,
    /// The other readouts' families, read and checked when first asked for.
    pub extra: Arc<ExtraReadouts>,
}

impl PartialEq for Reduced {
    fn eq(&self, o: &Self) -> bool {
        (
            self.readout,
            &self.readouts,
            self.layers,
            self.heads,
            &self.targets,
            &self.dtype,
            &self.core,
            &self.rows,
            self.attention,
            self.received,
        ) == (
            o.readout,
            &o.readouts,
            o.layers,
            o.heads,
            &o.targets,
            &o.dtype,
            &o.core,
            &o.rows,
            o.attention,
            o.received,
        )
    }
}

/// What one readout of a reduced recording holds: its families and whether its attention row.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ReadoutRows {
    pub rows: Vec<ReducedRows>,
    pub attention: bool,
}

/// Reads and checks a readout's part of `steps/reduced` (the format's reader implements it).
pub trait LoadReadout: Send + Sync + std::fmt::Debug {
    fn load(&self, readout: usize) -> Result<ReadoutRows, EpisodeError>;
}

/// The readouts other than the main one, each read (and its sizes checked) once, when first
/// asked for. A readout whose datasets are wrong gives the error naming the dataset each time
/// it is asked for.
#[derive(Debug, Default)]
pub struct ExtraReadouts {
    loader: Option<Arc<dyn LoadReadout>>,
    cells: Vec<(usize, std::sync::OnceLock<ReadoutRows>)>,
}

impl ExtraReadouts {
    pub fn new(loader: Arc<dyn LoadReadout>, readouts: &[usize]) -> ExtraReadouts {
        ExtraReadouts {
            loader: Some(loader),
            cells: readouts
                .iter()
                .map(|&r| (r, std::sync::OnceLock::new()))
                .collect(),
        }
    }

    /// What `readout` holds; `None` where it is not one of these readouts.
    pub fn get(&self, readout: usize) -> Option<Result<&ReadoutRows, EpisodeError>> {
        let (_, cell) = self.cells.iter().find(|(r, _)| *r == readout)?;
        if let Some(held) = cell.get() {
            return Some(Ok(held));
        }
        let loader = self.loader.as_ref()?;
        Some(loader.load(readout).map(|held| {
            let _ = cell.set(held);
            cell.get().expect("set just now")
        }))
    }
}

/// One family's rows of one readout (`steps/reduced/readout/<i>[/<target>]/<key>`, [T, K, N]).
#[derive(Debug, Clone, PartialEq)]
pub struct ReducedRows {
    pub readout: usize,
    /// `None` for the families of the attention alone.
    pub target: Option<String>,
    /// The family's name (`chefer_mean`, `raw`, ...: the relevancy core's `RowKey`).
    pub key: String,
    /// The start layers (or layers, `by_layer`) of its K rows.
    pub index: Vec<usize>,
    pub by_layer: bool,
    /// The dataset, from the file's root.
    pub path: String,
}

impl Reduced {
    /// The families of `readout` (none where the file holds no rows for it): the main
    /// readout's, or another's, read and checked now if not before (an error names the
    /// dataset that is wrong).
    pub fn families(&self, readout: usize) -> Result<&[ReducedRows], EpisodeError> {
        if readout == self.readout {
            return Ok(&self.rows);
        }
        match self.extra.get(readout) {
            Some(held) => held.map(|h| h.rows.as_slice()),
            None => Ok(&[]),
        }
    }

    /// Whether the file holds `readout`'s attention row at every layer and head.
    pub fn has_attention(&self, readout: usize) -> Result<bool, EpisodeError> {
        if readout == self.readout {
            return Ok(self.attention);
        }
        match self.extra.get(readout) {
            Some(held) => held.map(|h| h.attention),
            None => Ok(false),
        }
    }

    /// The family `key` of `readout` (and `target`, for a gradient family), if the file holds it.
    pub fn rows_of(
        &self,
        readout: usize,
        target: Option<&str>,
        key: &str,
    ) -> Result<Option<&ReducedRows>, EpisodeError> {
        Ok(self.families(readout)?.iter().find(|r| {
            r.readout == readout
                && r.key == key
                && (r.target.is_none() || r.target.as_deref() == target)
        }))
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
    /// Why the map is 0 at every step, where the recorder found it so (attr `degenerate`).
    pub degenerate: Option<String>,
}
