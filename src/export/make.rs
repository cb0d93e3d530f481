//! The figures of a step, each made from a view model of [`crate::analysis::views`] with the
//! labels of its formatting module: a figure holds only what analysis computed.

use crate::analysis::views::{self, format, Heatmap, ShareLines};
use crate::analysis::{AnalysisError, Timeline};
use crate::episode::Episode;

use super::figure::{self, FrameFig, HeatmapFig, LinesFig, MatrixFig};
use super::names::{figure_name, relevancy_key, step_desc};
use super::ramp::Ramp;
use super::{ExportError, ExportOptions};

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
            "deletion curves · target {} · {}, {} · {} · legend: rank, gap · {}",
            st.target,
            st.strategy,
            st.measure,
            step_desc(ep, st.step),
            figure_name(ep)
        ),
        x_desc: match (every_k, st.strategy.as_str()) {
            (true, "knockout") => "tokens knocked out, most relevant first",
            (false, "knockout") => "tenths of the tokens knocked out, most relevant first",
            (true, _) => "tokens replaced (by the strategy's mean), most relevant first",
            (false, _) => {
                "tenths of the tokens replaced (by the strategy's mean), most relevant first"
            }
        },
        y_desc: ep
            .faithfulness
            .as_ref()
            .and_then(|f| {
                f.scales
                    .iter()
                    .find(|(s, _, _)| {
                        s.target == st.target
                            && s.strategy == st.strategy
                            && s.measure == st.measure
                    })
                    // The formula, without its scale's definition (the text export has it).
                    .map(|(_, _, d)| {
                        format!("{}: {}", st.measure, d.split(", ").next().unwrap_or(d))
                    })
            })
            .unwrap_or_else(|| format!("output deviation ({})", st.measure)),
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
        // A map that is 0 everywhere: the frame, and the words of why in place of a map.
        let Some(why) = views::spatial_zero_why(ep, method, target, camera, step) else {
            return Ok(None);
        };
        let f = ep.read_frame(camera, step).map_err(AnalysisError::from)?;
        let (h, w, _) = f.pixels.dim();
        return Ok(Some(FrameFig {
            caption: format!("{camera} · {} · {method} of {target}", step_desc(ep, step)),
            pixels: f.pixels,
            scale: FrameFig::scale_for(h, w),
            overlay: None,
            ramp: opts.ramp,
            legend: Some(why),
        }));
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
