//! The modality plot: the share of each input group in the readout row at every step.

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
}

impl ShareLines {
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
        })
    }
}
