//! Work off the UI thread: relevancy timelines (through [`analysis::Cache`]), one step's
//! attention maps, series, and camera frames (decoded and encoded for the terminal's graphics
//! protocol). Jobs go in on channels, results come back on one channel the app drains.

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{channel, Receiver, Sender, TryRecvError};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use image::RgbImage;
use ratatui_image::picker::Picker;

use super::picture::{self, Picture};
use super::state::TimelineKey;
use super::theme::ColorDepth;
use crate::analysis::palette::Quantiser;
use crate::analysis::views::{self, overlay, PatchOverlay};
use crate::analysis::{self, Cache, Timeline};
use crate::episode::{Episode, Series};
use crate::relevancy::Params;

/// A frame of an episode as the terminal shows it: camera, step, cell size, overlay id (0:
/// none).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct FrameKey {
    pub camera: String,
    pub step: usize,
    pub cols: u16,
    pub rows: u16,
    pub overlay: u64,
}

/// One patch of an overlay: its (row, col), an RGB colour and an alpha.
pub type OverlayCell = ((usize, usize), (u8, u8, u8), f32);

/// Patch relevancy to lay over a frame, coloured: a [`PatchOverlay`] with the theme's colours.
#[derive(Debug, Clone, PartialEq)]
pub struct Overlay {
    pub grid: (usize, usize),
    pub cells: Vec<OverlayCell>,
}

/// What to lay over a camera's frames, as the frame job carries it: the inputs of the one
/// overlay view model ([`views::frame_overlay`], which scales the values, computed here off the
/// UI thread for every source alike) and the theme's ramp that colours them.
#[derive(Debug, Clone)]
pub struct OverlaySpec {
    pub source: views::OverlaySource,
    pub scale: views::OverlayScale,
    /// The target whose relevancy is laid over (its image-space maps, its patch tokens).
    pub target: String,
    /// The target's timeline: the patches' relevancy, and the cameras' shares for the share
    /// scaling (`None` while it is computed: the image-space maps over their own maximum).
    pub timeline: Option<Arc<Timeline>>,
    /// The theme's ramp.
    pub ramp: Vec<Option<(u8, u8, u8)>>,
}

impl OverlaySpec {
    /// An id of what is drawn (never 0), for the frame cache (whose keys have the camera and
    /// the step).
    pub fn id(&self) -> u64 {
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        (self.source, self.scale, &self.target, &self.ramp).hash(&mut h);
        self.timeline.as_ref().map(|t| t.params).hash(&mut h);
        h.finish() | 1
    }
    /// The coloured cells over `camera`'s frame at `step`: `None` where the camera has nothing
    /// of the source (no patch tokens, no map of that method and target).
    pub fn resolve(
        &self,
        ep: &Episode,
        camera: &str,
        step: usize,
    ) -> Result<Option<Overlay>, String> {
        let fo = views::frame_overlay(
            ep,
            self.timeline.as_deref(),
            self.source,
            self.scale,
            &self.target,
            camera,
            step,
        )
        .map_err(|e| e.to_string())?;
        Ok(fo.map(|fo| Overlay::new(&fo, |v| crate::tui::theme::ramp_rgb_of(&self.ramp, v))))
    }
}

impl Overlay {
    /// The cells of an overlay, each coloured by `colour(value)` (the theme's ramp) at the
    /// overlay's one alpha.
    pub fn new(p: &PatchOverlay, colour: impl Fn(f64) -> Option<(u8, u8, u8)>) -> Overlay {
        let cells = p
            .values
            .indexed_iter()
            .filter(|(_, v)| v.is_finite())
            .map(|((r, c), &v)| {
                let rgb = colour(v).unwrap_or((255, 64, 0));
                ((r, c), rgb, overlay::ALPHA as f32)
            })
            .collect();
        Overlay {
            grid: p.values.dim(),
            cells,
        }
    }
    /// An id of what is drawn (never 0), for the frame cache.
    pub fn id(&self) -> u64 {
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        self.grid.hash(&mut h);
        for (rc, rgb, a) in &self.cells {
            rc.hash(&mut h);
            rgb.hash(&mut h);
            a.to_bits().hash(&mut h);
        }
        h.finish() | 1
    }
}

/// All the attention maps of one step: `maps[stack][layer][head]`, the head mean last, the
/// stacks in the order of [`views::stacks`]; each the view model the attention figure draws.
#[derive(Debug, Clone, PartialEq)]
pub struct StepMaps {
    pub step: usize,
    pub maps: Vec<Vec<Vec<views::AttentionMatrix>>>,
}

