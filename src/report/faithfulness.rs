//! `attnscope faithfulness`: the file's faithfulness evaluation per target, over the episode
//! (each method's mean areas, gap, rank correlation and top-1 agreement with the Shapley
//! values; the random baseline) and per step.

use serde::Serialize;

use crate::analysis::faith::{self, FaithStep, FaithTarget, SHAPLEY};
use crate::analysis::AnalysisError;
use crate::episode::{Episode, FaithMeans};

/// The whole report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FaithReport {
    pub address: String,
    /// What was replayed (a checkpoint, or a random init).
    pub policy: String,
    pub steps_evaluated: usize,
    /// Points per curve.
    pub points: usize,
    pub random_orders: usize,
    pub targets: Vec<FaithTargetReport>,
}

/// One target's evaluation.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FaithTargetReport {
    pub target: String,
    /// The method keys by decreasing mean gap (the file's ranking).
    pub ranking: Vec<String>,
    /// Each key's means over the evaluated steps (with its rank), in the file's order.
    pub means: Vec<FaithMeans>,
    /// The random orders' mean deletion area over the steps, and its spread.
    pub random_area_mean: Option<f64>,
    pub random_area_std: Option<f64>,
    /// Steps whose knockouts left rows of kept queries all zero (their numbers rest on them).
    pub zero_row_steps: Vec<usize>,
    /// The steps asked for, in full.
    pub steps: Vec<FaithStep>,
}

impl FaithReport {
    /// The report of `targets` (all the evaluated ones where empty) at `steps`.
    pub fn new(
        ep: &Episode,
        targets: &[String],
        steps: &[usize],
    ) -> Result<FaithReport, AnalysisError> {
        let f = faith::faithfulness(ep)?;
        let names: Vec<String> = if targets.is_empty() {
            f.targets.clone()
        } else {
            targets.to_vec()
        };
        let mut out = Vec::new();
        for name in names {
            let data = FaithTarget::load(ep, &name)?;
            let zero = data.zero_rows();
            out.push(FaithTargetReport {
                ranking: f.ranking(&name).to_vec(),
                means: f
                    .methods
                    .iter()
                    .filter_map(|k| f.means(&name, k).cloned())
                    .collect(),
                random_area_mean: f.random(&name).map(|r| r.0),
                random_area_std: f.random(&name).map(|r| r.1),
                zero_row_steps: (0..zero.len()).filter(|&t| zero[t] > 0).collect(),
                steps: steps.iter().map(|&t| data.step(t)).collect(),
                target: name,
            });
        }
        Ok(FaithReport {
            address: ep.address.clone(),
            policy: f.policy.clone(),
            steps_evaluated: f.steps_evaluated,
            points: f.points,
            random_orders: f.random_orders,
            targets: out,
        })
    }

    /// The table: per target, the methods by rank with their means, the random baseline and
    /// Shapley's own curves; then each step's gap per method; `curves` adds each step's
    /// deletion curves.
    pub fn table(&self, curves: bool) -> String {
        let mut s = format!(
            "faithfulness of {}\npolicy: {}\n{} steps evaluated, {} points per curve, {} random \
             orders\n",
            self.address,
            if self.policy.is_empty() {
                "(not said)"
            } else {
                &self.policy
            },
            self.steps_evaluated,
            self.points,
            self.random_orders
        );
        s += "deletion/insertion: area under the target's deviation |y_k - y_0| / |y_0| as the \
              most/least relevant tokens are knocked out first; gap = deletion - insertion (large: \
              faithful; about 0: random); spearman, top1: agreement with |Shapley|; gap(act): the \
              gap of the action vector's deviation\n";
        for t in &self.targets {
            s += &format!("\ntarget {}\n", t.target);
            s += &format!(
                "{:>4}  {:<20} {:>9} {:>9} {:>8} {:>8} {:>6} {:>10}\n",
                "rank", "method", "deletion", "insertion", "gap", "spearman", "top1", "gap(act)"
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
                } else {
                    ""
                };
                s += &format!(
                    "{rank:>4}  {:<20} {:>9} {:>9} {:>8} {:>8} {:>6} {:>10}{note}\n",
                    key,
                    num(m.deletion_area),
                    num(m.insertion_area),
                    num(m.gap),
                    num(m.spearman),
                    num(m.top1),
                    num(m.gap_action)
                );
            }
            if let (Some(mean), Some(std)) = (t.random_area_mean, t.random_area_std) {
                s += &format!(
                    "{:>4}  {:<20} {:>9}  (± {} over the orders)\n",
                    "",
                    "random",
                    num(mean),
                    num(std)
                );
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
            s += "\ngap per step (deletion - insertion area; rand.del: the random orders' mean \
                  deletion area)\n";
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
                        st.method(k).map(|m| num(m.gap)).unwrap_or_default()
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
                        "\nstep {} deletion curves (deviation at k tokens knocked out; y0 {})\n",
                        st.step,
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
                    }
                }
            }
        }
        s
    }
}

/// A method key short enough for a column.
fn short(k: &str) -> String {
    let k = k
        .replace("chefer_gradnorm", "chefer_gn")
        .replace("grad-rollout", "grad-roll")
        .replace("relevancy/", "r/");
    k.chars().take(9).collect()
}

fn num(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.4}")
    } else {
        "—".to_string()
    }
}
