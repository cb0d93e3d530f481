//! Exporting steps: the request checked, the timelines computed once (through the cache), and
//! every file of each step written.

use std::path::{Path, PathBuf};

use crate::analysis::request::{self, MapAsked, Request, Resolved, Steps};
use crate::analysis::views::{self, Heatmap, Rows};
use crate::analysis::{self, AnalysisError, Cache, Timeline};
use crate::episode::Episode;
use crate::report::StepReport;

use super::make::{
    attention_figure, chunk_figure, faithfulness_figure, frame_figure, heatmap_figure,
    series_figure, share_figure, share_lines, spatial_frame_figure,
};
use super::names::{attention_stem, heatmap_stem, relevancy_key, safe, spatial_stem, step_part};
use super::write::{create_dir, write_figure};
use super::{ExportError, ExportOptions, Progress};

/// The target of the share plot and the overlay: the chosen one, or the first.
pub fn chosen_target(ep: &Episode, opts: &ExportOptions) -> String {
    analysis::chosen_target(ep, opts.target.as_deref())
}

/// The chosen target's timeline among `timelines` (the first where it has none): what the share
/// plot and the overlay draw, in a step's files and in an animation alike.
pub(crate) fn chosen_timeline(
    ep: &Episode,
    opts: &ExportOptions,
    timelines: &[std::sync::Arc<Timeline>],
) -> Option<std::sync::Arc<Timeline>> {
    let chosen = chosen_target(ep, opts);
    timelines
        .iter()
        .find(|t| t.target == chosen)
        .or_else(|| timelines.first())
        .cloned()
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

/// The timelines an export needs, computed (with progress) where the cache lacks them.
pub(crate) fn timelines(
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
    let chosen_tl = chosen_timeline(ep, opts, &timelines);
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
            progress,
        )?);
        progress(Progress::Step {
            done: k + 1,
            total: steps.len(),
        });
    }
    Ok(written)
}

#[allow(clippy::too_many_arguments)]
fn write_step(
    ep: &Episode,
    opts: &ExportOptions,
    timelines: &[std::sync::Arc<Timeline>],
    chosen_tl: Option<&Timeline>,
    faith: &[crate::analysis::faith::FaithTarget],
    step: usize,
    out: &Path,
    progress: &mut dyn FnMut(Progress),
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
    if ep.layout.is_some() && !ep.has_full(step) {
        // A reduced recording's step without its full tensors: its rows serve every other
        // figure, but not a layer's N x N attention.
        for (info, layer) in request::attention_layers(ep, &opts.attention)? {
            let head = opts.attention.head;
            let what = format!(
                "the attention figure ({})",
                views::AttentionMatrix::describe_choice(info.stack, layer, head)
            );
            progress(Progress::NotExported {
                step,
                what: &what,
                why: &ep.no_full_words(&[step]),
            });
        }
    } else if ep.layout.is_some() {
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
