//! Numbers and words as every screen, figure and report writes them: one rule each, so the
//! terminal, a PNG and `print` never word or round the same thing differently.
//!
//! - [`number`]: a number in a label (a colour bar's ends, a series value, a gap): three
//!   significant figures;
//! - [`fit`], [`fit_middle`] and [`fit_with`]: a text cut to its room with `…`, in characters
//!   (the screen) or in any other measure (a figure's pixels);
//! - [`outcome`], [`outcome_mark`] and [`outcome_line`]: whether an episode succeeded;
//! - [`rank_label`], [`gap_label`] and [`standing`]: a map's place in a faithfulness ranking;
//! - [`fold`]: a metadata value of several lines as one;
//! - [`completeness`], [`completeness_mark`] and [`completeness_line`]: whether a recording
//!   finished, and why not.
//!
//! Tables of numbers (the command line's text reports, where columns line up) keep a fixed
//! number of decimals of their own; everything else that shows one number takes [`number`].

use crate::episode::{Episode, Kind};

/// A number for a label: three significant figures, trailing zeros dropped (`0.0123`, `0.5`,
/// `12.3`; a whole number below 10 000 whole, `1234`); exponent form below 0.01 and from
/// 10 000 on (`1.23e-5`, `4.56e4`); `0`; `NaN`, `inf`, `-inf` as Rust writes them. The one
/// rule of the screen, the figures and `print` (tables of the text reports, whose columns line
/// up, keep fixed decimals).
pub fn number(x: f64) -> String {
    if !x.is_finite() {
        return format!("{x}");
    }
    let a = x.abs();
    if a == 0.0 {
        return "0".into();
    }
    if (0.01..10000.0).contains(&a) {
        let digits = (2 - a.log10().floor() as i32).max(0) as usize;
        let s = format!("{x:.digits$}");
        // Rounding may carry into a fourth figure (9.996 -> 10.00): still three shown.
        let s = if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        };
        if s == "10000" || s == "-10000" {
            return format!("{x:.2e}");
        }
        s
    } else {
        format!("{x:.2e}")
    }
}

/// Where a text too long for its room loses characters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cut {
    /// At its end: `turn on the stove and put the mok…`.
    End,
    /// In its middle, so that the end, which tells names of one kind apart, stays:
    /// `eye_in…nd_03`.
    Middle,
}

/// `s` in at most `room` units of `width` (characters on the screen, pixels in a figure), cut
/// with `…` at `cut`: the longest cut that fits, the spaces beside the `…` dropped. A room
/// that cannot hold the `…` itself gets nothing.
pub fn fit_with(s: &str, room: usize, cut: Cut, width: impl Fn(&str) -> usize) -> String {
    if width(s) <= room {
        return s.to_string();
    }
    let chars: Vec<char> = s.chars().collect();
    let shown = |keep: usize| -> String {
        let (head, tail) = match cut {
            Cut::End => (keep, 0),
            Cut::Middle => (keep - keep / 2, keep / 2),
        };
        let head: String = chars[..head].iter().collect();
        let tail: String = chars[chars.len() - tail..].iter().collect();
        format!("{}…{}", head.trim_end(), tail.trim_start())
    };
    // The most characters kept that fit (binary search: the width grows with what is kept).
    let (mut lo, mut hi) = (0usize, chars.len().saturating_sub(1));
    while lo < hi {
        let mid = (lo + hi).div_ceil(2);
        if width(&shown(mid)) <= room {
            lo = mid;
        } else {
            hi = mid - 1;
        }
    }
    let out = shown(lo);
    if width(&out) <= room {
        out
    } else {
        String::new()
    }
}

/// `s` in at most `n` characters, cut at its end with `…`.
pub fn fit(s: &str, n: usize) -> String {
    fit_with(s, n, Cut::End, |t| t.chars().count())
}

/// `s` in at most `n` characters, cut in its middle with `…` (`eye_in…nd_03`).
pub fn fit_middle(s: &str, n: usize) -> String {
    fit_with(s, n, Cut::Middle, |t| t.chars().count())
}

/// Whether an episode succeeded, in a word: `success`, `failure` or `unknown` (the file does
/// not say).
pub fn outcome(success: Option<bool>) -> &'static str {
    match success {
        Some(true) => "success",
        Some(false) => "failure",
        None => "unknown",
    }
}

