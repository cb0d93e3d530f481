//! `attnscope faithfulness`.

use attnscope::analysis::request::{Need, Request, Steps, TargetRule};
use attnscope::episode;
use attnscope::report::FaithReport;

use super::args::{FaithArgs, FaithFormat};
use super::request::listed;
use super::{out, Failure};

pub fn run(a: &FaithArgs) -> Result<u8, Failure> {
    let ep = episode::open_one(&a.file)?;
    let r = Request {
        steps: listed(&a.step, Steps::All),
        target: a.target.clone(),
        target_rule: TargetRule::Evaluated,
        need: Some(Need::Evaluate),
        ..Request::default()
    }
    .resolve(&ep)?;
    // No target named: every evaluated one.
    let targets: Vec<String> = r.target.into_iter().collect();
    let report = FaithReport::new(&ep, &targets, &r.steps)?;
    match a.format {
        FaithFormat::Json => {
            out(&(serde_json::to_string_pretty(&report).unwrap_or_default() + "\n"))
        }
        FaithFormat::Table => out(&report.table(!a.step.is_empty())),
    }
    Ok(0)
}
