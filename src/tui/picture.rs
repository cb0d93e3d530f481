//! A camera frame as the terminal shows it: encoded for an image protocol (sixel, kitty,
//! iTerm2, through ratatui-image), or as halfblocks drawn here: each cell a `▀` whose
//! foreground is the upper pixel and background the lower one, in the terminal's colours. In
//! 24-bit colour the pixels are as they are; with a palette they are dithered to it
//! ([`crate::analysis::palette`]), so a frame keeps its colours on average (the LIBERO table
//! stays beige in 256 colours).

use image::imageops::FilterType;
use image::RgbImage;
use ratatui::buffer::Buffer;
use ratatui::layout::{Rect, Size};
use ratatui::style::Color;
use ratatui::widgets::Widget;
use ratatui_image::picker::{Picker, ProtocolType};
use ratatui_image::protocol::Protocol;
use ratatui_image::{Image, Resize};

use super::theme::ColorDepth;
use crate::analysis::palette::Quantiser;

/// Halfblock cells: `width` x `height` cells of (upper, lower) colours, row by row.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HalfCells {
    pub width: u16,
    pub height: u16,
    pub cells: Vec<(Color, Color)>,
}

/// A frame ready to draw.
pub enum Picture {
    Protocol(Protocol),
    Cells(HalfCells),
}

/// The size in halfblock pixels (one a cell wide, two a cell high, taken as square) that an
/// image of `w` x `h` pixels fits into `cols` x `rows` cells at, its aspect kept.
pub fn fit(w: u32, h: u32, cols: u16, rows: u16) -> (u32, u32) {
    let (cw, ch) = (cols as f64, 2.0 * rows as f64);
    if w == 0 || h == 0 || cols == 0 || rows == 0 {
        return (0, 0);
    }
    let s = (cw / w as f64).min(ch / h as f64);
    let tw = ((w as f64 * s).round() as u32).clamp(1, cols as u32);
    let th = ((h as f64 * s).round() as u32).clamp(1, 2 * rows as u32);
    (tw, th)
}

/// Halfblock cells of `img` fitted into `cols` x `rows` cells, in `depth`'s colours (`quant`:
/// the palette's quantiser, for 256 and 16 colours). An odd last pixel row leaves the cells'
/// lower halves the terminal's background.
pub fn halfblocks(
    img: &RgbImage,
    cols: u16,
    rows: u16,
    depth: ColorDepth,
    quant: Option<&mut Quantiser>,
) -> HalfCells {
    let (tw, th) = fit(img.width(), img.height(), cols, rows);
    if tw == 0 || th == 0 {
        return HalfCells {
            width: 0,
            height: 0,
            cells: Vec::new(),
        };
    }
    let small = image::imageops::resize(img, tw, th, FilterType::Triangle);
    let pixels: Vec<(u8, u8, u8)> = small.pixels().map(|p| (p[0], p[1], p[2])).collect();
    let colours: Vec<Color> = match (depth, quant) {
        (ColorDepth::Ansi256 | ColorDepth::Ansi16, Some(q)) => q
            .dither(&pixels, tw as usize)
            .into_iter()
            .map(Color::Indexed)
            .collect(),
        (ColorDepth::None, _) => vec![Color::Reset; pixels.len()],
        _ => pixels
            .iter()
            .map(|&(r, g, b)| Color::Rgb(r, g, b))
            .collect(),
    };
    let (w, ch) = (tw as usize, (th as usize).div_ceil(2));
    let mut cells = Vec::with_capacity(w * ch);
    for cy in 0..ch {
        for x in 0..w {
            let up = colours[2 * cy * w + x];
            let low = colours
                .get((2 * cy + 1) * w + x)
                .filter(|_| 2 * cy + 1 < th as usize)
                .copied()
                .unwrap_or(Color::Reset);
            cells.push((up, low));
        }
    }
    HalfCells {
        width: tw as u16,
        height: ch as u16,
        cells,
    }
}

/// Encodes `img` for the picker's protocol into `cols` x `rows` cells: halfblocks drawn here,
/// the rest through ratatui-image.
pub fn encode(
    img: RgbImage,
    cols: u16,
    rows: u16,
    picker: &Picker,
    depth: ColorDepth,
    quant: Option<&mut Quantiser>,
) -> Result<Picture, String> {
    if picker.protocol_type() == ProtocolType::Halfblocks {
        return Ok(Picture::Cells(halfblocks(&img, cols, rows, depth, quant)));
    }
    picker
        .new_protocol(
            image::DynamicImage::ImageRgb8(img),
            Size::new(cols, rows),
            Resize::Scale(Some(ratatui_image::FilterType::Nearest)),
        )
        .map(Picture::Protocol)
        .map_err(|e| format!("cannot encode the frame: {e}"))
}

