//! Camera video without a system FFmpeg: MP4 demuxed by `re_mp4` (only the `moov` box is read),
//! AV1 decoded by `re_rav1d` (rav1d, dav1d's Rust port, without assembly) and H.264 by
//! `openh264` (Cisco's decoder, built from source). Other codecs (HEVC, VP9, MPEG-4 part 2,
//! LeRobot's depth maps) are named in a clear error; the rest of the episode still opens.
//!
//! A [`VideoIndex`] is a file's sample table, shared by every episode of the file (v3 packs
//! many). A [`VideoDecoder`] keeps its decoder between frames: the next frame is one more
//! sample, a jump goes back to the nearest keyframe (LeRobot writes one every 2 frames).

use std::collections::VecDeque;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use ndarray::Array3;

use crate::episode::EpisodeError;

/// The codecs of a video track.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Codec {
    Av1,
    H264,
    /// Anything else, by its MP4 sample entry (`hvc1`, `vp09`, `mp4v`, ...).
    Unsupported(String),
}

/// One sample (a frame's compressed bytes) of the video track, in decode order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleInfo {
    pub offset: u64,
    pub size: u64,
    pub is_sync: bool,
    /// Presentation time in seconds from the file's first frame.
    pub pts: f64,
}

/// H.264's decoder configuration (`avcC`): NAL length size and parameter sets.
#[derive(Debug, Clone, PartialEq)]
struct Avcc {
    length_size: usize,
    /// SPS and PPS NAL units, each with a start code, to put before every keyframe.
    parameter_sets: Vec<u8>,
}

/// A video file's track: codec, size and the sample table.
#[derive(Debug)]
pub struct VideoIndex {
    pub path: PathBuf,
    pub codec: Codec,
    pub width: usize,
    pub height: usize,
    pub samples: Vec<SampleInfo>,
    /// Sample indices (decode order) by presentation order.
    pub presentation: Vec<usize>,
    /// Each sample's place in presentation order.
    rank: Vec<usize>,
    /// The keyframe each sample's decoding starts from (decode order).
    gop_start: Vec<usize>,
    avcc: Option<Avcc>,
}

fn video_err(path: &Path, what: &str, found: impl Into<String>) -> EpisodeError {
    EpisodeError::invalid(path, what, "an MP4 video attnscope decodes", found)
}

