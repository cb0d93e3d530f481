//! A faithfulness study over many evaluated episodes (FORMAT.md `/faithfulness` version 2): per
//! strategy, target, measure and method, the mean over episodes of each episode's mean, with a
//! 95% percentile-bootstrap interval over episodes (the same resamples of episodes for every
//! method, so the intervals are paired), overall and per task; the methods ranked by the mean
//! gap; Kendall's tau between the strategies' rankings (of the overall means, and per episode);
//! the steps whose rows tied tokens; the sanity check where the episodes have one.
//!
//! The recorder's study (python/attnscope_recorder/faith/study.py) computes the same numbers
//! from the same files with the same generator ([`super::stats`]): their JSON agree (tested).

use std::collections::BTreeMap;

use super::stats::{bootstrap_mean, kendall_tau_b, Interval, RESAMPLES};
use super::AnalysisError;
use crate::episode::{Episode, FaithMeans, FaithSel};

/// The bootstrap's seed: one for every cell, so that every method is resampled over the same
/// episodes.
pub const SEED: u64 = 0;

/// One episode's means, as the study uses them.
#[derive(Debug, Clone)]
pub struct EpisodeMeans {
    pub address: String,
    pub task: String,
    pub steps: usize,
    pub keys: Vec<String>,
    pub strategies: Vec<String>,
    pub measures: Vec<String>,
    pub means: Vec<FaithMeans>,
    /// Per target: each method's correlation with the trained map once every layer is random.
    pub sanity: Vec<(String, Vec<(String, f64)>)>,
}

impl EpisodeMeans {
    /// An episode's means, or why it cannot be in a study.
    pub fn of(ep: &Episode) -> Result<EpisodeMeans, AnalysisError> {
        let f = super::faith::faithfulness(ep)?;
        if f.version < 2 {
            return Err(AnalysisError::Study {
                address: ep.address.clone(),
                reason:
                    "a version 1 faithfulness group (re-evaluate it: the study needs version 2's \
                         strategies and tie-averaged curves)"
                        .into(),
            });
        }
        Ok(EpisodeMeans {
            address: ep.address.clone(),
            task: ep
                .task_name()
                .filter(|t| !t.is_empty())
                .unwrap_or_else(|| "(no task)".into()),
            steps: f.steps_evaluated,
            keys: f.methods.clone(),
            strategies: f.strategies.clone(),
            measures: f.measures.clone(),
            means: f.means.clone(),
            sanity: f.sanity.clone(),
        })
    }
    fn get(&self, sel: &FaithSel, key: &str) -> Option<&FaithMeans> {
        self.means.iter().find(|m| {
            m.key == key
                && m.strategy == sel.strategy
                && m.target == sel.target
                && m.measure == sel.measure
        })
    }
}

/// One method under one strategy, target and measure, over the episodes of one scope (`all`, or
/// a task).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Cell {
    pub strategy: String,
    pub target: String,
    pub measure: String,
    pub key: String,
    pub scope: String,
    pub episodes: usize,
    pub gap: Interval,
    pub deletion_area: Interval,
    pub insertion_area: Interval,
    pub vs_random: Interval,
    pub spearman: Interval,
    pub top1: Interval,
    pub gap_min: Interval,
    pub gap_max: Interval,
    /// Steps whose rows tied tokens, and the steps evaluated, over the scope's episodes.
    pub tie_steps: i64,
    pub steps: usize,
    /// 1 = the largest mean gap in its scope (0: `shapley`).
    pub rank: usize,
}

/// Kendall's tau between two strategies' rankings of the methods.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Agreement {
    pub target: String,
    pub measure: String,
    pub a: String,
    pub b: String,
    /// Of the methods' overall mean gaps.
    pub tau: f64,
    /// Each episode's tau, over the episodes.
    pub tau_episodes: Interval,
}

/// A method's correlation with the trained map once every layer is random.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SanityCell {
    pub target: String,
    pub key: String,
    pub spearman_random: Interval,
}

