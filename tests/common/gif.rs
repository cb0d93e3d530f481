//! Reading animations back: a GIF's frames, a pixel, and how near a frame image's camera
//! region is to a camera figure. Include with `#[path = "common/gif.rs"] mod gif;`.

#![allow(dead_code)]

use std::path::Path;

use attnscope::export::figure::FrameFig;

pub fn rgb_at(img: &image::RgbaImage, x: i32, y: i32) -> (u8, u8, u8) {
    let p = img.get_pixel(x as u32, y as u32);
    (p[0], p[1], p[2])
}

pub fn decode_gif(path: &Path) -> Vec<image::Frame> {
    use image::AnimationDecoder;
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    image::codecs::gif::GifDecoder::new(file)
        .unwrap()
        .into_frames()
        .collect_frames()
        .unwrap()
}

/// The mean absolute channel difference between a camera figure's pixels (scaled) and the
/// frame image's region at `at`.
pub fn camera_error(img: &image::RgbaImage, at: (i32, i32), fig: &FrameFig) -> f64 {
    let (h, w, _) = fig.pixels.dim();
    let s = fig.scale as i32;
    let mut sum = 0u64;
    for y in 0..h {
        for x in 0..w {
            let want = fig.pixel(y, x);
            // The centre of the scaled pixel, below the 24-pixel caption.
            let got = rgb_at(
                img,
                at.0 + x as i32 * s + s / 2,
                at.1 + 24 + y as i32 * s + s / 2,
            );
            sum += want.0.abs_diff(got.0) as u64
                + want.1.abs_diff(got.1) as u64
                + want.2.abs_diff(got.2) as u64;
        }
    }
    sum as f64 / (3 * h * w) as f64
}
