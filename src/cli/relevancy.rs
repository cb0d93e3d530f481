//! `attnscope relevancy`.

use attnscope::analysis::request::{Need, Request, Resolved, Steps};
use attnscope::analysis::step_maps;
use attnscope::episode::{self, Episode};
use attnscope::report::{RelevancyReport, SpatialReport};

use super::args::RelevancyArgs;
use super::request::listed;
use super::{out, warn, Bar, Failure};

pub fn run(a: &RelevancyArgs) -> Result<u8, Failure> {
    let mut ep = episode::open_one(&a.file)?;
    if let Some(r) = &a.readout {
        attnscope::analysis::set_readout(&mut ep, r).map_err(super::usage)?;
    }
    let spatial = a
        .spatial
        .as_ref()
        .map(|camera| (camera.clone(), a.spatial_method.clone()));
    let r = Request {
        // The table: every step by default; the image-space map: the first.
        steps: listed(
            &a.step,
            if spatial.is_some() {
                Steps::Listed(vec![0])
            } else {
                Steps::All
            },
        ),
        target: a.target.clone(),
        map: spatial.is_none().then(|| a.m.asked()),
        gradient: spatial.is_none(),
        spatial,
        need: Some(Need::Explain),
        ..Request::default()
    }
    .resolve(&ep)?;
    if r.spatial.is_some() {
        return spatial_maps(a, &ep, &r);
    }
    let mut bar = Bar::stderr();
    let maps = step_maps(
        &ep,
        r.target_or_empty(),
        &r.params,
        &r.steps,
        a.full,
        |d, t| bar.show("relevancy", d, t),
    )?;
    bar.done();
    let report = RelevancyReport::new(&ep, r.target_or_empty(), &r.params, maps)?;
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
fn spatial_maps(a: &RelevancyArgs, ep: &Episode, r: &Resolved) -> Result<u8, Failure> {
    let info = r.spatial.as_ref().expect("resolved with a map");
    let mut reports = Vec::new();
    for &s in &r.steps {
        reports.push(SpatialReport::new(ep, info, s)?);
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
