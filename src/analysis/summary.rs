//! `attnscope summary`'s numbers: per episode and target, the mean and final share of each
//! input group.

use super::{modality_shares, readout, timelines, AnalysisError, Cache};
use crate::episode::{Episode, FaithMeans};
use crate::relevancy::Params;

/// The relevancy shares of one target over an episode.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TargetSummary {
    pub target: String,
    /// Input groups ([`token_groups`], the readout excluded).
    pub groups: Vec<String>,
    /// Mean share of each group over the valid steps.
    pub mean_share: Vec<f64>,
    /// Share of each group at the last valid step.
    pub final_share: Vec<f64>,
    /// Steps the core refused (NaN in attention, ...).
    pub invalid_steps: usize,
    /// The file's faithfulness evaluation of this map for this target, where it has one
    /// (means over the evaluated steps, and the map's rank among the methods).
    pub faithfulness: Option<FaithMeans>,
}

/// One row of `attnscope summary`: what the episode is, and per target the shares.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EpisodeSummary {
    pub path: String,
    pub kind: &'static str,
    pub task_name: Option<String>,
    pub steps: usize,
    pub success: Option<bool>,
    pub first_success_step: Option<usize>,
    /// Whether the recording finished: `yes`, `no`, `live` or `-` (not a recording): the
    /// steps summarised are those the file holds (FORMAT.md, "Recordings that stopped").
    pub complete: &'static str,
    pub targets: Vec<TargetSummary>,
}

/// Summarises an episode with `params` for each of its targets (none for episodes without
/// attention); the timelines go through `cache`.
pub fn summarise(
    ep: &Episode,
    cache: &Cache,
    params: &Params,
) -> Result<EpisodeSummary, AnalysisError> {
    summarise_with(ep, cache, params, |_, _| true).map(|s| s.expect("never stopped"))
}

/// [`summarise`], the timelines of every target computed in one pass over the episode;
/// `progress(done, total)` over its steps, returning false to stop (`None`).
pub fn summarise_with(
    ep: &Episode,
    cache: &Cache,
    params: &Params,
    progress: impl FnMut(usize, usize) -> bool,
) -> Result<Option<EpisodeSummary>, AnalysisError> {
    let mut targets = Vec::new();
    if ep.tokens.is_some() && ep.layout.is_some() {
        let names: Vec<String> = if params.method.per_target() {
            ep.targets.iter().map(|t| t.name.clone()).collect()
        } else {
            // Methods without a gradient give one map whatever the target.
            vec![ep
                .targets
                .first()
                .map(|t| t.name.clone())
                .unwrap_or_default()]
        };
        let missing: Vec<&str> = names
            .iter()
            .filter(|n| cache.get(ep, n, params).is_none())
            .map(String::as_str)
            .collect();
        if !missing.is_empty() {
            match timelines(ep, &missing, params, progress)? {
                Some(ts) => ts.into_iter().for_each(|t| {
                    cache.insert(ep, t);
                }),
                None => return Ok(None),
            }
        }
        for name in names {
            if let Some(t) = summarise_target(ep, cache, &name, params)? {
                targets.push(t);
            }
        }
    }
    Ok(Some(EpisodeSummary {
        path: ep.address.clone(),
        kind: ep.kind.as_str(),
        task_name: ep.task_name(),
        steps: ep.steps,
        success: ep.succeeded(),
        first_success_step: ep.first_success(),
        complete: crate::analysis::views::format::completeness(ep),
        targets,
    }))
}

/// The shares of one target over an episode (`None` for an episode without attention): the
/// mean over the valid steps and the last valid step's, per input group, and the file's
/// faithfulness of the map. What [`summarise`] computes for each target (its timelines computed
/// first, in one pass), and `attnscope diff` for the one it compares.
pub fn summarise_target(
    ep: &Episode,
    cache: &Cache,
    target: &str,
    params: &Params,
) -> Result<Option<TargetSummary>, AnalysisError> {
    let (Some(tokens), Some(_)) = (&ep.tokens, ep.layout) else {
        return Ok(None);
    };
    let excluded = readout(ep).and_then(|r| r.excluded());
    let timeline = cache.timeline(ep, target, params)?;
    let shares = modality_shares(&timeline, tokens, excluded);
    let g = shares.groups.len();
    let valid: Vec<usize> = (0..shares.values.nrows())
        .filter(|&t| shares.values.row(t).iter().all(|x| x.is_finite()))
        .collect();
    let mut mean = vec![f64::NAN; g];
    let mut last = vec![f64::NAN; g];
    if !valid.is_empty() {
        for (j, m) in mean.iter_mut().enumerate() {
            *m = valid.iter().map(|&t| shares.values[[t, j]]).sum::<f64>() / valid.len() as f64;
        }
        let t = *valid.last().expect("non-empty");
        for (j, l) in last.iter_mut().enumerate() {
            *l = shares.values[[t, j]];
        }
    }
    Ok(Some(TargetSummary {
        target: target.to_string(),
        groups: shares.groups,
        mean_share: mean,
        final_share: last,
        invalid_steps: timeline.invalid.len(),
        faithfulness: super::faith::key_of(params).and_then(|key| {
            ep.faithfulness
                .as_ref()
                .and_then(|f| f.means(target, &key).cloned())
        }),
    }))
}
