//! The command line's flags, declared in one place. Relevancy choices parse into the core's
//! own types by their own names (`Method::parse`, ...): no mirror enums, and every default is
//! the library's (`Params::default()`, `AttentionChoice::default()`).

use std::path::PathBuf;

use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::{Args, Parser, Subcommand, ValueEnum};

use attnscope::analysis::Normalisation;
use attnscope::export::{ExportFormat, FigureFormat};
use attnscope::relevancy::{Fusion, Heads, Params};

/// A parser for a type with `ALL`, `name()` and `parse()`: its names are the possible values.
macro_rules! named_parser {
    ($fn_name:ident, $t:ty) => {
        pub fn $fn_name() -> impl TypedValueParser<Value = $t> {
            PossibleValuesParser::new(<$t>::ALL.map(<$t>::name))
                .map(|s| <$t>::parse(&s).expect("a possible value parses"))
        }
    };
}
named_parser!(heads, Heads);
named_parser!(fusion, Fusion);
named_parser!(norm, Normalisation);
named_parser!(export_format, ExportFormat);

const DEFAULT: Params = Params::DEFAULT;

#[derive(Parser, Debug)]
#[command(
    name = "attnscope",
    version,
    about = "Terminal inspector for attention in multi-task robot-control transformers",
    args_conflicts_with_subcommands = true
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
    /// `attnscope PATH...` is `attnscope open PATH...`.
    #[command(flatten)]
    pub open: OpenArgs,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// What each episode holds: steps, tokens, layers, heads, targets, cameras, series.
    Info(InfoArgs),
    /// Relevancy of the readout token, per step, as a table or JSON.
    Relevancy(RelevancyArgs),
    /// What the inspector shows at one or more steps, as PNG/SVG figures and a text and JSON
    /// file.
    Export(ExportArgs),
    /// A row per episode: task, steps, success, and per target the mean and final relevancy
    /// share of each input token.
    Summary(SummaryArgs),
    /// Which map is right: the file's faithfulness evaluation (deletion and insertion curves,
    /// their gap, the random baseline, agreement with the Shapley values), per method, over
    /// the episode and per step.
    Faithfulness(FaithArgs),
    /// Two episodes' relevancy shares per token group (mean and final step) and their
    /// difference, B - A.
    Diff(DiffArgs),
    /// The inspector: the terminal app over episode files, demonstrations or directories.
    Open(OpenArgs),
    /// The inspector on the bundled sample episodes.
    Demo(DemoArgs),
    /// The inspector's screen for one step, printed once (ANSI colours on a terminal).
    Print(PrintArgs),
    /// The sink report: the tokens that take most of the attention at most layers (mean over
    /// heads and queries), and the tokens that receive most.
    Sinks(SinksArgs),
}

