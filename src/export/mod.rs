//! PNG, SVG and text renderings of the inspector's views, for scripts and papers.
//!
//! Every number drawn comes from [`crate::analysis`] (timelines, normalisation, modality shares,
//! readout rows, layer attention, patch relevancy): a figure and the terminal app's screen never
//! disagree. Library code: it prints nothing and returns the paths it wrote. The terminal app
//! calls [`export_step`] for its `s` key; the `export` command calls [`export_steps`].
//!
//! Files, named after what they show and the step (`step` zero-padded to at least 4 digits):
//!
//! | file | what |
//! | --- | --- |
//! | `heatmap_<key>_stepNNNN.png` | relevancy, tokens x steps, for each main target |
//! | `modality_<key>_stepNNNN.png` | the share of each input group over steps |
//! | `proprio_stepNNNN.png`, `action_stepNNNN.png` | a line per dimension |
//! | `frame_<camera>_stepNNNN.png` | the camera frame, upright, scaled up, patch overlay |
//! | `attention_layer<K>_head<H or mean>_stepNNNN.png` | one layer's attention, N x N |
//! | `stepNNNN.txt` | metadata, goal status, readout rows of every target and method |
//!
//! `<key>` is `<target>_<method>` for gradient methods (`action_chefer_mean` for chefer, with
//! its head weighting) and `<method>` for raw and rollout, which use no target. With
//! [`Format::Svg`] or [`Format::Both`], each figure but the raster frames is written as SVG too.

pub mod ansi;
pub mod figure;
pub mod font;
pub mod ramp;
mod text;

use std::path::{Path, PathBuf};

use crate::analysis::{self, AnalysisError, Cache, Normalisation, Timeline};
use crate::episode::Episode;
use crate::relevancy::{Heads, Method, Params};

use figure::{Figure, FrameFig, HeatmapFig, LinesFig, MatrixFig};
use ramp::Ramp;

pub use text::step_text;

/// Which files a figure is written as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Format {
    #[default]
    Png,
    Svg,
    Both,
}

impl Format {
    fn png(self) -> bool {
        matches!(self, Format::Png | Format::Both)
    }
    fn svg(self) -> bool {
        matches!(self, Format::Svg | Format::Both)
    }
}

/// What to export: the relevancy parameters and the views' choices, as the terminal app holds
/// them.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportOptions {
    /// Method, head weighting, fusion, start layer and layer of the relevancy figures.
    pub params: Params,
    /// The target of the modality plot and the frame overlay (a heatmap is drawn for it too
    /// when it is not one of the two main targets). `None`: the first target.
    pub target: Option<String>,
    /// The layer of the attention matrix; negative counts from the end (-1: the last).
    pub layer: i64,
    /// The head of the attention matrix; `None`: the head mean.
    pub head: Option<usize>,
    /// How the heatmaps are normalised (the terminal app's default: per step).
    pub norm: Normalisation,
    pub format: Format,
    pub ramp: Ramp,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            params: Params::default(),
            target: None,
            layer: -1,
            head: None,
            norm: Normalisation::PerStep,
            format: Format::Png,
            ramp: ramp::VIRIDIS,
        }
    }
}

/// Why an export failed.
#[derive(Debug)]
pub enum ExportError {
    /// A wrong request: an unknown target, a step, layer or head out of range. The message
    /// lists the valid ones.
    Usage(String),
    /// The method needs a target's gradient and the file has none.
    NoGradient(String),
    /// The episode could not be read, or a number not computed (boxed: it is large).
    Analysis(Box<AnalysisError>),
    /// A file could not be written.
    Write { path: PathBuf, message: String },
    /// A figure could not be drawn.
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

impl std::fmt::Display for ExportError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ExportError::Usage(m) | ExportError::NoGradient(m) => f.write_str(m),
            ExportError::Analysis(e) => write!(f, "{e}"),
            ExportError::Write { path, message } => {
                write!(f, "{}: cannot write: {message}", path.display())
            }
            ExportError::Draw { path, message } => {
                write!(f, "{}: cannot draw: {message}", path.display())
            }
        }
    }
}