impl VideoIndex {
    /// Reads the sample table of the file's first video track (the `moov` box; `mdat` is
    /// skipped, not read).
    pub fn open(path: &Path) -> Result<VideoIndex, EpisodeError> {
        let file = File::open(path).map_err(|e| EpisodeError::io(path, e))?;
        let size = file
            .metadata()
            .map_err(|e| EpisodeError::io(path, e))?
            .len();
        let reader = std::io::BufReader::with_capacity(64 << 10, file);
        let mp4 = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            re_mp4::Mp4::read(reader, size)
        }))
        .map_err(|_| video_err(path, "its boxes", "the MP4 reader failed on them"))?
        .map_err(|e| {
            video_err(
                path,
                "its boxes",
                format!("not an MP4 file, or a cut one ({e})"),
            )
        })?;
        let track = mp4
            .tracks()
            .values()
            .find(|t| t.kind == Some(re_mp4::TrackKind::Video))
            .ok_or_else(|| video_err(path, "its tracks", "no video track"))?;
        let stsd = &track.trak(&mp4).mdia.minf.stbl.stsd.contents;
        let mut avcc = None;
        let codec = match stsd {
            re_mp4::StsdBoxContent::Av01(_) => Codec::Av1,
            re_mp4::StsdBoxContent::Avc1(b) => {
                let c = &b.avcc;
                let mut ps = Vec::new();
                for nal in c
                    .sequence_parameter_sets
                    .iter()
                    .chain(c.picture_parameter_sets.iter())
                {
                    ps.extend_from_slice(&[0, 0, 0, 1]);
                    ps.extend_from_slice(&nal.bytes);
                }
                avcc = Some(Avcc {
                    length_size: c.length_size_minus_one as usize % 4 + 1,
                    parameter_sets: ps,
                });
                Codec::H264
            }
            re_mp4::StsdBoxContent::Hvc1(_) => Codec::Unsupported("hvc1 (HEVC)".into()),
            re_mp4::StsdBoxContent::Hev1(_) => Codec::Unsupported("hev1 (HEVC)".into()),
            re_mp4::StsdBoxContent::Vp08(_) => Codec::Unsupported("vp08 (VP8)".into()),
            re_mp4::StsdBoxContent::Vp09(_) => Codec::Unsupported("vp09 (VP9)".into()),
            other => Codec::Unsupported(
                track
                    .codec_string(&mp4)
                    .unwrap_or_else(|| format!("{other:?}")),
            ),
        };
        let samples: Vec<SampleInfo> = track
            .samples
            .iter()
            .map(|s| SampleInfo {
                offset: s.offset,
                size: s.size,
                is_sync: s.is_sync,
                pts: s.composition_timestamp as f64 / s.timescale.max(1) as f64,
            })
            .collect();
        for (i, s) in samples.iter().enumerate() {
            if s.offset.saturating_add(s.size) > size {
                return Err(video_err(
                    path,
                    &format!("frame {i}"),
                    format!(
                        "its bytes end at {} but the file has {size}: the file is cut",
                        s.offset + s.size
                    ),
                ));
            }
        }
        let mut presentation: Vec<usize> = (0..samples.len()).collect();
        presentation.sort_by(|&a, &b| samples[a].pts.total_cmp(&samples[b].pts));
        let mut rank = vec![0; samples.len()];
        for (r, &s) in presentation.iter().enumerate() {
            rank[s] = r;
        }
        let mut gop_start = Vec::with_capacity(samples.len());
        let mut g = 0;
        for (i, s) in samples.iter().enumerate() {
            if s.is_sync {
                g = i;
            }
            gop_start.push(g);
        }
        Ok(VideoIndex {
            path: path.to_path_buf(),
            codec,
            width: track.width as usize,
            height: track.height as usize,
            samples,
            presentation,
            rank,
            gop_start,
            avcc,
        })
    }

    /// The frame (presentation index) shown at `t` seconds, within half a frame.
    pub fn frame_at(&self, t: f64) -> Result<usize, EpisodeError> {
        let p = &self.presentation;
        if p.is_empty() {
            return Err(video_err(&self.path, "its video track", "no frames"));
        }
        let i = p.partition_point(|&s| self.samples[s].pts < t);
        let mut best = None;
        for j in [i.saturating_sub(1), i.min(p.len() - 1)] {
            let d = (self.samples[p[j]].pts - t).abs();
            if best.is_none_or(|(_, bd)| d < bd) {
                best = Some((j, d));
            }
        }
        let (j, d) = best.expect("at least one frame");
        // Half the distance to the neighbouring frame (LeRobot itself allows 1e-4 s).
        let period = if p.len() > 1 {
            let a = self.samples[p[j.saturating_sub(1).min(p.len() - 2)]].pts;
            let b = self.samples[p[(j.saturating_sub(1).min(p.len() - 2)) + 1]].pts;
            (b - a).abs()
        } else {
            f64::INFINITY
        };
        if d > period / 2.0 + 1e-6 {
            let last = self.samples[p[p.len() - 1]].pts;
            return Err(video_err(
                &self.path,
                &format!("the frame at {t:.4} s"),
                format!(
                    "no frame there (its {} frames run from {:.4} s to {last:.4} s)",
                    p.len(),
                    self.samples[p[0]].pts
                ),
            ));
        }
        Ok(j)
    }

    /// A clear error where this build cannot decode the codec.
    pub fn check_codec(&self) -> Result<(), EpisodeError> {
        match &self.codec {
            Codec::Av1 | Codec::H264 => Ok(()),
            Codec::Unsupported(c) => Err(unsupported(&self.path, c)),
        }
    }
}

