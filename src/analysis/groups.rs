//! Token groups and the share of each in a readout row.

use std::collections::HashMap;

use ndarray::Array2;

use super::Timeline;
use crate::episode::{Modality, Tokens};

/// The share of each input group of a row: groups of the tokens (BAKU: one token each for
/// lang, agentview, eye_in_hand, proprio), each the group's sum over the row's total, readout
/// excluded.
#[derive(Debug, Clone, PartialEq)]
pub struct Shares {
    /// Group names, in token order of first appearance.
    pub groups: Vec<String>,
    /// [T, G]
    pub values: Array2<f64>,
}

/// The group a token belongs to: its camera for image tokens, its modality otherwise, with
/// single-token modalities keeping the token's own label; the tokens of a predicted action
/// chunk (`tokens/chunk_index`) are one group (their modality's, or `action chunk`).
pub fn token_groups(tokens: &Tokens) -> (Vec<String>, Vec<usize>) {
    let in_chunk = |i: usize| tokens.chunk_index.get(i).is_some_and(|&k| k >= 0);
    let mut count: HashMap<(Modality, &str), usize> = HashMap::new();
    for i in 0..tokens.len() {
        *count
            .entry((tokens.modality[i], tokens.camera[i].as_str()))
            .or_default() += 1;
    }
    let mut groups: Vec<String> = Vec::new();
    let mut of = Vec::with_capacity(tokens.len());
    for i in 0..tokens.len() {
        let key = (tokens.modality[i], tokens.camera[i].as_str());
        let name = if in_chunk(i) {
            match tokens.modality[i] {
                Modality::Other => "action chunk".to_string(),
                m => m.as_str().to_string(),
            }
        } else if count[&key] == 1 || tokens.modality[i] == Modality::Other {
            tokens.label[i].clone()
        } else if !tokens.camera[i].is_empty() {
            tokens.camera[i].clone()
        } else {
            tokens.modality[i].as_str().to_string()
        };
        let g = match groups.iter().position(|g| *g == name) {
            Some(g) => g,
            None => {
                groups.push(name);
                groups.len() - 1
            }
        };
        of.push(g);
    }
    (groups, of)
}

/// Shares of each input group per step, the readout token excluded.
pub fn modality_shares(timeline: &Timeline, tokens: &Tokens, readout: Option<usize>) -> Shares {
    let (mut groups, of) = token_groups(tokens);
    let readout_group = readout.filter(|&r| r < of.len()).map(|r| of[r]);
    let n = timeline.rows.ncols().min(of.len());
    let mut values = Array2::<f64>::zeros((timeline.steps(), groups.len()));
    for (t, row) in timeline.rows.rows().into_iter().enumerate() {
        let mut total = 0.0;
        for i in 0..n {
            if Some(i) == readout || !row[i].is_finite() {
                continue;
            }
            values[[t, of[i]]] += row[i];
            total += row[i];
        }
        if !row.iter().all(|x| !x.is_nan()) {
            values.row_mut(t).fill(f64::NAN);
        } else if total > 0.0 {
            values.row_mut(t).mapv_inplace(|x| x / total);
        }
    }
    // The readout group, if it holds only the readout token, carries no share: drop it.
    if let Some(g) = readout_group {
        if of.iter().filter(|&&x| x == g).count() == 1 {
            groups.remove(g);
            values = values.select(
                ndarray::Axis(1),
                &(0..values.ncols()).filter(|&c| c != g).collect::<Vec<_>>(),
            );
        }
    }
    Shares { groups, values }
}
