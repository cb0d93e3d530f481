//! An animated picture of an episode: one frame per step, each the step's camera frames, the
//! relevancy heatmaps with the step marked and the share plot, composed from the same
//! figures (and so the same view models) as the PNGs. Written as one GIF, or as an MP4 through
//! an `ffmpeg` found on `PATH` (the frames piped to it as raw RGB).
//!
//! The GIF has one global palette of 255 colours and a transparent index: the colour ramp's
//! stops and the figures' fixed colours exactly, greys for the anti-aliased text, and the rest
//! picked by NeuQuant from the camera frames of a sample of steps. After the first, each frame
//! holds only the rectangle that changed, its unchanged pixels transparent: the figures'
//! paper, axes and legends are written once.
//!
//! This file composes the frames; `gif_sink` (the palette and the GIF encoder) and `ffmpeg`
//! (the MP4 through an ffmpeg process) write them.

mod ffmpeg;
mod gif_sink;

use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::figure::{DrawResult, Figure, FrameFig, HeatmapFig, LinesFig};
use super::font::FAMILY;
use super::ramp;
use super::{
    check, chosen_target, chosen_timeline, create_dir, frame_figure, heatmap_figure, relevancy_key,
    series_figure, share_figure, share_lines, spatial_frame_figure, step_part, timelines,
    ExportError, ExportOptions, Progress,
};
use crate::analysis::request::RequestError;
use crate::analysis::views::format::{self, Cut};
use crate::analysis::views::{Heatmap, Rows, ShareLines};
use crate::analysis::Timeline;
use crate::episode::Episode;

use ffmpeg::Mp4Sink;
pub use ffmpeg::{find_ffmpeg, no_ffmpeg};
use gif_sink::GifSink;

/// How an animation is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AnimationFormat {
    /// One GIF (the `gif` crate's encoder, a palette of our own).
    Gif,
    /// One MP4, encoded by an `ffmpeg` on `PATH`.
    Mp4,
}

impl AnimationFormat {
    pub fn name(self) -> &'static str {
        match self {
            AnimationFormat::Gif => "gif",
            AnimationFormat::Mp4 => "mp4",
        }
    }
}

/// The default frame rate of an animation, in steps per second.
pub const DEFAULT_FPS: u32 = 10;

/// The longer side of a camera frame in an animation, about (128 x 128 cameras are drawn at
/// 256 x 256: two thirds of the PNGs' size, to keep the frames and the file small).
pub const CAMERA_SIDE: usize = 256;

/// The width the figures of a frame are drawn at.
const WIDTH: i32 = 960;

const HEADER_H: i32 = 30;

const HEADER_SIZE: f64 = 15.0;

const GAP: i32 = 8;

/// One frame of an animation: the figures of a step, laid out top to bottom: a header line,
/// the camera frames side by side, the heatmaps, the share plot (or, for an episode without
/// attention, the series plots).
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeFrameFig {
    /// `file · task · step k of T · outcome`.
    pub header: String,
    pub cameras: Vec<FrameFig>,
    /// The camera row's height at least: the tallest a camera's figure is at any step (a
    /// step whose image-space map is 0 everywhere has lines of words in place of its colour
    /// bar), so every frame has the same layout and none is cut to the first's size.
    pub camera_row_h: u32,
    pub heatmaps: Vec<HeatmapFig>,
    /// The share plot, then (without attention) the series plots.
    pub lines: Vec<LinesFig>,
}

/// Where each figure of an [`EpisodeFrameFig`] sits: the top-left corner of each, in the
/// frame's pixels.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameLayout {
    pub width: u32,
    pub height: u32,
    pub cameras: Vec<(i32, i32)>,
    pub heatmaps: Vec<(i32, i32)>,
    pub lines: Vec<(i32, i32)>,
}