/// The whole study.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Study {
    pub episodes: usize,
    /// Episodes left out, and why.
    pub errors: Vec<String>,
    pub resamples: usize,
    pub level: f64,
    /// The first episode's strategies and measures, its defaults first.
    pub strategies: Vec<String>,
    pub measures: Vec<String>,
    /// Episodes per task.
    pub tasks: BTreeMap<String, usize>,
    pub cells: Vec<Cell>,
    pub agreement: Vec<Agreement>,
    pub sanity: Vec<SanityCell>,
}

fn interval(xs: &[f64]) -> Interval {
    bootstrap_mean(xs, RESAMPLES, 0.95, SEED)
}

impl Study {
    /// The study of `eps` (the episodes that could not be read or have no version 2 group are
    /// in `errors`).
    pub fn new(eps: &[EpisodeMeans], errors: Vec<String>) -> Study {
        let mut out = Study {
            episodes: eps.len(),
            errors,
            resamples: RESAMPLES,
            level: 0.95,
            strategies: eps
                .first()
                .map(|e| e.strategies.clone())
                .unwrap_or_default(),
            measures: eps.first().map(|e| e.measures.clone()).unwrap_or_default(),
            tasks: BTreeMap::new(),
            cells: Vec::new(),
            agreement: Vec::new(),
            sanity: Vec::new(),
        };
        let Some(first) = eps.first() else {
            return out;
        };
        for e in eps {
            *out.tasks.entry(e.task.clone()).or_insert(0) += 1;
        }
        let tasks: Vec<String> = out.tasks.keys().cloned().collect();
        let mut sels: Vec<FaithSel> = Vec::new();
        for e in eps {
            for m in &e.means {
                let s = FaithSel::new(&m.strategy, &m.target, &m.measure);
                if !sels.contains(&s) {
                    sels.push(s);
                }
            }
        }
        sels.sort_by(|a, b| {
            (&a.strategy, &a.target, &a.measure).cmp(&(&b.strategy, &b.target, &b.measure))
        });
        let keys = first.keys.clone();
        for sel in &sels {
            let have: Vec<&EpisodeMeans> = eps
                .iter()
                .filter(|e| keys.iter().any(|k| e.get(sel, k).is_some()))
                .collect();
            for scope in std::iter::once("all".to_string()).chain(tasks.iter().cloned()) {
                let group: Vec<&EpisodeMeans> = have
                    .iter()
                    .copied()
                    .filter(|e| scope == "all" || e.task == scope)
                    .collect();
                if group.is_empty() {
                    continue;
                }
                let mut rows: Vec<Cell> = keys
                    .iter()
                    .map(|k| {
                        let vals: Vec<&FaithMeans> =
                            group.iter().filter_map(|e| e.get(sel, k)).collect();
                        let of = |f: fn(&FaithMeans) -> f64| -> Interval {
                            interval(&vals.iter().map(|m| f(m)).collect::<Vec<_>>())
                        };
                        Cell {
                            strategy: sel.strategy.clone(),
                            target: sel.target.clone(),
                            measure: sel.measure.clone(),
                            key: k.clone(),
                            scope: scope.clone(),
                            episodes: vals.len(),
                            gap: of(|m| m.gap),
                            deletion_area: of(|m| m.deletion_area),
                            insertion_area: of(|m| m.insertion_area),
                            vs_random: of(|m| m.vs_random),
                            spearman: of(|m| m.spearman),
                            top1: of(|m| m.top1),
                            gap_min: of(|m| m.gap_min),
                            gap_max: of(|m| m.gap_max),
                            tie_steps: vals.iter().map(|m| m.tie_steps.unwrap_or(0)).sum(),
                            steps: group.iter().map(|e| e.steps).sum(),
                            rank: 0,
                        }
                    })
                    .collect();
                let mut order: Vec<usize> = (0..rows.len())
                    .filter(|&i| rows[i].key != super::faith::SHAPLEY)
                    .collect();
                order.sort_by(|&a, &b| {
                    let g = |c: &Cell| {
                        if c.gap.mean.is_finite() {
                            -c.gap.mean
                        } else {
                            f64::INFINITY
                        }
                    };
                    g(&rows[a]).total_cmp(&g(&rows[b])).then(a.cmp(&b))
                });
                for (r, &i) in order.iter().enumerate() {
                    rows[i].rank = r + 1;
                }
                out.cells.extend(rows);
            }
        }
        // The strategies' agreement per target and measure.
        let mut strategies: Vec<String> = Vec::new();
        for s in &sels {
            if !strategies.contains(&s.strategy) {
                strategies.push(s.strategy.clone());
            }
        }
        strategies.sort_by_key(|s| {
            first
                .strategies
                .iter()
                .position(|x| x == s)
                .unwrap_or(usize::MAX)
        });
        let ranked: Vec<&String> = keys
            .iter()
            .filter(|k| *k != super::faith::SHAPLEY)
            .collect();
        let mut targets: Vec<String> = sels.iter().map(|s| s.target.clone()).collect();
        targets.sort();
        targets.dedup();
        let mut measures: Vec<String> = sels.iter().map(|s| s.measure.clone()).collect();
        measures.sort();
        measures.dedup();
        for t in &targets {
            for meas in &measures {
                for (i, a) in strategies.iter().enumerate() {
                    for b in &strategies[i + 1..] {
                        let overall = |st: &str| -> Vec<f64> {
                            ranked
                                .iter()
                                .map(|k| {
                                    out.cells
                                        .iter()
                                        .find(|c| {
                                            c.scope == "all"
                                                && c.strategy == st
                                                && c.target == *t
                                                && c.measure == *meas
                                                && c.key == **k
                                        })
                                        .map_or(f64::NAN, |c| c.gap.mean)
                                })
                                .collect()
                        };
                        let (sa, sb) = (FaithSel::new(a, t, meas), FaithSel::new(b, t, meas));
                        let gaps = |e: &EpisodeMeans, s: &FaithSel| -> Option<Vec<f64>> {
                            ranked.iter().map(|k| e.get(s, k).map(|m| m.gap)).collect()
                        };
                        let per: Vec<f64> = eps
                            .iter()
                            .filter_map(|e| Some(kendall_tau_b(&gaps(e, &sa)?, &gaps(e, &sb)?)))
                            .collect();
                        out.agreement.push(Agreement {
                            target: t.clone(),
                            measure: meas.clone(),
                            a: a.clone(),
                            b: b.clone(),
                            tau: kendall_tau_b(&overall(a), &overall(b)),
                            tau_episodes: interval(&per),
                        });
                    }
                }
            }
        }
        let mut sanity_targets: Vec<String> = eps
            .iter()
            .flat_map(|e| e.sanity.iter().map(|(t, _)| t.clone()))
            .collect();
        sanity_targets.sort();
        sanity_targets.dedup();
        for t in sanity_targets {
            let group: Vec<&Vec<(String, f64)>> = eps
                .iter()
                .filter_map(|e| e.sanity.iter().find(|(x, _)| *x == t).map(|(_, v)| v))
                .collect();
            let mut ks: Vec<String> = Vec::new();
            for v in &group {
                for (k, _) in v.iter() {
                    if !ks.contains(k) {
                        ks.push(k.clone());
                    }
                }
            }
            ks.sort_by_key(|k| keys.iter().position(|x| x == k).unwrap_or(usize::MAX));
            for k in ks {
                let vals: Vec<f64> = group
                    .iter()
                    .filter_map(|v| v.iter().find(|(x, _)| *x == k).map(|(_, r)| *r))
                    .collect();
                out.sanity.push(SanityCell {
                    target: t.clone(),
                    key: k,
                    spearman_random: interval(&vals),
                });
            }
        }
        out
    }

    /// The cell of a method under a strategy, target, measure and scope.
    pub fn cell(&self, sel: &FaithSel, key: &str, scope: &str) -> Option<&Cell> {
        self.cells.iter().find(|c| {
            c.key == key
                && c.scope == scope
                && c.strategy == sel.strategy
                && c.target == sel.target
                && c.measure == sel.measure
        })
    }
}
