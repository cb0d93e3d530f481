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

pub mod animation;
pub mod ansi;
pub mod figure;
pub mod font;
pub mod ramp;

use std::path::{Path, PathBuf};

use crate::analysis::request::{self, MapAsked, Request, RequestError, Resolved, Steps};
use crate::analysis::views::{self, format, AttentionChoice, Heatmap, Rows, ShareLines, Stack};
use crate::analysis::{self, AnalysisError, Cache, Normalisation, Timeline};
use crate::episode::Episode;
use crate::relevancy::{Method, Params};
use crate::report::StepReport;

use figure::{Figure, FrameFig, HeatmapFig, LinesFig, MatrixFig};
use ramp::Ramp;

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
    fn png(self) -> bool {
        matches!(self, FigureFormat::Png | FigureFormat::Both)
    }
    fn svg(self) -> bool {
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

pub use crate::analysis::request::DEFAULT_FRAME_MAP;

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

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// A wrong request: an unknown target, a step, layer or head out of range. The message
    /// lists the valid ones.
    #[error("{0}")]
    Usage(RequestError),
    /// A right request the episode cannot answer: the method needs a target's gradient and the
    /// file has none.
    #[error("{0}")]
    Unmet(RequestError),
    /// The episode could not be read, or a number not computed (boxed: it is large).
    #[error("{0}")]
    Analysis(Box<AnalysisError>),
    /// A file could not be written.
    #[error("{}: cannot write: {message}", path.display())]
    Write { path: PathBuf, message: String },
    /// A figure could not be drawn.
    #[error("{}: cannot draw: {message}", path.display())]
    Draw { path: PathBuf, message: String },
}

impl ExportError {
    /// Whether the request was wrong (rather than the input unreadable).
    pub fn is_usage(&self) -> bool {
        match self {
            ExportError::Usage(_) => true,
            ExportError::Analysis(a) => match a.as_ref() {
                AnalysisError::Episode(e) => e.is_usage(),
                _ => false,
            },
            _ => false,
        }
    }
}

impl From<RequestError> for ExportError {
    fn from(e: RequestError) -> Self {
        if e.is_usage() {
            ExportError::Usage(e)
        } else {
            ExportError::Unmet(e)
        }
    }
}

