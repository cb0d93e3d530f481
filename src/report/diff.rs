//! `attnscope diff A B`: per input group, the mean and final relevancy share in two episodes
//! and their difference (B - A), as a table, CSV or JSON.
//!
//! The shares are [`TargetSummary`]'s (what `summary` prints, computed by
//! [`crate::analysis::summarise_target`]); this report only matches the groups by name and
//! subtracts.

use serde::Serialize;

use crate::analysis::views::format::outcome;
use crate::analysis::TargetSummary;
use crate::episode::Episode;
use crate::relevancy::{Fusion, Heads, Method, Params};

/// One side of the comparison: which episode, and how it went.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DiffSide {
    pub path: String,
    pub kind: &'static str,
    pub task_name: Option<String>,
    pub language_instruction: Option<String>,
    pub steps: usize,
    pub success: Option<bool>,
    pub first_success_step: Option<usize>,
    /// Steps the core refused (left out of the mean; the final share is the last valid step's).
    pub invalid_steps: usize,
}

impl DiffSide {
    pub fn new(ep: &Episode, shares: &TargetSummary) -> DiffSide {
        DiffSide {
            path: ep.address.clone(),
            kind: ep.kind.as_str(),
            task_name: ep.task_name(),
            language_instruction: ep.language_instruction(),
            steps: ep.steps,
            success: ep.succeeded(),
            first_success_step: ep.first_success(),
            invalid_steps: shares.invalid_steps,
        }
    }
}

/// One input group's shares in A and B. `None` where the episode has no such group (or no
/// valid step), and the differences `None` where either side is.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GroupDiff {
    pub group: String,
    pub mean_a: Option<f64>,
    pub mean_b: Option<f64>,
    /// `mean_b - mean_a`.
    pub mean_diff: Option<f64>,
    pub final_a: Option<f64>,
    pub final_b: Option<f64>,
    /// `final_b - final_a`.
    pub final_diff: Option<f64>,
}

/// The whole comparison.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DiffReport {
    pub method: Method,
    pub heads: Heads,
    pub fusion: Fusion,
    pub start_layer: i64,
    pub layer: i64,
    /// The target compared (`None` for methods without a gradient).
    pub target: Option<String>,
    pub a: DiffSide,
    pub b: DiffSide,
    /// A's groups in order, then those only B has.
    pub groups: Vec<GroupDiff>,
}

fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

impl DiffReport {
    /// Matches the groups of `sa` (episode `a`) and `sb` (episode `b`) by name.
    pub fn new(
        params: &Params,
        target: Option<String>,
        (a, sa): (&Episode, &TargetSummary),
        (b, sb): (&Episode, &TargetSummary),
    ) -> DiffReport {
        DiffReport {
            method: params.method,
            heads: params.heads,
            fusion: params.fusion,
            start_layer: params.start_layer,
            layer: params.layer,
            target,
            a: DiffSide::new(a, sa),
            b: DiffSide::new(b, sb),
            groups: Self::groups(sa, sb),
        }
    }

    /// A's groups in order, then B's others, each with both sides' shares.
    fn groups(sa: &TargetSummary, sb: &TargetSummary) -> Vec<GroupDiff> {
        let mut names: Vec<&String> = sa.groups.iter().collect();
        for g in &sb.groups {
            if !names.contains(&g) {
                names.push(g);
            }
        }
        let get = |s: &TargetSummary, g: &str| -> (Option<f64>, Option<f64>) {
            match s.groups.iter().position(|x| x == g) {
                Some(j) => (finite(s.mean_share[j]), finite(s.final_share[j])),
                None => (None, None),
            }
        };
        let sub = |x: Option<f64>, y: Option<f64>| Some(y? - x?);
        names
            .into_iter()
            .map(|g| {
                let (mean_a, final_a) = get(sa, g);
                let (mean_b, final_b) = get(sb, g);
                GroupDiff {
                    group: g.clone(),
                    mean_a,
                    mean_b,
                    mean_diff: sub(mean_a, mean_b),
                    final_a,
                    final_b,
                    final_diff: sub(final_a, final_b),
                }
            })
            .collect()
    }

    /// What the shares are of: `target action · method chefer · heads mean`.
    pub fn describe(&self) -> String {
        let params = Params {
            method: self.method,
            heads: self.heads,
            fusion: self.fusion,
            start_layer: self.start_layer,
            layer: self.layer,
        };
        crate::analysis::views::describe(self.target.as_deref().unwrap_or(""), &params)
    }

