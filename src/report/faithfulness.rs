//! `attnscope faithfulness FILE`: the file's faithfulness evaluation per target, over the
//! episode (each method's mean areas, gap, the gap's range over the orders its ties allow, the
//! gap to random, the agreement with the Shapley values; the same under every removal
//! strategy, with Kendall's tau between the strategies' rankings) and per step.

use serde::Serialize;

use crate::analysis::faith::{self, measure_words, FaithSel, FaithStep, FaithTarget, SHAPLEY};
use crate::analysis::stats::kendall_tau_b;
use crate::analysis::AnalysisError;
use crate::episode::{Episode, FaithMeans};

/// The whole report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FaithReport {
    pub address: String,
    /// What was replayed (a checkpoint, or a random init).
    pub policy: String,
    /// The group's format version (1: one strategy, the tie rule's order).
    pub version: i64,
    pub steps_evaluated: usize,
    /// Points per curve.
    pub points: usize,
    pub random_orders: usize,
    pub strategies: Vec<String>,
    pub measures: Vec<String>,
    pub targets: Vec<FaithTargetReport>,
}

/// One method's gap and rank under one strategy.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AcrossStrategies {
    pub key: String,
    /// Per strategy (in `FaithReport::strategies`' order): the mean gap and the rank.
    pub gaps: Vec<f64>,
    pub ranks: Vec<Option<i64>>,
}

/// Kendall's tau between two strategies' rankings of the methods.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StrategyAgreement {
    pub a: String,
    pub b: String,
    /// Of the episode's mean gaps.
    pub tau: f64,
    /// The mean over the evaluated steps of the steps' tau (of the steps' gaps).
    pub tau_steps: f64,
}

/// One target's evaluation under the chosen strategy and measure.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FaithTargetReport {
    pub target: String,
    pub strategy: String,
    pub measure: String,
    /// The measure in words, and its scale (the episode's spread; null: relative).
    pub measure_words: String,
    pub scale: Option<f64>,
    /// The method keys by decreasing mean gap (the file's ranking).
    pub ranking: Vec<String>,
    /// Each key's means over the evaluated steps (with its rank), in the file's order.
    pub means: Vec<FaithMeans>,
    /// The random orders' mean deletion area over the steps, and its spread.
    pub random_area_mean: Option<f64>,
    pub random_area_std: Option<f64>,
    /// Steps whose knockouts left rows of kept queries all zero (their numbers rest on them).
    pub zero_row_steps: Vec<usize>,
    /// Methods whose standing (above or below random; or above or below the next method) is
    /// not the same over every order their ties allow: their tie-averaged gap is the verdict,
    /// and the range says how far a tie rule could have moved it.
    pub tie_sensitive: Vec<String>,
    /// Every method under every strategy, and the strategies' agreement.
    pub across: Vec<AcrossStrategies>,
    pub agreement: Vec<StrategyAgreement>,
    /// The steps asked for, in full.
    pub steps: Vec<FaithStep>,
}

