//! `attnscope summary`: a row per episode, as JSON, CSV or a table.

use serde::Serialize;

use crate::analysis::views::format::outcome;
use crate::analysis::EpisodeSummary;
use crate::relevancy::{Heads, Method, Params};

/// The whole summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SummaryReport {
    pub method: Method,
    pub heads: Heads,
    pub episodes: Vec<EpisodeSummary>,
}

impl SummaryReport {
    pub fn new(params: &Params, episodes: Vec<EpisodeSummary>) -> SummaryReport {
        SummaryReport {
            method: params.method,
            heads: params.heads,
            episodes,
        }
    }

    /// CSV with the union of every episode's (target, group) columns, blank where an episode
    /// has none.
    pub fn csv(&self) -> String {
        let rows = &self.episodes;
        let mut cols: Vec<(String, String)> = Vec::new();
        for r in rows {
            for t in &r.targets {
                for g in &t.groups {
                    let c = (t.target.clone(), g.clone());
                    if !cols.contains(&c) {
                        cols.push(c);
                    }
                }
            }
        }
        // Faithfulness columns for the targets some episode has them of.
        let mut faith: Vec<String> = Vec::new();
        for r in rows {
            for t in r.targets.iter().filter(|t| t.faithfulness.is_some()) {
                if !faith.contains(&t.target) {
                    faith.push(t.target.clone());
                }
            }
        }
        let mut s = String::from("path,kind,task_name,steps,success,first_success_step,complete");
        for (t, g) in &cols {
            s += &format!(
                ",{},{}",
                csv_field(&format!("{t}.mean.{g}")),
                csv_field(&format!("{t}.final.{g}"))
            );
        }
        for t in &faith {
            for m in FAITH_COLUMNS {
                s += &format!(",{}", csv_field(&format!("{t}.faithfulness.{m}")));
            }
        }
        s.push('\n');
        let full = |v: f64| {
            if v.is_finite() {
                v.to_string()
            } else {
                String::new()
            }
        };
        for r in rows {
            s += &format!(
                "{},{},{},{},{},{},{}",
                csv_field(&r.path),
                r.kind,
                csv_field(r.task_name.as_deref().unwrap_or("")),
                r.steps,
                r.success.map(|b| b.to_string()).unwrap_or_default(),
                r.first_success_step
                    .map(|b| b.to_string())
                    .unwrap_or_default(),
                if r.complete == "-" { "" } else { r.complete }
            );
            for (t, g) in &cols {
                let cell = r
                    .targets
                    .iter()
                    .find(|x| &x.target == t)
                    .and_then(|x| x.groups.iter().position(|y| y == g).map(|j| (x, j)));
                match cell {
                    Some((x, j)) => {
                        s += &format!(",{},{}", full(x.mean_share[j]), full(x.final_share[j]))
                    }
                    None => s += ",,",
                }
            }
            for t in &faith {
                let m = r
                    .targets
                    .iter()
                    .find(|x| &x.target == t)
                    .and_then(|x| x.faithfulness.as_ref());
                match m {
                    Some(m) => {
                        s += &format!(
                            ",{},{},{},{},{},{},{},{}",
                            csv_field(&m.strategy),
                            csv_field(&m.measure),
                            m.rank.map(|r| r.to_string()).unwrap_or_default(),
                            full(m.gap),
                            full(m.deletion_area),
                            full(m.insertion_area),
                            full(m.spearman),
                            full(m.top1)
                        )
                    }
                    None => s += &",".repeat(FAITH_COLUMNS.len()),
                }
            }
            s.push('\n');
        }
        s
    }

    /// A table: per episode and target, each group's mean and final share.
    pub fn table(&self) -> String {
        let rows = &self.episodes;
        let pw = rows
            .iter()
            .map(|r| r.path.chars().count())
            .max()
            .unwrap_or(4)
            .max(4);
        let mut s = format!(
            "relevancy shares: method {}, heads {}; mean over steps / final step\n",
            self.method.name(),
            self.heads.name()
        );
        s += &format!(
            "{:<pw$} {:>6} {:<8} {:>6} {:<8}  {}\n",
            "path", "steps", "success", "first", "complete", "target: group mean/final ..."
        );
        for r in rows {
            let first = r
                .first_success_step
                .map(|x| x.to_string())
                .unwrap_or_else(|| "-".into());
            let lead = format!(
                "{:<pw$} {:>6} {:<8} {:>6} {:<8}",
                r.path,
                r.steps,
                match r.success {
                    // Still being written: no outcome yet.
                    Some(false) if r.complete == "live" => "so far",
                    s => outcome(s),
                },
                first,
                r.complete
            );
            if r.targets.is_empty() {
                s += &format!("{lead}  (no attention)\n");
            }
            for (k, t) in r.targets.iter().enumerate() {
                let cells: Vec<String> = t
                    .groups
                    .iter()
                    .enumerate()
                    .map(|(j, g)| {
                        format!(
                            "{g} {}/{}",
                            share_cell(t.mean_share[j]),
                            share_cell(t.final_share[j])
                        )
                    })
                    .collect();
                let head = if k == 0 {
                    lead.clone()
                } else {
                    " ".repeat(lead.chars().count())
                };
                let faith = match &t.faithfulness {
                    Some(m) => format!(
                        "  | faithfulness ({}, {}): rank {} gap {} spearman {} top1 {}",
                        m.strategy,
                        m.measure,
                        m.rank.map(|r| r.to_string()).unwrap_or_else(|| "-".into()),
                        share_cell(m.gap),
                        share_cell(m.spearman),
                        share_cell(m.top1)
                    ),
                    None => String::new(),
                };
                s += &format!("{head}  {}: {}{faith}\n", t.target, cells.join("  "));
            }
        }
        let ok = rows.iter().filter(|r| r.success == Some(true)).count();
        let short = rows
            .iter()
            .filter(|r| matches!(r.complete, "no" | "live"))
            .count();
        s += &format!(
            "total: {} episodes, {} succeeded{}\n",
            rows.len(),
            ok,
            if short > 0 {
                format!(", {short} incomplete (their steps so far)")
            } else {
                String::new()
            }
        );
        s
    }
}

/// The faithfulness columns of the CSV, after `<target>.faithfulness.`.
const FAITH_COLUMNS: [&str; 8] = [
    "strategy",
    "measure",
    "rank",
    "gap",
    "deletion_area",
    "insertion_area",
    "spearman",
    "top1",
];

fn share_cell(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.4}")
    } else {
        String::new()
    }
}

pub(crate) fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}
