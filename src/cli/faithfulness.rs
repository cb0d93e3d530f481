//! `attnscope faithfulness`.

use attnscope::analysis::request::{Need, Request, Steps, TargetRule};
use attnscope::episode;
use attnscope::report::FaithReport;

use super::args::{FaithArgs, FaithFormat};
use super::request::listed;
use super::{expand, out, usage, warn, Failure};

pub fn run(a: &FaithArgs) -> Result<u8, Failure> {
    let study = a.paths.len() > 1 || a.paths.iter().any(|p| std::path::Path::new(p).is_dir());
    if study {
        return run_study(a);
    }
    let ep = episode::open_one(&a.paths[0])?;
    let r = Request {
        steps: listed(&a.step, Steps::All),
        target: a.target.clone(),
        target_rule: TargetRule::Evaluated,
        need: Some(Need::Evaluate),
        ..Request::default()
    }
    .resolve(&ep)?;
    let f = attnscope::analysis::faith::faithfulness(&ep)?;
    for (what, v, valid) in [
        ("strategy", &a.strategy, &f.strategies),
        ("measure", &a.measure, &f.measures),
    ] {
        if let Some(v) = v {
            if !valid.contains(v) {
                return Err(usage(format!(
                    "{}: no {what} {v:?} in its faithfulness group (it has: {})",
                    ep.address,
                    valid.join(", ")
                )));
            }
        }
    }
    // No target named: every evaluated one.
    let targets: Vec<String> = r.target.into_iter().collect();
    let report = FaithReport::new(
        &ep,
        &targets,
        &r.steps,
        a.strategy.as_deref(),
        a.measure.as_deref(),
    )?;
    match a.format {
        FaithFormat::Json => {
            out(&(serde_json::to_string_pretty(&report).unwrap_or_default() + "\n"))
        }
        FaithFormat::Table => out(&report.table(!a.step.is_empty())),
    }
    Ok(0)
}

/// The study over many episodes.
fn run_study(a: &FaithArgs) -> Result<u8, Failure> {
    use attnscope::analysis::study::{EpisodeMeans, Study};

    if !a.step.is_empty() {
        return Err(usage(
            "--step shows one episode's steps: give one file, not a study's files",
        ));
    }
    let (episodes, mut errors) = expand(&a.paths);
    let mut means = Vec::new();
    for ep in &episodes {
        if ep.faithfulness.is_none() {
            continue;
        }
        match EpisodeMeans::of(ep) {
            Ok(m) => means.push(m),
            Err(e) => errors.push(e.to_string()),
        }
        ep.release();
    }
    let s = Study::new(&means, errors);
    for (what, v) in [
        ("target", &a.target),
        ("strategy", &a.strategy),
        ("measure", &a.measure),
    ] {
        if let Some(v) = v {
            let known = s.cells.iter().any(|c| match what {
                "target" => &c.target == v,
                "strategy" => &c.strategy == v,
                _ => &c.measure == v,
            });
            if !known && !s.cells.is_empty() {
                return Err(usage(format!("no {what} {v:?} in the study's episodes")));
            }
        }
    }
    match a.format {
        FaithFormat::Json => out(&(serde_json::to_string_pretty(&s).unwrap_or_default() + "\n")),
        FaithFormat::Table => out(&attnscope::report::study::table(
            &s,
            a.target.as_deref(),
            a.strategy.as_deref(),
            a.measure.as_deref(),
        )),
    }
    for e in &s.errors {
        warn(e);
    }
    Ok(if s.episodes == 0 { 1 } else { 0 })
}