impl FaithReport {
    /// The report of `targets` (all the evaluated ones where empty) at `steps`, under
    /// `strategy` and `measure` (the file's defaults where `None`).
    pub fn new(
        ep: &Episode,
        targets: &[String],
        steps: &[usize],
        strategy: Option<&str>,
        measure: Option<&str>,
    ) -> Result<FaithReport, AnalysisError> {
        let f = faith::faithfulness(ep)?;
        let names: Vec<String> = if targets.is_empty() {
            f.targets.clone()
        } else {
            targets.to_vec()
        };
        let mut out = Vec::new();
        for name in names {
            let d = f.default_sel(&name);
            let sel = FaithSel::new(
                strategy.unwrap_or(&d.strategy),
                &name,
                measure.unwrap_or(&d.measure),
            );
            let data = FaithTarget::load_in(ep, &sel)?;
            let zero = data.zero_rows();
            let means: Vec<FaithMeans> = f
                .methods
                .iter()
                .filter_map(|k| f.means_in(&sel, k).cloned())
                .collect();
            let ranking = f.ranking_in(&sel).to_vec();
            let random = f.random_in(&sel);
            // Every strategy's ranking of the same target and measure.
            let mut all = Vec::new();
            for st in &f.strategies {
                let s2 = FaithSel::new(st, &name, &sel.measure);
                all.push((st.clone(), FaithTarget::load_in(ep, &s2)?));
            }
            let keys: Vec<String> = f
                .methods
                .iter()
                .filter(|k| *k != SHAPLEY)
                .cloned()
                .collect();
            let across: Vec<AcrossStrategies> = keys
                .iter()
                .map(|k| AcrossStrategies {
                    key: k.clone(),
                    gaps: f
                        .strategies
                        .iter()
                        .map(|st| {
                            f.means_in(&FaithSel::new(st, &name, &sel.measure), k)
                                .map_or(f64::NAN, |m| m.gap)
                        })
                        .collect(),
                    ranks: f
                        .strategies
                        .iter()
                        .map(|st| {
                            f.means_in(&FaithSel::new(st, &name, &sel.measure), k)
                                .and_then(|m| m.rank)
                        })
                        .collect(),
                })
                .collect();
            let mut agreement = Vec::new();
            for i in 0..all.len() {
                for j in i + 1..all.len() {
                    let ga: Vec<f64> = across.iter().map(|a| a.gaps[i]).collect();
                    let gb: Vec<f64> = across.iter().map(|a| a.gaps[j]).collect();
                    let per_step: Vec<f64> = (0..ep.steps)
                        .filter(|&t| {
                            let s = all[i].1.step(t);
                            !s.k.is_empty()
                        })
                        .map(|t| {
                            let (si, sj) = (all[i].1.step(t), all[j].1.step(t));
                            let a: Vec<f64> = keys
                                .iter()
                                .map(|k| si.method(k).map_or(f64::NAN, |m| m.gap))
                                .collect();
                            let b: Vec<f64> = keys
                                .iter()
                                .map(|k| sj.method(k).map_or(f64::NAN, |m| m.gap))
                                .collect();
                            kendall_tau_b(&a, &b)
                        })
                        .collect();
                    agreement.push(StrategyAgreement {
                        a: all[i].0.clone(),
                        b: all[j].0.clone(),
                        tau: kendall_tau_b(&ga, &gb),
                        tau_steps: crate::analysis::stats::mean(&per_step),
                    });
                }
            }
            let (scale, _) = data.scale();
            out.push(FaithTargetReport {
                tie_sensitive: tie_sensitive(&means, &ranking),
                measure_words: measure_words(&sel.measure).to_string(),
                scale: scale.is_finite().then_some(scale),
                strategy: sel.strategy.clone(),
                measure: sel.measure.clone(),
                ranking,
                means,
                random_area_mean: random.map(|r| r.0),
                random_area_std: random.map(|r| r.1),
                zero_row_steps: (0..zero.len()).filter(|&t| zero[t] > 0).collect(),
                across,
                agreement,
                steps: steps.iter().map(|&t| data.step(t)).collect(),
                target: name,
            });
        }
        Ok(FaithReport {
            address: ep.address.clone(),
            policy: f.policy.clone(),
            version: f.version,
            steps_evaluated: f.steps_evaluated,
            points: f.points,
            random_orders: f.random_orders,
            strategies: f.strategies.clone(),
            measures: f.measures.clone(),
            targets: out,
        })
    }

