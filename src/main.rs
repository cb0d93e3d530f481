//! The command line: the only place that prints results or exits.
//!
//! Exit codes: 0 success, 1 unreadable input, 2 a wrong command line (an unknown target,
//! method or step included).
#![allow(clippy::result_large_err)] // as in the library: rich errors on the cold path

use std::io::Write;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand, ValueEnum};
use serde_json::{json, Value};

use attnscope::analysis;
use attnscope::episode::{self, catalog, Episode, EpisodeError};
use attnscope::export;
use attnscope::relevancy::{Fusion, Heads, Method, Params};

#[derive(Parser, Debug)]
#[command(
    name = "attnscope",
    version,
    about = "Terminal inspector for attention in multi-task robot-control transformers",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    /// `attnscope PATH...` is `attnscope open PATH...`.
    #[command(flatten)]
    open: OpenArgs,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// What each episode holds: steps, tokens, layers, heads, targets, cameras, series.
    Info(InfoArgs),
    /// Relevancy of the readout token, per step, as a table or JSON.
    Relevancy(RelevancyArgs),
    /// The views of one or more steps as PNG/SVG figures and a text file.
    Export(ExportArgs),
    /// A row per episode: task, steps, success, and per target the mean and final relevancy
    /// share of each input token.
    Summary(SummaryArgs),
    /// The inspector: the terminal app over episode files, demonstrations or directories.
    Open(OpenArgs),
    /// The inspector on the bundled sample episodes.
    Demo(DemoArgs),
    /// The inspector's screen for one step, printed once (ANSI colours on a terminal).
    Print(PrintArgs),
}

#[derive(Args, Debug)]
struct DemoArgs {
    #[command(flatten)]
    ui: UiArgs,
}

#[derive(Args, Debug)]
struct PrintArgs {
    /// An episode file or FILE#demo_<i>.
    file: String,
    #[arg(long, default_value_t = 0)]
    step: usize,
    /// Columns (default: the terminal's width, or 160).
    #[arg(long)]
    width: Option<u16>,
    /// Rows (default: the terminal's height, or 48).
    #[arg(long)]
    height: Option<u16>,
    /// A built-in theme (dark, light, viridis, mono) or a theme TOML file.
    #[arg(long, default_value = "dark")]
    theme: String,
    /// Colour: auto (a terminal, and NO_COLOR unset), always or never.
    #[arg(long, value_enum, default_value = "auto")]
    color: ColorArg,
}

#[derive(Copy, Clone, Debug, ValueEnum, PartialEq)]
enum ColorArg {
    Auto,
    Always,
    Never,
}

#[derive(Args, Debug, Default)]
struct OpenArgs {
    /// Episode files, FILE#demo_<i>, LIBERO demonstration files or directories.
    paths: Vec<String>,
    #[command(flatten)]
    ui: UiArgs,
}

