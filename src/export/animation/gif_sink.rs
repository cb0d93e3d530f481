//! The GIF writer: one global palette of 255 colours and a transparent index (the colour ramp's
//! stops and the figures' fixed colours exactly, greys for the anti-aliased text, the rest
//! picked by NeuQuant from the camera frames of a sample of steps), each frame after the first
//! only the rectangle that changed.

use std::borrow::Cow;
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::episode::Episode;

use super::super::ramp::{self, Rgb};
use super::super::{ExportError, ExportOptions};
use super::{camera_frame, write_err, FrameSink, Views};

/// The palette index left transparent (a pixel the frame does not change).
const TRANSPARENT: u8 = 255;

/// Colours NeuQuant may add from the camera frames, at most.
const CAMERA_COLOURS: usize = 128;

/// A GIF palette: the colours, and a lookup from any RGB to its nearest entry (exact for the
/// entries themselves), filled in as colours are met.
struct Palette {
    colours: Vec<Rgb>,
    exact: HashMap<Rgb, u8>,
    /// 6 bits a channel: `u16::MAX` where not yet computed.
    lut: Vec<u16>,
}

impl Palette {
    /// The ramp's colours at 64 values, the figures' fixed colours, 16 greys between ink and
    /// paper, and up to [`CAMERA_COLOURS`] from `samples` (RGB pixels of camera frames).
    fn new(ramp: &ramp::Ramp, samples: &[u8]) -> Palette {
        let mut colours: Vec<Rgb> = Vec::with_capacity(255);
        let add = |c: Rgb, colours: &mut Vec<Rgb>| {
            if !colours.contains(&c) && colours.len() < 255 {
                colours.push(c);
            }
        };
        for c in [
            ramp::PAPER,
            ramp::INK,
            ramp::MARK,
            ramp::INVALID,
            ramp::INVALID_HATCH,
            ramp::PADDING,
            (230, 230, 230),
            (215, 215, 215),
        ] {
            add(c, &mut colours);
        }
        for &c in &ramp::PALETTE {
            add(c, &mut colours);
        }
        for &c in ramp.stops {
            add(c, &mut colours);
        }
        for k in 0..64 {
            add(ramp.rgb(k as f64 / 63.0), &mut colours);
        }
        for k in 1..16 {
            let mix = |a: u8, b: u8| (a as f64 + (b as f64 - a as f64) * k as f64 / 16.0) as u8;
            let (i, p) = (ramp::INK, ramp::PAPER);
            add((mix(i.0, p.0), mix(i.1, p.1), mix(i.2, p.2)), &mut colours);
        }
        let room = (255 - colours.len()).min(CAMERA_COLOURS);
        if room > 0 && samples.len() >= 3 * 64 {
            let rgba: Vec<u8> = samples
                .chunks_exact(3)
                .flat_map(|p| [p[0], p[1], p[2], 255])
                .collect();
            let nq = color_quant::NeuQuant::new(10, room.max(4), &rgba);
            for c in nq.color_map_rgb().chunks_exact(3) {
                add((c[0], c[1], c[2]), &mut colours);
            }
        }
        let exact = colours
            .iter()
            .enumerate()
            .map(|(i, &c)| (c, i as u8))
            .collect();
        Palette {
            colours,
            exact,
            lut: vec![u16::MAX; 1 << 18],
        }
    }

    fn index(&mut self, c: Rgb) -> u8 {
        if let Some(&i) = self.exact.get(&c) {
            return i;
        }
        let key = ((c.0 as usize >> 2) << 12) | ((c.1 as usize >> 2) << 6) | (c.2 as usize >> 2);
        if self.lut[key] == u16::MAX {
            // The bucket's centre, matched to the nearest colour (squared RGB distance).
            let centre = |v: u8| (v & !3) as i32 + 2;
            let (r, g, b) = (centre(c.0), centre(c.1), centre(c.2));
            let mut best = (0usize, i32::MAX);
            for (i, p) in self.colours.iter().enumerate() {
                let d = (p.0 as i32 - r).pow(2) + (p.1 as i32 - g).pow(2) + (p.2 as i32 - b).pow(2);
                if d < best.1 {
                    best = (i, d);
                }
            }
            self.lut[key] = best.0 as u16;
        }
        self.lut[key] as u8
    }

    /// The palette as the GIF's global colour table: 256 entries, the last transparent.
    fn table(&self) -> Vec<u8> {
        let mut t = Vec::with_capacity(256 * 3);
        for c in &self.colours {
            t.extend([c.0, c.1, c.2]);
        }
        t.resize(256 * 3, 255);
        t
    }
}

pub(super) struct GifSink {
    path: PathBuf,
    encoder: gif::Encoder<std::io::BufWriter<std::fs::File>>,
    palette: Palette,
    prev: Option<Vec<u8>>,
    w: u32,
    h: u32,
    delay: u16,
}

