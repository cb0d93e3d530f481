//! `attnscope faithfulness`.

use attnscope::episode;
use attnscope::report::FaithReport;

use super::args::{FaithArgs, FaithFormat};
use super::{out, unreadable, usage, valid_steps, Failure};

pub fn run(a: &FaithArgs) -> Result<u8, Failure> {
    let ep = episode::open_one(&a.file)?;
    if ep.tokens.is_none() {
        return Err(unreadable(format!(
            "{}: the episode has no attention, so no map to evaluate",
            ep.address
        )));
    }
    let f = attnscope::analysis::faith::faithfulness(&ep)?;
    let targets: Vec<String> = match &a.target {
        Some(t) if !f.targets.contains(t) => {
            return Err(usage(format!(
                "{}: target {t:?} was not evaluated (evaluated: {})",
                ep.address,
                f.targets.join(", ")
            )))
        }
        Some(t) => vec![t.clone()],
        None => Vec::new(),
    };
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
    let report = FaithReport::new(&ep, &targets, &steps)?;
    match a.format {
        FaithFormat::Json => {
            out(&(serde_json::to_string_pretty(&report).unwrap_or_default() + "\n"))
        }
        FaithFormat::Table => out(&report.table(!a.step.is_empty())),
    }
    Ok(0)
}