    /// The table: a header line per episode (path, task, outcome, steps), then a row per group.
    pub fn table(&self) -> String {
        let mut s = format!(
            "relevancy shares, B - A: {}; mean over steps and final step\n",
            self.describe()
        );
        for (k, side) in [("A", &self.a), ("B", &self.b)] {
            let first = side
                .first_success_step
                .map(|t| format!(" (first at step {t})"))
                .unwrap_or_default();
            let invalid = match side.invalid_steps {
                0 => String::new(),
                n => format!(", {n} invalid steps left out"),
            };
            s += &format!(
                "{k}  {}\n   task {} · {}{first} · {} steps{invalid}\n",
                side.path,
                side.task_name.as_deref().unwrap_or("-"),
                outcome(side.success),
                side.steps
            );
        }
        let gw = self
            .groups
            .iter()
            .map(|g| g.group.chars().count())
            .max()
            .unwrap_or(5)
            .max(5);
        s += &format!(
            "{:<gw$}  {:>8} {:>8} {:>8}  {:>8} {:>8} {:>8}\n",
            "group", "mean A", "mean B", "B - A", "final A", "final B", "B - A"
        );
        for g in &self.groups {
            s += &format!(
                "{:<gw$}  {:>8} {:>8} {:>8}  {:>8} {:>8} {:>8}\n",
                g.group,
                cell(g.mean_a),
                cell(g.mean_b),
                signed(g.mean_diff),
                cell(g.final_a),
                cell(g.final_b),
                signed(g.final_diff)
            );
        }
        s
    }

    /// CSV, a row per group: `group,mean_a,mean_b,mean_diff,final_a,final_b,final_diff`, full
    /// precision, blank where a side has no such group.
    pub fn csv(&self) -> String {
        let mut s = String::from("group,mean_a,mean_b,mean_diff,final_a,final_b,final_diff\n");
        let full = |v: Option<f64>| v.map(|x| x.to_string()).unwrap_or_default();
        for g in &self.groups {
            s += &format!(
                "{},{},{},{},{},{},{}\n",
                super::summary::csv_field(&g.group),
                full(g.mean_a),
                full(g.mean_b),
                full(g.mean_diff),
                full(g.final_a),
                full(g.final_b),
                full(g.final_diff)
            );
        }
        s
    }
}

fn cell(x: Option<f64>) -> String {
    x.map(|x| format!("{x:.4}")).unwrap_or_default()
}

fn signed(x: Option<f64>) -> String {
    x.map(|x| format!("{x:+.4}")).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(groups: &[&str], mean: &[f64], fin: &[f64]) -> TargetSummary {
        TargetSummary {
            target: "action".into(),
            groups: groups.iter().map(|g| g.to_string()).collect(),
            mean_share: mean.to_vec(),
            final_share: fin.to_vec(),
            invalid_steps: 0,
            faithfulness: None,
        }
    }

    #[test]
    fn groups_match_by_name_and_a_missing_one_is_blank() {
        let sa = summary(&["lang", "agentview"], &[0.25, 0.75], &[0.5, 0.5]);
        let sb = summary(&["agentview", "proprio"], &[0.5, 0.5], &[0.25, 0.75]);
        let report = DiffReport {
            method: Method::Chefer,
            heads: Heads::Mean,
            fusion: Fusion::Mean,
            start_layer: 0,
            layer: -1,
            target: Some("action".into()),
            a: side(),
            b: side(),
            groups: DiffReport::groups(&sa, &sb),
        };
        let names: Vec<&str> = report.groups.iter().map(|g| g.group.as_str()).collect();
        assert_eq!(names, ["lang", "agentview", "proprio"]);
        let csv = report.csv();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(
            lines,
            [
                "group,mean_a,mean_b,mean_diff,final_a,final_b,final_diff",
                "lang,0.25,,,0.5,,",
                "agentview,0.75,0.5,-0.25,0.5,0.25,-0.25",
                "proprio,,0.5,,,0.75,",
            ]
        );
        let table = report.table();
        assert!(
            table.contains("agentview    0.7500   0.5000  -0.2500    0.5000   0.2500  -0.2500"),
            "{table}"
        );
        let json = serde_json::to_value(&report).unwrap();
        assert_eq!(json["groups"][0]["mean_b"], serde_json::Value::Null);
        assert_eq!(json["groups"][1]["final_diff"], -0.25);
    }

    fn side() -> DiffSide {
        DiffSide {
            path: "a.h5".into(),
            kind: "episode",
            task_name: None,
            language_instruction: None,
            steps: 3,
            success: None,
            first_success_step: None,
            invalid_steps: 0,
        }
    }
}