impl From<AnalysisError> for ExportError {
    fn from(e: AnalysisError) -> Self {
        ExportError::Analysis(Box::new(e))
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
}

/// The target of the share plot and the overlay: the chosen one, or the first.
pub fn chosen_target(ep: &Episode, opts: &ExportOptions) -> String {
    analysis::chosen_target(ep, opts.target.as_deref())
}

/// The targets whose heatmaps are drawn: the main targets and the chosen one; a single entry
/// (the chosen target) for methods that use no gradient.
pub fn heatmap_targets(ep: &Episode, opts: &ExportOptions) -> Vec<String> {
    let chosen = chosen_target(ep, opts);
    if !opts.params.method.per_target() {
        return vec![chosen];
    }
    let mut v: Vec<String> = ep.targets.iter().take(2).map(|t| t.name.clone()).collect();
    if !chosen.is_empty() && !v.contains(&chosen) {
        v.push(chosen);
    }
    v
}

/// Checks a request against the episode (through the one request layer,
/// [`crate::analysis::request`]): steps, target, layer and head, and whether the method has the
/// gradient it needs. Episodes without attention (LIBERO demonstrations) accept any relevancy
/// choice: they export frames, series and metadata only. The command line resolves its flags
/// with the same layer; the terminal app's `s` enters here.
pub fn check(ep: &Episode, opts: &ExportOptions, steps: &[usize]) -> Result<Resolved, ExportError> {
    Ok(Request {
        steps: Steps::Listed(steps.to_vec()),
        target: opts.target.clone(),
        map: Some(MapAsked::of(&opts.params)),
        gradient: true,
        attention: Some(opts.attention),
        ..Request::default()
    }
    .resolve(ep)?)
}

/// A name part safe in a file name.
fn safe(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// `stepNNNN`: the step zero-padded to 4 digits, or to the digits of the last step.
pub fn step_part(step: usize, steps: usize) -> String {
    let w = steps.saturating_sub(1).to_string().len().max(4);
    format!("step{step:0w$}")
}

/// What a relevancy figure shows: `<target>_<method>[_<heads>]` or `<method>` (see the module
/// docs).
pub fn relevancy_key(target: &str, params: &Params) -> String {
    let m = params.method.name();
    match params.method {
        Method::Chefer => format!("{}_{m}_{}", safe(target), params.heads.name()),
        Method::GradRollout | Method::GradCam => format!("{}_{m}", safe(target)),
        Method::Raw | Method::Rollout => m.to_string(),
        Method::Precomputed(name) => format!("precomputed_{}", safe(name)),
        Method::Shapley => format!("{}_shapley", safe(target)),
    }
}

/// The file stem of a heatmap.
pub fn heatmap_stem(target: &str, params: &Params, step: usize, steps: usize) -> String {
    format!(
        "heatmap_{}_{}",
        relevancy_key(target, params),
        step_part(step, steps)
    )
}

fn step_desc(ep: &Episode, step: usize) -> String {
    match ep.t.get(step) {
        Some(t) => format!("step {step} (t={t})"),
        None => format!("step {step}"),
    }
}

/// The heatmap figure of a heatmap at a step.
pub fn heatmap_figure(ep: &Episode, map: &Heatmap, step: usize, ramp: Ramp) -> HeatmapFig {
    let mut subtitle = format!(
        "{} · {} marked · normalised {}",
        figure_name(ep),
        step_desc(ep, step),
        map.norm.describe()
    );
    if !map.invalid.is_empty() {
        subtitle += &format!(" · {} invalid steps hatched", map.invalid.len());
    }
    if let Some(why) = &map.blank {
        subtitle += &format!(" · all zero: {why}");
    }
    if let Some(w) = ep.target(&map.target).and_then(|t| t.warning.as_ref()) {
        subtitle += &format!(" · recorder warning: {w}");
    }
    let subtitle = figure::fit_text(&subtitle, 12.0, figure::HEAT_W - 20);
    HeatmapFig {
        title: map.title.clone(),
        subtitle,
        labels: map.labels.clone(),
        values: map.values.clone(),
        range: map.range,
        present: map.present.clone(),
        step,
        ramp,
    }
}

/// The share plot of share lines at a step (written as `modality_<key>_stepNNNN`).
pub fn share_figure(ep: &Episode, lines: &ShareLines, step: usize) -> LinesFig {
    LinesFig {
        title: format!(
            "share of relevancy per input · {} · {}",
            lines.title,
            step_desc(ep, step)
        ),
        x_desc: "step",
        y_desc: format!("share of the readout row ({})", lines.axis_label()),
        names: lines.lines().0,
        data: lines.lines().1,
        step,
        invalid: lines.invalid.clone(),
        y_range: Some(lines.y_range()),
    }
}

/// A step's deletion curves: each method's in the file's order (a method keeps its colour
/// from step to step), with its rank and gap at the step in the legend, the Shapley order's,
/// and the random orders' mean.
pub fn faithfulness_figure(ep: &Episode, st: &crate::analysis::faith::FaithStep) -> LinesFig {
    use crate::analysis::faith::SHAPLEY;
    let ranked: Vec<&str> = st.ranked().iter().map(|m| m.key.as_str()).collect();
    let mut names = Vec::new();
    let mut cols: Vec<&[f64]> = Vec::new();
    for m in &st.methods {
        let rank = ranked.iter().position(|k| *k == m.key).map(|r| r + 1);
        let standing = format::standing(rank, ranked.len(), m.gap, m.key == SHAPLEY);
        names.push(format!("{} {standing}", m.key));
        cols.push(&m.deletion);
    }
    if let Some(r) = &st.random {
        names.push(format!(
            "random (mean) area {}",
            format::number(r.area_mean)
        ));
        cols.push(&r.deletion_mean);
    }
    let k = st.k.len();
    let data = ndarray::Array2::from_shape_fn((k, cols.len()), |(i, j)| {
        cols[j].get(i).copied().unwrap_or(f64::NAN)
    });
    // x: the points; they are k itself where every count of tokens is a point.
    let every_k = st.k.iter().enumerate().all(|(i, &k)| i == k);
    LinesFig {
        title: format!(
            "deletion curves · target {} · {} · legend: rank and gap at the step · {}",
            st.target,
            step_desc(ep, st.step),
            figure_name(ep)
        ),
        x_desc: if every_k {
            "tokens knocked out, most relevant first"
        } else {
            "tenths of the tokens knocked out, most relevant first"
        },
        y_desc: "output deviation |y_k - y_0| / |y_0|".to_string(),
        names,
        data,
        step: usize::MAX,
        invalid: Vec::new(),
        y_range: None,
    }
}

/// The attention figure of one stack at a step.
pub fn attention_figure(ep: &Episode, m: &views::AttentionMatrix, ramp: Ramp) -> MatrixFig {
    MatrixFig {
        title: format!("{} · {}", m.describe(), step_desc(ep, m.step)),
        subtitle: format!("{} · colour: probability / its maximum", figure_name(ep)),
        row_labels: m.rows.clone(),
        col_labels: m.cols.clone(),
        values: m.scaled(),
        range: (0.0, m.max),
        ramp,
    }
}

/// An attention figure's file stem: `attention_layer<K>_head<H>` for a single-stream model,
/// `attention_<stack>_layer<K>_head<H>` for each stack of an encoder-decoder one.
pub fn attention_stem(
    stack: Stack,
    layer: usize,
    head: Option<usize>,
    step: usize,
    steps: usize,
) -> String {
    let h = head.map(|h| h.to_string()).unwrap_or_else(|| "mean".into());
    let s = match stack {
        Stack::SelfAttn => String::new(),
        other => format!("{}_", other.name()),
    };
    format!(
        "attention_{s}layer{layer}_head{h}_{}",
        step_part(step, steps)
    )
}

/// A series plot (`proprio`, `action`, ...) at a step.
pub fn series_figure(
    ep: &Episode,
    name: &str,
    step: usize,
) -> Result<Option<LinesFig>, ExportError> {
    if ep.series_info(name).is_none() {
        return Ok(None);
    }
    let s = ep.read_series(name).map_err(AnalysisError::from)?;
    Ok(Some(LinesFig {
        title: format!("{name} · {} · {}", figure_name(ep), step_desc(ep, step)),
        x_desc: "step",
        y_desc: name.to_string(),
        names: s.info.columns.clone(),
        data: s.data,
        step,
        invalid: Vec::new(),
        y_range: None,
    }))
}

/// The action chunk predicted at a step (`action_chunk` [T, K, A]): a line per action dimension
/// over the chunk's `K` rows (k = 0 is this step's own).
pub fn chunk_figure(ep: &Episode, step: usize) -> Result<Option<LinesFig>, ExportError> {
    let Some(info) = ep.series_info("action_chunk") else {
        return Ok(None);
    };
    let s = ep
        .read_series("action_chunk")
        .map_err(AnalysisError::from)?;
    let (k, w) = (info.rows, info.width);
    let data = ndarray::Array2::from_shape_fn((k, w), |(j, d)| {
        s.data.get([step, j * w + d]).copied().unwrap_or(f64::NAN)
    });
    Ok(Some(LinesFig {
        title: format!(
            "action chunk predicted at {} · {}",
            step_desc(ep, step),
            figure_name(ep)
        ),
        x_desc: "k (steps ahead)",
        y_desc: "action".into(),
        names: info.columns.clone(),
        data,
        step: usize::MAX,
        invalid: Vec::new(),
        y_range: None,
    }))
}

/// The modality shares of the chosen target's timeline, with the language-via-FiLM line where
/// the file holds the FiLM attribution of that target.
pub(crate) fn share_lines(
    ep: &Episode,
    chosen_tl: Option<&Timeline>,
) -> Result<Option<ShareLines>, ExportError> {
    let Some(tl) = chosen_tl else {
        return Ok(None);
    };
    let film = if ep.film.contains(&tl.target) {
        Some(
            crate::analysis::faith::film_share(ep, &tl.target)
                .map_err(|e| ExportError::Analysis(Box::new(e)))?,
        )
    } else {
        None
    };
    Ok(ShareLines::new(ep, tl).map(|l| l.with_film(film)))
}

/// A camera frame of a step, with the patch overlay of `timeline` (the chosen target's timeline)
/// where the camera's tokens carry patches.
pub fn frame_figure(
    ep: &Episode,
    camera: &str,
    timeline: Option<&Timeline>,
    opts: &ExportOptions,
    step: usize,
) -> Result<FrameFig, ExportError> {
    let f = ep.read_frame(camera, step).map_err(AnalysisError::from)?;
    let (h, w, _) = f.pixels.dim();
    let overlay = timeline.and_then(|timeline| views::patch_overlay(ep, timeline, camera, step));
    let mut caption = format!("{camera} · {}", step_desc(ep, step));
    if let (Some(_), Some(timeline)) = (&overlay, timeline) {
        caption += &format!(
            " · overlay {}",
            relevancy_key(&timeline.target, &timeline.params)
        );
    }
    Ok(FrameFig {
        caption,
        pixels: f.pixels,
        scale: FrameFig::scale_for(h, w),
        overlay: overlay.map(|o| o.values),
        ramp: opts.ramp,
        legend: None,
    })
}

/// A camera frame of a step with an image-space map of `target` by `method` over it
/// (`views::frame_overlay`, each map over its own maximum), and its colour bar.
pub fn spatial_frame_figure(
    ep: &Episode,
    camera: &str,
    method: &str,
    target: &str,
    opts: &ExportOptions,
    step: usize,
) -> Result<Option<FrameFig>, ExportError> {
    let source = views::OverlaySource::Spatial(crate::episode::intern(method));
    let Some(ov) = views::frame_overlay(
        ep,
        None,
        source,
        views::OverlayScale::CameraMax,
        target,
        camera,
        step,
    )?
    else {
        return Ok(None);
    };
    let f = ep.read_frame(camera, step).map_err(AnalysisError::from)?;
    let (h, w, _) = f.pixels.dim();
    let (mh, mw) = ov.values.dim();
    Ok(Some(FrameFig {
        caption: format!(
            "{camera} · {} · {method} of {target} ({mh}×{mw} map)",
            step_desc(ep, step)
        ),
        pixels: f.pixels,
        scale: FrameFig::scale_for(h, w),
        overlay: Some(ov.values),
        ramp: opts.ramp,
        legend: Some(format!("{method} · target {target} · over the map's max")),
    }))
}

/// A spatial frame's file stem: `frame_<camera>_spatial_<target>_stepNNNN` for the default
/// method (`grad_x_act`), `frame_<camera>_spatial_<method>_<target>_stepNNNN` for the others.
pub fn spatial_stem(camera: &str, method: &str, target: &str, step: usize, steps: usize) -> String {
    let m = if method == "grad_x_act" {
        String::new()
    } else {
        format!("{}_", safe(method))
    };
    format!(
        "frame_{}_spatial_{m}{}_{}",
        safe(camera),
        safe(target),
        step_part(step, steps)
    )
}

/// Draws a figure into a file per format: `<out>/<stem>.png` and/or `.svg`.
pub fn write_figure(
    fig: &impl Figure,
    out: &Path,
    stem: &str,
    format: FigureFormat,
) -> Result<Vec<PathBuf>, ExportError> {
    font::ensure();
    let mut written = Vec::new();
    let (w, h) = fig.size();
    if format.png() || !fig.has_svg() {
        let path = out.join(format!("{stem}.png"));
        let (w, h, buf) = animation::render_rgb(fig).map_err(|e| ExportError::Draw {
            path: path.clone(),
            message: e,
        })?;
        image::save_buffer_with_format(
            &path,
            &buf,
            w,
            h,
            image::ExtendedColorType::Rgb8,
            image::ImageFormat::Png,
        )
        .map_err(|e| ExportError::Write {
            path: path.clone(),
            message: e.to_string(),
        })?;
        written.push(path);
    }
    if format.svg() && fig.has_svg() {
        let path = out.join(format!("{stem}.svg"));
        let mut s = String::new();
        {
            let root =
                plotters::backend::SVGBackend::with_string(&mut s, (w, h)).into_drawing_area();
            let draw_err = |e: String| ExportError::Draw {
                path: path.clone(),
                message: e,
            };
            fig.draw(&root).map_err(|e| draw_err(e.to_string()))?;
            root.present().map_err(|e| draw_err(e.to_string()))?;
        }
        std::fs::write(&path, s).map_err(|e| ExportError::Write {
            path: path.clone(),
            message: e.to_string(),
        })?;
        written.push(path);
    }
    Ok(written)
}

use plotters::prelude::IntoDrawingArea;

/// The timelines an export needs, computed (with progress) where the cache lacks them.
fn timelines(
    ep: &Episode,
    cache: &Cache,
    opts: &ExportOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<Vec<std::sync::Arc<Timeline>>, ExportError> {
    if ep.layout.is_none() {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    for target in heatmap_targets(ep, opts) {
        let timeline = match cache.get(ep, &target, &opts.params) {
            Some(timeline) => timeline,
            None => {
                let timeline = analysis::timeline(ep, &target, &opts.params, |done, total| {
                    progress(Progress::Timeline {
                        target: &target,
                        done,
                        total,
                    });
                    true
                })?;
                match timeline {
                    Some(timeline) => cache.insert(ep, timeline),
                    None => continue,
                }
            }
        };
        out.push(timeline);
    }
    Ok(out)
}

fn create_dir(out: &Path) -> Result<(), ExportError> {
    std::fs::create_dir_all(out).map_err(|e| ExportError::Write {
        path: out.to_path_buf(),
        message: e.to_string(),
    })
}

/// Writes every file of one step into `out` (created if missing) and returns their paths: what
/// the terminal app's `s` key calls with its episode, cache and choices. Timelines missing
/// from the cache are computed and cached.
pub fn export_step(
    ep: &Episode,
    cache: &Cache,
    opts: &ExportOptions,
    step: usize,
    out: &Path,
) -> Result<Vec<PathBuf>, ExportError> {
    export_steps(ep, cache, opts, &[step], out, &mut |_| {})
}

/// Writes every file of each of `steps` into `out`, reporting progress.
pub fn export_steps(
    ep: &Episode,
    cache: &Cache,
    opts: &ExportOptions,
    steps: &[usize],
    out: &Path,
    progress: &mut dyn FnMut(Progress),
) -> Result<Vec<PathBuf>, ExportError> {
    check(ep, opts, steps)?;
    create_dir(out)?;
    let timelines = timelines(ep, cache, opts, progress)?;
    let chosen = chosen_target(ep, opts);
    let chosen_tl = timelines
        .iter()
        .find(|t| t.target == chosen)
        .or_else(|| timelines.first())
        .cloned();
    // The faithfulness evaluation, read once for every step.
    let faith: Vec<crate::analysis::faith::FaithTarget> = match &ep.faithfulness {
        Some(f) => f
            .targets
            .iter()
            .map(|t| crate::analysis::faith::FaithTarget::load(ep, t))
            .collect::<Result<_, _>>()
            .map_err(|e| ExportError::Analysis(Box::new(e)))?,
        None => Vec::new(),
    };
    let mut written = Vec::new();
    for (k, &step) in steps.iter().enumerate() {
        written.extend(write_step(
            ep,
            opts,
            &timelines,
            chosen_tl.as_deref(),
            &faith,
            step,
            out,
        )?);
        progress(Progress::Step {
            done: k + 1,
            total: steps.len(),
        });
    }
    Ok(written)
}

fn write_step(
    ep: &Episode,
    opts: &ExportOptions,
    timelines: &[std::sync::Arc<Timeline>],
    chosen_tl: Option<&Timeline>,
    faith: &[crate::analysis::faith::FaithTarget],
    step: usize,
    out: &Path,
) -> Result<Vec<PathBuf>, ExportError> {
    let mut w = Vec::new();
    let sp = step_part(step, ep.steps);
    let fmt = opts.format;
    for timeline in timelines {
        let map = Heatmap::new(ep, timeline, opts.norm, Rows::Tokens);
        let fig = heatmap_figure(ep, &map, step, opts.ramp);
        let stem = heatmap_stem(&timeline.target, &timeline.params, step, ep.steps);
        w.extend(write_figure(&fig, out, &stem, fmt)?);
    }
    if let Some(lines) = share_lines(ep, chosen_tl)? {
        let fig = share_figure(ep, &lines, step);
        let stem = format!(
            "modality_{}_{sp}",
            relevancy_key(&lines.target, &lines.params)
        );
        w.extend(write_figure(&fig, out, &stem, fmt)?);
    }
    for name in ["proprio", "action"] {
        if let Some(fig) = series_figure(ep, name, step)? {
            w.extend(write_figure(&fig, out, &format!("{name}_{sp}"), fmt)?);
        }
    }
    if let Some(fig) = chunk_figure(ep, step)? {
        w.extend(write_figure(&fig, out, &format!("action_chunk_{sp}"), fmt)?);
    }
    let target = chosen_target(ep, opts);
    for cam in &ep.cameras {
        let fig = frame_figure(ep, &cam.name, chosen_tl, opts, step)?;
        let stem = format!("frame_{}_{sp}", safe(&cam.name));
        w.extend(write_figure(&fig, out, &stem, fmt)?);
        // The image-space maps of the chosen target over the frame, one figure per method.
        let methods: Vec<String> = ep
            .spatial_of(&cam.name)
            .filter(|m| m.target == target)
            .map(|m| m.method.clone())
            .collect();
        for method in methods {
            if let Some(fig) = spatial_frame_figure(ep, &cam.name, &method, &target, opts, step)? {
                let stem = spatial_stem(&cam.name, &method, &target, step, ep.steps);
                w.extend(write_figure(&fig, out, &stem, fmt)?);
            }
        }
    }
    if ep.layout.is_some() {
        let tensors = ep.read_step(step, None).map_err(AnalysisError::from)?;
        for (info, layer) in request::attention_layers(ep, &opts.attention)? {
            let head = opts.attention.head;
            let m = views::attention_matrix(&info, &tensors, layer, head)?;
            let fig = attention_figure(ep, &m, opts.ramp);
            let stem = attention_stem(info.stack, layer, head, step, ep.steps);
            w.extend(write_figure(&fig, out, &stem, fmt)?);
        }
    }
    for data in faith {
        let st = data.step(step);
        let fig = faithfulness_figure(ep, &st);
        let stem = format!("faithfulness_{}_{sp}", safe(&st.target));
        w.extend(write_figure(&fig, out, &stem, fmt)?);
    }
    let report = StepReport::new(ep, &opts.params, step)?.with_faithfulness(faith);
    let write = |path: PathBuf, body: String| -> Result<PathBuf, ExportError> {
        std::fs::write(&path, body).map_err(|e| ExportError::Write {
            path: path.clone(),
            message: e.to_string(),
        })?;
        Ok(path)
    };
    w.push(write(out.join(format!("{sp}.txt")), report.text())?);
    let json = serde_json::to_string_pretty(&report).map_err(|e| ExportError::Write {
        path: out.join(format!("{sp}.json")),
        message: e.to_string(),
    })?;
    w.push(write(out.join(format!("{sp}.json")), json + "\n")?);
    Ok(w)
}

/// How a figure names its episode: the file name (with `#demo_<i>`), not the whole path, so a
/// figure reads the same wherever the file lives.
fn figure_name(ep: &Episode) -> String {
    let base = ep
        .path
        .file_name()
        .map(|f| f.to_string_lossy().into_owned())
        .unwrap_or_else(|| ep.address.clone());
    match ep.address.rsplit_once('#') {
        Some((_, frag)) if ep.kind != crate::episode::Kind::Episode => format!("{base}#{frag}"),
        _ => base,
    }
}