#[derive(Args, Debug)]
pub struct SinksArgs {
    /// An episode file with attention (HDF5 or pickle).
    pub file: String,
    /// A step to examine; repeat for several (default: every step that holds the attention
    /// received, `steps/reduced/received`, or its full tensors).
    #[arg(long)]
    pub step: Vec<usize>,
    /// A sink receives at least this share of a layer's attention at more than half of the
    /// layers.
    #[arg(long, default_value_t = attnscope::analysis::sinks::DEFAULT_SHARE)]
    pub share: f64,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct DemoArgs {
    #[command(flatten)]
    pub ui: UiArgs,
}

#[derive(Copy, Clone, Debug, ValueEnum, PartialEq)]
pub enum ColorArg {
    Auto,
    Always,
    Never,
}

#[derive(Args, Debug)]
pub struct PrintArgs {
    /// An episode file or FILE#demo_<i>.
    pub file: String,
    #[arg(long, default_value_t = 0)]
    pub step: usize,
    /// The scalar target of the shares and overlay (default: the first target).
    #[arg(long)]
    pub target: Option<String>,
    /// A relevancy method (chefer, raw, rollout, grad-rollout, gradcam, gradsam; shapley
    /// where the file holds a faithfulness evaluation) or the name of a map the file holds
    /// (`relevancy/<name>`: a map computed elsewhere, such as LRP).
    #[arg(long, default_value = DEFAULT.method.name())]
    pub method: String,
    #[arg(long, value_parser = heads(), default_value_t = DEFAULT.heads)]
    pub heads: Heads,
    /// Columns (default: the terminal's width, or 160).
    #[arg(long)]
    pub width: Option<u16>,
    /// Rows (default: the terminal's height, or 48).
    #[arg(long)]
    pub height: Option<u16>,
    /// A built-in theme (dark, light, viridis, mono) or a theme TOML file.
    #[arg(long, default_value = "dark")]
    pub theme: String,
    /// Colour: auto (a terminal, and NO_COLOR unset), always or never.
    #[arg(long, value_enum, default_value = "auto")]
    pub color: ColorArg,
    /// The attention sinks left out of the heatmaps and shares, renormalised (the key `x`).
    #[arg(long)]
    pub sinks_out: bool,
    /// Another token as the readout: its index, or its label (`action 3`: one action index of
    /// a predicted chunk).
    #[arg(long, value_name = "TOKEN")]
    pub readout: Option<String>,
    /// The colours to write: 24-bit, the 256-colour palette or 16 colours (default: from
    /// ATTNSCOPE_COLOR_DEPTH, the theme's color_depth, COLORTERM, TERM and known terminals;
    /// print does not ask the terminal).
    #[arg(long, value_enum)]
    pub color_depth: Option<attnscope::tui::ColorDepth>,
}

#[derive(Args, Debug, Default)]
pub struct OpenArgs {
    /// Episode files, FILE#demo_<i>, LIBERO demonstration files or directories.
    pub paths: Vec<String>,
    #[command(flatten)]
    pub ui: UiArgs,
}

#[derive(Args, Debug, Default)]
pub struct UiArgs {
    /// A built-in theme (dark, light, viridis, mono) or a theme TOML file.
    #[arg(long, default_value = "dark")]
    pub theme: String,
    /// How camera frames are drawn: auto asks the terminal (sixel, kitty or iTerm2 where it
    /// says it can, halfblocks otherwise; the help says what was chosen and why).
    #[arg(long, value_enum, default_value = "auto")]
    pub graphics: attnscope::tui::Graphics,
    /// The terminal's cell size in pixels, WIDTHxHEIGHT (e.g. 8x16), where it is reported wrong
    /// or not at all: sixel, kitty and iTerm2 images are sized by it.
    #[arg(long, value_name = "WxH", value_parser = attnscope::tui::caps::parse_cell_size)]
    pub cell_size: Option<(u16, u16)>,
    /// The colours to draw in: truecolor (24-bit), 256 (the xterm palette) or 16 (default:
    /// ATTNSCOPE_COLOR_DEPTH, the theme's color_depth, else detected: COLORTERM, TERM, tmux's
    /// client, the terminal's answers, known terminals).
    #[arg(long, value_enum)]
    pub color_depth: Option<attnscope::tui::ColorDepth>,
    /// A keymap TOML file: overrides only the actions it lists.
    #[arg(long)]
    pub keymap: Option<PathBuf>,
    /// Where `s` saves the current screen's files.
    #[arg(long, default_value = "attnscope-export")]
    pub out: PathBuf,
    /// Another token as the readout: its index, or its label (`action 3`: one action index of
    /// π0's chunk); `,` and `.` change it in the app.
    #[arg(long, value_name = "TOKEN")]
    pub readout: Option<String>,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
pub enum SummaryFormat {
    Table,
    Csv,
    Json,
}

#[derive(Args, Debug)]
pub struct SummaryArgs {
    /// Episode files, FILE#demo_<i>, LIBERO demonstration files or directories.
    #[arg(required = true)]
    pub paths: Vec<String>,
    #[arg(long, value_enum, default_value = "table")]
    pub format: SummaryFormat,
    /// A relevancy method (chefer, raw, rollout, grad-rollout, gradcam, gradsam; shapley
    /// where the file holds a faithfulness evaluation) or the name of a map the file holds
    /// (`relevancy/<name>`: a map computed elsewhere, such as LRP).
    #[arg(long, default_value = DEFAULT.method.name())]
    pub method: String,
    #[arg(long, value_parser = heads(), default_value_t = DEFAULT.heads)]
    pub heads: Heads,
    /// The removal strategy of the faithfulness numbers (rank, gap) where the file has an
    /// evaluation (default: the file's first, `knockout`; also `mean_token`, `mean_frame`).
    #[arg(long)]
    pub strategy: Option<String>,
    /// The deviation of those numbers (default: the file's first, `action_spread`; also
    /// `target_spread`, `target_relative`, `action_relative`).
    #[arg(long)]
    pub measure: Option<String>,
}

#[derive(Args, Debug)]
pub struct FaithArgs {
    /// An episode file with a faithfulness group (HDF5); several files, or a directory
    /// (searched recursively): the study over them (per-method means with 95% bootstrap
    /// intervals over episodes, per task and overall, under every strategy).
    #[arg(required = true)]
    pub paths: Vec<String>,
    /// One target (default: every evaluated target).
    #[arg(long)]
    pub target: Option<String>,
    /// A step to show in full (its deletion curves); repeat for several (default: every
    /// step's gap, no curves).
    #[arg(long)]
    pub step: Vec<usize>,
    /// The removal strategy whose numbers rank the methods (default: the file's first,
    /// `knockout`).
    #[arg(long)]
    pub strategy: Option<String>,
    /// The deviation the curves are drawn in (default: the file's first, `action_spread`;
    /// also `target_spread`, `target_relative`, `action_relative`).
    #[arg(long)]
    pub measure: Option<String>,
    #[arg(long, value_enum, default_value = "table")]
    pub format: FaithFormat,
}

#[derive(Copy, Clone, Debug, ValueEnum, PartialEq)]
pub enum FaithFormat {
    Table,
    Json,
}

#[derive(Args, Debug)]
pub struct DiffArgs {
    /// The first episode (A): an episode file or FILE#demo_<i>.
    pub a: String,
    /// The second episode (B); differences are B - A.
    pub b: String,
    /// The scalar target whose shares are compared (default: A's first target); both episodes
    /// must have it.
    #[arg(long)]
    pub target: Option<String>,
    #[command(flatten)]
    pub m: MethodArgs,
    #[arg(long, value_enum, default_value = "table")]
    pub format: SummaryFormat,
}

#[derive(Args, Debug)]
pub struct InfoArgs {
    /// Episode files, FILE#demo_<i>, LIBERO demonstration files or directories.
    #[arg(required = true)]
    pub paths: Vec<String>,
    /// One JSON list of objects.
    #[arg(long)]
    pub json: bool,
}

/// What picks one relevancy map (`relevancy` and `export`).
#[derive(Args, Debug)]
pub struct MethodArgs {
    /// A relevancy method (chefer, raw, rollout, grad-rollout, gradcam, gradsam; shapley
    /// where the file holds a faithfulness evaluation) or the name of a map the file holds
    /// (`relevancy/<name>`: a map computed elsewhere, such as LRP).
    #[arg(long, default_value = DEFAULT.method.name())]
    pub method: String,
    /// Head weighting of the Chefer rules.
    #[arg(long, value_parser = heads(), default_value_t = DEFAULT.heads)]
    pub heads: Heads,
    /// Head fusion of rollout.
    #[arg(long, value_parser = fusion(), default_value_t = DEFAULT.fusion)]
    pub fusion: Fusion,
    /// Chefer and rollouts: use layers K..L-1 only (negative: from the end; -1 = the last).
    #[arg(long, default_value_t = DEFAULT.start_layer, allow_negative_numbers = true)]
    pub start_layer: i64,
    /// Raw and Grad-CAM (and export's attention figures): the layer (negative: from the end).
    #[arg(long, default_value_t = DEFAULT.layer, allow_negative_numbers = true)]
    pub layer: i64,
}

#[derive(Args, Debug)]
pub struct RelevancyArgs {
    /// An episode file with attention (HDF5 or pickle).
    pub file: String,
    /// The scalar target whose gradient is used (default: the first target).
    #[arg(long)]
    pub target: Option<String>,
    #[command(flatten)]
    pub m: MethodArgs,
    /// A step to show; repeat for several (default: all steps).
    #[arg(long, conflicts_with = "all")]
    pub step: Vec<usize>,
    /// Every step (the default).
    #[arg(long)]
    pub all: bool,
    /// The whole relevancy matrix, untouched, instead of the readout row.
    #[arg(long)]
    pub full: bool,
    /// Another token as the readout: its index, or its label (`action 3`: one action index of
    /// a predicted chunk).
    #[arg(long, value_name = "TOKEN")]
    pub readout: Option<String>,
    /// Instead: the image-space map of this camera at each step asked for (`--step`).
    #[arg(long, value_name = "CAMERA", conflicts_with = "full")]
    pub spatial: Option<String>,
    /// The method of the image-space map: grad_x_act, gradcam or input_x_grad.
    #[arg(long, default_value = "grad_x_act", requires = "spatial")]
    pub spatial_method: String,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// An episode file (HDF5 or pickle) or FILE#demo_<i>.
    pub file: String,
    /// The step to export (default: 0).
    #[arg(long, conflicts_with_all = ["steps", "all_steps"])]
    pub step: Option<usize>,
    /// A range of steps, both ends included.
    #[arg(long, value_name = "A:B", conflicts_with = "all_steps")]
    pub steps: Option<String>,
    /// Every step.
    #[arg(long)]
    pub all_steps: bool,
    /// The target of the share plot and the frame overlay (default: the first); the two
    /// main targets always get a heatmap.
    #[arg(long)]
    pub target: Option<String>,
    #[command(flatten)]
    pub m: MethodArgs,
    /// The head of the attention figures: a number, or `mean`.
    #[arg(long, default_value = "mean")]
    pub head: String,
    /// How heatmaps are normalised.
    #[arg(long, value_parser = norm(), default_value_t = Normalisation::PerStep)]
    pub norm: Normalisation,
    /// The directory to write into (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Figures per step (png, svg, both), or one animation of the steps (gif, or mp4 through
    /// an ffmpeg on PATH): every step unless --step or --steps says otherwise.
    #[arg(long, value_parser = export_format(), default_value_t = ExportFormat::Figures(FigureFormat::Png))]
    pub format: ExportFormat,
    /// Frames a second of an animation (gif, mp4).
    #[arg(long, default_value_t = attnscope::export::animation::DEFAULT_FPS,
          value_parser = clap::value_parser!(u32).range(1..=50))]
    pub fps: u32,
    /// The image-space map an animation lays over the camera frames where the file holds it
    /// for the target (grad_x_act, gradcam, input_x_grad), or `none`: the patch overlay (patch
    /// tokens) or the plain frame.
    #[arg(long, value_name = "METHOD|none", default_value = attnscope::export::DEFAULT_FRAME_MAP)]
    pub frame_map: String,
    /// The removal strategy of the faithfulness numbers (the deletion curves' figure and text) where the file has an
    /// evaluation (default: the file's first, `knockout`; also `mean_token`, `mean_frame`).
    #[arg(long)]
    pub strategy: Option<String>,
    /// The deviation of those numbers (default: the file's first, `action_spread`; also
    /// `target_spread`, `target_relative`, `action_relative`).
    #[arg(long)]
    pub measure: Option<String>,
}
