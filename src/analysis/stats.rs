//! The statistics of a faithfulness study: means with percentile-bootstrap confidence intervals
//! over episodes, Kendall's rank correlation between method rankings, and the seeded generator
//! both draw from.
//!
//! The generator is SplitMix64 (Steele, Lea & Flood 2014), the index of a draw
//! `floor(u * n)` with `u = (x >> 11) * 2^-53`: the recorder's study
//! (python/attnscope_recorder/study.py) draws the same numbers from the same seed, so both
//! give the same intervals (tested).

/// SplitMix64: a small, fast generator with a 64-bit state; the same sequence in Python.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> SplitMix64 {
        SplitMix64(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1), 53 bits.
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
    /// Uniform in 0..n (n > 0).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.unit() * n as f64) as usize).min(n.saturating_sub(1))
    }
}

/// The mean of the finite values (NaN where there are none).
pub fn mean(xs: &[f64]) -> f64 {
    let (s, n) = xs
        .iter()
        .filter(|x| x.is_finite())
        .fold((0.0, 0usize), |(s, n), &x| (s + x, n + 1));
    if n == 0 {
        f64::NAN
    } else {
        s / n as f64
    }
}

/// The q-quantile of sorted values, linear between the two nearest ranks (NumPy's default).
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    let f = pos - lo as f64;
    sorted[lo] + (sorted[hi] - sorted[lo]) * f
}

/// A mean and its confidence interval.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Interval {
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
    /// The values the mean is over (the finite ones).
    pub n: usize,
}

impl Interval {
    /// Whether the interval lies wholly above `x` (below: [`Interval::below`]).
    pub fn above(&self, x: f64) -> bool {
        self.lo > x
    }
    pub fn below(&self, x: f64) -> bool {
        self.hi < x
    }
}

/// The default number of bootstrap resamples.
pub const RESAMPLES: usize = 2000;

/// The mean of `xs` (finite values only) with the percentile-bootstrap interval at `level`
/// (0.95): `resamples` draws of n values with replacement, the interval between the
/// (1 - level) / 2 and (1 + level) / 2 quantiles of their means. One value: the interval is
/// the value itself; none: NaN.
pub fn bootstrap_mean(xs: &[f64], resamples: usize, level: f64, seed: u64) -> Interval {
    let v: Vec<f64> = xs.iter().copied().filter(|x| x.is_finite()).collect();
    let n = v.len();
    let m = mean(&v);
    if n < 2 || resamples == 0 {
        return Interval {
            mean: m,
            lo: m,
            hi: m,
            n,
        };
    }
    let mut rng = SplitMix64::new(seed);
    let mut means: Vec<f64> = (0..resamples)
        .map(|_| {
            let mut s = 0.0;
            for _ in 0..n {
                s += v[rng.below(n)];
            }
            s / n as f64
        })
        .collect();
    means.sort_by(f64::total_cmp);
    let a = (1.0 - level) / 2.0;
    Interval {
        mean: m,
        lo: quantile_sorted(&means, a),
        hi: quantile_sorted(&means, 1.0 - a),
        n,
    }
}

/// Kendall's tau-b of two rankings' scores (pairs where either side is NaN are left out):
/// (concordant - discordant) / sqrt((n0 - ties_a)(n0 - ties_b)). NaN where either side is
/// constant or fewer than two pairs are left.
pub fn kendall_tau_b(a: &[f64], b: &[f64]) -> f64 {
    let idx: Vec<usize> = (0..a.len().min(b.len()))
        .filter(|&i| a[i].is_finite() && b[i].is_finite())
        .collect();
    let (mut conc, mut disc, mut ta, mut tb) = (0i64, 0i64, 0i64, 0i64);
    for (p, &i) in idx.iter().enumerate() {
        for &j in &idx[p + 1..] {
            let da = (a[i] - a[j]).signum() * ((a[i] != a[j]) as i32 as f64);
            let db = (b[i] - b[j]).signum() * ((b[i] != b[j]) as i32 as f64);
            match (da == 0.0, db == 0.0) {
                (true, true) => {
                    ta += 1;
                    tb += 1
                }
                (true, false) => ta += 1,
                (false, true) => tb += 1,
                (false, false) => {
                    if da == db {
                        conc += 1
                    } else {
                        disc += 1
                    }
                }
            }
        }
    }
    let n0 = (idx.len() * idx.len().saturating_sub(1) / 2) as i64;
    let den = (((n0 - ta) as f64) * ((n0 - tb) as f64)).sqrt();
    if den == 0.0 || n0 == 0 {
        f64::NAN
    } else {
        (conc - disc) as f64 / den
    }
}