pub enum Job {
    Timeline {
        ep: Episode,
        target: String,
        params: Params,
    },
    Series {
        ep: Episode,
    },
    StepMaps {
        ep: Episode,
        step: usize,
    },
    Frame {
        ep: Episode,
        key: FrameKey,
        overlay: Option<OverlaySpec>,
        generation: u64,
    },
}

/// What comes back, for the episode at `address`.
#[derive(Clone)]
pub enum Done {
    Progress {
        address: String,
        key: TimelineKey,
        done: usize,
        total: usize,
    },
    Timeline {
        address: String,
        key: TimelineKey,
        result: Result<Arc<Timeline>, String>,
        /// The episode's reload count the job was sent at ([`Reloads`]): an answer for the
        /// episode as it was before a reload (or another readout) is dropped.
        generation: u64,
    },
    /// The episode's series, and its faithfulness evaluation and FiLM shares (read with
    /// them, once per opening).
    Series {
        address: String,
        series: Vec<Series>,
        errors: Vec<String>,
        faith: Arc<crate::analysis::faith::EpisodeFaith>,
    },
    StepMaps {
        address: String,
        step: usize,
        result: Result<Arc<StepMaps>, String>,
    },
    Frame {
        address: String,
        key: FrameKey,
        /// `None`: skipped because the cursor moved on.
        result: Option<Result<Arc<FrameImage>, String>>,
    },
    /// A job for an episode as it was before a reload: dropped (a timeline being computed
    /// for it is cancelled). The app has already forgotten it and asked again.
    Skipped { address: String },
}

impl Done {
    /// What kind of answer it is, for messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Done::Progress { .. } => "progress",
            Done::Timeline { .. } => "timeline",
            Done::Series { .. } => "series",
            Done::StepMaps { .. } => "step maps",
            Done::Frame { .. } => "frame",
            Done::Skipped { .. } => "skipped",
        }
    }
    /// The episode the answer is for.
    pub fn address(&self) -> &str {
        match self {
            Done::Progress { address, .. }
            | Done::Timeline { address, .. }
            | Done::Series { address, .. }
            | Done::StepMaps { address, .. }
            | Done::Frame { address, .. }
            | Done::Skipped { address } => address,
        }
    }
}

/// How many times each episode (by address) has been reloaded. A job carries the count of
/// its episode when sent; the compute threads skip it once the count has moved on, so that
/// reloads never leave the old file's work queued (each timeline job holds its episode, and
/// with it the open file, until it runs).
#[derive(Debug, Clone, Default)]
pub struct Reloads(Arc<Mutex<HashMap<String, u64>>>);

impl Reloads {
    pub fn of(&self, address: &str) -> u64 {
        self.0
            .lock()
            .map(|m| m.get(address).copied().unwrap_or(0))
            .unwrap_or(0)
    }
    pub fn bump(&self, address: &str) {
        if let Ok(mut m) = self.0.lock() {
            *m.entry(address.to_string()).or_insert(0) += 1;
        }
    }
}

impl Job {
    fn address(&self) -> &str {
        match self {
            Job::Timeline { ep, .. }
            | Job::Series { ep }
            | Job::StepMaps { ep, .. }
            | Job::Frame { ep, .. } => &ep.address,
        }
    }
}

/// The worker threads and their channels.
pub struct Worker {
    compute: Sender<(u64, Job)>,
    maps: Sender<(u64, Job)>,
    frames: Sender<Job>,
    rx: Receiver<Done>,
    pub cache: Arc<Cache>,
    /// Frames requested for an older cursor position are skipped.
    pub generation: Arc<AtomicU64>,
    /// Jobs sent for an episode before its last reload are skipped.
    pub reloads: Reloads,
    /// Jobs sent whose final answer has not come back yet.
    pending: usize,
}

pub(crate) fn panic_message(p: Box<dyn std::any::Any + Send>) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        format!("internal error: {s}")
    } else if let Some(s) = p.downcast_ref::<String>() {
        format!("internal error: {s}")
    } else {
        "internal error".to_string()
    }
}

