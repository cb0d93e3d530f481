//! The recorder's two checks of a target over an episode (python/attnscope_recorder/checks.py,
//! FORMAT.md `steps/grad/<target>` attr `warning`), for a file whose writer never wrote them (it
//! was killed, or is still writing): made here on the same numbers the writer makes them on, the
//! stored target values and each step's gradient RMS, with the same words.
//!
//! - constant: relative spread (max - min) / max |value| of the values below [`CONSTANT_SPREAD`];
//! - faint: the gradient's RMS over the episode (the root of the mean of the steps' squared
//!   RMS, summed in step order) divided by the RMS of the target's values, [`FAINT_RATIO`] times
//!   or more below another target's (relative to its size: a trained policy's small actions have
//!   small gradients and are not faint).

/// Below this relative spread a target is constant.
pub const CONSTANT_SPREAD: f64 = 1e-5;
/// A target whose gradients are this many times below another's is faint.
pub const FAINT_RATIO: f64 = 100.0;

/// One target's stored numbers: its value at each step and its gradient's RMS at each step
/// (either may be absent).
#[derive(Debug, Clone, Default)]
pub struct TargetSteps {
    pub name: String,
    pub values: Option<Vec<f64>>,
    pub rms: Option<Vec<f64>>,
}

/// `{target: message}` for the targets that are constant or faint, in the order given.
pub fn target_warnings(targets: &[TargetSteps]) -> Vec<(String, String)> {
    let mut out: Vec<(String, Vec<String>)> = targets
        .iter()
        .map(|t| (t.name.clone(), Vec::new()))
        .collect();
    for (i, t) in targets.iter().enumerate() {
        let Some(v) = t.values.as_ref().filter(|v| v.len() >= 2) else {
            continue;
        };
        let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let top = v.iter().map(|x| x.abs()).fold(f64::NEG_INFINITY, f64::max);
        let spread = if top > 0.0 { (hi - lo) / top } else { 0.0 };
        if spread < CONSTANT_SPREAD {
            out[i].1.push(format!(
                "constant over the episode: {} to {} over {} steps (relative spread {} < {}); its \
                 gradients do not follow the input",
                g(lo, 9),
                g(hi, 9),
                v.len(),
                g(spread, 2),
                g(CONSTANT_SPREAD, 6)
            ));
        }
    }
    // Each target's RMS over the episode, where its steps' are stored.
    let rms: Vec<(usize, f64)> = targets
        .iter()
        .enumerate()
        .filter_map(|(i, t)| {
            let r = t.rms.as_ref()?;
            let mean = if r.is_empty() {
                0.0
            } else {
                r.iter().fold(0.0, |a, x| a + x * x) / r.len() as f64
            };
            Some((i, mean.sqrt()))
        })
        .collect();
    // The gradient relative to the target's own size: RMS of the gradient / RMS of the values
    // (a target's gradient scales with the target; a trained policy's small actions are not
    // faint), where the values are stored and not all 0.
    let rel: Vec<(usize, f64)> = rms
        .iter()
        .filter_map(|&(i, gi)| {
            let v = targets[i].values.as_ref().filter(|v| !v.is_empty())?;
            let size = (v.iter().fold(0.0, |a, x| a + x * x) / v.len() as f64).sqrt();
            (size > 0.0).then_some((i, gi / size))
        })
        .collect();
    for &(i, gi) in &rms {
        // The largest of the others (the first of equal ones, as Python's max does).
        let mut best: Option<(usize, f64)> = None;
        for &(j, rj) in &rel {
            if j != i && rj > 0.0 && best.is_none_or(|(_, b)| rj > b) {
                best = Some((j, rj));
            }
        }
        let Some((j, rj)) = best else { continue };
        let other = &targets[j].name;
        let ri = rel.iter().find(|&&(k, _)| k == i).map(|&(_, r)| r);
        if gi == 0.0 {
            out[i].1.push(format!(
                "its gradients are all zero (its maps are 0: the target does not depend on the \
                 attention); {other}'s are not"
            ));
        } else if let Some(ri) = ri.filter(|&ri| rj / ri >= FAINT_RATIO) {
            out[i].1.push(format!(
                "its gradients, for its size (gradient RMS {} / value RMS {} = {}), are {:.0}x \
                 below {other}'s ({}; warned at >= {}x): the target hardly responds to the \
                 attention, and its maps rest on gradients that are numerically negligible",
                g(gi, 3),
                g(gi / ri, 3),
                g(ri, 3),
                rj / ri,
                g(rj, 3),
                g(FAINT_RATIO, 6)
            ));
        }
    }
    out.into_iter()
        .filter(|(_, v)| !v.is_empty())
        .map(|(k, v)| (k, v.join("; ")))
        .collect()
}