impl EpisodeFrameFig {
    /// Where the figures go. The size is rounded up to even numbers (what an MP4's chroma
    /// subsampling needs).
    pub fn layout(&self) -> FrameLayout {
        let mut y = HEADER_H;
        let mut x = 0;
        let mut cameras = Vec::new();
        let mut row_h = self.camera_row_h as i32;
        for c in &self.cameras {
            let (w, h) = c.size();
            cameras.push((x, y));
            x += w as i32 + GAP;
            row_h = row_h.max(h as i32);
        }
        let mut width = WIDTH.max(x - GAP);
        if !self.cameras.is_empty() {
            y += row_h + GAP;
        }
        let mut place = |sizes: Vec<(u32, u32)>| -> Vec<(i32, i32)> {
            sizes
                .into_iter()
                .map(|(w, h)| {
                    let at = (0, y);
                    y += h as i32;
                    width = width.max(w as i32);
                    at
                })
                .collect()
        };
        let heatmaps = place(self.heatmaps.iter().map(|f| f.size()).collect());
        let lines = place(self.lines.iter().map(|f| f.size()).collect());
        let even = |v: i32| (v + 1) / 2 * 2;
        FrameLayout {
            width: even(width) as u32,
            height: even(y) as u32,
            cameras,
            heatmaps,
            lines,
        }
    }
}

fn sub<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    at: (i32, i32),
    size: (u32, u32),
) -> DrawingArea<DB, Shift> {
    root.clone().shrink(at, size)
}

impl Figure for EpisodeFrameFig {
    fn size(&self) -> (u32, u32) {
        let l = self.layout();
        (l.width, l.height)
    }
    fn has_svg(&self) -> bool {
        false
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        let l = self.layout();
        root.fill(&RGBColor(ramp::PAPER.0, ramp::PAPER.1, ramp::PAPER.2))?;
        let ink = RGBColor(ramp::INK.0, ramp::INK.1, ramp::INK.2);
        let style = TextStyle::from((FAMILY, HEADER_SIZE).into_font())
            .color(&ink)
            .pos(Pos::new(HPos::Left, VPos::Center));
        root.draw_text(&self.header, &style, (10, HEADER_H / 2))?;
        for (f, &at) in self.cameras.iter().zip(&l.cameras) {
            f.draw(&sub(root, at, f.size()))?;
        }
        for (f, &at) in self.heatmaps.iter().zip(&l.heatmaps) {
            f.draw(&sub(root, at, f.size()))?;
        }
        for (f, &at) in self.lines.iter().zip(&l.lines) {
            f.draw(&sub(root, at, f.size()))?;
        }
        Ok(())
    }
}

/// The file an animation of `steps` is written to: `animation_<key>_stepAAAA-BBBB.<ext>`, the
/// key of the chosen target's map (`animation_action_chefer_mean_step0000-0119.gif`), or
/// `animation_stepAAAA-BBBB` for an episode without attention.
pub fn animation_path(
    ep: &Episode,
    opts: &ExportOptions,
    steps: &[usize],
    out: &Path,
    format: AnimationFormat,
) -> PathBuf {
    let first = steps.first().copied().unwrap_or(0);
    let last = steps.last().copied().unwrap_or(0);
    let range = format!(
        "{}-{}",
        step_part(first, ep.steps),
        step_part(last, ep.steps).trim_start_matches("step")
    );
    let stem = if ep.layout.is_some() {
        format!(
            "animation_{}_{range}",
            relevancy_key(&chosen_target(ep, opts), &opts.params)
        )
    } else {
        format!("animation_{range}")
    };
    out.join(format!("{stem}.{}", format.name()))
}

/// What every frame of an animation is drawn from: the heatmaps and share lines of the
/// episode's timelines, computed once.
struct Views {
    heatmaps: Vec<Heatmap>,
    shares: Option<ShareLines>,
    chosen: Option<std::sync::Arc<Timeline>>,
}

impl Views {
    fn new(
        ep: &Episode,
        opts: &ExportOptions,
        timelines: &[std::sync::Arc<Timeline>],
    ) -> Result<Views, ExportError> {
        let chosen_tl = chosen_timeline(ep, opts, timelines);
        Ok(Views {
            heatmaps: timelines
                .iter()
                .map(|t| Heatmap::new(ep, t, opts.norm, Rows::Tokens))
                .collect(),
            shares: share_lines(ep, chosen_tl.as_deref())?,
            chosen: chosen_tl,
        })
    }
}

/// The frame of one step, as [`export_animation`] draws it (timelines through `cache`).
pub fn episode_frame(
    ep: &Episode,
    cache: &crate::analysis::Cache,
    opts: &ExportOptions,
    step: usize,
) -> Result<EpisodeFrameFig, ExportError> {
    check(ep, opts, &[step])?;
    let timelines = timelines(ep, cache, opts, &mut |_| {})?;
    let views = Views::new(ep, opts, &timelines)?;
    frame_of(ep, opts, &views, step)
}