    /// The table: per target, the methods by rank with their means, the random baseline and
    /// Shapley's own curves; every strategy's gaps and their agreement; then each step's gap per
    /// method; `curves` adds each step's deletion curves.
    pub fn table(&self, curves: bool) -> String {
        let mut s = format!(
            "faithfulness of {}\npolicy: {}\n{} steps evaluated, {} points per curve, {} random \
             orders; strategies: {}\n",
            self.address,
            if self.policy.is_empty() {
                "(not said)"
            } else {
                &self.policy
            },
            self.steps_evaluated,
            self.points,
            self.random_orders,
            self.strategies.join(", ")
        );
        s += "deletion/insertion: the area under the measure's curve as the most/least relevant \
              tokens are removed first (tied tokens: the mean over the orders their tie allows); \
              gap = deletion - insertion (large: faithful; about 0: random), [lo, hi] its range \
              over those orders; vs rand: deletion - the random orders' deletion area; spearman, \
              top1: agreement with |Shapley|; ties: steps whose row tied tokens\n";
        if self.version == 1 {
            s += "(a version 1 group: knockout only, ties broken by token index; the spread \
                  measures are derived from its relative curves)\n";
        }
        for t in &self.targets {
            s += &format!(
                "\ntarget {}, removal by {}, measure {}: {}{}\n",
                t.target,
                t.strategy,
                t.measure,
                t.measure_words,
                t.scale
                    .map(|x| format!(" (spread {})", num(x)))
                    .unwrap_or_default()
            );
            s += &format!(
                "{:>4}  {:<16} {:>9} {:>9} {:>8} {:>19} {:>8} {:>8} {:>6} {:>5}\n",
                "rank",
                "method",
                "deletion",
                "insertion",
                "gap",
                "[lo, hi]",
                "vs rand",
                "spearman",
                "top1",
                "ties"
            );
            let mut keys: Vec<&str> = t.ranking.iter().map(String::as_str).collect();
            for m in &t.means {
                if !keys.contains(&m.key.as_str()) {
                    keys.push(&m.key);
                }
            }
            for key in keys {
                let Some(m) = t.means.iter().find(|m| m.key == key) else {
                    continue;
                };
                let rank = m.rank.map(|r| r.to_string()).unwrap_or_else(|| "-".into());
                let note = if key == SHAPLEY {
                    "  (the ground truth's own curves)"
                } else if t.tie_sensitive.iter().any(|k| k == key) {
                    "  (ties: its standing is not the same over every order)"
                } else {
                    ""
                };
                let range = if m.gap_min.is_finite() && m.gap_max.is_finite() {
                    format!("[{}, {}]", num(m.gap_min), num(m.gap_max))
                } else {
                    "—".into()
                };
                s += &format!(
                    "{rank:>4}  {:<16} {:>9} {:>9} {:>8} {:>19} {:>8} {:>8} {:>6} {:>5}{note}\n",
                    key,
                    num(m.deletion_area),
                    num(m.insertion_area),
                    num(m.gap),
                    range,
                    num(m.vs_random),
                    num(m.spearman),
                    num(m.top1),
                    m.tie_steps
                        .map(|x| x.to_string())
                        .unwrap_or_else(|| "?".into())
                );
            }
            if let (Some(mean), Some(std)) = (t.random_area_mean, t.random_area_std) {
                s += &format!(
                    "{:>4}  {:<16} {:>9}  (± {} over the orders)\n",
                    "",
                    "random",
                    num(mean),
                    num(std)
                );
            }
            if self.strategies.len() > 1 {
                s += &format!(
                    "\nthe gap (rank) under each strategy, measure {}\n",
                    t.measure
                );
                s += &format!("{:<16}", "method");
                for st in &self.strategies {
                    s += &format!(" {:>18}", st);
                }
                s.push('\n');
                for a in &t.across {
                    s += &format!("{:<16}", a.key);
                    for (g, r) in a.gaps.iter().zip(&a.ranks) {
                        s += &format!(
                            " {:>18}",
                            format!(
                                "{} ({})",
                                num(*g),
                                r.map(|r| r.to_string()).unwrap_or_else(|| "-".into())
                            )
                        );
                    }
                    s.push('\n');
                }
                for a in &t.agreement {
                    s += &format!(
                        "Kendall's tau {} vs {}: {} (the episode's means), {} (the mean over steps)\n",
                        a.a,
                        a.b,
                        num(a.tau),
                        num(a.tau_steps)
                    );
                }
            }
            if !t.zero_row_steps.is_empty() {
                s += &format!(
                    "warning: at steps {:?} a knockout left attention rows of kept queries all \
                     zero; their numbers rest on those rows\n",
                    t.zero_row_steps
                );
            }
            if t.steps.is_empty() {
                continue;
            }
            // Per step: each method's gap, in rank order.
            let order: Vec<&str> = t.ranking.iter().map(String::as_str).collect();
            s += "\ngap per step (deletion - insertion area; *: the row ties tokens; rand.del: \
                  the random orders' mean deletion area)\n";
            s += &format!("{:>5} {:>3}", "step", "M");
            for k in &order {
                s += &format!(" {:>9}", short(k));
            }
            s += &format!(" {:>9}\n", "rand.del");
            for st in &t.steps {
                s += &format!("{:>5} {:>3}", st.step, st.n_removable);
                for k in &order {
                    s += &format!(
                        " {:>9}",
                        st.method(k)
                            .map(|m| format!(
                                "{}{}",
                                num(m.gap),
                                if m.ties.unwrap_or(0) > 0 { "*" } else { "" }
                            ))
                            .unwrap_or_default()
                    );
                }
                let r = st
                    .random
                    .as_ref()
                    .map(|r| num(r.area_mean))
                    .unwrap_or_default();
                s += &format!(" {:>9}", r);
                if st.zero_rows > 0 {
                    s += &format!("  ({} zero rows)", st.zero_rows);
                }
                s.push('\n');
            }
            if curves {
                for st in &t.steps {
                    s += &format!(
                        "\nstep {} deletion curves ({} at k tokens removed; y0 {})\n",
                        st.step,
                        st.measure,
                        num(st.y0)
                    );
                    s += &format!("{:<20}", "k");
                    for k in &st.k {
                        s += &format!(" {k:>7}");
                    }
                    s.push('\n');
                    for m in st.ranked().into_iter().chain(st.method(SHAPLEY)) {
                        s += &format!("{:<20}", m.key);
                        for v in &m.deletion {
                            s += &format!(" {:>7}", num(*v));
                        }
                        if m.deletion_se.iter().any(|&e| e > 0.0) {
                            s += "  (tie-sampled, ± ";
                            s += &m
                                .deletion_se
                                .iter()
                                .map(|e| num(*e))
                                .collect::<Vec<_>>()
                                .join(" ");
                            s += ")";
                        }
                        s.push('\n');
                    }
                    if let Some(r) = &st.random {
                        s += &format!("{:<20}", "random (mean)");
                        for v in &r.deletion_mean {
                            s += &format!(" {:>7}", num(*v));
                        }
                        s.push('\n');
                    }
                    if let Some(sh) = &st.shapley {
                        s += &format!(
                            "shapley values ({}): {}\n",
                            if sh.exact {
                                "exact"
                            } else {
                                "sampled, ± stderr"
                            },
                            sh.values
                                .iter()
                                .zip(&sh.stderr)
                                .map(|(v, e)| if sh.exact {
                                    num(*v)
                                } else {
                                    format!("{}±{}", num(*v), num(*e))
                                })
                                .collect::<Vec<_>>()
                                .join(" ")
                        );
                        if let Some(d) = &sh.deviation {
                            s += &format!(
                                "shapley values of the deviation (the shapley row's order): {}\n",
                                d.iter().map(|v| num(*v)).collect::<Vec<_>>().join(" ")
                            );
                        }
                    }
                }
            }
        }
        s
    }
}