impl std::error::Error for ExportError {}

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

fn list(v: &[String]) -> String {
    if v.is_empty() {
        "none".into()
    } else {
        v.join(", ")
    }
}

/// The valid steps, for messages.
fn valid_steps(ep: &Episode) -> String {
    if ep.steps == 0 {
        "none".into()
    } else {
        format!("0..={}", ep.steps - 1)
    }
}

/// The target of the modality plot and the overlay: the chosen one, or the first.
pub fn chosen_target(ep: &Episode, opts: &ExportOptions) -> String {
    opts.target
        .clone()
        .or_else(|| ep.targets.first().map(|t| t.name.clone()))
        .unwrap_or_default()
}

/// The targets whose heatmaps are drawn: the two main targets (the first two) and the chosen
/// one; a single entry (the first target) for methods that use no gradient.
pub fn heatmap_targets(ep: &Episode, opts: &ExportOptions) -> Vec<String> {
    if !opts.params.method.needs_grad() {
        return vec![chosen_target(ep, opts)];
    }
    let mut v: Vec<String> = ep.targets.iter().take(2).map(|t| t.name.clone()).collect();
    let chosen = chosen_target(ep, opts);
    if !chosen.is_empty() && !v.contains(&chosen) {
        v.push(chosen);
    }
    v
}

/// The attention layer as an index, checked against the episode.
pub fn resolve_layer(ep: &Episode, layer: i64) -> Result<usize, ExportError> {
    let Some(l) = ep.layout.map(|l| l.layers()) else {
        return Err(ExportError::Usage(format!(
            "{}: the episode has no attention layers",
            ep.address
        )));
    };
    let idx = if layer < 0 { l as i64 + layer } else { layer };
    if idx < 0 || idx >= l as i64 {
        return Err(ExportError::Usage(format!(
            "{}: layer {layer} out of range (valid: 0..={}, or -{l}..=-1)",
            ep.address,
            l.saturating_sub(1)
        )));
    }
    Ok(idx as usize)
}