/// The error of a codec attnscope does not decode.
pub fn unsupported(path: &Path, codec: &str) -> EpisodeError {
    EpisodeError::invalid(
        path,
        "its video codec",
        "AV1 or H.264 (what attnscope decodes)",
        format!("{codec}: re-encode it (LeRobot's default is AV1) to see its frames here"),
    )
}

/// A decoded picture, planar YUV (8 bits).
struct Yuv {
    width: usize,
    height: usize,
    y: Vec<u8>,
    u: Vec<u8>,
    v: Vec<u8>,
    y_stride: usize,
    uv_stride: usize,
    /// Chroma subsampling: (x shift, y shift); `None` for greyscale.
    chroma: Option<(usize, usize)>,
    full_range: bool,
    bt709: bool,
}

impl Yuv {
    /// RGB, [H, W, 3]: BT.601 (BT.709 where the stream says so), limited range unless the
    /// stream says full; each chroma sample for its 2x2 pixels (as swscale's unscaled path).
    fn to_rgb(&self) -> Result<Array3<u8>, String> {
        let (w, h) = (self.width, self.height);
        let short = |plane: &[u8], stride: usize, rows: usize, cols: usize| {
            rows > 0 && (stride < cols || plane.len() < (rows - 1) * stride + cols)
        };
        let (cw, ch) = match self.chroma {
            Some((sx, sy)) => ((w + sx) >> sx, (h + sy) >> sy),
            None => (0, 0),
        };
        if short(&self.y, self.y_stride, h, w)
            || (self.chroma.is_some()
                && (short(&self.u, self.uv_stride, ch, cw)
                    || short(&self.v, self.uv_stride, ch, cw)))
        {
            return Err(format!("a {w}x{h} picture with planes too small for it"));
        }
        let mut out = vec![0u8; w * h * 3];
        let (kr, kb) = if self.bt709 {
            (0.2126, 0.0722)
        } else {
            (0.299, 0.114)
        };
        let kg = 1.0 - kr - kb;
        let (ys, cs) = if self.full_range {
            (1.0, 1.0)
        } else {
            (255.0 / 219.0, 255.0 / 224.0)
        };
        // Fixed point, 16 bits.
        let f = |x: f64| (x * 65536.0).round() as i32;
        let cy = f(ys);
        let crv = f(2.0 * (1.0 - kr) * cs);
        let cbu = f(2.0 * (1.0 - kb) * cs);
        let cgu = f(2.0 * (1.0 - kb) * kb / kg * cs);
        let cgv = f(2.0 * (1.0 - kr) * kr / kg * cs);
        let y0 = if self.full_range { 0 } else { 16 };
        // Truncated, as swscale's unscaled converter (what PyAV and ffmpeg use) leaves it:
        // nearer its output (0.6 levels on average, 2 at most on the fixtures) than rounding.
        let clamp = |x: i32| (x >> 16).clamp(0, 255) as u8;
        for r in 0..h {
            let yrow = &self.y[r * self.y_stride..r * self.y_stride + w];
            for (c, &yv) in yrow.iter().enumerate() {
                let yy = (yv as i32 - y0) * cy;
                let (u, v) = match self.chroma {
                    Some((sx, sy)) => {
                        let i = (r >> sy) * self.uv_stride + (c >> sx);
                        (self.u[i] as i32 - 128, self.v[i] as i32 - 128)
                    }
                    None => (0, 0),
                };
                let o = (r * w + c) * 3;
                out[o] = clamp(yy + crv * v);
                out[o + 1] = clamp(yy - cgu * u - cgv * v);
                out[o + 2] = clamp(yy + cbu * u);
            }
        }
        Array3::from_shape_vec((h, w, 3), out).map_err(|e| e.to_string())
    }
}

