//! `attnscope diff A B`.

use attnscope::analysis::request::{Need, Request, Steps};
use attnscope::analysis::{self, Cache};
use attnscope::episode::{self, Episode};
use attnscope::relevancy::Params;
use attnscope::report::DiffReport;

use super::args::{DiffArgs, SummaryFormat};
use super::{out, unreadable, Failure};

pub fn run(args: &DiffArgs) -> Result<u8, Failure> {
    let a = episode::open_one(&args.a)?;
    let b = episode::open_one(&args.b)?;
    let request = Request {
        steps: Steps::Listed(Vec::new()),
        target: args.target.clone(),
        map: Some(args.m.asked()),
        gradient: true,
        need: Some(Need::Compare),
        ..Request::default()
    };
    // The method by name in each (a precomputed map must be in both files); the target named
    // (each must have it), or A's first where the map is of one target.
    let ra = request.resolve(&a)?;
    let per_target = ra.params.method.per_target();
    let rb = Request {
        target: if per_target {
            ra.target.clone()
        } else {
            args.target.clone()
        },
        ..request
    }
    .resolve(&b)?;
    let target = per_target.then(|| ra.target.clone().unwrap_or_default());
    let name = target.clone().unwrap_or_default();
    let shares = |ep: &Episode, params: &Params| -> Result<analysis::TargetSummary, Failure> {
        analysis::summarise_target(ep, &Cache::new(), &name, params)?
            .ok_or_else(|| unreadable(format!("{}: the episode has no attention", ep.address)))
    };
    let (sa, sb) = (shares(&a, &ra.params)?, shares(&b, &rb.params)?);
    let report = DiffReport::new(&ra.params, target, (&a, &sa), (&b, &sb));
    match args.format {
        SummaryFormat::Json => {
            out(&(serde_json::to_string_pretty(&report).unwrap_or_default() + "\n"))
        }
        SummaryFormat::Csv => out(&report.csv()),
        SummaryFormat::Table => out(&report.table()),
    }
    Ok(0)
}
