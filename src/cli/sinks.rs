//! `attnscope sinks`: the sink report (tokens that take most of the attention at most layers).

use attnscope::analysis::request::{Need, Request, Steps};
use attnscope::analysis::sinks::sink_report;
use attnscope::episode;

use super::args::SinksArgs;
use super::request::listed;
use super::{out, usage, Failure};

pub fn run(a: &SinksArgs) -> Result<u8, Failure> {
    if !(a.share > 0.0 && a.share <= 1.0) {
        return Err(usage(format!(
            "--share {}: a share of a layer's attention, in (0, 1]",
            a.share
        )));
    }
    let ep = episode::open_one(&a.file)?;
    let r = Request {
        steps: listed(&a.step, Steps::All),
        need: Some(Need::Explain),
        ..Request::default()
    }
    .resolve(&ep)?;
    let report = sink_report(&ep, &r.steps, a.share)?;
    if a.json {
        out(&(serde_json::to_string(&report).unwrap_or_default() + "\n"));
    } else {
        out(&report.text());
    }
    Ok(0)
}