/// A codec's decoder: samples in (decode order), pictures out (presentation order).
trait Decode: Send {
    fn send(&mut self, sample: &[u8], is_sync: bool) -> Result<Vec<Yuv>, String>;
    /// The pictures still held at the end of the stream.
    fn drain(&mut self) -> Result<Vec<Yuv>, String>;
}

struct Av1 {
    dec: re_rav1d::dav1d::Decoder,
}

impl Av1 {
    fn new() -> Result<Av1, String> {
        let mut s = re_rav1d::dav1d::Settings::new();
        // One thread, no frame delay: each sample gives its picture at once (the app decodes
        // on a worker thread already; the cores are the relevancy's).
        s.set_n_threads(1);
        s.set_max_frame_delay(1);
        let dec = re_rav1d::dav1d::Decoder::with_settings(&s).map_err(|e| e.to_string())?;
        Ok(Av1 { dec })
    }

    fn pictures(&mut self, out: &mut Vec<Yuv>) -> Result<(), String> {
        use re_rav1d::dav1d::{pixel, PixelLayout, PlanarImageComponent as P};
        loop {
            match self.dec.get_picture() {
                Ok(p) => {
                    if p.bit_depth() != 8 {
                        return Err(format!(
                            "{}-bit video (attnscope decodes 8-bit AV1)",
                            p.bit_depth()
                        ));
                    }
                    let chroma = match p.pixel_layout() {
                        PixelLayout::I400 => None,
                        PixelLayout::I420 => Some((1, 1)),
                        PixelLayout::I422 => Some((1, 0)),
                        PixelLayout::I444 => Some((0, 0)),
                    };
                    let (u, v) = if chroma.is_some() {
                        (p.plane(P::U).to_vec(), p.plane(P::V).to_vec())
                    } else {
                        (Vec::new(), Vec::new())
                    };
                    out.push(Yuv {
                        width: p.width() as usize,
                        height: p.height() as usize,
                        y: p.plane(P::Y).to_vec(),
                        u,
                        v,
                        y_stride: p.stride(P::Y) as usize,
                        uv_stride: p.stride(P::U) as usize,
                        chroma,
                        full_range: matches!(p.color_range(), pixel::YUVRange::Full),
                        bt709: matches!(p.matrix_coefficients(), pixel::MatrixCoefficients::BT709),
                    });
                }
                Err(e) if e.is_again() => return Ok(()),
                Err(e) => return Err(e.to_string()),
            }
        }
    }
}

impl Decode for Av1 {
    fn send(&mut self, sample: &[u8], _is_sync: bool) -> Result<Vec<Yuv>, String> {
        let mut out = Vec::new();
        let mut r = self.dec.send_data(sample.to_vec(), None, None, None);
        loop {
            match r {
                Ok(()) => break,
                Err(e) if e.is_again() => {
                    self.pictures(&mut out)?;
                    r = self.dec.send_pending_data();
                }
                Err(e) => return Err(e.to_string()),
            }
        }
        self.pictures(&mut out)?;
        Ok(out)
    }
    fn drain(&mut self) -> Result<Vec<Yuv>, String> {
        let mut out = Vec::new();
        self.pictures(&mut out)?;
        Ok(out)
    }
}

struct H264 {
    dec: openh264::decoder::Decoder,
    avcc: Avcc,
    buf: Vec<u8>,
}

impl H264 {
    fn new(avcc: Avcc) -> Result<H264, String> {
        use openh264::decoder::{Decoder, DecoderConfig, Flush};
        // NoFlush: flushing after every sample loses the frames that B-frames reorder.
        let cfg = DecoderConfig::new().flush_after_decode(Flush::NoFlush);
        let dec = Decoder::with_api_config(openh264::OpenH264API::from_source(), cfg)
            .map_err(|e| e.to_string())?;
        Ok(H264 {
            dec,
            avcc,
            buf: Vec::new(),
        })
    }
}

