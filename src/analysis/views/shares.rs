//! The share plot's view model: the share of each input group in the readout row at every step.

use ndarray::Array2;

use super::describe;
use crate::analysis::{modality_shares, readout, Timeline};
use crate::episode::Episode;
use crate::relevancy::Params;

/// The share lines of one timeline.
#[derive(Debug, Clone, PartialEq)]
pub struct ShareLines {
    pub target: String,
    pub params: Params,
    /// Input groups, the readout left out where it is one of the row's tokens.
    pub groups: Vec<String>,
    /// [T, G]: each row sums to 1 (0 where the row is all zero; NaN where the step is refused).
    pub values: Array2<f64>,
    pub invalid: Vec<usize>,
    /// `target <t> · method <m> · heads <h>`.
    pub title: String,
    /// The FiLM share of the target at each step (`steps/film/<target>/share`), shown beside
    /// the groups as "lang via FiLM": language through the image encoder's conditioning, which
    /// no attention map sees. Gradient x input, not relevancy: a line of its own.
    pub film: Option<Vec<f64>>,
    /// What was done to the rows first, where something was (the attention sinks left out),
    /// shown in the plot's title.
    pub note: Option<String>,
}

/// The FiLM line's name.
pub const FILM_LINE: &str = "lang via FiLM";

/// A share axis's range in words, `axis 0.15–0.38` ([`ShareLines::axis_label`]; also of an
/// axis two plots share, the pair screen's).
pub fn axis_label((lo, hi): (f64, f64)) -> String {
    format!(
        "axis {}–{}",
        super::format::number(lo),
        super::format::number(hi)
    )
}

impl ShareLines {
    /// The y range a plot of the shares uses: the data's, padded by a twentieth, within
    /// [0, 1], at least 0.02 tall, so that lines between 0.19 and 0.35 do not overlap in one
    /// band of a 0..1 axis. The screen and the figures both use it, and say it.
    pub fn y_range(&self) -> (f64, f64) {
        let film = self.film.iter().flatten();
        let (lo, hi) = self
            .values
            .iter()
            .chain(film)
            .filter(|x| x.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                (a.min(x), b.max(x))
            });
        if lo > hi {
            return (0.0, 1.0);
        }
        let pad = ((hi - lo) * 0.05).max(0.01);
        let (mut lo, mut hi) = ((lo - pad).max(0.0), (hi + pad).min(1.0));
        if hi - lo < 0.02 {
            let mid = (lo + hi) / 2.0;
            lo = (mid - 0.01).max(0.0);
            hi = (lo + 0.02).min(1.0);
        }
        (lo, hi)
    }

    /// The y range in words, as the screen and the figures say it: `axis 0.15–0.38`.
    pub fn axis_label(&self) -> String {
        axis_label(self.y_range())
    }

    /// The shares of a timeline (`None` for an episode without tokens).
    pub fn new(ep: &Episode, timeline: &Timeline) -> Option<ShareLines> {
        let tokens = ep.tokens.as_ref()?;
        let excluded = readout(ep).and_then(|r| r.excluded());
        let shares = modality_shares(timeline, tokens, excluded);
        Some(ShareLines {
            target: timeline.target.clone(),
            params: timeline.params,
            groups: shares.groups,
            values: shares.values,
            invalid: timeline.invalid.iter().map(|(s, _)| *s).collect(),
            title: describe(&timeline.target, &timeline.params),
            film: None,
            note: None,
        })
    }

    /// With the target's FiLM share (a series of the episode's length, or none).
    pub fn with_film(mut self, film: Option<Vec<f64>>) -> ShareLines {
        self.film = film.filter(|f| f.len() == self.values.nrows());
        self
    }

    /// The names and [T, lines] values of every line: the groups, then the FiLM share.
    pub fn lines(&self) -> (Vec<String>, Array2<f64>) {
        let mut names = self.groups.clone();
        let Some(f) = &self.film else {
            return (names, self.values.clone());
        };
        names.push(FILM_LINE.to_string());
        let (t, g) = self.values.dim();
        let data =
            Array2::from_shape_fn(
                (t, g + 1),
                |(i, j)| {
                    if j < g {
                        self.values[[i, j]]
                    } else {
                        f[i]
                    }
                },
            );
        (names, data)
    }
}
