//! `attnscope relevancy`.

use attnscope::episode;
use attnscope::report::RelevancyReport;

use super::args::RelevancyArgs;
use super::{out, target_of, unreadable, usage, valid_steps, warn, Bar, Failure};

pub fn run(a: &RelevancyArgs) -> Result<u8, Failure> {
    let ep = episode::open_one(&a.file)?;
    if ep.tokens.is_none() {
        return Err(unreadable(format!(
            "{}: the episode has no attention to explain",
            ep.address
        )));
    }
    if let Some(camera) = &a.spatial {
        return spatial(a, &ep, camera);
    }
    let params = a.m.params(&ep)?;
    let target = target_of(&ep, a.target.as_deref())?;
    if params.method.per_target() && target.is_none() {
        return Err(unreadable(format!(
            "{}: method {} needs a target's gradient, and the file has no steps/grad \
             (methods without one: raw, rollout)",
            ep.address,
            params.method.name()
        )));
    }
    if let Some(&s) = a.step.iter().find(|&&s| s >= ep.steps) {
        return Err(usage(format!(
            "{}: step {s} out of range (valid: {})",
            ep.address,
            valid_steps(&ep)
        )));
    }
    let steps: Vec<usize> = if a.step.is_empty() {
        (0..ep.steps).collect()
    } else {
        a.step.clone()
    };
    let target = target.unwrap_or_default();
    let mut bar = Bar::stderr();
    let report = RelevancyReport::new_with(&ep, &target, &params, &steps, a.full, |d, t| {
        bar.show("relevancy", d, t)
    })?;
    bar.done();
    for (step, msg) in report.invalid() {
        warn(&format!("{}: step {step} is invalid: {msg}", ep.address));
    }
    if a.json {
        out(&(serde_json::to_string(&report).unwrap_or_default() + "\n"));
    } else {
        out(&report.text());
    }
    Ok(0)
}

/// `--spatial CAMERA`: the image-space map at each step asked for (one JSON object per step,
/// a list where several).
fn spatial(
    a: &RelevancyArgs,
    ep: &attnscope::episode::Episode,
    camera: &str,
) -> Result<u8, Failure> {
    let target = target_of(ep, a.target.as_deref())?.unwrap_or_default();
    if let Some(&s) = a.step.iter().find(|&&s| s >= ep.steps) {
        return Err(usage(format!(
            "{}: step {s} out of range (valid: {})",
            ep.address,
            valid_steps(ep)
        )));
    }
    let steps: Vec<usize> = if a.step.is_empty() {
        vec![0]
    } else {
        a.step.clone()
    };
    let mut reports = Vec::new();
    for &s in &steps {
        reports.push(attnscope::report::SpatialReport::new(
            ep,
            camera,
            &a.spatial_method,
            &target,
            s,
        )?);
    }
    if a.json {
        let text = if reports.len() == 1 {
            serde_json::to_string(&reports[0])
        } else {
            serde_json::to_string(&reports)
        };
        out(&(text.unwrap_or_default() + "\n"));
    } else {
        for r in &reports {
            out(&r.text());
        }
    }
    Ok(0)
}
