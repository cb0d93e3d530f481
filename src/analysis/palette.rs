//! Colours for a terminal that shows a palette instead of true colour: the xterm 256-colour
//! palette's colour cube and grey ramp, or the 16 ANSI colours. A colour is matched to the
//! nearest entry in CIELAB (CIE76), not in RGB: the nearest to the LIBERO table's beige
//! (197, 179, 159) in RGB is the pink (215, 175, 175), in CIELAB the grey (178, 178, 178). No
//! entry is beige, so images are dithered (Knoll's pattern dithering over an 8x8 Bayer matrix):
//! an area keeps its mean colour, and a beige table stays beige.
//!
//! The 256-colour palette's first 16 entries are left out: every terminal and theme sets them
//! differently, while the cube (16-231) and the greys (232-255) have the same values in xterm,
//! VTE, kitty, tmux and the rest. The 16 colours are xterm's defaults; a terminal with another
//! theme shows other colours for them, which no program can know.
//!
//! Used by the terminal's theme (flat colours: the nearest entry) and by the frames drawn as
//! halfblocks (dithered), so the screen, `print` and the app agree.

/// Which palette a terminal shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Palette {
    /// The xterm 256-colour palette's cube and grey ramp (indices 16-255).
    Xterm256,
    /// The 16 ANSI colours (indices 0-15), as xterm draws them by default.
    Ansi16,
}

/// xterm's default values of the 16 ANSI colours.
pub const ANSI16: [(u8, u8, u8); 16] = [
    (0, 0, 0),
    (205, 0, 0),
    (0, 205, 0),
    (205, 205, 0),
    (0, 0, 238),
    (205, 0, 205),
    (0, 205, 205),
    (229, 229, 229),
    (127, 127, 127),
    (255, 0, 0),
    (0, 255, 0),
    (255, 255, 0),
    (92, 92, 255),
    (255, 0, 255),
    (0, 255, 255),
    (255, 255, 255),
];

/// The levels of the xterm colour cube, per channel.
pub const CUBE_LEVELS: [u8; 6] = [0, 95, 135, 175, 215, 255];

/// The colour of a palette index as xterm draws it by default.
pub fn rgb_of(index: u8) -> (u8, u8, u8) {
    match index {
        0..=15 => ANSI16[index as usize],
        16..=231 => {
            let i = index - 16;
            (
                CUBE_LEVELS[(i / 36) as usize],
                CUBE_LEVELS[((i / 6) % 6) as usize],
                CUBE_LEVELS[(i % 6) as usize],
            )
        }
        _ => {
            let v = 8 + 10 * (index - 232);
            (v, v, v)
        }
    }
}

/// sRGB (8 bits a channel, D65) to CIELAB.
pub fn lab(c: (u8, u8, u8)) -> [f32; 3] {
    fn linear(v: u8) -> f32 {
        let v = v as f32 / 255.0;
        if v <= 0.04045 {
            v / 12.92
        } else {
            ((v + 0.055) / 1.055).powf(2.4)
        }
    }
    let (r, g, b) = (linear(c.0), linear(c.1), linear(c.2));
    let x = (0.412_456_4 * r + 0.357_576_1 * g + 0.180_437_5 * b) / 0.950_47;
    let y = 0.212_672_9 * r + 0.715_152_2 * g + 0.072_175 * b;
    let z = (0.019_333_9 * r + 0.119_192 * g + 0.950_304_1 * b) / 1.088_83;
    fn f(t: f32) -> f32 {
        const D: f32 = 6.0 / 29.0;
        if t > D * D * D {
            t.cbrt()
        } else {
            t / (3.0 * D * D) + 4.0 / 29.0
        }
    }
    let (fx, fy, fz) = (f(x), f(y), f(z));
    [116.0 * fy - 16.0, 500.0 * (fx - fy), 200.0 * (fy - fz)]
}

fn dist2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

type Entry = (u8, (u8, u8, u8), [f32; 3]);

/// The nearest entries found so far, per palette and colour.
type Seen = std::collections::HashMap<(Palette, (u8, u8, u8)), u8>;

