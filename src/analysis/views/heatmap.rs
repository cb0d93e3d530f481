//! The heatmap: relevancy of each token (or token group) at every step, normalised for colour.

use ndarray::Array2;

use super::describe;
use crate::analysis::{
    group_columns, normalised, readout, token_groups, token_labels, Normalisation, Timeline,
};
use crate::episode::Episode;
use crate::relevancy::Params;

/// More tokens than this are shown grouped (by camera or modality) unless every token is asked
/// for.
pub const GROUP_ABOVE: usize = 16;

/// What a heatmap's rows are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Rows {
    /// One row per token.
    Tokens,
    /// One row per token group ([`token_groups`]): the tokens' relevancy summed.
    Groups,
}

impl Rows {
    /// The rows an episode's heatmap has by default: its tokens, or their groups where there
    /// are more than [`GROUP_ABOVE`] tokens in fewer groups; `every_token` asks for the tokens.
    pub fn default_for(ep: &Episode, every_token: bool) -> Rows {
        let Some(t) = &ep.tokens else {
            return Rows::Tokens;
        };
        let groups = token_groups(t).0.len();
        if every_token || t.len() <= GROUP_ABOVE || groups >= t.len() {
            Rows::Tokens
        } else {
            Rows::Groups
        }
    }
    /// How many rows an episode's heatmap has this way.
    pub fn count(self, ep: &Episode) -> usize {
        match (&ep.tokens, self) {
            (None, _) => 0,
            (Some(t), Rows::Tokens) => t.len(),
            (Some(t), Rows::Groups) => token_groups(t).0.len(),
        }
    }
}

/// A heatmap: rows (tokens or groups) x steps, each value in [0, 1] for colouring.
#[derive(Debug, Clone, PartialEq)]
pub struct Heatmap {
    pub target: String,
    pub params: Params,
    pub norm: Normalisation,
    pub rows: Rows,
    /// Row labels: the tokens' (`label[-k]` for earlier steps) or the groups'.
    pub labels: Vec<String>,
    /// Whether a row is the readout alone (zero by construction: its own entry is set to 0).
    pub readout_row: Vec<bool>,
    /// [T, R] in [0, 1]; NaN marks a step the core refused.
    pub values: Array2<f64>,
    /// The numbers the colour scale's ends stand for.
    pub range: (f64, f64),
    /// The steps the core refused.
    pub invalid: Vec<usize>,
    /// Which rows exist at each step, [T, R], where that varies (`n_tokens` padding, a
    /// `token_mask`): the other cells are drawn as absent. `None` for groups (a group exists
    /// wherever one of its tokens does) and where every token is there at every step.
    pub present: Option<Array2<bool>>,
    /// What the map shows: `relevancy of <readout> · target <t> · method <m> · heads <h>`.
    pub title: String,
    /// Why every value is 0, where the map is blank.
    pub blank: Option<String>,
    /// What was done to the rows before they were drawn, where something was (the attention
    /// sinks left out: `sinks out: 41.2% of the row`), shown beside the colour scale.
    pub note: Option<String>,
}

impl Heatmap {
    /// The heatmap of a timeline.
    pub fn new(ep: &Episode, timeline: &Timeline, norm: Normalisation, rows: Rows) -> Heatmap {
        let ro = readout(ep);
        let excluded = ro.as_ref().and_then(|r| r.excluded());
        let (labels, readout_row, grid, present) = match (&ep.tokens, rows) {
            (Some(tokens), Rows::Groups) => {
                let (groups, of) = token_groups(tokens);
                let readout_group = excluded.and_then(|r| of.get(r).copied());
                let alone = |g: usize| of.iter().filter(|&&x| x == g).count() == 1;
                let readout_row = (0..groups.len())
                    .map(|g| Some(g) == readout_group && alone(g))
                    .collect();
                let grouped = group_columns(timeline, &of, groups.len());
                (groups, readout_row, normalised(&grouped, norm), None)
            }
            _ => {
                let mut labels = token_labels(ep);
                labels.truncate(timeline.rows.ncols());
                let readout_row = (0..labels.len()).map(|i| Some(i) == excluded).collect();
                let present = ep.tokens_vary().then(|| {
                    Array2::from_shape_fn((timeline.steps(), labels.len()), |(t, i)| {
                        ep.has_token(t, i)
                    })
                });
                (labels, readout_row, normalised(timeline, norm), present)
            }
        };
        let (values, range) = grid;
        Heatmap {
            target: timeline.target.clone(),
            params: timeline.params,
            norm,
            rows,
            labels,
            readout_row,
            values,
            range,
            invalid: timeline.invalid.iter().map(|(s, _)| *s).collect(),
            present,
            blank: timeline.blank.clone(),
            note: None,
            title: format!(
                "relevancy of {} · {}",
                ro.map(|r| r.label).unwrap_or_default(),
                describe(&timeline.target, &timeline.params)
            ),
        }
    }

    pub fn steps(&self) -> usize {
        self.values.nrows()
    }

    /// Whether the cell of `row` at `step` is absent (padding, or a token the step lacks).
    pub fn is_absent(&self, step: usize, row: usize) -> bool {
        self.present
            .as_ref()
            .and_then(|p| p.get([step, row]))
            .is_some_and(|&x| !x)
    }
}