impl Worker {
    /// Starts the threads. `picker` encodes frames; `None` decodes nothing (graphics off).
    /// `depth`: the colours halfblock frames are drawn in.
    pub fn start(picker: Option<Picker>, depth: ColorDepth) -> Worker {
        let (done_tx, rx) = channel::<Done>();
        let cache = Arc::new(Cache::new());
        let generation = Arc::new(AtomicU64::new(0));
        let reloads = Reloads::default();

        let (compute, compute_rx) = channel::<(u64, Job)>();
        {
            let tx = done_tx.clone();
            let cache = cache.clone();
            let reloads = reloads.clone();
            thread::Builder::new()
                .name("attnscope-timelines".into())
                .spawn(move || compute_loop(compute_rx, tx, cache, reloads))
                .ok();
        }
        let (maps, maps_rx) = channel::<(u64, Job)>();
        {
            let tx = done_tx.clone();
            let reloads = reloads.clone();
            thread::Builder::new()
                .name("attnscope-maps".into())
                .spawn(move || compute_loop(maps_rx, tx, Arc::new(Cache::new()), reloads))
                .ok();
        }
        let (frames, frames_rx) = channel::<Job>();
        {
            let tx = done_tx;
            let generation = generation.clone();
            thread::Builder::new()
                .name("attnscope-frames".into())
                .spawn(move || frame_loop(frames_rx, tx, picker, depth, generation))
                .ok();
        }
        Worker {
            compute,
            maps,
            frames,
            rx,
            cache,
            generation,
            reloads,
            pending: 0,
        }
    }

    pub fn send(&mut self, job: Job) {
        let reloads = self.reloads.of(job.address());
        let sent = match job {
            Job::Timeline { .. } | Job::Series { .. } => self.compute.send((reloads, job)).is_ok(),
            Job::StepMaps { .. } => self.maps.send((reloads, job)).is_ok(),
            Job::Frame { .. } => self.frames.send(job).is_ok(),
        };
        if sent {
            self.pending += 1;
        }
    }

    /// Results ready now, without waiting.
    pub fn try_recv(&mut self) -> Option<Done> {
        match self.rx.try_recv() {
            Ok(d) => {
                if !matches!(d, Done::Progress { .. }) {
                    self.pending = self.pending.saturating_sub(1);
                }
                Some(d)
            }
            Err(TryRecvError::Empty | TryRecvError::Disconnected) => None,
        }
    }

    /// Waits up to `timeout` for a result.
    pub fn recv_timeout(&mut self, timeout: Duration) -> Option<Done> {
        match self.rx.recv_timeout(timeout) {
            Ok(d) => {
                if !matches!(d, Done::Progress { .. }) {
                    self.pending = self.pending.saturating_sub(1);
                }
                Some(d)
            }
            Err(_) => None,
        }
    }

    pub fn pending(&self) -> usize {
        self.pending
    }
}

fn compute_loop(rx: Receiver<(u64, Job)>, tx: Sender<Done>, cache: Arc<Cache>, reloads: Reloads) {
    while let Ok((sent_at, job)) = rx.recv() {
        let address = job.address().to_string();
        let stale = || reloads.of(&address) != sent_at;
        if stale() {
            if tx.send(Done::Skipped { address }).is_err() {
                return;
            }
            continue;
        }
        let out = match job {
            Job::Timeline { ep, target, params } => {
                let key: TimelineKey = (target.clone(), params);
                let result = if let Some(timeline) = cache.get(&ep, &target, &params) {
                    Ok(timeline)
                } else {
                    let mut last = Instant::now();
                    let progress_tx = tx.clone();
                    let r = catch_unwind(AssertUnwindSafe(|| {
                        analysis::timeline(&ep, &target, &params, |done, total| {
                            if last.elapsed() > Duration::from_millis(50) || done == total {
                                last = Instant::now();
                                let _ = progress_tx.send(Done::Progress {
                                    address: address.clone(),
                                    key: key.clone(),
                                    done,
                                    total,
                                });
                            }
                            // Cancelled once its episode is reloaded.
                            !stale()
                        })
                    }));
                    match r {
                        Ok(Ok(Some(timeline))) => Ok(cache.insert(&ep, timeline)),
                        Ok(Ok(None)) => {
                            if tx.send(Done::Skipped { address }).is_err() {
                                return;
                            }
                            continue;
                        }
                        Ok(Err(e)) => Err(e.to_string()),
                        Err(p) => Err(panic_message(p)),
                    }
                };
                Done::Timeline {
                    address,
                    key,
                    result,
                    generation: sent_at,
                }
            }
            Job::Series { ep } => {
                let mut series = Vec::new();
                let mut errors = Vec::new();
                for info in &ep.series {
                    match catch_unwind(AssertUnwindSafe(|| ep.read_series(&info.name))) {
                        Ok(Ok(s)) => series.push(s),
                        Ok(Err(e)) => errors.push(e.to_string()),
                        Err(p) => errors.push(panic_message(p)),
                    }
                }
                let faith = match catch_unwind(AssertUnwindSafe(|| {
                    crate::analysis::faith::EpisodeFaith::load(&ep)
                })) {
                    Ok(f) => f,
                    Err(p) => crate::analysis::faith::EpisodeFaith {
                        errors: vec![panic_message(p)],
                        ..Default::default()
                    },
                };
                errors.extend(faith.errors.iter().cloned());
                Done::Series {
                    address,
                    series,
                    errors,
                    faith: Arc::new(faith),
                }
            }
            Job::StepMaps { ep, step } => {
                let r = catch_unwind(AssertUnwindSafe(|| step_maps(&ep, step)));
                let result = match r {
                    Ok(r) => r.map(Arc::new),
                    Err(p) => Err(panic_message(p)),
                };
                Done::StepMaps {
                    address,
                    step,
                    result,
                }
            }
            Job::Frame { key, .. } => Done::Frame {
                address,
                key,
                result: None,
            },
        };
        if tx.send(out).is_err() {
            return;
        }
    }
}