/// The same as a mark, for a narrow column beside the word or a colour: `✓`, `✗` or `?`.
pub fn outcome_mark(success: Option<bool>) -> &'static str {
    match success {
        Some(true) => "✓",
        Some(false) => "✗",
        None => "?",
    }
}

/// The outcome as a phrase of its own, with the first step the goal was reached where the file
/// says: `success (first at step 12)`, `success`, `failure`, `outcome unknown`.
pub fn outcome_line(success: Option<bool>, first_success: Option<usize>) -> String {
    match (success, first_success) {
        (Some(true), Some(t)) => format!("{} (first at step {t})", outcome(success)),
        (None, _) => format!("outcome {}", outcome(None)),
        _ => outcome(success).to_string(),
    }
}

/// Whether an episode's recording finished, in a word for a column: `yes`, `no` (it stopped
/// short), `live` (a writer is adding steps), `-` (a source that is not a recording).
pub fn completeness(ep: &Episode) -> &'static str {
    match &ep.incomplete {
        Some(i) if i.is_live() => "live",
        Some(_) => "no",
        None if ep.kind == Kind::Episode => "yes",
        None => "-",
    }
}

/// The same as a mark, before a name: `●` a writer is adding steps, `◌` the recording stopped
/// short, nothing for one that finished.
pub fn completeness_mark(ep: &Episode) -> &'static str {
    match &ep.incomplete {
        Some(i) if i.is_live() => "●",
        Some(_) => "◌",
        None => "",
    }
}

/// Why a recording stops short, as a phrase of its own: `no, stopped after step 127: the writer
/// did not close the file` (or the exception that stopped it), `no, being written: 58 steps so
/// far (pid 4242 on host)`, with a step the writer had begun and whether the targets' warnings
/// were worked out here. `None` for one that finished.
pub fn completeness_line(ep: &Episode) -> Option<String> {
    let inc = ep.incomplete.as_ref()?;
    let last = ep.steps.saturating_sub(1);
    let reason = inc.reason();
    let mut s = if inc.is_live() {
        format!(
            "no, being written: {} steps so far ({})",
            ep.steps,
            reason
                .trim_start_matches("still being written ")
                .trim_matches(['(', ')'])
        )
    } else {
        format!("no, stopped after step {last}: {reason}")
    };
    if let Some((dataset, n)) = &inc.partial {
        s += &format!(
            "; {dataset} holds {n} steps (step {} was begun, not finished)",
            last + 1
        );
    }
    if inc.warnings_recomputed {
        s += "; the targets' warnings are worked out from the steps there are";
    }
    Some(s)
}

/// What the Shapley values are called where maps are ranked against them.
pub const GROUND_TRUTH: &str = "ground truth";

/// A rank: `#2/7` (second of the seven ranked), or `#2` where how many is not known (`of` 0).
/// Ranks count from 1.
pub fn rank_label(rank: usize, of: usize) -> String {
    if of > 0 {
        format!("#{rank}/{of}")
    } else {
        format!("#{rank}")
    }
}

/// A faithfulness gap (deletion minus insertion area): `gap 0.153`.
pub fn gap_label(gap: f64) -> String {
    format!("gap {}", number(gap))
}

/// A map's place in a faithfulness ranking: `#2/7 gap 0.0983`; `gap 0.0983` unranked;
/// `ground truth gap 0.153` for the Shapley values (`truth`), which are not ranked.
pub fn standing(rank: Option<usize>, of: usize, gap: f64, truth: bool) -> String {
    match rank {
        _ if truth => format!("{GROUND_TRUTH} {}", gap_label(gap)),
        Some(r) => format!("{} {}", rank_label(r, of), gap_label(gap)),
        None => gap_label(gap),
    }
}