/// The palette's entries: (index, colour, CIELAB).
fn entries(p: Palette) -> &'static [Entry] {
    static E256: std::sync::OnceLock<Vec<Entry>> = std::sync::OnceLock::new();
    static E16: std::sync::OnceLock<Vec<Entry>> = std::sync::OnceLock::new();
    let (cell, range) = match p {
        Palette::Xterm256 => (&E256, 16..=255u8),
        Palette::Ansi16 => (&E16, 0..=15u8),
    };
    cell.get_or_init(|| {
        range
            .map(|i| {
                let c = rgb_of(i);
                (i, c, lab(c))
            })
            .collect()
    })
}

/// The index of the entry nearest to `c` in CIELAB (exact: every entry compared; the answers
/// are remembered per thread, for a theme's colours are asked for at every cell drawn).
pub fn nearest(p: Palette, c: (u8, u8, u8)) -> u8 {
    use std::cell::RefCell;
    thread_local! {
        static SEEN: RefCell<Seen> = RefCell::new(Seen::new());
    }
    SEEN.with(|seen| {
        let mut seen = seen.borrow_mut();
        if let Some(&i) = seen.get(&(p, c)) {
            return i;
        }
        if seen.len() >= 1 << 16 {
            seen.clear();
        }
        let i = nearest_in(entries(p), c);
        seen.insert((p, c), i);
        i
    })
}

fn nearest_in(entries: &[Entry], c: (u8, u8, u8)) -> u8 {
    let l = lab(c);
    let mut best = (entries[0].0, f32::INFINITY);
    for (i, _, e) in entries {
        let d = dist2(&l, e);
        if d < best.1 {
            best = (*i, d);
        }
    }
    best.0
}

/// The 8x8 Bayer matrix: the order in which a tile's pixels take the lighter candidates.
const BAYER8: [[u8; 8]; 8] = [
    [0, 32, 8, 40, 2, 34, 10, 42],
    [48, 16, 56, 24, 50, 18, 58, 26],
    [12, 44, 4, 36, 14, 46, 6, 38],
    [60, 28, 52, 20, 62, 30, 54, 22],
    [3, 35, 11, 43, 1, 33, 9, 41],
    [51, 19, 59, 27, 49, 17, 57, 25],
    [15, 47, 7, 39, 13, 45, 5, 37],
    [63, 31, 55, 23, 61, 29, 53, 21],
];

/// How many of the entries nearest to a colour its pair is chosen from.
const NEAR: usize = 16;

/// How much a pair's spread counts against it (times its squared RGB distance, at an even mix).
const PAIR_PENALTY: f32 = 0.01;

/// How far (CIELAB distance) from a pixel's colour its candidates may be.
const RADIUS: f32 = 25.0;

/// How many candidates a pixel's colour is mixed from (one per cell of the Bayer matrix); in
/// a pair, the steps of its ratio.
const CANDIDATES: usize = 64;

/// Matches colours to a palette, remembering the answers (a table over 6 bits a channel,
/// filled as colours are met): one per thread that draws, for images.
pub struct Quantiser {
    palette: Palette,
    entries: &'static [Entry],
    /// The nearest entry's position in `entries` per 6-bit colour; `u8::MAX`: not yet known.
    lut: Vec<u8>,
    /// The pairs chosen, per colour.
    pairs: std::collections::HashMap<(u8, u8, u8), (u8, u8, u8)>,
}

impl Quantiser {
    pub fn new(palette: Palette) -> Quantiser {
        Quantiser {
            palette,
            entries: entries(palette),
            lut: vec![u8::MAX; 1 << 18],
            pairs: std::collections::HashMap::new(),
        }
    }

    pub fn palette(&self) -> Palette {
        self.palette
    }

    /// The position in `entries` of the entry nearest to `c` (at 6 bits a channel: the centre
    /// of `c`'s bucket).
    fn slot(&mut self, c: (u8, u8, u8)) -> usize {
        let key = ((c.0 as usize >> 2) << 12) | ((c.1 as usize >> 2) << 6) | (c.2 as usize >> 2);
        if self.lut[key] == u8::MAX {
            let centre = |v: u8| (v & !3) | 2;
            let l = lab((centre(c.0), centre(c.1), centre(c.2)));
            let mut best = (0usize, f32::INFINITY);
            for (k, (_, _, e)) in self.entries.iter().enumerate() {
                let d = dist2(&l, e);
                if d < best.1 {
                    best = (k, d);
                }
            }
            self.lut[key] = best.0 as u8;
        }
        self.lut[key] as usize
    }