/// Every stack's and layer's maps of one step: each head, then the head mean.
pub fn step_maps(ep: &Episode, step: usize) -> Result<StepMaps, String> {
    let tensors = match ep.read_step(step, None) {
        Ok(t) => t,
        Err(e @ crate::episode::EpisodeError::NotKept { .. }) => {
            return readout_rows_only(ep, step).unwrap_or_else(|| Err(e.to_string()));
        }
        Err(e) => return Err(e.to_string()),
    };
    let mut maps = Vec::new();
    for info in views::stacks(ep) {
        let mut layers = Vec::with_capacity(info.layers);
        for l in 0..info.layers {
            let mut row = Vec::with_capacity(info.heads + 1);
            for h in (0..info.heads).map(Some).chain([None]) {
                let m =
                    views::attention_matrix(&info, &tensors, l, h).map_err(|e| e.to_string())?;
                row.push(m);
            }
            layers.push(row);
        }
        maps.push(layers);
    }
    Ok(StepMaps { step, maps })
}

/// A reduced recording's step without its full tensors (FORMAT.md "Reduced steps"): of each
/// layer and head, the readout's own attention row (`steps/reduced/readout/<i>/attention`), as
/// one-row maps whose row label says so, over every token as a full map is.
/// `None` where the file holds no such rows for the readout shown.
fn readout_rows_only(ep: &Episode, step: usize) -> Option<Result<StepMaps, String>> {
    let r = ep.reduced.as_ref()?;
    let ro = crate::analysis::readout(ep)?;
    match r.has_attention(ro.index) {
        Ok(true) => {}
        Ok(false) => return None,
        Err(e) => return Some(Err(e.to_string())),
    }
    let info = views::stacks(ep).into_iter().next()?;
    Some((|| {
        let a = ep
            .read_reduced_step(&format!("readout/{}/attention", ro.index), step)
            .map_err(|e| e.to_string())?;
        let &[l, h, n] = a.shape() else {
            return Err(format!(
                "steps/reduced/readout/{}/attention: a step of {:?}, not [L, H, N]",
                ro.index,
                a.shape()
            ));
        };
        // Every token, as the full map has them (padded ones 0).
        let present: Vec<usize> = (0..n).collect();
        let labels = crate::analysis::token_labels(ep);
        let cols: Vec<String> = present
            .iter()
            .map(|&j| labels.get(j).cloned().unwrap_or_default())
            .collect();
        // The row's label says it is the readout's alone (the screen has no other row).
        let row = format!("{} row only", ro.label);
        let matrix = |layer: usize, head: Option<usize>| {
            let values = ndarray::Array2::from_shape_fn((1, present.len()), |(_, k)| {
                let j = present[k];
                match head {
                    Some(hd) => a[[layer, hd, j]],
                    None => (0..h).map(|hd| a[[layer, hd, j]]).sum::<f64>() / h.max(1) as f64,
                }
            });
            let max = values
                .iter()
                .filter(|x| x.is_finite())
                .fold(0.0f64, |m, &b| m.max(b));
            views::AttentionMatrix {
                stack: info.stack,
                layer,
                head,
                step,
                rows: vec![row.clone()],
                cols: cols.clone(),
                values,
                max: if max > 0.0 { max } else { 1.0 },
            }
        };
        let layers = (0..l)
            .map(|layer| {
                (0..h)
                    .map(Some)
                    .chain([None])
                    .map(|hd| matrix(layer, hd))
                    .collect()
            })
            .collect();
        Ok(StepMaps {
            step,
            maps: vec![layers],
        })
    })())
}

