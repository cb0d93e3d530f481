//! `attnscope diff A B`.

use attnscope::analysis::{self, Cache};
use attnscope::episode::{self, Episode};
use attnscope::report::DiffReport;

use super::args::{DiffArgs, SummaryFormat};
use super::{out, unreadable, usage, Failure};

/// The target both episodes are compared on: the one named (each must have it), or A's first.
fn target(a: &Episode, b: &Episode, named: Option<&str>) -> Result<String, Failure> {
    let t = match named {
        Some(t) => t.to_string(),
        None => a
            .targets
            .first()
            .map(|t| t.name.clone())
            .unwrap_or_default(),
    };
    for ep in [a, b] {
        if ep.target(&t).is_none() {
            return Err(usage(format!(
                "{}: unknown target {t:?} (valid: {})",
                ep.address,
                ep.target_names()
            )));
        }
    }
    Ok(t)
}

pub fn run(args: &DiffArgs) -> Result<u8, Failure> {
    let a = episode::open_one(&args.a)?;
    let b = episode::open_one(&args.b)?;
    for ep in [&a, &b] {
        if ep.layout.is_none() {
            return Err(unreadable(format!(
                "{}: the episode has no attention: its relevancy shares cannot be compared",
                ep.address
            )));
        }
    }
    // A method by name for each (a precomputed map must be in both files).
    let params = args.m.params(&a)?;
    let params_b = args.m.params(&b)?;
    if params.method.needs_grad() {
        for ep in [&a, &b] {
            if ep.targets.is_empty() {
                return Err(unreadable(format!(
                    "{}: method {} needs a target's gradient, and the file has no steps/grad \
                     (methods without one: raw, rollout)",
                    ep.address,
                    params.method.name()
                )));
            }
        }
    }
    // Maps of one target (the gradient methods, Shapley values) compare that target.
    let target = if params.method.per_target() {
        Some(target(&a, &b, args.target.as_deref())?)
    } else {
        None
    };
    let name = target.clone().unwrap_or_default();
    let shares = |ep: &Episode, params| -> Result<analysis::TargetSummary, Failure> {
        analysis::summarise_target(ep, &Cache::new(), &name, params)?
            .ok_or_else(|| unreadable(format!("{}: the episode has no attention", ep.address)))
    };
    let (sa, sb) = (shares(&a, &params)?, shares(&b, &params_b)?);
    let report = DiffReport::new(&params, target, (&a, &sa), (&b, &sb));
    match args.format {
        SummaryFormat::Json => {
            out(&(serde_json::to_string_pretty(&report).unwrap_or_default() + "\n"))
        }
        SummaryFormat::Csv => out(&report.csv()),
        SummaryFormat::Table => out(&report.table()),
    }
    Ok(0)
}