/// Checks a request against the episode: steps, target, layer and head, and whether the method
/// has the gradient it needs. Episodes without attention (LIBERO demonstrations) accept any
/// relevancy choice: they export frames, series and metadata only.
pub fn check(ep: &Episode, opts: &ExportOptions, steps: &[usize]) -> Result<(), ExportError> {
    if let Some(&s) = steps.iter().find(|&&s| s >= ep.steps) {
        return Err(ExportError::Usage(format!(
            "{}: step {s} out of range (valid: {})",
            ep.address,
            valid_steps(ep)
        )));
    }
    if ep.layout.is_none() {
        return Ok(());
    }
    let names: Vec<String> = ep.targets.iter().map(|t| t.name.clone()).collect();
    if let Some(t) = &opts.target {
        if ep.target(t).is_none() {
            return Err(ExportError::Usage(format!(
                "{}: unknown target {t:?} (valid: {})",
                ep.address,
                list(&names)
            )));
        }
    }
    if opts.params.method.needs_grad() && ep.targets.is_empty() {
        return Err(ExportError::NoGradient(format!(
            "{}: method {} needs a target's gradient, and the file has no steps/grad \
             (methods without one: raw, rollout)",
            ep.address,
            opts.params.method.name()
        )));
    }
    resolve_layer(ep, opts.layer)?;
    let heads = ep.layout.map(|l| l.heads()).unwrap_or(0);
    if let Some(h) = opts.head {
        if h >= heads {
            return Err(ExportError::Usage(format!(
                "{}: head {h} out of range (valid: 0..={} or mean)",
                ep.address,
                heads.saturating_sub(1)
            )));
        }
    }
    Ok(())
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

/// The labels of the tokens, with `[-k]` for tokens of earlier steps (as the terminal app
/// shows them).
pub fn token_labels(ep: &Episode) -> Vec<String> {
    let Some(t) = &ep.tokens else {
        return Vec::new();
    };
    (0..t.len())
        .map(|i| match t.step_offset.get(i).copied().unwrap_or(0) {
            0 => t.label[i].clone(),
            off => format!("{}[{off}]", t.label[i]),
        })
        .collect()
}

fn readout_label(ep: &Episode) -> String {
    match (&ep.decoder_tokens, &ep.tokens) {
        (Some(d), _) => d.label.get(d.readout).cloned().unwrap_or_default(),
        (None, Some(t)) => t.label.get(t.readout).cloned().unwrap_or_default(),
        _ => String::new(),
    }
}

fn params_desc(target: &str, params: &Params) -> String {
    let mut s = format!("method {}", params.method.name());
    match params.method {
        Method::Chefer => s += &format!(" · heads {}", params.heads.name()),
        Method::Rollout => s += &format!(" · fusion {}", params.fusion.name()),
        Method::Raw | Method::GradCam => s += &format!(" · layer {}", params.layer),
        Method::GradRollout => {}
    }
    if params.method.needs_grad() {
        s = format!("target {target} · {s}");
    }
    s
}

fn step_desc(ep: &Episode, step: usize) -> String {
    match ep.t.get(step) {
        Some(t) => format!("step {step} (t={t})"),
        None => format!("step {step}"),
    }
}

/// The heatmap of a timeline at a step, as the export draws it.
pub fn heatmap_figure(
    ep: &Episode,
    tl: &Timeline,
    opts: &ExportOptions,
    step: usize,
) -> HeatmapFig {
    let (values, range) = analysis::normalised(tl, opts.norm);
    let n = values.ncols();
    let valid_tokens = match &ep.n_tokens {
        Some(v) => v.clone(),
        None => vec![n; values.nrows()],
    };
    let norm = match opts.norm {
        Normalisation::PerStep => "per step (each step's max = 1)",
        Normalisation::PerEpisode => "per episode",
    };
    let mut subtitle = format!(
        "{} · {} marked · normalised {norm}",
        figure_name(ep),
        step_desc(ep, step)
    );
    if !tl.invalid.is_empty() {
        subtitle += &format!(" · {} invalid steps hatched", tl.invalid.len());
    }
    let mut labels = token_labels(ep);
    labels.truncate(n);
    HeatmapFig {
        title: format!(
            "relevancy of {} · {}",
            readout_label(ep),
            params_desc(&tl.target, &tl.params)
        ),
        subtitle,
        labels,
        values,
        range,
        valid_tokens,
        step,
        ramp: opts.ramp,
    }
}

fn shares_readout(ep: &Episode) -> Option<usize> {
    analysis::readout_of(ep).filter(|_| ep.decoder_tokens.is_none())
}

/// The modality plot of a timeline at a step.
pub fn modality_figure(ep: &Episode, tl: &Timeline, step: usize) -> Option<LinesFig> {
    let tokens = ep.tokens.as_ref()?;
    let shares = analysis::modality_shares(tl, tokens, shares_readout(ep));
    Some(LinesFig {
        title: format!(
            "share of relevancy per input · {} · {}",
            params_desc(&tl.target, &tl.params),
            step_desc(ep, step)
        ),
        y_desc: "share of the readout row".into(),
        names: shares.groups,
        data: shares.values,
        step,
        invalid: tl.invalid.iter().map(|(s, _)| *s).collect(),
        y_range: Some((0.0, 1.0)),
    })
}

/// The attention matrix of a step, as the export draws it.
pub fn attention_figure(
    ep: &Episode,
    opts: &ExportOptions,
    step: usize,
) -> Result<Option<MatrixFig>, ExportError> {
    if ep.layout.is_none() {
        return Ok(None);
    }
    let layer = resolve_layer(ep, opts.layer)?;
    let st = ep.read_step(step, None).map_err(AnalysisError::from)?;
    let m = analysis::layer_attention(&st, layer, opts.head)?;
    let max = m
        .iter()
        .filter(|x| x.is_finite())
        .fold(0.0f64, |a, &b| a.max(b));
    let scale = if max > 0.0 { max } else { 1.0 };
    let values = m.mapv(|x| x / scale);
    let mut labels = token_labels(ep);
    labels.truncate(values.nrows().max(values.ncols()));
    let head = opts
        .head
        .map(|h| format!("head {h}"))
        .unwrap_or_else(|| "head mean".into());
    Ok(Some(MatrixFig {
        title: format!(
            "attention · layer {layer} · {head} · {}",
            step_desc(ep, step)
        ),
        subtitle: format!("{} · colour: probability / its maximum", figure_name(ep)),
        labels,
        values,
        range: (0.0, scale),
        ramp: opts.ramp,
    }))
}

/// The attention matrix's file stem.
pub fn attention_stem(layer: usize, head: Option<usize>, step: usize, steps: usize) -> String {
    let h = head.map(|h| h.to_string()).unwrap_or_else(|| "mean".into());
    format!("attention_layer{layer}_head{h}_{}", step_part(step, steps))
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
        y_desc: name.to_string(),
        names: s.info.columns.clone(),
        data: s.data,
        step,
        invalid: Vec::new(),
        y_range: None,
    }))
}