    /// The palette index of each pixel of an image `w` pixels wide (`pixels` row by row),
    /// dithered over an 8x8 Bayer matrix so that an area keeps its mean colour. A colour that
    /// is an entry stays that entry.
    ///
    /// In 256 colours each colour is a mixture of two entries near it (within [`RADIUS`] in
    /// CIELAB, or three times the nearest's distance for a saturated colour): the pair whose
    /// mixture comes closest, in the ratio that does; the Bayer matrix spreads the second over
    /// the area in that ratio. Two near colours make a fine texture
    /// (the beige table: a grey and a tan), not confetti, and no far colour appears as a speck.
    /// In 16 colours, whose entries are far apart, Knoll's pattern dithering: [`CANDIDATES`]
    /// entries chosen one after the other, each nearest to the colour plus the error so far,
    /// sorted by lightness, the matrix picking one.
    pub fn dither(&mut self, pixels: &[(u8, u8, u8)], w: usize) -> Vec<u8> {
        let mut out = Vec::with_capacity(pixels.len());
        let mut last: Option<((u8, u8, u8), Mix)> = None;
        for (i, &c) in pixels.iter().enumerate() {
            let (x, y) = (i % w.max(1), i / w.max(1));
            let t = BAYER8[y % 8][x % 8] as usize;
            let mix = match &last {
                Some((lc, m)) if *lc == c => m,
                _ => {
                    let m = match self.palette {
                        Palette::Xterm256 => self.pair(c),
                        Palette::Ansi16 => self.knoll(c),
                    };
                    &last.insert((c, m)).1
                }
            };
            out.push(match mix {
                Mix::Pair(a, b, n) => {
                    if t < *n as usize {
                        *b
                    } else {
                        *a
                    }
                }
                Mix::Plan(p) => p[t],
            });
        }
        out
    }

    /// The two entries a colour is mixed from, and how many of 64 pixels take the second:
    /// of the pairs of entries near it (at most [`NEAR`] of them), the one whose best mixture
    /// comes closest in RGB, a little against pairs far apart (their texture shows).
    /// Remembered per colour.
    fn pair(&mut self, c: (u8, u8, u8)) -> Mix {
        if let Some(&(a, b, n)) = self.pairs.get(&c) {
            return Mix::Pair(a, b, n);
        }
        if self.pairs.len() >= 1 << 18 {
            self.pairs.clear();
        }
        let src = [c.0 as f32, c.1 as f32, c.2 as f32];
        let src_lab = lab(c);
        let mut near: Vec<(f32, usize)> = self
            .entries
            .iter()
            .enumerate()
            .map(|(k, e)| (dist2(&e.2, &src_lab), k))
            .collect();
        near.sort_by(|x, y| x.0.total_cmp(&y.0));
        let reach = RADIUS.max(3.0 * near[0].0.sqrt());
        near.retain(|(d, _)| *d <= reach * reach);
        near.truncate(NEAR);
        let v = |k: usize| {
            let p = self.entries[k].1;
            [p.0 as f32, p.1 as f32, p.2 as f32]
        };
        let off = |p: [f32; 3]| -> f32 { (0..3).map(|i| (p[i] - src[i]).powi(2)).sum() };
        // The nearest alone, to beat.
        let first = near[0].1;
        let mut best = (first, first, 0u8, off(v(first)));
        for (i, &(_, ka)) in near.iter().enumerate() {
            let a = v(ka);
            for &(_, kb) in &near[i + 1..] {
                let b = v(kb);
                let d = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
                let len: f32 = d.iter().map(|x| x * x).sum();
                let along: f32 = (0..3).map(|k| (src[k] - a[k]) * d[k]).sum();
                let n = ((along / len).clamp(0.0, 1.0) * CANDIDATES as f32).round();
                let r = n / CANDIDATES as f32;
                let mix = [a[0] + r * d[0], a[1] + r * d[1], a[2] + r * d[2]];
                let cost = off(mix) + PAIR_PENALTY * r * (1.0 - r) * len;
                if cost < best.3 {
                    best = (ka, kb, n as u8, cost);
                }
            }
        }
        let (a, b, n) = (self.entries[best.0].0, self.entries[best.1].0, best.2);
        self.pairs.insert(c, (a, b, n));
        Mix::Pair(a, b, n)
    }

