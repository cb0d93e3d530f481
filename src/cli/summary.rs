//! `attnscope summary`.

use attnscope::analysis::{self, EpisodeSummary};
use attnscope::episode::Episode;
use attnscope::relevancy::Params;
use attnscope::report::SummaryReport;

use super::args::{SummaryArgs, SummaryFormat};
use super::{expand, out, warn, Failure};

pub fn run(a: &SummaryArgs) -> Result<u8, Failure> {
    let (episodes, mut errors) = expand(&a.paths);
    let params = Params {
        method: a.method,
        heads: a.heads,
        ..Params::default()
    };
    let rows = summarise_all(&episodes, &params);
    let mut ok = Vec::new();
    for (ep, r) in episodes.iter().zip(rows) {
        match r {
            Ok(s) => ok.push(s),
            Err(e) => errors.push(format!("{}: {e}", ep.address)),
        }
    }
    let report = SummaryReport::new(&params, ok);
    match a.format {
        SummaryFormat::Json => {
            out(&(serde_json::to_string_pretty(&report).unwrap_or_default() + "\n"))
        }
        SummaryFormat::Csv => out(&report.csv()),
        SummaryFormat::Table => out(&report.table()),
    }
    for e in &errors {
        warn(e);
    }
    Ok(if errors.is_empty() { 0 } else { 1 })
}

/// Summaries of many episodes, on every core: relevancy is computed in parallel (HDF5 reads
/// are serialised by the library's lock, the arithmetic is not).
fn summarise_all(
    episodes: &[Episode],
    params: &Params,
) -> Vec<Result<EpisodeSummary, analysis::AnalysisError>> {
    // A cache per episode: a summary computes each of its timelines once, and keeps none.
    attnscope::par::map(episodes, attnscope::par::threads(), |ep| {
        analysis::summarise(ep, &analysis::Cache::new(), params)
    })
}