/// A camera frame of a step, with the overlay of `tl` (the chosen target's timeline) where the
/// camera's tokens carry patches.
pub fn frame_figure(
    ep: &Episode,
    camera: &str,
    tl: Option<&Timeline>,
    opts: &ExportOptions,
    step: usize,
) -> Result<FrameFig, ExportError> {
    let f = ep.read_frame(camera, step).map_err(AnalysisError::from)?;
    let (h, w, _) = f.pixels.dim();
    let overlay = match (tl, &ep.tokens) {
        (Some(tl), Some(tokens)) if step < tl.steps() => {
            analysis::patch_relevancy(tokens, tl.rows.row(step), camera)
        }
        _ => None,
    };
    let mut caption = format!("{camera} · {}", step_desc(ep, step));
    if let (Some(_), Some(tl)) = (&overlay, tl) {
        caption += &format!(" · overlay {}", relevancy_key(&tl.target, &tl.params));
    }
    Ok(FrameFig {
        caption,
        pixels: f.pixels,
        scale: FrameFig::scale_for(h, w),
        overlay,
        ramp: opts.ramp,
    })
}

/// Draws a figure into a file per format: `<out>/<stem>.png` and/or `.svg`.
pub fn write_figure(
    fig: &impl Figure,
    out: &Path,
    stem: &str,
    format: Format,
) -> Result<Vec<PathBuf>, ExportError> {
    font::ensure();
    let mut written = Vec::new();
    let (w, h) = fig.size();
    if format.png() || !fig.has_svg() {
        let path = out.join(format!("{stem}.png"));
        let draw_err = |e: String| ExportError::Draw {
            path: path.clone(),
            message: e,
        };
        let mut buf = vec![255u8; w as usize * h as usize * 3];
        {
            let root =
                plotters::backend::BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
            fig.draw(&root).map_err(|e| draw_err(e.to_string()))?;
            root.present().map_err(|e| draw_err(e.to_string()))?;
        }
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
        let tl = match cache.get(ep, &target, &opts.params) {
            Some(tl) => tl,
            None => {
                let tl = analysis::timeline(ep, &target, &opts.params, |done, total| {
                    progress(Progress::Timeline {
                        target: &target,
                        done,
                        total,
                    });
                    true
                })?;
                match tl {
                    Some(tl) => cache.insert(ep, tl),
                    None => continue,
                }
            }
        };
        out.push(tl);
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
/// the terminal app's `s` key calls with its episode, cache and view choices. Timelines missing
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
    let tls = timelines(ep, cache, opts, progress)?;
    let chosen = chosen_target(ep, opts);
    let chosen_tl = tls
        .iter()
        .find(|t| t.target == chosen)
        .or_else(|| tls.first())
        .cloned();
    let mut written = Vec::new();
    for (k, &step) in steps.iter().enumerate() {
        written.extend(write_step(ep, opts, &tls, chosen_tl.as_deref(), step, out)?);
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
    tls: &[std::sync::Arc<Timeline>],
    chosen_tl: Option<&Timeline>,
    step: usize,
    out: &Path,
) -> Result<Vec<PathBuf>, ExportError> {
    let mut w = Vec::new();
    let sp = step_part(step, ep.steps);
    let fmt = opts.format;
    for tl in tls {
        let fig = heatmap_figure(ep, tl, opts, step);
        let stem = heatmap_stem(&tl.target, &tl.params, step, ep.steps);
        w.extend(write_figure(&fig, out, &stem, fmt)?);
    }
    if let Some(tl) = chosen_tl {
        if let Some(fig) = modality_figure(ep, tl, step) {
            let stem = format!("modality_{}_{sp}", relevancy_key(&tl.target, &tl.params));
            w.extend(write_figure(&fig, out, &stem, fmt)?);
        }
    }
    for name in ["proprio", "action"] {
        if let Some(fig) = series_figure(ep, name, step)? {
            w.extend(write_figure(&fig, out, &format!("{name}_{sp}"), fmt)?);
        }
    }
    for cam in &ep.cameras {
        let fig = frame_figure(ep, &cam.name, chosen_tl, opts, step)?;
        let stem = format!("frame_{}_{sp}", safe(&cam.name));
        w.extend(write_figure(&fig, out, &stem, fmt)?);
    }
    if let Some(fig) = attention_figure(ep, opts, step)? {
        let layer = resolve_layer(ep, opts.layer)?;
        let stem = attention_stem(layer, opts.head, step, ep.steps);
        w.extend(write_figure(&fig, out, &stem, fmt)?);
    }
    let path = out.join(format!("{sp}.txt"));
    let txt = step_text(ep, opts, step)?;
    std::fs::write(&path, txt).map_err(|e| ExportError::Write {
        path: path.clone(),
        message: e.to_string(),
    })?;
    w.push(path);
    Ok(w)
}

/// One readout row of the text file: target, method, and the row or why the core refused it.
pub type ReadoutRow = (String, Method, Result<Vec<f64>, String>);

/// The readout rows of one step: per target, per method (head mean; raw and rollout once, under
/// the first target), with `Err` for a step the core refused. For episodes without attention: none. What the text file prints.
pub fn readout_rows(
    ep: &Episode,
    opts: &ExportOptions,
    step: usize,
) -> Result<Vec<ReadoutRow>, ExportError> {
    let mut rows = Vec::new();
    if ep.layout.is_none() {
        return Ok(rows);
    }
    let targets: Vec<String> = if ep.targets.is_empty() {
        vec![String::new()]
    } else {
        ep.targets.iter().map(|t| t.name.clone()).collect()
    };
    for target in &targets {
        for method in Method::ALL {
            // Methods without a gradient give one row whatever the target: listed once.
            if (method.needs_grad() && target.is_empty())
                || (!method.needs_grad() && *target != targets[0])
            {
                continue;
            }
            let params = Params {
                method,
                heads: Heads::Mean,
                ..opts.params
            };
            let row = match analysis::step_row(ep, step, target, &params) {
                Ok(r) => Ok(r.to_vec()),
                Err(AnalysisError::Step { error, .. }) => Err(error.to_string()),
                Err(e) => return Err(e.into()),
            };
            rows.push((target.clone(), method, row));
        }
    }
    Ok(rows)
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
        Some((_, frag)) if ep.kind == crate::episode::Kind::LiberoDemo => format!("{base}#{frag}"),
        _ => base,
    }
}
