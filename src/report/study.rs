//! `attnscope faithfulness DIR`: the faithfulness study over many evaluated episodes
//! ([`crate::analysis::study`]), as text; its JSON is the study itself.

use crate::analysis::faith::measure_words;
use crate::analysis::stats::Interval;
use crate::analysis::study::{Cell, Study};
use crate::episode::FaithSel;

fn num(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.4}")
    } else {
        "—".to_string()
    }
}

fn ci(i: &Interval) -> String {
    format!("[{}, {}]", num(i.lo), num(i.hi))
}

/// Where an interval lies against 0: above, below, or across it.
fn side(i: &Interval) -> &'static str {
    if i.lo > 0.0 {
        "+"
    } else if i.hi < 0.0 {
        "-"
    } else {
        "0"
    }
}

/// The study as text: per strategy and target, the methods by overall mean gap with their 95%
/// intervals, per task the mean gaps; the strategies' agreement; what holds under every strategy;
/// the sanity check.
pub fn table(
    s: &Study,
    target: Option<&str>,
    strategy: Option<&str>,
    measure: Option<&str>,
) -> String {
    let tasks: Vec<String> = s.tasks.keys().cloned().collect();
    let mut out = format!(
        "faithfulness study: {} episodes ({}); 95% bootstrap intervals over episodes ({} \
         resamples, the same for every method)\n",
        s.episodes,
        s.tasks
            .iter()
            .map(|(t, n)| format!("{t}: {n}"))
            .collect::<Vec<_>>()
            .join(", "),
        s.resamples
    );
    for e in &s.errors {
        out += &format!("left out: {e}\n");
    }
    let Some(first) = s.cells.first() else {
        out += "no evaluated episode (attnscope faithfulness takes files with a version 2 group: \
                python -m attnscope_recorder.faithfulness DIR)\n";
        return out;
    };
    let meas = measure
        .or(s.measures.first().map(String::as_str))
        .unwrap_or(&first.measure)
        .to_string();
    let mut strategies: Vec<String> = Vec::new();
    let mut targets: Vec<String> = Vec::new();
    for c in &s.cells {
        if !strategies.contains(&c.strategy) {
            strategies.push(c.strategy.clone());
        }
        if !targets.contains(&c.target) {
            targets.push(c.target.clone());
        }
    }
    // The files' strategy order (the default first) where the cells are alphabetical.
    strategies.sort_by_key(|x| {
        s.strategies
            .iter()
            .position(|o| o == x)
            .unwrap_or(usize::MAX)
    });
    out += &format!(
        "measure {meas}: {}; gap = deletion - insertion area (> 0: the map's most relevant \
         tokens move the output more than its least relevant; 0: random); [lo, hi] its 95% \
         interval; vs rand: deletion area - the random orders'; ties: steps whose row tied tokens \
         (their curves are the mean over the orders the ties allow)\n",
        measure_words(&meas)
    );
    for t in targets.iter().filter(|t| target.is_none_or(|x| x == *t)) {
        for st in strategies
            .iter()
            .filter(|s| strategy.is_none_or(|x| x == *s))
        {
            let sel = FaithSel::new(st, t, &meas);
            let mut rows: Vec<&Cell> = s
                .cells
                .iter()
                .filter(|c| {
                    c.scope == "all" && c.strategy == *st && c.target == *t && c.measure == meas
                })
                .collect();
            if rows.is_empty() {
                continue;
            }
            rows.sort_by_key(|c| if c.rank == 0 { usize::MAX } else { c.rank });
            out += &format!("\ntarget {t}, removal by {st}\n");
            out += &format!(
                "{:>4}  {:<16} {:>8} {:>19} {:>8} {:>19} {:>8} {:>9}",
                "rank",
                "method",
                "gap",
                "95% interval",
                "vs rand",
                "95% interval",
                "spearman",
                "ties"
            );
            for task in &tasks {
                out += &format!(" {:>12}", short_task(task));
            }
            out.push('\n');
            for c in rows {
                out += &format!(
                    "{:>4}  {:<16} {:>8} {:>19} {:>8} {:>19} {:>8} {:>9}",
                    if c.rank == 0 {
                        "-".to_string()
                    } else {
                        c.rank.to_string()
                    },
                    c.key,
                    num(c.gap.mean),
                    ci(&c.gap),
                    num(c.vs_random.mean),
                    ci(&c.vs_random),
                    num(c.spearman.mean),
                    format!("{}/{}", c.tie_steps, c.steps)
                );
                for task in &tasks {
                    let v = s.cell(&sel, &c.key, task).map_or(f64::NAN, |c| c.gap.mean);
                    out += &format!(" {:>12}", num(v));
                }
                out.push('\n');
            }
        }
        // What holds under every strategy: the sign of each method's gap interval.
        if strategies.len() > 1 && strategy.is_none() {
            out += &format!(
                "\ntarget {t}: the gap's interval against 0 under each strategy (+ above, - below, \
                 0 across)\n"
            );
            let keys: Vec<String> = s
                .cells
                .iter()
                .filter(|c| c.scope == "all" && c.target == *t && c.measure == meas && c.rank > 0)
                .map(|c| c.key.clone())
                .fold(Vec::new(), |mut v, k| {
                    if !v.contains(&k) {
                        v.push(k);
                    }
                    v
                });
            out += &format!("{:<16}", "method");
            for st in &strategies {
                out += &format!(" {:>11}", st);
            }
            out += "  holds across strategies\n";
            for k in keys {
                let sides: Vec<&str> = strategies
                    .iter()
                    .map(|st| {
                        s.cell(&FaithSel::new(st, t, &meas), &k, "all")
                            .map_or("?", |c| side(&c.gap))
                    })
                    .collect();
                let ranks: Vec<String> = strategies
                    .iter()
                    .map(|st| {
                        s.cell(&FaithSel::new(st, t, &meas), &k, "all")
                            .map_or("?".into(), |c| format!("{} #{}", side(&c.gap), c.rank))
                    })
                    .collect();
                let verdict = if sides.iter().all(|x| *x == "+") {
                    "better than random under every strategy"
                } else if sides.iter().all(|x| *x == "-") {
                    "worse than random under every strategy"
                } else if sides.iter().all(|x| *x == "0") {
                    "not told from random under any strategy"
                } else {
                    "no: the strategies disagree"
                };
                out += &format!("{:<16}", k);
                for r in ranks {
                    out += &format!(" {:>11}", r);
                }
                out += &format!("  {verdict}\n");
            }
        }
        for a in s
            .agreement
            .iter()
            .filter(|a| a.target == *t && a.measure == meas)
        {
            out += &format!(
                "Kendall's tau {} vs {}: {} (the methods' mean gaps); per episode {} {}\n",
                a.a,
                a.b,
                num(a.tau),
                num(a.tau_episodes.mean),
                ci(&a.tau_episodes)
            );
        }
    }
    if !s.sanity.is_empty() {
        out += "\nsanity check (Adebayo et al. 2018): each map's Spearman correlation with the \
                trained policy's once every layer of the replayed module is re-initialised (1: \
                the map ignores what was learned)\n";
        for c in &s.sanity {
            if target.is_some_and(|x| x != c.target) {
                continue;
            }
            out += &format!(
                "  {:<16} {:<16} {:>8} {:>19}  ({} episodes){}\n",
                c.target,
                c.key,
                num(c.spearman_random.mean),
                ci(&c.spearman_random),
                c.spearman_random.n,
                if c.spearman_random.mean >= 0.8 {
                    "  flagged: its map does not change"
                } else {
                    ""
                }
            );
        }
    }
    out
}

fn short_task(t: &str) -> String {
    let t = t.strip_prefix("KITCHEN_").unwrap_or(t);
    t.chars().take(12).collect()
}