/// `x` as Python's format spec `.{precision}g` writes it: `precision` significant digits,
/// fixed notation for exponents -4 to precision - 1, else scientific (`1.5e-07`), trailing
/// zeros (and a trailing point) removed.
pub fn g(x: f64, precision: usize) -> String {
    if x.is_nan() {
        return "nan".into();
    }
    if x.is_infinite() {
        return if x > 0.0 { "inf".into() } else { "-inf".into() };
    }
    let p = precision.max(1);
    if x == 0.0 {
        return if x.is_sign_negative() { "-0" } else { "0" }.into();
    }
    // The exponent after rounding to p significant digits.
    let sci = format!("{:.*e}", p - 1, x);
    let (mant, exp) = sci.split_once('e').unwrap_or((&sci, "0"));
    let exp: i32 = exp.parse().unwrap_or(0);
    if exp < -4 || exp >= p as i32 {
        let m = trim_zeros(mant);
        let sign = if exp < 0 { '-' } else { '+' };
        format!("{m}e{sign}{:02}", exp.abs())
    } else {
        let decimals = (p as i32 - 1 - exp).max(0) as usize;
        trim_zeros(&format!("{x:.decimals$}")).to_string()
    }
}

fn trim_zeros(s: &str) -> &str {
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.')
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn g_writes_numbers_as_python_does() {
        // (value, precision, Python's format(value, f".{precision}g"))
        for (x, p, want) in [
            (127.99968, 9, "127.99968"),
            (127.999725, 9, "127.999725"),
            (3.6e-7, 2, "3.6e-07"),
            (1e-5, 6, "1e-05"),
            (100.0, 6, "100"),
            (0.0223, 3, "0.0223"),
            (10.4, 3, "10.4"),
            (15.999876, 9, "15.999876"),
            (0.0001234, 3, "0.000123"),
            (0.00001234, 3, "1.23e-05"),
            (123456.0, 3, "1.23e+05"),
            (999.96, 4, "1000"),
            (9999.6, 4, "1e+04"),
            (0.5, 2, "0.5"),
            (-2.5e-9, 3, "-2.5e-09"),
            (0.0, 9, "0"),
            (1.0, 9, "1"),
        ] {
            assert_eq!(g(x, p), want, "{x} .{p}g");
        }
    }

    #[test]
    fn constant_and_faint_targets_are_worded_as_the_recorder_words_them() {
        let t = |name: &str, values: Vec<f64>, rms: Vec<f64>| TargetSteps {
            name: name.into(),
            values: Some(values),
            rms: Some(rms),
        };
        let w = target_warnings(&[
            t("action", vec![0.1, 0.5, 0.3], vec![10.0, 11.0, 9.0]),
            t(
                "features",
                vec![127.99968, 127.999725, 127.9997],
                vec![0.02, 0.03, 0.02],
            ),
            t("dead", vec![1.0, 2.0, 3.0], vec![0.0, 0.0, 0.0]),
        ]);
        // Python's target_warnings on the same numbers (checks.py), word for word.
        assert_eq!(w.len(), 2, "{w:?}");
        assert_eq!(w[0].0, "features");
        assert_eq!(
            w[0].1,
            "constant over the episode: 127.99968 to 127.999725 over 3 steps (relative spread \
             3.5e-07 < 1e-05); its gradients do not follow the input; its gradients, for its \
             size (gradient RMS 0.0238 / value RMS 128 = 0.000186), are 157948x below action's \
             (29.4; warned at >= 100x): the target hardly responds to the attention, and its maps \
             rest on gradients that are numerically negligible"
        );
        assert_eq!(w[1].0, "dead");
        assert_eq!(
            w[1].1,
            "its gradients are all zero (its maps are 0: the target does not depend on the \
             attention); action's are not"
        );
    }
}