fn frame_of(
    ep: &Episode,
    opts: &ExportOptions,
    views: &Views,
    step: usize,
) -> Result<EpisodeFrameFig, ExportError> {
    let mut cameras = Vec::new();
    let mut camera_row_h = 0;
    for cam in &ep.cameras {
        let mut f = camera_frame(ep, opts, views, &cam.name, step)?;
        let (h, w, _) = f.pixels.dim();
        f.scale = (CAMERA_SIDE / h.max(w).max(1)).clamp(1, 64);
        // The figure as a step where its map is 0 everywhere draws it: its words' lines.
        let target = chosen_target(ep, opts);
        let zero = opts
            .frame_map
            .as_deref()
            .and_then(|m| crate::analysis::views::spatial_zero_words(ep, m, &target, &cam.name));
        if let Some(words) = zero {
            let as_zero = FrameFig {
                overlay: None,
                legend: Some(words),
                ..f.clone()
            };
            camera_row_h = camera_row_h.max(as_zero.size().1);
        }
        camera_row_h = camera_row_h.max(f.size().1);
        cameras.push(f);
    }
    let heatmaps = views
        .heatmaps
        .iter()
        .map(|m| heatmap_figure(ep, m, step, opts.ramp))
        .collect();
    let mut lines = Vec::new();
    if let Some(s) = &views.shares {
        lines.push(share_figure(ep, s, step));
    }
    if ep.layout.is_none() {
        for name in ["proprio", "action"] {
            if let Some(f) = series_figure(ep, name, step)? {
                lines.push(f);
            }
        }
    }
    let outcome = format::outcome_line(ep.succeeded(), ep.first_success());
    let mut fig = EpisodeFrameFig {
        header: String::new(),
        cameras,
        camera_row_h,
        heatmaps,
        lines,
    };
    let room = fig.layout().width as i32 - 20;
    fig.header = header(
        &super::figure_name(ep),
        ep.task_name().as_deref(),
        &format!("step {step} of {} · {outcome}", ep.steps),
        room,
    );
    Ok(fig)
}

/// A camera's frame in an animation: the image-space map `opts.frame_map` of the chosen target
/// over it where the file holds that map for this camera, else the frame with the patch overlay
/// of the chosen target's timeline (patch tokens) or none.
fn camera_frame(
    ep: &Episode,
    opts: &ExportOptions,
    views: &Views,
    camera: &str,
    step: usize,
) -> Result<FrameFig, ExportError> {
    if let Some(method) = &opts.frame_map {
        let target = chosen_target(ep, opts);
        if ep.spatial_map(method, &target, camera).is_some() {
            if let Some(f) = spatial_frame_figure(ep, camera, method, &target, opts, step)? {
                return Ok(f);
            }
        }
    }
    frame_figure(ep, camera, views.chosen.as_deref(), opts, step)
}

/// `name · task · rest` in at most `room` pixels at the header's size: the task left out where
/// the name already says it (a LIBERO file is named after its task) or there is no room, then
/// the name cut in the middle.
fn header(name: &str, task: Option<&str>, rest: &str, room: i32) -> String {
    super::font::ensure();
    let width = |s: &str| super::figure::text_width(s, HEADER_SIZE);
    if let Some(task) = task.filter(|t| !name.contains(t)) {
        let full = format!("{name} · {task} · {rest}");
        if width(&full) <= room {
            return full;
        }
    }
    let rest = format!(" · {rest}");
    let name = super::figure::fit_pixels(name, HEADER_SIZE, room - width(&rest), Cut::Middle);
    format!("{name}{rest}")
}

/// Draws a figure into an RGB buffer of its own size.
pub fn render_rgb(fig: &impl Figure) -> Result<(u32, u32, Vec<u8>), String> {
    super::font::ensure();
    let (w, h) = fig.size();
    let mut buf = vec![255u8; w as usize * h as usize * 3];
    {
        let root =
            plotters::backend::BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        fig.draw(&root).map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())?;
    }
    Ok((w, h, buf))
}