/// The methods whose standing a tie rule could change: a gap above random's (0) at one end of
/// its range over the orders the ties allow and below at the other, or a range that reaches
/// past a neighbour's gap in the ranking.
fn tie_sensitive(means: &[FaithMeans], ranking: &[String]) -> Vec<String> {
    let get = |k: &str| means.iter().find(|m| m.key == k);
    let mut out = Vec::new();
    for (i, k) in ranking.iter().enumerate() {
        let Some(m) = get(k) else { continue };
        if !(m.gap_min.is_finite() && m.gap_max.is_finite()) || m.gap_min == m.gap_max {
            continue;
        }
        let sign_flips = m.gap_min < 0.0 && m.gap_max > 0.0;
        let neighbour = |j: usize| ranking.get(j).and_then(|k| get(k)).map(|n| n.gap);
        let passes_next = neighbour(i + 1).is_some_and(|g| m.gap_min < g)
            || (i > 0 && neighbour(i - 1).is_some_and(|g| m.gap_max > g));
        if sign_flips || passes_next {
            out.push(k.clone());
        }
    }
    out
}

/// A method key short enough for a column.
fn short(k: &str) -> String {
    let k = k
        .replace("chefer_gradnorm", "chef_gn")
        .replace("chefer_mean", "chef_mn")
        .replace("chefer_max", "chef_mx")
        .replace("grad-rollout", "grad-rol")
        .replace("relevancy/", "r/");
    k.chars().take(8).collect()
}

fn num(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.4}")
    } else {
        "—".to_string()
    }
}
