//! `attnscope summary`.

use attnscope::analysis::request::{method_by_name, MapAsked, Request, Steps};
use attnscope::analysis::{self, EpisodeSummary};
use attnscope::episode::Episode;
use attnscope::relevancy::Params;
use attnscope::report::SummaryReport;

use super::args::{SummaryArgs, SummaryFormat};
use super::{choose_faith, expand, out, warn, Bar, Failure};

pub fn run(a: &SummaryArgs) -> Result<u8, Failure> {
    let (episodes, mut errors) = expand(&a.paths);
    // --strategy / --measure: the faithfulness numbers of each episode that has them in.
    let asked = a.strategy.is_some() || a.measure.is_some();
    let mut episodes = episodes;
    if asked {
        let mut kept = Vec::new();
        let mut evaluated = 0;
        for mut ep in episodes {
            match choose_faith(&mut ep, a.strategy.as_deref(), a.measure.as_deref()) {
                Ok(has) => {
                    evaluated += usize::from(has);
                    kept.push(ep);
                }
                Err(e) => errors.push(e),
            }
        }
        if evaluated == 0 && errors.is_empty() {
            errors.push(
                "--strategy/--measure: no episode has a faithfulness evaluation \
                 (python -m attnscope_recorder.faithfulness FILE makes one)"
                    .to_string(),
            );
        }
        episodes = kept;
    }
    // One method by name for every episode (a core method, the Shapley values of a
    // faithfulness group, or a precomputed map), resolved against each: an episode without it
    // is an error of its own.
    let request = Request {
        steps: Steps::Listed(Vec::new()),
        map: Some(MapAsked {
            method: a.method.clone(),
            heads: a.heads,
            ..MapAsked::default()
        }),
        ..Request::default()
    };
    let params = Params {
        method: method_by_name(&a.method),
        heads: a.heads,
        ..Params::default()
    };
    let rows = summarise_all(&episodes, &request);
    let mut ok = Vec::new();
    for r in rows {
        match r {
            Ok(s) => ok.push(s),
            Err(e) => errors.push(e),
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

/// Summaries of many episodes: episodes in parallel on every core (each read block by block
/// on its worker, decoded there, and closed when done: memory does not grow with the number
/// of episodes), or a single episode's steps in parallel. A progress bar on stderr.
fn summarise_all(episodes: &[Episode], request: &Request) -> Vec<Result<EpisodeSummary, String>> {
    let mut bar = Bar::stderr();
    let mut out: Vec<Option<Result<EpisodeSummary, String>>> =
        episodes.iter().map(|_| None).collect();
    // A cache per episode: a summary computes each of its timelines once, and keeps none.
    let one = |ep: &Episode, progress: &mut dyn FnMut(usize, usize) -> bool| {
        // The request's errors name the episode; the analysis's are said after its address.
        let params = request.resolve(ep).map_err(|e| e.to_string())?.params;
        let r = analysis::summarise_with(ep, &analysis::Cache::new(), &params, progress)
            .map(|s| s.expect("never stopped"))
            .map_err(|e| format!("{}: {e}", ep.address));
        ep.release();
        r
    };
    if let [ep] = episodes {
        out[0] = Some(one(ep, &mut |d, t| {
            bar.show("summary (steps)", d, t);
            true
        }));
    } else {
        let mut done = 0;
        attnscope::par::run(
            episodes.len(),
            attnscope::par::threads(),
            |i| one(&episodes[i], &mut |_, _| true),
            |i, r| {
                out[i] = Some(r);
                done += 1;
                bar.show("summary (episodes)", done, episodes.len());
                true
            },
        );
    }
    bar.done();
    out.into_iter()
        .map(|r| r.expect("every episode summarised"))
        .collect()
}