fn yuv_of(p: &openh264::decoder::DecodedYUV<'_>) -> Yuv {
    use openh264::formats::YUVSource;
    let (w, h) = p.dimensions();
    let (ys, us, _) = p.strides();
    Yuv {
        width: w,
        height: h,
        y: p.y().to_vec(),
        u: p.u().to_vec(),
        v: p.v().to_vec(),
        y_stride: ys,
        uv_stride: us,
        chroma: Some((1, 1)),
        full_range: false,
        bt709: false,
    }
}

impl Decode for H264 {
    fn send(&mut self, sample: &[u8], is_sync: bool) -> Result<Vec<Yuv>, String> {
        // Length-prefixed NAL units to Annex B, the parameter sets before each keyframe.
        self.buf.clear();
        if is_sync {
            self.buf.extend_from_slice(&self.avcc.parameter_sets);
        }
        let n = self.avcc.length_size;
        let mut i = 0;
        while i + n <= sample.len() {
            let len = sample[i..i + n]
                .iter()
                .fold(0usize, |a, &b| (a << 8) | b as usize);
            i += n;
            let end = i
                .checked_add(len)
                .filter(|&e| e <= sample.len())
                .ok_or_else(|| "a NAL unit runs past its sample".to_string())?;
            self.buf.extend_from_slice(&[0, 0, 0, 1]);
            self.buf.extend_from_slice(&sample[i..end]);
            i = end;
        }
        match self.dec.decode(&self.buf) {
            Ok(Some(p)) => Ok(vec![yuv_of(&p)]),
            Ok(None) => Ok(Vec::new()),
            Err(e) => Err(e.to_string()),
        }
    }
    fn drain(&mut self) -> Result<Vec<Yuv>, String> {
        let frames = self.dec.flush_remaining().map_err(|e| e.to_string())?;
        Ok(frames.iter().map(yuv_of).collect())
    }
}

/// How many decoded frames a decoder keeps (stepping back a little costs nothing).
const KEEP: usize = 8;

/// A decoder over one video file, kept between frames.
pub struct VideoDecoder {
    pub index: Arc<VideoIndex>,
    file: File,
    dec: Option<Box<dyn Decode>>,
    /// The keyframe decoding started from, the next sample to send, and how many pictures
    /// came out since (the k-th is presentation index `rank[start] + k`).
    start: usize,
    next: usize,
    outputs: usize,
    kept: VecDeque<(usize, Array3<u8>)>,
}

impl std::fmt::Debug for VideoDecoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoDecoder")
            .field("path", &self.index.path)
            .field("next", &self.next)
            .finish()
    }
}

impl VideoDecoder {
    pub fn new(index: Arc<VideoIndex>) -> Result<VideoDecoder, EpisodeError> {
        index.check_codec()?;
        let file = File::open(&index.path).map_err(|e| EpisodeError::io(&index.path, e))?;
        Ok(VideoDecoder {
            index,
            file,
            dec: None,
            start: 0,
            next: 0,
            outputs: 0,
            kept: VecDeque::new(),
        })
    }

    fn fresh(&self) -> Result<Box<dyn Decode>, EpisodeError> {
        let r: Result<Box<dyn Decode>, String> = match &self.index.codec {
            Codec::Av1 => Av1::new().map(|d| Box::new(d) as Box<dyn Decode>),
            Codec::H264 => match &self.index.avcc {
                Some(a) => H264::new(a.clone()).map(|d| Box::new(d) as Box<dyn Decode>),
                None => Err("no avcC configuration".into()),
            },
            Codec::Unsupported(c) => return Err(unsupported(&self.index.path, c)),
        };
        r.map_err(|e| self.decode_err("the decoder", e))
    }

    fn decode_err(&self, what: &str, e: String) -> EpisodeError {
        EpisodeError::invalid(&self.index.path, what, "a video stream that decodes", e)
    }