impl GifSink {
    #[allow(clippy::too_many_arguments)]
    pub(super) fn new(
        ep: &Episode,
        opts: &ExportOptions,
        views: &Views,
        steps: &[usize],
        path: &Path,
        w: u32,
        h: u32,
        fps: u32,
    ) -> Result<GifSink, ExportError> {
        if w > u16::MAX as u32 || h > u16::MAX as u32 {
            return Err(ExportError::Draw {
                path: path.to_path_buf(),
                message: format!("a frame of {w}x{h} pixels is larger than a GIF can hold"),
            });
        }
        // Camera pixels of up to 12 steps spread over the animation, as the frames show them
        // (overlay blended in).
        let every = steps.len().div_ceil(12).max(1);
        let mut samples = Vec::new();
        for &step in steps.iter().step_by(every) {
            for cam in &ep.cameras {
                let f = camera_frame(ep, opts, views, &cam.name, step)?;
                let (fh, fw, _) = f.pixels.dim();
                for y in 0..fh {
                    for x in 0..fw {
                        let p = f.pixel(y, x);
                        samples.extend([p.0, p.1, p.2]);
                    }
                }
            }
        }
        let palette = Palette::new(&opts.ramp, &samples);
        let file = std::fs::File::create(path).map_err(|e| write_err(path, e))?;
        let mut encoder = gif::Encoder::new(
            std::io::BufWriter::new(file),
            w as u16,
            h as u16,
            &palette.table(),
        )
        .map_err(|e| write_err(path, e))?;
        encoder
            .set_repeat(gif::Repeat::Infinite)
            .map_err(|e| write_err(path, e))?;
        Ok(GifSink {
            path: path.to_path_buf(),
            encoder,
            palette,
            prev: None,
            w,
            h,
            delay: (100 / fps.max(1)).clamp(2, 65535) as u16,
        })
    }
}

impl FrameSink for GifSink {
    fn frame(&mut self, rgb: &[u8]) -> Result<(), ExportError> {
        let (w, h) = (self.w as usize, self.h as usize);
        let px = |buf: &[u8], i: usize| (buf[3 * i], buf[3 * i + 1], buf[3 * i + 2]);
        // The rectangle that changed since the last frame (all of it for the first).
        let (x0, y0, x1, y1) = match &self.prev {
            None => (0, 0, w, h),
            Some(prev) => {
                let (mut x0, mut y0, mut x1, mut y1) = (w, h, 0, 0);
                for y in 0..h {
                    let row = &rgb[3 * y * w..3 * (y + 1) * w];
                    let old = &prev[3 * y * w..3 * (y + 1) * w];
                    if row == old {
                        continue;
                    }
                    y0 = y0.min(y);
                    y1 = y + 1;
                    let first = (0..w).find(|&x| row[3 * x..3 * x + 3] != old[3 * x..3 * x + 3]);
                    let last = (0..w).rfind(|&x| row[3 * x..3 * x + 3] != old[3 * x..3 * x + 3]);
                    if let (Some(a), Some(b)) = (first, last) {
                        x0 = x0.min(a);
                        x1 = x1.max(b + 1);
                    }
                }
                if y1 == 0 {
                    // Nothing changed: one transparent pixel keeps the frame (and its delay).
                    (0, 0, 1, 1)
                } else {
                    (x0, y0, x1, y1)
                }
            }
        };
        let (fw, fh) = (x1 - x0, y1 - y0);
        let mut indices = Vec::with_capacity(fw * fh);
        for y in y0..y1 {
            for x in x0..x1 {
                let i = y * w + x;
                let c = px(rgb, i);
                let same = self.prev.as_ref().is_some_and(|p| px(p, i) == c);
                indices.push(if same {
                    TRANSPARENT
                } else {
                    self.palette.index(c)
                });
            }
        }
        let frame = gif::Frame {
            delay: self.delay,
            dispose: gif::DisposalMethod::Keep,
            transparent: self.prev.is_some().then_some(TRANSPARENT),
            left: x0 as u16,
            top: y0 as u16,
            width: fw as u16,
            height: fh as u16,
            buffer: Cow::Owned(indices),
            ..gif::Frame::default()
        };
        self.encoder
            .write_frame(&frame)
            .map_err(|e| write_err(&self.path, e))?;
        self.prev = Some(rgb.to_vec());
        Ok(())
    }

    fn finish(self: Box<Self>) -> Result<(), ExportError> {
        let path = self.path.clone();
        let mut w = self.encoder.into_inner().map_err(|e| write_err(&path, e))?;
        w.flush().map_err(|e| write_err(&path, e))
    }
}
