//! `attnscope summary`.

use attnscope::analysis::{self, EpisodeSummary};
use attnscope::episode::Episode;
use attnscope::relevancy::{Method, Params};
use attnscope::report::SummaryReport;

use super::args::{SummaryArgs, SummaryFormat};
use super::{expand, out, warn, Failure};

pub fn run(a: &SummaryArgs) -> Result<u8, Failure> {
    let (episodes, mut errors) = expand(&a.paths);
    // A core method, the Shapley values of a faithfulness group, or a precomputed map each episode names (an episode without it is an
    // error of its own).
    let core = Method::parse(&a.method)
        .or((a.method == Method::Shapley.name()).then_some(Method::Shapley));
    let params = Params {
        method: core.unwrap_or(Method::Precomputed(attnscope::episode::intern(&a.method))),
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
fn summarise_all(episodes: &[Episode], params: &Params) -> Vec<Result<EpisodeSummary, String>> {
    // A cache per episode: a summary computes each of its timelines once, and keeps none.
    attnscope::par::map(episodes, attnscope::par::threads(), |ep| {
        if let Method::Precomputed(name) = params.method {
            if ep.layout.is_some() && !ep.precomputed.iter().any(|p| p == name) {
                return Err(format!(
                    "no method {name:?}: not a relevancy method, and the file holds no such \
                     precomputed map (valid: {})",
                    analysis::methods(ep)
                        .iter()
                        .map(|m| m.name())
                        .collect::<Vec<_>>()
                        .join(", ")
                ));
            }
        }
        analysis::summarise(ep, &analysis::Cache::new(), params).map_err(|e| e.to_string())
    })
}