/// Removable tokens whose value another removable token shares: how many of a row's tokens a
/// tie rule has to order. 0: the row orders them all by itself.
pub fn tied(values: &[f64]) -> usize {
    values
        .iter()
        .enumerate()
        .filter(|&(i, v)| {
            values
                .iter()
                .enumerate()
                .any(|(j, w)| j != i && w.total_cmp(v).is_eq())
        })
        .count()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix_matches_its_reference_sequence() {
        // Seed 0 gives 0xe220a8397b1dcdaf first (the reference C implementation's), seed
        // 1234567 the sequence below.
        assert_eq!(SplitMix64::new(0).next_u64(), 0xe220_a839_7b1d_cdaf);
        let mut r = SplitMix64::new(1234567);
        assert_eq!(r.next_u64(), 6457827717110365317);
        assert_eq!(r.next_u64(), 3203168211198807973);
        assert_eq!(r.next_u64(), 9817491932198370423);
    }

    #[test]
    fn kendall_on_known_cases() {
        assert_eq!(kendall_tau_b(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0]), 1.0);
        assert_eq!(kendall_tau_b(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]), -1.0);
        // 4 items, one swap: 5 concordant, 1 discordant of 6: 4/6.
        let t = kendall_tau_b(&[1.0, 2.0, 3.0, 4.0], &[1.0, 3.0, 2.0, 4.0]);
        assert!((t - 4.0 / 6.0).abs() < 1e-15);
        // Ties: a = [1, 1, 2], b = [1, 2, 3]: pairs (0,1) tied in a; (0,2), (1,2) concordant.
        // tau-b = 2 / sqrt((3 - 1) * 3).
        let t = kendall_tau_b(&[1.0, 1.0, 2.0], &[1.0, 2.0, 3.0]);
        assert!((t - 2.0 / 6f64.sqrt()).abs() < 1e-15);
        assert!(kendall_tau_b(&[1.0, 1.0], &[1.0, 2.0]).is_nan());
    }

    #[test]
    fn bootstrap_interval_contains_the_mean_and_narrows() {
        let xs: Vec<f64> = (0..40).map(|i| (i % 7) as f64).collect();
        let a = bootstrap_mean(&xs, 2000, 0.95, 1);
        assert!(a.lo < a.mean && a.mean < a.hi, "{a:?}");
        let more: Vec<f64> = xs.iter().cycle().take(400).copied().collect();
        let b = bootstrap_mean(&more, 2000, 0.95, 1);
        assert!(b.hi - b.lo < (a.hi - a.lo) / 2.0, "{a:?} {b:?}");
        // One value: no spread.
        let c = bootstrap_mean(&[2.5], 2000, 0.95, 1);
        assert_eq!((c.lo, c.mean, c.hi), (2.5, 2.5, 2.5));
        assert!(bootstrap_mean(&[], 10, 0.95, 1).mean.is_nan());
    }

    #[test]
    fn ties_are_counted() {
        assert_eq!(tied(&[0.0, 0.0, 1.0, 2.0]), 2);
        assert_eq!(tied(&[0.5, 0.25, 1.0]), 0);
        assert_eq!(tied(&[1.0, 1.0, 1.0]), 3);
    }
}