impl Picture {
    /// Draws into `area` (clipped to it).
    pub fn render(&self, area: Rect, buf: &mut Buffer) {
        match self {
            Picture::Protocol(p) => Image::new(p).render(area, buf),
            Picture::Cells(c) => {
                let w = c.width as usize;
                for (i, &(up, low)) in c.cells.iter().enumerate() {
                    let (x, y) = ((i % w.max(1)) as u16, (i / w.max(1)) as u16);
                    if x >= area.width || y >= area.height {
                        continue;
                    }
                    if let Some(cell) = buf.cell_mut((area.x + x, area.y + y)) {
                        if up == low {
                            cell.set_char(' ').set_bg(low);
                        } else {
                            cell.set_char('▀').set_fg(up).set_bg(low);
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::analysis::palette::{rgb_of, Palette};

    #[test]
    fn fitting_keeps_the_aspect() {
        assert_eq!(fit(64, 64, 33, 16), (32, 32));
        assert_eq!(fit(128, 64, 20, 20), (20, 10));
        assert_eq!(fit(64, 128, 40, 8), (8, 16));
        assert_eq!(fit(0, 10, 5, 5), (0, 0));
        assert_eq!(fit(1000, 1, 3, 3), (3, 1));
    }

    #[test]
    fn cells_hold_two_pixels_each() {
        // Top half red, bottom half blue: the cells' upper and lower colours.
        let img = RgbImage::from_fn(4, 4, |_, y| {
            if y < 2 {
                image::Rgb([200, 0, 0])
            } else {
                image::Rgb([0, 0, 200])
            }
        });
        let c = halfblocks(&img, 4, 2, ColorDepth::TrueColor, None);
        assert_eq!((c.width, c.height), (4, 2));
        assert!(c
            .cells
            .iter()
            .take(4)
            .all(|&(u, l)| u == Color::Rgb(200, 0, 0) && l == Color::Rgb(200, 0, 0)));
        assert!(c.cells[4..]
            .iter()
            .all(|&(u, _)| u == Color::Rgb(0, 0, 200)));
        let mut buf = Buffer::empty(Rect::new(0, 0, 4, 2));
        Picture::Cells(c).render(buf.area, &mut buf);
        assert_eq!(buf.cell((0, 0)).unwrap().symbol(), " ");
        assert_eq!(buf.cell((0, 0)).unwrap().bg, Color::Rgb(200, 0, 0));
        // An odd number of pixel rows: the last cell's lower half is the background.
        let img = RgbImage::from_pixel(2, 3, image::Rgb([10, 20, 30]));
        let c = halfblocks(&img, 2, 2, ColorDepth::TrueColor, None);
        assert_eq!(c.height, 2);
        assert_eq!(c.cells[2], (Color::Rgb(10, 20, 30), Color::Reset));
    }

    /// A beige area in 256 colours: palette indices whose mean keeps the beige's G - B, where
    /// each pixel's nearest entry in RGB (the old conversion) turns it pink.
    #[test]
    fn a_beige_frame_stays_beige_in_256_colours() {
        let beige = (197u8, 179u8, 159u8);
        let img = RgbImage::from_pixel(64, 64, image::Rgb([beige.0, beige.1, beige.2]));
        let mut q = Quantiser::new(Palette::Xterm256);
        let c = halfblocks(&img, 32, 16, ColorDepth::Ansi256, Some(&mut q));
        let mut sum = [0f64; 3];
        let mut n = 0.0;
        for &(u, l) in &c.cells {
            for col in [u, l] {
                let Color::Indexed(i) = col else {
                    panic!("{col:?}")
                };
                let p = rgb_of(i);
                sum[0] += p.0 as f64;
                sum[1] += p.1 as f64;
                sum[2] += p.2 as f64;
                n += 1.0;
            }
        }
        let gb = (sum[1] - sum[2]) / n;
        assert!((gb - 20.0).abs() <= 3.0, "G - B {gb}");
        // The nearest entry in RGB, the conversion before: a pink.
        let d = |p: (u8, u8, u8)| {
            let e = |a: u8, b: u8| (a as i32 - b as i32).pow(2);
            e(p.0, beige.0) + e(p.1, beige.1) + e(p.2, beige.2)
        };
        let old = (16..=255u8).map(rgb_of).min_by_key(|&p| d(p)).unwrap();
        assert_eq!(old, (215, 175, 175));
    }
}
