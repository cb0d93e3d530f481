//! Colour ramps: where a value falls between a ramp's stops. The screen's theme and the
//! figures' ramps both colour by it, so they colour a value alike.

/// Where a value in [0, 1] (clamped; NaN and Inf as 0) falls on a colour ramp of `stops`
/// (at least 2) evenly spaced stops: the stop below it and the fraction of the way to the next.
/// The screen and the figures colour by it, so they colour a value alike.
pub fn ramp_position(v: f64, stops: usize) -> (usize, f64) {
    let v = if v.is_finite() {
        v.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = v * (stops.max(2) - 1) as f64;
    let i = (x.floor() as usize).min(stops.max(2) - 2);
    (i, x - i as f64)
}

/// The sRGB colour a fraction `f` of the way from `a` to `b`, rounded.
pub fn ramp_mix(a: (u8, u8, u8), b: (u8, u8, u8), f: f64) -> (u8, u8, u8) {
    let mix = |p: u8, q: u8| (p as f64 + (q as f64 - p as f64) * f).round() as u8;
    (mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}