    fn read_sample(&self, i: usize) -> Result<Vec<u8>, EpisodeError> {
        use std::os::unix::fs::FileExt;
        let s = self.index.samples[i];
        let mut buf = vec![0u8; s.size as usize];
        self.file.read_exact_at(&mut buf, s.offset).map_err(|e| {
            EpisodeError::invalid(
                &self.index.path,
                format!("frame {i}"),
                "its bytes in the file",
                format!("{e} (the file is cut?)"),
            )
        })?;
        Ok(buf)
    }

    /// The frame at presentation index `k`, RGB [H, W, 3].
    pub fn frame(&mut self, k: usize) -> Result<Array3<u8>, EpisodeError> {
        let ix = self.index.clone();
        if k >= ix.presentation.len() {
            return Err(EpisodeError::invalid(
                &ix.path,
                format!("frame {k}"),
                format!("a frame of the {} it has", ix.presentation.len()),
                "past its end",
            ));
        }
        if let Some((_, f)) = self.kept.iter().find(|(i, _)| *i == k) {
            return Ok(f.clone());
        }
        let s = ix.presentation[k];
        let g = ix.gop_start[s];
        // Go on from where the decoder is while k is still to come out of it (its sample sent
        // and held for reordering, or ahead no further than from k's keyframe); else start
        // again at k's keyframe.
        let next_out = ix.rank.get(self.start).copied().unwrap_or(0) + self.outputs;
        let go_on = self.dec.is_some() && next_out <= k && (s < self.next || self.next >= g);
        if !go_on {
            self.dec = Some(self.fresh()?);
            self.start = g;
            self.next = g;
            self.outputs = 0;
        }
        loop {
            let pics = if self.next < ix.samples.len() {
                let i = self.next;
                let bytes = self.read_sample(i)?;
                let d = self.dec.as_mut().expect("a decoder");
                let r = d.send(&bytes, ix.samples[i].is_sync);
                self.next += 1;
                match r {
                    Ok(p) => p,
                    Err(e) => {
                        self.dec = None;
                        return Err(self.decode_err(&format!("frame {i}"), e));
                    }
                }
            } else {
                let d = self.dec.as_mut().expect("a decoder");
                match d.drain() {
                    Ok(p) if !p.is_empty() => p,
                    Ok(_) => {
                        self.dec = None;
                        return Err(self.decode_err(
                            &format!("frame {k}"),
                            "the stream ended before it".into(),
                        ));
                    }
                    Err(e) => {
                        self.dec = None;
                        return Err(self.decode_err(&format!("frame {k}"), e));
                    }
                }
            };
            let mut found = None;
            for p in pics {
                let at = ix.rank[self.start] + self.outputs;
                self.outputs += 1;
                if at + KEEP >= k && at <= k {
                    let rgb = p
                        .to_rgb()
                        .map_err(|e| self.decode_err(&format!("frame {at}"), e))?;
                    if at == k {
                        found = Some(rgb.clone());
                    }
                    if self.kept.len() == KEEP {
                        self.kept.pop_front();
                    }
                    self.kept.push_back((at, rgb));
                }
            }
            if let Some(f) = found {
                return Ok(f);
            }
        }
    }
}

/// How many frames a camera's thread decodes past the last one asked for.
pub const AHEAD: usize = 8;

/// What a camera's thread and its askers share.
#[derive(Default)]
struct AheadState {
    /// The frame last asked for (or hinted), `None` before any: decoding goes on from it.
    want: Option<usize>,
    /// The frame an asker waits for: decoded first, kept until taken.
    asked: Option<usize>,
    /// Decoded frames (and errors) around `want`, by presentation index.
    done: std::collections::BTreeMap<usize, Result<Arc<Array3<u8>>, EpisodeError>>,
    stop: bool,
}

type Shared = Arc<(std::sync::Mutex<AheadState>, std::sync::Condvar)>;

fn lock_state(s: &Shared) -> std::sync::MutexGuard<'_, AheadState> {
    s.0.lock().unwrap_or_else(|e| e.into_inner())
}