/// Writes an animation of `steps` into `out` (created if missing) and returns its path. Every
/// frame has the size of the first; `fps` frames a second.
#[allow(clippy::too_many_arguments)]
pub fn export_animation(
    ep: &Episode,
    cache: &crate::analysis::Cache,
    opts: &ExportOptions,
    steps: &[usize],
    out: &Path,
    format: AnimationFormat,
    fps: u32,
    progress: &mut dyn FnMut(Progress),
) -> Result<PathBuf, ExportError> {
    check(ep, opts, steps)?;
    if steps.is_empty() {
        return Err(RequestError::NoSteps {
            address: ep.address.clone(),
        }
        .into());
    }
    let ffmpeg = match format {
        AnimationFormat::Mp4 => {
            Some(find_ffmpeg().ok_or(ExportError::Usage(RequestError::NoFfmpeg))?)
        }
        AnimationFormat::Gif => None,
    };
    create_dir(out)?;
    let timelines = timelines(ep, cache, opts, progress)?;
    let views = Views::new(ep, opts, &timelines)?;
    let path = animation_path(ep, opts, steps, out, format);
    let draw_err = |e: String| ExportError::Draw {
        path: path.clone(),
        message: e,
    };
    let first = frame_of(ep, opts, &views, steps[0])?;
    let layout = first.layout();
    let (w, h) = (layout.width, layout.height);
    let mut sink: Box<dyn FrameSink> = match ffmpeg {
        Some(bin) => Box::new(Mp4Sink::start(&bin, &path, w, h, fps)?),
        None => Box::new(GifSink::new(ep, opts, &views, steps, &path, w, h, fps)?),
    };
    let mut fig = Some(first);
    for (k, &step) in steps.iter().enumerate() {
        let f = match fig.take() {
            Some(f) => f,
            None => frame_of(ep, opts, &views, step)?,
        };
        let (fw, fh, rgb) = render_rgb(&f).map_err(draw_err)?;
        // A later frame may differ in size (a longer title); every frame is the first's size.
        let rgb = if (fw, fh) == (w, h) {
            rgb
        } else {
            fit(&rgb, fw, fh, w, h)
        };
        sink.frame(&rgb)?;
        progress(Progress::Step {
            done: k + 1,
            total: steps.len(),
        });
    }
    sink.finish()?;
    Ok(path)
}

/// `rgb` (`w` x `h`) cut or padded with paper to `tw` x `th`.
fn fit(rgb: &[u8], w: u32, h: u32, tw: u32, th: u32) -> Vec<u8> {
    let mut out = vec![255u8; tw as usize * th as usize * 3];
    let cw = w.min(tw) as usize * 3;
    for y in 0..h.min(th) as usize {
        let src = y * w as usize * 3;
        let dst = y * tw as usize * 3;
        out[dst..dst + cw].copy_from_slice(&rgb[src..src + cw]);
    }
    out
}

/// Where an animation's frames go: a GIF, or an ffmpeg.
trait FrameSink {
    fn frame(&mut self, rgb: &[u8]) -> Result<(), ExportError>;
    fn finish(self: Box<Self>) -> Result<(), ExportError>;
}

fn write_err(path: &Path, e: impl std::fmt::Display) -> ExportError {
    ExportError::Write {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::header;

    #[test]
    fn the_header_fits_its_frame() {
        let w = |s: &str| super::super::figure::text_width(s, super::HEADER_SIZE);
        let h = header(
            "ep.h5",
            Some("KITCHEN_SCENE3_turn_on_the_stove"),
            "step 3 of 9",
            940,
        );
        assert_eq!(h, "ep.h5 · KITCHEN_SCENE3_turn_on_the_stove · step 3 of 9");
        // A LIBERO demo is named after its task: said once.
        let name = "KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5#demo_0";
        let h = header(
            name,
            Some("KITCHEN_SCENE1_put_the_black_bowl_on_the_plate"),
            "step 4",
            940,
        );
        assert_eq!(h, format!("{name} · step 4"));
        // Too long: the name is cut in the middle, the step and outcome kept whole.
        let long = format!("{}{}", "a".repeat(150), "_tail.h5");
        let h = header(&long, None, "step 4 of 10 · success", 400);
        assert!(w(&h) <= 400, "{h}");
        assert!(
            h.contains('…') && h.ends_with("_tail.h5 · step 4 of 10 · success"),
            "{h}"
        );
    }
}