#[derive(Args, Debug, Default)]
struct UiArgs {
    /// A built-in theme (dark, light, viridis, mono) or a theme TOML file.
    #[arg(long, default_value = "dark")]
    theme: String,
    /// How camera frames are drawn.
    #[arg(long, value_enum, default_value = "auto")]
    graphics: attnscope::tui::Graphics,
    /// A keymap TOML file: overrides only the actions it lists.
    #[arg(long)]
    keymap: Option<std::path::PathBuf>,
    /// Where `s` saves the current view's files.
    #[arg(long, default_value = "attnscope-export")]
    out: std::path::PathBuf,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum SummaryFormat {
    Table,
    Csv,
    Json,
}

#[derive(Args, Debug)]
struct SummaryArgs {
    /// Episode files, FILE#demo_<i>, LIBERO demonstration files or directories.
    #[arg(required = true)]
    paths: Vec<String>,
    #[arg(long, value_enum, default_value = "table")]
    format: SummaryFormat,
    #[arg(long, value_enum, default_value = "chefer")]
    method: MethodArg,
    #[arg(long, value_enum, default_value = "mean")]
    heads: HeadsArg,
}

#[derive(Args, Debug)]
struct InfoArgs {
    /// Episode files, FILE#demo_<i>, LIBERO demonstration files or directories.
    #[arg(required = true)]
    paths: Vec<String>,
    /// One JSON list of objects.
    #[arg(long)]
    json: bool,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum MethodArg {
    Chefer,
    Raw,
    Rollout,
    GradRollout,
    Gradcam,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum HeadsArg {
    Mean,
    Gradnorm,
    Max,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum FusionArg {
    Mean,
    Max,
    Min,
}

/// What picks one relevancy map (`relevancy` and `export`).
#[derive(Args, Debug)]
struct MethodArgs {
    #[arg(long, value_enum, default_value = "chefer")]
    method: MethodArg,
    /// Head weighting of the Chefer rules.
    #[arg(long, value_enum, default_value = "mean")]
    heads: HeadsArg,
    /// Head fusion of rollout.
    #[arg(long, value_enum, default_value = "mean")]
    fusion: FusionArg,
    /// Chefer and rollouts: use layers K..L-1 only (negative: from the end; -1 = the last).
    #[arg(long, default_value_t = 0, allow_negative_numbers = true)]
    start_layer: i64,
    /// Raw and Grad-CAM (and export's attention matrix): the layer (negative: from the end).
    #[arg(long, default_value_t = -1, allow_negative_numbers = true)]
    layer: i64,
}

impl MethodArgs {
    fn params(&self) -> Params {
        params_from(
            self.method,
            self.heads,
            self.fusion,
            self.start_layer,
            self.layer,
        )
    }
}

#[derive(Args, Debug)]
struct RelevancyArgs {
    /// An episode file with attention (HDF5 or pickle).
    file: String,
    /// The scalar target whose gradient is used (default: the first target).
    #[arg(long)]
    target: Option<String>,
    #[command(flatten)]
    m: MethodArgs,
    /// A step to show; repeat for several (default: all steps).
    #[arg(long, conflicts_with = "all")]
    step: Vec<usize>,
    /// Every step (the default).
    #[arg(long)]
    all: bool,
    /// The whole relevancy matrix, untouched, instead of the readout row.
    #[arg(long)]
    full: bool,
    #[arg(long)]
    json: bool,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum FormatArg {
    Png,
    Svg,
    Both,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum NormArg {
    PerStep,
    PerEpisode,
}

#[derive(Args, Debug)]
struct ExportArgs {
    /// An episode file (HDF5 or pickle) or FILE#demo_<i>.
    file: String,
    /// The step to export (default: 0).
    #[arg(long, conflicts_with_all = ["steps", "all_steps"])]
    step: Option<usize>,
    /// A range of steps, both ends included.
    #[arg(long, value_name = "A:B", conflicts_with = "all_steps")]
    steps: Option<String>,
    /// Every step.
    #[arg(long)]
    all_steps: bool,
    /// The target of the modality plot and the frame overlay (default: the first); the two
    /// main targets always get a heatmap.
    #[arg(long)]
    target: Option<String>,
    #[command(flatten)]
    m: MethodArgs,
    /// The head of the attention matrix: a number, or `mean`.
    #[arg(long, default_value = "mean")]
    head: String,
    /// How heatmaps are normalised.
    #[arg(long, value_enum, default_value = "per-step")]
    norm: NormArg,
    /// The directory to write into (created if missing).
    #[arg(long)]
    out: std::path::PathBuf,
    #[arg(long, value_enum, default_value = "png")]
    format: FormatArg,
}

/// A failure and its exit code.
struct Failure {
    code: u8,
    message: String,
}

impl From<EpisodeError> for Failure {
    fn from(e: EpisodeError) -> Self {
        Failure {
            code: if e.is_usage() { 2 } else { 1 },
            message: e.to_string(),
        }
    }
}

impl From<analysis::AnalysisError> for Failure {
    fn from(e: analysis::AnalysisError) -> Self {
        match e {
            analysis::AnalysisError::Episode(e) => e.into(),
            other => Failure {
                code: 1,
                message: other.to_string(),
            },
        }
    }
}

impl From<export::ExportError> for Failure {
    fn from(e: export::ExportError) -> Self {
        match e {
            export::ExportError::Analysis(a) => (*a).into(),
            other => Failure {
                code: if other.is_usage() { 2 } else { 1 },
                message: other.to_string(),
            },
        }
    }
}

fn usage(message: impl Into<String>) -> Failure {
    Failure {
        code: 2,
        message: message.into(),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Some(Command::Info(a)) => cmd_info(&a),
        Some(Command::Relevancy(a)) => cmd_relevancy(&a),
        Some(Command::Export(a)) => cmd_export(&a),
        Some(Command::Summary(a)) => cmd_summary(&a),
        Some(Command::Open(a)) => cmd_open(&a.paths, &a.ui),
        Some(Command::Demo(a)) => cmd_demo(&a),
        Some(Command::Print(a)) => cmd_print(&a),
        None if !cli.open.paths.is_empty() => cmd_open(&cli.open.paths, &cli.open.ui),
        None => Err(usage(
            "no command or file given: try `attnscope demo`, `attnscope FILE...` or `attnscope --help`",
        )),
    };
    match result {
        Ok(code) => ExitCode::from(code),
        Err(f) => {
            let _ = writeln!(std::io::stderr(), "attnscope: {}", f.message);
            ExitCode::from(f.code)
        }
    }
}

fn out(s: &str) {
    let mut o = std::io::stdout().lock();
    // A closed pipe (`| head`) is not an error worth a panic.
    let _ = o.write_all(s.as_bytes());
}

fn success_json(s: Option<bool>) -> Value {
    s.map(Value::Bool).unwrap_or(Value::Null)
}

fn info_json(ep: &Episode) -> Value {
    json!({
        "path": ep.address,
        "kind": ep.kind.as_str(),
        "steps": ep.steps,
        "tokens": ep.tokens.as_ref().map(|t| t.label.clone()).unwrap_or_default(),
        "layers": ep.layout.map(|l| l.layers()),
        "heads": ep.layout.map(|l| l.heads()),
        "targets": ep.targets.iter().map(|t| t.name.clone()).collect::<Vec<_>>(),
        "cameras": ep.cameras.iter().map(|c| json!({
            "name": c.name, "height": c.height, "width": c.width, "channels": c.channels,
        })).collect::<Vec<_>>(),
        "series": ep.series.iter().map(|s| json!({"name": s.name, "width": s.width}))
            .collect::<Vec<_>>(),
        "success": success_json(ep.succeeded()),
        "first_success_step": ep.first_success(),
        "task_name": ep.task_name(),
        "language_instruction": ep.language_instruction(),
        "file_size": ep.file_size,
    })
}

fn human_size(bytes: u64) -> String {
    let units = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = bytes as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < units.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{bytes} B")
    } else {
        format!("{v:.1} {}", units[u])
    }
}

fn success_str(s: Option<bool>) -> &'static str {
    match s {
        Some(true) => "success",
        Some(false) => "failure",
        None => "unknown",
    }
}

fn info_block(ep: &Episode) -> String {
    let mut s = String::new();
    let na = || "-".to_string();
    s += &format!("{}\n", ep.address);
    s += &format!("  kind          {}\n", ep.kind.as_str());
    s += &format!("  task          {}\n", ep.task_name().unwrap_or_else(na));
    s += &format!(
        "  instruction   {}\n",
        ep.language_instruction().unwrap_or_else(na)
    );
    s += &format!("  steps         {}\n", ep.steps);
    if let Some(t) = &ep.tokens {
        s += &format!("  tokens        {} ({})\n", t.len(), t.label.join(", "));
        s += &format!("  readout       {} ({})\n", t.label[t.readout], t.readout);
    }
    if let Some(l) = ep.layout {
        match l {
            episode::Layout::SelfAttn { layers, heads, .. } => {
                s += &format!("  attention     self: {layers} layers x {heads} heads\n")
            }
            episode::Layout::EncDec {
                enc_layers,
                dec_layers,
                heads,
                q,
                ..
            } => {
                s += &format!(
                    "  attention     encoder-decoder: {enc_layers} + {dec_layers} layers x \
                     {heads} heads, {q} queries\n"
                )
            }
        }
    } else {
        s += "  attention     none\n";
    }
    let targets: Vec<String> = ep.targets.iter().map(|t| t.name.clone()).collect();
    s += &format!(
        "  targets       {}\n",
        if targets.is_empty() {
            "-".into()
        } else {
            targets.join(", ")
        }
    );
    let cams: Vec<String> = ep
        .cameras
        .iter()
        .map(|c| {
            format!(
                "{} {}x{}{}",
                c.name,
                c.width,
                c.height,
                if c.channels == 1 { " grey" } else { "" }
            )
        })
        .collect();
    s += &format!(
        "  cameras       {}\n",
        if cams.is_empty() {
            "-".into()
        } else {
            cams.join(", ")
        }
    );
    let series: Vec<String> = ep
        .series
        .iter()
        .map(|x| format!("{}[{}]", x.name, x.width))
        .collect();
    s += &format!("  series        {}\n", series.join(", "));
    if !ep.precomputed.is_empty() {
        s += &format!("  precomputed   {}\n", ep.precomputed.join(", "));
    }
    s += &format!(
        "  success       {}{}\n",
        success_str(ep.succeeded()),
        ep.first_success()
            .map(|t| format!(" (first at step {t})"))
            .unwrap_or_default()
    );
    let known = [
        "task_name",
        "language_instruction",
        "env_name",
        "suite",
        "agent",
        "task_id",
        "episode_index",
        "seed",
        "checkpoint",
        "recorder",
    ];
    for (k, v) in &ep.meta {
        if known.contains(&k.as_str())
            && !matches!(k.as_str(), "task_name" | "language_instruction")
        {
            s += &format!("  {k:<13} {v}\n");
        }
    }
    for (k, v) in &ep.meta {
        if !known.contains(&k.as_str()) {
            s += &format!("  {k:<13} {v}\n");
        }
    }
    s += &format!("  file size     {}\n", human_size(ep.file_size));
    s
}

/// Where the bundled sample episodes are: `$ATTNSCOPE_SAMPLES`, `samples/` beside the
/// checkout the binary was built in, or `samples/` in the current directory.
fn samples_dir() -> Option<std::path::PathBuf> {
    let mut candidates = Vec::new();
    if let Some(p) = std::env::var_os("ATTNSCOPE_SAMPLES") {
        candidates.push(std::path::PathBuf::from(p));
    }
    candidates.push(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("samples"));
    if let Ok(exe) = std::env::current_exe() {
        // target/<profile>/attnscope -> the checkout.
        if let Some(root) = exe.ancestors().nth(3) {
            candidates.push(root.join("samples"));
        }
    }
    candidates.push(std::path::PathBuf::from("samples"));
    candidates.into_iter().find(|p| p.is_dir())
}

fn cmd_demo(a: &DemoArgs) -> Result<u8, Failure> {
    let dir = samples_dir().ok_or_else(|| Failure {
        code: 1,
        message: "the sample episodes are not where this build expects them (samples/ of the \
                  checkout): set ATTNSCOPE_SAMPLES to their directory"
            .into(),
    })?;
    cmd_open(&[dir.to_string_lossy().into_owned()], &a.ui)
}

/// The app's `s`: the export module's files for the current step, into `--out`.
struct ExportSaver {
    out: std::path::PathBuf,
}

impl attnscope::tui::Saver for ExportSaver {
    fn save(&self, req: &attnscope::tui::SaveRequest) -> anyhow::Result<String> {
        let opts = attnscope::export::ExportOptions {
            params: req.params,
            target: req.target.clone(),
            layer: req.layer as i64,
            head: req.head,
            norm: req.norm,
            ..Default::default()
        };
        let files =
            attnscope::export::export_step(&req.episode, &req.cache, &opts, req.step, &self.out)
                .map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(format!("{} files in {}", files.len(), self.out.display()))
    }
}

fn cmd_open(paths: &[String], ui: &UiArgs) -> Result<u8, Failure> {
    let mut episodes = Vec::new();
    let mut errors = Vec::new();
    for e in catalog::expand(paths) {
        match e.result {
            Ok(eps) => episodes.extend(eps),
            Err(err) => errors.push(err.to_string()),
        }
    }
    for e in &errors {
        let _ = writeln!(std::io::stderr(), "attnscope: {e}");
    }
    if episodes.is_empty() {
        return Err(Failure {
            code: 1,
            message: format!("nothing to open in {}", paths.join(" ")),
        });
    }
    let opener = |address: &str| -> anyhow::Result<Vec<Episode>> { Ok(episode::open(address)?) };
    let opts = attnscope::tui::TuiOptions {
        theme: if ui.theme.is_empty() {
            "dark".into()
        } else {
            ui.theme.clone()
        },
        graphics: ui.graphics,
        keymap: ui.keymap.clone(),
    };
    attnscope::tui::run(
        episodes,
        Box::new(opener),
        Box::new(ExportSaver {
            out: ui.out.clone(),
        }),
        opts,
    )
    .map_err(|e| Failure {
        // Ended by a signal (the terminal restored): the status a shell gives a killed process.
        code: match e.downcast_ref::<attnscope::tui::terminal::Terminated>() {
            Some(t) => (128 + t.0) as u8,
            None => 1,
        },
        message: format!("{e:#}"),
    })?;
    Ok(0)
}

fn cmd_print(a: &PrintArgs) -> Result<u8, Failure> {
    use std::io::IsTerminal;
    let ep = episode::open_one(&a.file)?;
    if a.step >= ep.steps.max(1) {
        return Err(usage(format!(
            "{}: step {} out of range (valid: 0..={})",
            ep.address,
            a.step,
            ep.steps.saturating_sub(1)
        )));
    }
    let tty = std::io::stdout().is_terminal();
    let no_color = std::env::var("NO_COLOR").is_ok_and(|v| !v.is_empty());
    let color = match a.color {
        ColorArg::Always => true,
        ColorArg::Never => false,
        ColorArg::Auto => tty && !no_color,
    };
    let (tw, th) = if tty {
        crossterm::terminal::size().unwrap_or((160, 48))
    } else {
        (160, 48)
    };
    let width = a.width.unwrap_or(tw).clamp(20, 1000);
    let height = a.height.unwrap_or(th).clamp(10, 1000);
    let depth = if color {
        attnscope::tui::ColorDepth::from_vars(None, std::env::var("COLORTERM").ok().as_deref())
    } else {
        attnscope::tui::ColorDepth::None
    };
    let buf = attnscope::tui::render_once(
        ep,
        a.step,
        width,
        height,
        &a.theme,
        depth,
        std::time::Duration::from_secs(120),
    )
    .map_err(|e| Failure {
        code: 1,
        message: format!("{e:#}"),
    })?;
    out(&attnscope::export::ansi::buffer_to_ansi(&buf, color));
    Ok(0)
}

fn cmd_info(a: &InfoArgs) -> Result<u8, Failure> {
    let entries = catalog::expand(&a.paths);
    let mut episodes: Vec<&Episode> = Vec::new();
    let mut errors: Vec<String> = Vec::new();
    let mut json_items = Vec::new();
    for e in &entries {
        match &e.result {
            Ok(eps) => {
                for ep in eps {
                    json_items.push(info_json(ep));
                    episodes.push(ep);
                }
            }
            Err(err) => {
                json_items
                    .push(json!({"path": e.path.display().to_string(), "error": err.to_string()}));
                errors.push(err.to_string());
            }
        }
    }
    let any_dir = a.paths.iter().any(|p| std::path::Path::new(p).is_dir());
    if a.json {
        out(&(serde_json::to_string_pretty(&Value::Array(json_items)).unwrap_or_default() + "\n"));
    } else if episodes.len() == 1 && !any_dir {
        out(&info_block(episodes[0]));
    } else if !episodes.is_empty() || any_dir {
        let pw = episodes
            .iter()
            .map(|e| e.address.chars().count())
            .max()
            .unwrap_or(4)
            .max(4);
        let mut s = String::new();
        s += &format!(
            "{:<pw$} {:<12} {:>6} {:>6} {:<8} {}\n",
            "path", "kind", "steps", "tokens", "success", "task"
        );
        for ep in &episodes {
            s += &format!(
                "{:<pw$} {:<12} {:>6} {:>6} {:<8} {}\n",
                ep.address,
                ep.kind.as_str(),
                ep.steps,
                ep.tokens.as_ref().map(|t| t.len()).unwrap_or(0),
                success_str(ep.succeeded()),
                ep.task_name().unwrap_or_default()
            );
        }
        let ok = episodes
            .iter()
            .filter(|e| e.succeeded() == Some(true))
            .count();
        let steps: usize = episodes.iter().map(|e| e.steps).sum();
        let files = entries.iter().filter(|e| e.result.is_ok()).count();
        let bytes: u64 = entries
            .iter()
            .filter_map(|e| e.result.as_ref().ok().and_then(|v| v.first()))
            .map(|e| e.file_size)
            .sum();
        s += &format!(
            "total: {} episodes in {} files ({}), {} steps, {} succeeded, {} unreadable\n",
            episodes.len(),
            files,
            human_size(bytes),
            steps,
            ok,
            errors.len()
        );
        out(&s);
    }
    for e in &errors {
        let _ = writeln!(std::io::stderr(), "attnscope: {e}");
    }
    Ok(if errors.is_empty() { 0 } else { 1 })
}

fn method_of(m: MethodArg) -> Method {
    match m {
        MethodArg::Chefer => Method::Chefer,
        MethodArg::Raw => Method::Raw,
        MethodArg::Rollout => Method::Rollout,
        MethodArg::GradRollout => Method::GradRollout,
        MethodArg::Gradcam => Method::GradCam,
    }
}

fn heads_of(h: HeadsArg) -> Heads {
    match h {
        HeadsArg::Mean => Heads::Mean,
        HeadsArg::Gradnorm => Heads::GradNorm,
        HeadsArg::Max => Heads::Max,
    }
}

fn params_from(
    method: MethodArg,
    heads: HeadsArg,
    fusion: FusionArg,
    start_layer: i64,
    layer: i64,
) -> Params {
    Params {
        method: method_of(method),
        heads: heads_of(heads),
        fusion: match fusion {
            FusionArg::Mean => Fusion::Mean,
            FusionArg::Max => Fusion::Max,
            FusionArg::Min => Fusion::Min,
        },
        start_layer,
        layer,
    }
}

/// One row of numbers under the labels; columns past the row (padding at steps with fewer
/// tokens, `n_tokens`) show as `-`.
fn fmt_row(labels_w: &[usize], row: &[f64]) -> String {
    labels_w
        .iter()
        .enumerate()
        .map(|(i, w)| match row.get(i) {
            Some(x) => format!(" {:>w$.6}", x, w = *w),
            None => format!(" {:>w$}", "-", w = *w),
        })
        .collect()
}

fn cmd_relevancy(a: &RelevancyArgs) -> Result<u8, Failure> {
    let ep = episode::open_one(&a.file)?;
    let Some(tokens) = ep.tokens.clone() else {
        return Err(Failure {
            code: 1,
            message: format!("{}: the episode has no attention to explain", ep.address),
        });
    };
    let params = a.m.params();
    let target = match &a.target {
        Some(t) => {
            if ep.target(t).is_none() {
                return Err(usage(format!(
                    "{}: unknown target {t:?} (valid: {})",
                    ep.address,
                    ep.target_names()
                )));
            }
            Some(t.clone())
        }
        None => ep.targets.first().map(|t| t.name.clone()),
    };
    if params.method.needs_grad() && target.is_none() {
        return Err(Failure {
            code: 1,
            message: format!(
                "{}: method {} needs a target's gradient, and the file has no steps/grad \
                 (methods without one: raw, rollout)",
                ep.address,
                params.method.name()
            ),
        });
    }
    if let Some(&s) = a.step.iter().find(|&&s| s >= ep.steps) {
        return Err(usage(format!(
            "{}: step {s} out of range (valid: {})",
            ep.address,
            if ep.steps == 0 {
                "none".to_string()
            } else {
                format!("0..={}", ep.steps - 1)
            }
        )));
    }
    let steps: Vec<usize> = if a.step.is_empty() {
        (0..ep.steps).collect()
    } else {
        a.step.clone()
    };
    let target_name = target.clone().unwrap_or_default();
    let readout = analysis::readout_of(&ep).unwrap_or(0);
    let (readout_label, col_labels): (String, Vec<String>) = match &ep.decoder_tokens {
        Some(d) => (d.label[d.readout].clone(), tokens.label.clone()),
        None => (tokens.label[readout].clone(), tokens.label.clone()),
    };
    let mut items = Vec::new();
    let mut text = String::new();
    let widths: Vec<usize> = col_labels.iter().map(|l| l.len().max(10)).collect();
    text += &format!(
        "method {} · heads {} · target {} · readout {} ({})\n",
        params.method.name(),
        params.heads.name(),
        if params.method.needs_grad() {
            target_name.as_str()
        } else {
            "-"
        },
        readout_label,
        readout
    );
    if !a.full {
        text += &format!(
            "{:>6}{}\n",
            "step",
            col_labels
                .iter()
                .zip(&widths)
                .map(|(l, w)| format!(" {l:>w$}"))
                .collect::<String>()
        );
    }
    for &s in &steps {
        let st = analysis::read_step(&ep, s, &target_name, &params)?;
        let result = if a.full {
            analysis::full_matrix(&st, &params).map(|m| {
                let rows: Vec<Vec<f64>> = m.rows().into_iter().map(|r| r.to_vec()).collect();
                (None, Some(rows))
            })
        } else {
            analysis::readout_row(&st, &params, readout, ep.decoder_tokens.is_none())
                .map(|r| (Some(r.to_vec()), None))
        };
        match result {
            Ok((row, matrix)) => {
                let mut item = json!({"step": s, "t": ep.t.get(s)});
                if st.n_tokens != tokens.len() {
                    item["n_tokens"] = json!(st.n_tokens);
                }
                if let Some(row) = &row {
                    item["row"] = json!(row);
                    text += &format!("{s:>6}{}\n", fmt_row(&widths, row));
                }
                if let Some(m) = &matrix {
                    item["matrix"] = json!(m);
                    text += &format!("step {s}\n");
                    let row_labels: Vec<String> = match &ep.decoder_tokens {
                        Some(d) => d.label.clone(),
                        None => tokens.label.clone(),
                    };
                    let lw = row_labels.iter().map(|l| l.len()).max().unwrap_or(4);
                    text += &format!(
                        "{:>lw$}{}\n",
                        "",
                        col_labels
                            .iter()
                            .zip(&widths)
                            .map(|(l, w)| format!(" {l:>w$}"))
                            .collect::<String>()
                    );
                    for (i, r) in m.iter().enumerate() {
                        let label = row_labels.get(i).cloned().unwrap_or_else(|| i.to_string());
                        text += &format!("{label:>lw$}{}\n", fmt_row(&widths, r));
                    }
                }
                items.push(item);
            }
            Err(analysis::AnalysisError::Step { step, error }) => {
                let msg = error.to_string();
                text += &format!("{step:>6} invalid: {msg}\n");
                let _ = writeln!(
                    std::io::stderr(),
                    "attnscope: {}: step {step} is invalid: {msg}",
                    ep.address
                );
                items.push(json!({"step": step, "t": ep.t.get(step), "invalid": msg}));
            }
            Err(e) => return Err(e.into()),
        }
    }
    if a.json {
        let obj = json!({
            "method": params.method.name(),
            "heads": params.heads.name(),
            "fusion": params.fusion.name(),
            "start_layer": params.start_layer,
            "layer": params.layer,
            "target": if params.method.needs_grad() { Value::from(target_name) } else { Value::Null },
            "readout": readout,
            "readout_label": readout_label,
            "tokens": col_labels,
            "steps": items,
        });
        out(&(serde_json::to_string(&obj).unwrap_or_default() + "\n"));
    } else {
        out(&text);
    }
    Ok(0)
}

/// `A:B`, both ends included.
fn parse_range(s: &str) -> Option<(usize, usize)> {
    let (a, b) = s.split_once(':')?;
    let (a, b) = (a.trim().parse().ok()?, b.trim().parse().ok()?);
    (a <= b).then_some((a, b))
}

/// A progress bar on stderr, drawn only when stderr is a terminal.
struct Bar {
    on: bool,
    last: String,
}

impl Bar {
    fn new(on: bool) -> Self {
        Bar {
            on,
            last: String::new(),
        }
    }
    fn show(&mut self, what: &str, done: usize, total: usize) {
        if !self.on || total == 0 {
            return;
        }
        let w = 30;
        let filled = done * w / total;
        let line = format!(
            "\r{what:<28} [{}{}] {done}/{total}",
            "#".repeat(filled),
            " ".repeat(w - filled)
        );
        if line != self.last {
            let _ = write!(std::io::stderr(), "{line}");
            self.last = line;
        }
    }
    fn done(&self) {
        if self.on && !self.last.is_empty() {
            let _ = writeln!(std::io::stderr());
        }
    }
}

fn cmd_export(a: &ExportArgs) -> Result<u8, Failure> {
    use std::io::IsTerminal;
    let ep = episode::open_one(&a.file)?;
    let steps: Vec<usize> = if a.all_steps {
        (0..ep.steps).collect()
    } else if let Some(r) = &a.steps {
        let Some((lo, hi)) = parse_range(r) else {
            return Err(usage(format!(
                "--steps {r:?}: expected A:B with A <= B, e.g. 0:9 (both included; valid steps: {})",
                if ep.steps == 0 {
                    "none".to_string()
                } else {
                    format!("0..={}", ep.steps - 1)
                }
            )));
        };
        (lo..=hi).collect()
    } else {
        vec![a.step.unwrap_or(0)]
    };
    let head = match a.head.as_str() {
        "mean" => None,
        h => match h.parse::<usize>() {
            Ok(h) => Some(h),
            Err(_) => {
                return Err(usage(format!(
                    "--head {h:?}: expected a head number or `mean`"
                )))
            }
        },
    };
    let opts = export::ExportOptions {
        params: a.m.params(),
        target: a.target.clone(),
        layer: a.m.layer,
        head,
        norm: match a.norm {
            NormArg::PerStep => analysis::Normalisation::PerStep,
            NormArg::PerEpisode => analysis::Normalisation::PerEpisode,
        },
        format: match a.format {
            FormatArg::Png => export::Format::Png,
            FormatArg::Svg => export::Format::Svg,
            FormatArg::Both => export::Format::Both,
        },
        ..Default::default()
    };
    let cache = analysis::Cache::new();
    let mut bar = Bar::new(std::io::stderr().is_terminal() && (steps.len() > 1 || ep.steps > 50));
    let written = export::export_steps(&ep, &cache, &opts, &steps, &a.out, &mut |p| match p {
        export::Progress::Timeline {
            target,
            done,
            total,
        } => bar.show(&format!("relevancy {target}"), done, total),
        export::Progress::Step { done, total } => bar.show("writing steps", done, total),
    });
    bar.done();
    let written = written?;
    let mut s = String::new();
    for p in &written {
        s += &format!("{}\n", p.display());
    }
    out(&s);
    Ok(0)
}

fn share_cell(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.4}")
    } else {
        String::new()
    }
}

fn cmd_summary(a: &SummaryArgs) -> Result<u8, Failure> {
    let entries = catalog::expand(&a.paths);
    let mut errors = Vec::new();
    let mut episodes = Vec::new();
    for e in entries {
        match e.result {
            Ok(eps) => episodes.extend(eps),
            Err(err) => errors.push(err.to_string()),
        }
    }
    let params = Params {
        method: method_of(a.method),
        heads: heads_of(a.heads),
        ..Params::default()
    };
    let rows = summarise_all(&episodes, &params);
    let mut ok = Vec::new();
    for (ep, r) in episodes.iter().zip(rows) {
        match r {
            Ok(s) => ok.push(s),
            Err(e) => errors.push(format!("{}: {e}", ep.address)),
        }
    }
    match a.format {
        SummaryFormat::Json => {
            let v = json!({
                "method": params.method.name(),
                "heads": params.heads.name(),
                "episodes": ok,
            });
            out(&(serde_json::to_string_pretty(&v).unwrap_or_default() + "\n"));
        }
        SummaryFormat::Csv => out(&summary_csv(&ok)),
        SummaryFormat::Table => out(&summary_table(&ok, &params)),
    }
    for e in &errors {
        let _ = writeln!(std::io::stderr(), "attnscope: {e}");
    }
    Ok(if errors.is_empty() { 0 } else { 1 })
}

/// Summaries of many episodes, on every core: relevancy is computed in parallel (HDF5 reads
/// are serialised by the library's lock, the arithmetic is not).
fn summarise_all(
    episodes: &[Episode],
    params: &Params,
) -> Vec<Result<analysis::EpisodeSummary, analysis::AnalysisError>> {
    // A cache per episode: a summary computes each of its timelines once, and keeps none.
    attnscope::par::map(episodes, attnscope::par::threads(), |ep| {
        analysis::summarise(ep, &analysis::Cache::new(), params)
    })
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// CSV with the union of every episode's (target, group) columns, blank where an episode has
/// none.
fn summary_csv(rows: &[analysis::EpisodeSummary]) -> String {
    let mut cols: Vec<(String, String)> = Vec::new();
    for r in rows {
        for t in &r.targets {
            for g in &t.groups {
                let c = (t.target.clone(), g.clone());
                if !cols.contains(&c) {
                    cols.push(c);
                }
            }
        }
    }
    let mut s = String::from("path,kind,task_name,steps,success,first_success_step");
    for (t, g) in &cols {
        s += &format!(
            ",{},{}",
            csv_field(&format!("{t}.mean.{g}")),
            csv_field(&format!("{t}.final.{g}"))
        );
    }
    s.push('\n');
    for r in rows {
        s += &format!(
            "{},{},{},{},{},{}",
            csv_field(&r.path),
            r.kind,
            csv_field(r.task_name.as_deref().unwrap_or("")),
            r.steps,
            r.success.map(|b| b.to_string()).unwrap_or_default(),
            r.first_success_step
                .map(|b| b.to_string())
                .unwrap_or_default()
        );
        for (t, g) in &cols {
            let cell = r
                .targets
                .iter()
                .find(|x| &x.target == t)
                .and_then(|x| x.groups.iter().position(|y| y == g).map(|j| (x, j)));
            match cell {
                Some((x, j)) => {
                    let full = |v: f64| {
                        if v.is_finite() {
                            v.to_string()
                        } else {
                            String::new()
                        }
                    };
                    s += &format!(",{},{}", full(x.mean_share[j]), full(x.final_share[j]))
                }
                None => s += ",,",
            }
        }
        s.push('\n');
    }
    s
}

fn summary_table(rows: &[analysis::EpisodeSummary], params: &Params) -> String {
    let pw = rows
        .iter()
        .map(|r| r.path.chars().count())
        .max()
        .unwrap_or(4)
        .max(4);
    let mut s = format!(
        "relevancy shares: method {}, heads {}; mean over steps / final step\n",
        params.method.name(),
        params.heads.name()
    );
    s += &format!(
        "{:<pw$} {:>6} {:<8} {:>6}  {}\n",
        "path", "steps", "success", "first", "target: group mean/final ..."
    );
    for r in rows {
        let first = r
            .first_success_step
            .map(|x| x.to_string())
            .unwrap_or_else(|| "-".into());
        let lead = format!(
            "{:<pw$} {:>6} {:<8} {:>6}",
            r.path,
            r.steps,
            success_str(r.success),
            first
        );
        if r.targets.is_empty() {
            s += &format!("{lead}  (no attention)\n");
        }
        for (k, t) in r.targets.iter().enumerate() {
            let cells: Vec<String> = t
                .groups
                .iter()
                .enumerate()
                .map(|(j, g)| {
                    format!(
                        "{g} {}/{}",
                        share_cell(t.mean_share[j]),
                        share_cell(t.final_share[j])
                    )
                })
                .collect();
            let head = if k == 0 {
                lead.clone()
            } else {
                " ".repeat(lead.chars().count())
            };
            s += &format!("{head}  {}: {}\n", t.target, cells.join("  "));
        }
    }
    let ok = rows.iter().filter(|r| r.success == Some(true)).count();
    s += &format!("total: {} episodes, {} succeeded\n", rows.len(), ok);
    s
}