/// A camera's [`VideoDecoder`] on a thread of its own that decodes from the frame asked for
/// up to [`AHEAD`] frames past it: stepping finds the next frame decoded, and the cameras of
/// an episode decode at once (each on its thread) while the app's frame worker encodes.
/// Dropping it stops the thread.
pub struct AheadDecoder {
    pub index: Arc<VideoIndex>,
    shared: Shared,
}

impl std::fmt::Debug for AheadDecoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AheadDecoder")
            .field("path", &self.index.path)
            .finish()
    }
}

impl AheadDecoder {
    pub fn new(index: Arc<VideoIndex>) -> Result<AheadDecoder, EpisodeError> {
        let mut dec = VideoDecoder::new(index.clone())?;
        let shared: Shared = Arc::default();
        let s = shared.clone();
        let n = index.presentation.len();
        std::thread::Builder::new()
            .name("attnscope-video".into())
            .spawn(move || loop {
                let k = {
                    let mut st = lock_state(&s);
                    loop {
                        if st.stop {
                            return;
                        }
                        let next = st.asked.filter(|a| !st.done.contains_key(a)).or_else(|| {
                            st.want.and_then(|w| {
                                (w..(w + AHEAD + 1).min(n)).find(|k| !st.done.contains_key(k))
                            })
                        });
                        if let Some(k) = next {
                            break k;
                        }
                        st = s.1.wait(st).unwrap_or_else(|e| e.into_inner());
                    }
                };
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| dec.frame(k)))
                    .unwrap_or_else(|_| {
                        Err(EpisodeError::invalid(
                            &dec.index.path,
                            format!("frame {k}"),
                            "a video stream that decodes",
                            "the decoder failed on it",
                        ))
                    })
                    .map(Arc::new);
                let mut st = lock_state(&s);
                st.done.insert(k, r);
                if let Some(w) = st.want {
                    let asked = st.asked;
                    st.done
                        .retain(|&i, _| (i + KEEP >= w && i <= w + AHEAD) || Some(i) == asked);
                }
                s.1.notify_all();
            })
            .map_err(|e| EpisodeError::io(&index.path, e))?;
        Ok(AheadDecoder { index, shared })
    }

    /// Starts decoding at frame `k` (and past it) without waiting for it.
    pub fn hint(&self, k: usize) {
        let mut st = lock_state(&self.shared);
        if st.want != Some(k) {
            st.want = Some(k);
            self.shared.1.notify_all();
        }
    }

    /// The frame at presentation index `k`, RGB [H, W, 3].
    pub fn frame(&self, k: usize) -> Result<Array3<u8>, EpisodeError> {
        let n = self.index.presentation.len();
        if k >= n {
            return Err(EpisodeError::invalid(
                &self.index.path,
                format!("frame {k}"),
                format!("a frame of the {n} it has"),
                "past its end",
            ));
        }
        let mut st = lock_state(&self.shared);
        st.want = Some(k);
        st.asked = Some(k);
        self.shared.1.notify_all();
        loop {
            match st.done.get(&k) {
                Some(Ok(f)) => {
                    let f = f.as_ref().clone();
                    if st.asked == Some(k) {
                        st.asked = None;
                    }
                    return Ok(f);
                }
                Some(Err(_)) => {
                    if st.asked == Some(k) {
                        st.asked = None;
                    }
                    return Err(st.done.remove(&k).expect("held").expect_err("an error"));
                }
                None => {
                    // Another asker of the same camera may have taken the slot and gone.
                    if st.asked.is_none() {
                        st.asked = Some(k);
                        self.shared.1.notify_all();
                    }
                    st = self.shared.1.wait(st).unwrap_or_else(|e| e.into_inner());
                }
            }
        }
    }
}

impl Drop for AheadDecoder {
    fn drop(&mut self) {
        lock_state(&self.shared).stop = true;
        self.shared.1.notify_all();
    }
}