fn frame_loop(
    rx: Receiver<Job>,
    tx: Sender<Done>,
    picker: Option<Picker>,
    depth: ColorDepth,
    generation: Arc<AtomicU64>,
) {
    let mut quant = depth.palette().map(Quantiser::new);
    while let Ok(job) = rx.recv() {
        let address = job.address().to_string();
        let out = match job {
            Job::Frame {
                ep,
                key,
                overlay,
                generation: g,
            } => {
                let result = (g >= generation.load(Ordering::Relaxed)).then(|| {
                    let r = catch_unwind(AssertUnwindSafe(|| {
                        let q = quant.as_mut();
                        encode_frame(&ep, &key, overlay.as_ref(), picker.as_ref(), depth, q)
                    }));
                    match r {
                        Ok(r) => r.map(Arc::new),
                        Err(p) => Err(panic_message(p)),
                    }
                });
                Done::Frame {
                    address,
                    key,
                    result,
                }
            }
            // Only frames come here (`Worker::send` routes the rest).
            _ => Done::Skipped { address },
        };
        if tx.send(out).is_err() {
            return;
        }
    }
}

/// Frame pixels as an RGB image, greyscale expanded.
pub fn frame_image(pixels: &ndarray::Array3<u8>) -> Result<RgbImage, String> {
    let (h, w, c) = pixels.dim();
    if h == 0 || w == 0 || !(c == 1 || c == 3) {
        return Err(format!("a frame of shape [{h}, {w}, {c}] cannot be shown"));
    }
    let mut img = RgbImage::new(w as u32, h as u32);
    for (x, y, p) in img.enumerate_pixels_mut() {
        let (yy, xx) = (y as usize, x as usize);
        *p = if c == 3 {
            image::Rgb([
                pixels[[yy, xx, 0]],
                pixels[[yy, xx, 1]],
                pixels[[yy, xx, 2]],
            ])
        } else {
            let v = pixels[[yy, xx, 0]];
            image::Rgb([v, v, v])
        };
    }
    Ok(img)
}

/// Lays patch colours over an image.
pub fn apply_overlay(img: &mut RgbImage, ov: &Overlay) {
    let (gr, gc) = ov.grid;
    if gr == 0 || gc == 0 {
        return;
    }
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut cell = vec![None; gr * gc];
    for &((r, c), rgb, a) in &ov.cells {
        if r < gr && c < gc {
            cell[r * gc + c] = Some((rgb, a.clamp(0.0, 1.0)));
        }
    }
    for (x, y, p) in img.enumerate_pixels_mut() {
        let r = (y as usize * gr / h.max(1)).min(gr - 1);
        let c = (x as usize * gc / w.max(1)).min(gc - 1);
        if let Some((rgb, a)) = cell[r * gc + c] {
            let (r, g, b) = overlay::blend((p.0[0], p.0[1], p.0[2]), rgb, a as f64);
            p.0 = [r, g, b];
        }
    }
}

/// A frame encoded for the terminal, and whether an overlay lies over it.
pub struct FrameImage {
    pub picture: Picture,
    /// The overlay asked for covered this camera's frame (else the camera says why not).
    pub overlaid: bool,
}

fn encode_frame(
    ep: &Episode,
    key: &FrameKey,
    overlay: Option<&OverlaySpec>,
    picker: Option<&Picker>,
    depth: ColorDepth,
    quant: Option<&mut Quantiser>,
) -> Result<FrameImage, String> {
    let picker = picker.ok_or("graphics are off")?;
    let frame = ep
        .read_frame(&key.camera, key.step)
        .map_err(|e| e.to_string())?;
    let mut img = frame_image(&frame.pixels)?;
    let mut overlaid = false;
    if let Some(spec) = overlay {
        if let Some(ov) = spec.resolve(ep, &key.camera, key.step)? {
            apply_overlay(&mut img, &ov);
            overlaid = true;
        }
    }
    let picture = picture::encode(img, key.cols, key.rows, picker, depth, quant)?;
    Ok(FrameImage { picture, overlaid })
}