    /// Knoll's plan for a colour: [`CANDIDATES`] entries whose mean is the colour, by lightness.
    fn knoll(&mut self, c: (u8, u8, u8)) -> Mix {
        let src = [c.0 as f32, c.1 as f32, c.2 as f32];
        let mut err = [0f32; 3];
        let mut plan: Vec<(f32, u8)> = Vec::with_capacity(CANDIDATES);
        for _ in 0..CANDIDATES {
            let attempt = |k: usize| (src[k] + err[k]).round().clamp(0.0, 255.0) as u8;
            let k = self.slot((attempt(0), attempt(1), attempt(2)));
            let (index, rgb, lab) = self.entries[k];
            for (e, (s, v)) in err.iter_mut().zip(src.iter().zip([rgb.0, rgb.1, rgb.2])) {
                *e += s - v as f32;
            }
            plan.push((lab[0], index));
        }
        plan.sort_by(|a, b| a.0.total_cmp(&b.0));
        Mix::Plan(plan.into_iter().map(|(_, i)| i).collect())
    }
}

/// How a colour is dithered: two entries and how many of 64 take the second, or a plan of 64.
enum Mix {
    Pair(u8, u8, u8),
    Plan(Vec<u8>),
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The LIBERO table's beige, as the issue measured it.
    const BEIGE: (u8, u8, u8) = (197, 179, 159);

    #[test]
    fn the_palettes_values() {
        assert_eq!(rgb_of(16), (0, 0, 0));
        assert_eq!(rgb_of(231), (255, 255, 255));
        assert_eq!(rgb_of(181), (215, 175, 175));
        assert_eq!(rgb_of(232), (8, 8, 8));
        assert_eq!(rgb_of(255), (238, 238, 238));
        assert_eq!(rgb_of(9), (255, 0, 0));
    }

    #[test]
    fn every_entry_is_its_own_nearest() {
        for i in 16..=255u8 {
            let n = nearest(Palette::Xterm256, rgb_of(i));
            assert_eq!(rgb_of(n), rgb_of(i), "{i}");
        }
        for i in 0..16u8 {
            assert_eq!(nearest(Palette::Ansi16, rgb_of(i)), i);
        }
    }

    #[test]
    fn lab_of_known_colours() {
        let w = lab((255, 255, 255));
        assert!((w[0] - 100.0).abs() < 0.01 && w[1].abs() < 0.01 && w[2].abs() < 0.01);
        let k = lab((0, 0, 0));
        assert!(k[0].abs() < 1e-4);
        // sRGB red: L 53.24, a 80.09, b 67.20.
        let r = lab((255, 0, 0));
        assert!((r[0] - 53.24).abs() < 0.05, "{r:?}");
        assert!((r[1] - 80.09).abs() < 0.1, "{r:?}");
        assert!((r[2] - 67.20).abs() < 0.1, "{r:?}");
    }

    #[test]
    fn the_beige_table_is_not_pink() {
        // Nearest in RGB: 181, (215, 175, 175), a pink (B > G). In CIELAB: a grey.
        let i = nearest(Palette::Xterm256, BEIGE);
        let (r, g, b) = rgb_of(i);
        assert_ne!(i, 181);
        assert!(g >= b && r >= g, "{i}: {:?}", (r, g, b));
    }