/// A metadata value as one line of text: a value of several lines (LIBERO's 70-line
/// `bddl_file_content`) by its first line and how many more there are,
/// `(define (problem LIBERO_Kitchen_Tabletop_Manipulation) (+69 lines)`. The JSON reports keep
/// the value whole; the screen's episode panel, `info` and the step text show this.
pub fn fold(value: &str) -> String {
    let v = value.trim();
    let mut lines = v.lines();
    let first = lines.next().unwrap_or("").trim_end();
    match lines.count() {
        0 => first.to_string(),
        1 => format!("{first} (+1 line)"),
        n => format!("{first} (+{n} lines)"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_number_has_three_significant_figures() {
        let cases = [
            (0.0123, "0.0123"),
            (0.012345, "0.0123"),
            (0.5, "0.5"),
            (0.153, "0.153"),
            (-0.0883, "-0.0883"),
            (1.0, "1"),
            (1.2345, "1.23"),
            (12.345, "12.3"),
            (123.45, "123"),
            (1234.6, "1235"),
            (9999.4, "9999"),
            (9999.7, "1.00e4"),
            (0.0099, "9.90e-3"),
            (1.234e-5, "1.23e-5"),
            (45600.0, "4.56e4"),
            (0.0, "0"),
            (-0.0, "0"),
            (9.996, "10"),
            (0.09996, "0.1"),
        ];
        for (x, want) in cases {
            assert_eq!(number(x), want, "{x}");
        }
        assert_eq!(number(f64::NAN), "NaN");
        assert_eq!(number(f64::INFINITY), "inf");
        assert_eq!(number(f64::NEG_INFINITY), "-inf");
    }

    #[test]
    fn fit_cuts_at_the_end_or_the_middle() {
        assert_eq!(fit("abcdef", 6), "abcdef");
        assert_eq!(fit("abcdef", 5), "abcd…");
        assert_eq!(fit("abcdef", 1), "…");
        assert_eq!(fit("abcdef", 0), "");
        assert_eq!(fit("", 0), "");
        // The space before the cut goes.
        assert_eq!(fit("put the mokapot", 9), "put the…");
        assert_eq!(fit_middle("eye_in_hand_03", 12), "eye_in…nd_03");
        assert_eq!(fit_middle("eye_in_hand_03", 14), "eye_in_hand_03");
        assert_eq!(fit_middle("abcdef", 2), "a…");
        assert_eq!(fit_middle("abcdef", 1), "…");
        assert_eq!(fit_middle("abcdef", 0), "");
        for n in 0..20 {
            let s = "turn on the stove and put the moka pot on it";
            assert!(fit(s, n).chars().count() <= n, "{n}");
            assert!(fit_middle(s, n).chars().count() <= n, "{n}");
        }
        // Multi-byte characters are characters.
        assert_eq!(fit("ααααα", 3), "αα…");
    }

    #[test]
    fn fit_with_measures_in_its_own_unit() {
        // Two units a character: room 7 holds three characters with the ellipsis.
        let w = |s: &str| 2 * s.chars().count();
        assert_eq!(fit_with("abcdefgh", 8, Cut::End, w), "abc…");
        assert_eq!(fit_with("abcdefgh", 8, Cut::Middle, w), "ab…h");
        assert_eq!(fit_with("abcd", 8, Cut::End, w), "abcd");
        assert_eq!(fit_with("abcd", 1, Cut::End, w), "");
    }

    #[test]
    fn outcome_words() {
        assert_eq!(outcome(Some(true)), "success");
        assert_eq!(outcome(Some(false)), "failure");
        assert_eq!(outcome(None), "unknown");
        assert_eq!(outcome_mark(Some(false)), "✗");
        assert_eq!(
            outcome_line(Some(true), Some(12)),
            "success (first at step 12)"
        );
        assert_eq!(outcome_line(Some(true), None), "success");
        assert_eq!(outcome_line(Some(false), None), "failure");
        assert_eq!(outcome_line(None, None), "outcome unknown");
    }

    #[test]
    fn rank_and_gap_labels() {
        assert_eq!(rank_label(2, 7), "#2/7");
        assert_eq!(rank_label(2, 0), "#2");
        assert_eq!(gap_label(0.0983), "gap 0.0983");
        assert_eq!(standing(Some(1), 7, 0.153, false), "#1/7 gap 0.153");
        assert_eq!(standing(None, 7, -0.088, false), "gap -0.088");
        assert_eq!(standing(None, 7, 0.2, true), "ground truth gap 0.2");
    }

    #[test]
    fn fold_keeps_the_first_line_and_counts_the_rest() {
        assert_eq!(fold("one line"), "one line");
        assert_eq!(fold("a\nb"), "a (+1 line)");
        let bddl: String = (0..70).map(|i| format!("line {i}\n")).collect();
        assert_eq!(fold(&bddl), "line 0 (+69 lines)");
        assert_eq!(fold("\n\n  (define x)\r\n  (y)\n"), "(define x) (+1 line)");
        assert_eq!(fold(""), "");
    }
}
