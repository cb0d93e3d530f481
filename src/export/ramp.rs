//! Colour ramps and the few fixed colours of the figures, defined once.
//!
//! The viridis stops are those of the terminal app's `themes/viridis.toml`, and [`Ramp::rgb`]
//! interpolates between them as the screen does ([`crate::analysis::ramp_position`]), so a
//! figure and a screen colour a value alike.

/// An sRGB colour.
pub type Rgb = (u8, u8, u8);

/// A colour ramp: evenly spaced stops, low to high, linearly interpolated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ramp {
    pub name: &'static str,
    pub stops: &'static [Rgb],
}

/// Viridis (perceptually uniform, colour-blind safe): the default ramp.
pub const VIRIDIS: Ramp = Ramp {
    name: "viridis",
    stops: &[
        (0x44, 0x01, 0x54),
        (0x47, 0x2d, 0x7b),
        (0x3b, 0x52, 0x8b),
        (0x2c, 0x72, 0x8e),
        (0x21, 0x91, 0x8c),
        (0x28, 0xae, 0x80),
        (0x5e, 0xc9, 0x62),
        (0xad, 0xdc, 0x30),
        (0xfd, 0xe7, 0x25),
    ],
};

/// Greys, black to white.
pub const GREYS: Ramp = Ramp {
    name: "greys",
    stops: &[(0, 0, 0), (255, 255, 255)],
};

/// Every ramp, by name.
pub const ALL: [Ramp; 2] = [VIRIDIS, GREYS];

/// A cell that could not be computed (an invalid step: NaN in the file).
pub const INVALID: Rgb = (0x9a, 0x9a, 0x9a);
/// The hatching drawn over invalid cells.
pub const INVALID_HATCH: Rgb = (0x5a, 0x5a, 0x5a);
/// A token past a step's `n_tokens` (padding).
pub const PADDING: Rgb = (0xee, 0xee, 0xee);
/// The mark of the current step: magenta, a colour no line of [`PALETTE`] and no cell of a
/// ramp has (the tests keep it at least [`MARK_DISTANCE`] from each), so the step line is
/// never read as a series.
pub const MARK: Rgb = (0xff, 0x00, 0xcc);
/// The least RGB (Euclidean) distance of [`MARK`] from every palette and ramp colour.
pub const MARK_DISTANCE: f64 = 100.0;
/// Text and axes.
pub const INK: Rgb = (0x20, 0x20, 0x20);
/// Background.
pub const PAPER: Rgb = (0xff, 0xff, 0xff);

/// Line colours (Okabe-Ito, as the terminal app's palette, then a few more).
pub const PALETTE: [Rgb; 12] = [
    (0x00, 0x72, 0xb2),
    (0xe6, 0x9f, 0x00),
    (0x00, 0x9e, 0x73),
    (0xcc, 0x79, 0xa7),
    (0x56, 0xb4, 0xe9),
    (0xd5, 0x5e, 0x00),
    (0xf0, 0xe4, 0x42),
    (0x00, 0x00, 0x00),
    (0x99, 0x99, 0x99),
    (0x88, 0x22, 0x55),
    (0x44, 0xaa, 0x99),
    (0x99, 0x99, 0x33),
];

/// The colour of line `i`.
pub fn line_colour(i: usize) -> Rgb {
    PALETTE[i % PALETTE.len()]
}

impl Ramp {
    /// A ramp by name.
    pub fn by_name(name: &str) -> Option<Ramp> {
        ALL.into_iter().find(|r| r.name == name)
    }

    /// The colour of a value in [0, 1] (clamped; NaN as 0).
    pub fn rgb(&self, v: f64) -> Rgb {
        match self.stops.len() {
            0 => return INVALID,
            1 => return self.stops[0],
            _ => {}
        }
        let (i, f) = crate::analysis::ramp_position(v, self.stops.len());
        crate::analysis::ramp_mix(self.stops[i], self.stops[i + 1], f)
    }

    /// The value in [0, 1] whose colour is nearest to `c` (to 1/1000), and the distance (the
    /// largest channel difference) to it: maps a figure's pixel back to a number.
    pub fn invert(&self, c: Rgb) -> (f64, u8) {
        let mut best = (0.0, u8::MAX);
        for k in 0..=1000 {
            let v = k as f64 / 1000.0;
            let r = self.rgb(v);
            let d =
                r.0.abs_diff(c.0)
                    .max(r.1.abs_diff(c.1))
                    .max(r.2.abs_diff(c.2));
            if d < best.1 {
                best = (v, d);
            }
        }
        best
    }
}

/// The Euclidean distance of two colours in RGB.
pub fn distance(a: Rgb, b: Rgb) -> f64 {
    let d = |x: u8, y: u8| (x as f64 - y as f64).powi(2);
    (d(a.0, b.0) + d(a.1, b.1) + d(a.2, b.2)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_step_mark_is_no_line_colour_and_no_ramp_colour() {
        for (i, &c) in PALETTE.iter().enumerate() {
            let d = distance(MARK, c);
            assert!(
                d >= MARK_DISTANCE,
                "palette entry {i} {c:?} is {d:.0} from the mark"
            );
        }
        for ramp in ALL {
            for k in 0..=100 {
                let c = ramp.rgb(k as f64 / 100.0);
                let d = distance(MARK, c);
                assert!(
                    d >= MARK_DISTANCE,
                    "{} at {k}% {c:?} is {d:.0} from the mark",
                    ramp.name
                );
            }
        }
        assert!(distance(MARK, INK) >= MARK_DISTANCE && distance(MARK, PAPER) >= MARK_DISTANCE);
    }

    #[test]
    fn ends_and_inverse() {
        assert_eq!(VIRIDIS.rgb(0.0), VIRIDIS.stops[0]);
        assert_eq!(VIRIDIS.rgb(1.0), VIRIDIS.stops[8]);
        assert_eq!(VIRIDIS.rgb(f64::NAN), VIRIDIS.stops[0]);
        assert_eq!(VIRIDIS.rgb(7.0), VIRIDIS.stops[8]);
        for k in 0..=20 {
            let v = k as f64 / 20.0;
            let (w, d) = VIRIDIS.invert(VIRIDIS.rgb(v));
            assert_eq!(d, 0);
            assert!((w - v).abs() < 0.01, "{v} -> {w}");
        }
    }
}