    /// A flat area of a colour, dithered: its mean over whole tiles is the colour, within a
    /// few levels (the mixture's leftover error), and the beige's G - B kept.
    #[test]
    fn dithering_keeps_an_areas_mean() {
        let colours256 = [BEIGE, (128, 128, 128), (60, 60, 60)];
        // 16 colours hold fewer mixtures: the beige and a grey.
        let colours16 = [BEIGE, (128, 128, 128), (60, 60, 60)];
        for (palette, tol, colours) in [
            (Palette::Xterm256, 3.0, &colours256[..]),
            (Palette::Ansi16, 6.0, &colours16[..]),
        ] {
            let mut q = Quantiser::new(palette);
            for &c in colours {
                let (w, h) = (16, 16);
                let idx = q.dither(&vec![c; w * h], w);
                let n = idx.len() as f32;
                let mean = idx.iter().fold([0f32; 3], |m, &i| {
                    let p = rgb_of(i);
                    [m[0] + p.0 as f32, m[1] + p.1 as f32, m[2] + p.2 as f32]
                });
                let mean = mean.map(|v| v / n);
                let want = [c.0 as f32, c.1 as f32, c.2 as f32];
                for k in 0..3 {
                    assert!(
                        (mean[k] - want[k]).abs() <= tol,
                        "{palette:?} {c:?}: mean {mean:?}"
                    );
                }
                if c == BEIGE {
                    let gb = mean[1] - mean[2];
                    assert!((gb - 20.0).abs() <= 3.0, "{palette:?}: G - B {gb}");
                }
            }
        }
    }

    /// A dark brown is mixed from greys near it, not from the cube's (95, 0, 0) and (0, 95, 0)
    /// that would make up its tint (red and green specks); a saturated colour, whose
    /// neighbours are all far, still keeps its mean.
    #[test]
    fn candidates_stay_near_the_colour() {
        let mut q = Quantiser::new(Palette::Xterm256);
        let c = (40, 38, 30);
        let idx = q.dither(&[c; 256], 16);
        for &i in &idx {
            let d = dist2(&lab(rgb_of(i)), &lab(c)).sqrt();
            assert!(d <= RADIUS, "{i} {:?} at {d}", rgb_of(i));
        }
        let c = (200, 60, 40);
        let idx = q.dither(&[c; 256], 16);
        let mean = idx.iter().fold(0f32, |m, &i| m + rgb_of(i).1 as f32) / 256.0;
        assert!((mean - 60.0).abs() <= 2.0, "{mean}");
    }

    /// Over 500 colours (seeded), the mean of an 8x8 tile is within a few levels of the colour
    /// on average (a pair of entries reproduces a colour along the line between them; one far
    /// from every pair of entries near it keeps the nearest mixture): 3.2 levels measured, where
    /// the nearest entry alone is off by more than twice as much.
    #[test]
    fn dithering_is_near_on_average() {
        let mut q = Quantiser::new(Palette::Xterm256);
        let mut seed = 7u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) as u8
        };
        let (mut dithered, mut nearest_only, mut n) = (0f32, 0f32, 0f32);
        for _ in 0..500 {
            let c = (next(), next(), next());
            let idx = q.dither(&[c; 64], 8);
            let mut m = [0f32; 3];
            for &i in &idx {
                let p = rgb_of(i);
                m[0] += p.0 as f32 / 64.0;
                m[1] += p.1 as f32 / 64.0;
                m[2] += p.2 as f32 / 64.0;
            }
            let want = [c.0 as f32, c.1 as f32, c.2 as f32];
            let near = rgb_of(nearest(Palette::Xterm256, c));
            let near = [near.0 as f32, near.1 as f32, near.2 as f32];
            for k in 0..3 {
                dithered += (m[k] - want[k]).abs();
                nearest_only += (near[k] - want[k]).abs();
                n += 1.0;
            }
        }
        let (d, o) = (dithered / n, nearest_only / n);
        assert!(d <= 3.5, "dithered: {d} levels off on average");
        assert!(o >= 2.0 * d, "nearest alone: {o}, dithered {d}");
    }

    #[test]
    fn an_entry_is_not_dithered() {
        let mut q = Quantiser::new(Palette::Xterm256);
        let c = rgb_of(110);
        let idx = q.dither(&[c; 64], 8);
        assert!(idx.iter().all(|&i| rgb_of(i) == c), "{idx:?}");
    }
}
