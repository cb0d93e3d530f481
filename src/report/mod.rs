//! Typed reports: everything the command line and the exports print as data. Each is a serde
//! struct; the JSON is what it serialises, and the text (or CSV) is rendered from the same
//! struct, so the two never say different things.
//!
//! - [`relevancy`]: `attnscope relevancy` (rows or matrices per step);
//! - [`info`]: `attnscope info` (what each episode holds);
//! - [`summary`]: `attnscope summary` (shares per episode and target);
//! - [`diff`]: `attnscope diff` (shares per group in two episodes, and their difference);
//! - [`faithfulness`]: `attnscope faithfulness` (the file's evaluation of each map);
//! - [`step`]: a step's text and JSON file, as `export` writes them.

pub mod diff;
pub mod faithfulness;
pub mod info;
pub mod relevancy;
pub mod spatial;
pub mod step;
pub mod summary;

pub use diff::DiffReport;
pub use faithfulness::FaithReport;
pub use info::{EpisodeInfo, InfoEntry};
pub use relevancy::{RelevancyReport, RelevancyStep, StepResult};
pub use spatial::SpatialReport;
pub use step::StepReport;
pub use summary::SummaryReport;

/// A metadata value as one line of text: a value of several lines (LIBERO's 70-line
/// `bddl_file_content`) by its first line and how many more there are,
/// `(define (problem LIBERO_Kitchen_Tabletop_Manipulation) (+69 lines)`. The JSON reports keep
/// the value whole; `info` and the step text show this.
pub fn fold(value: &str) -> String {
    let v = value.trim();
    let mut lines = v.lines();
    let first = lines.next().unwrap_or("").trim_end();
    match lines.count() {
        0 => first.to_string(),
        1 => format!("{first} (+1 line)"),
        n => format!("{first} (+{n} lines)"),
    }
}

use serde::ser::SerializeMap;
use serde::{Serialize, Serializer};

/// `[(key, value), ...]` as a JSON object in that order.
pub(crate) fn ordered_map<S: Serializer, V: Serialize>(
    pairs: &[(String, V)],
    s: S,
) -> Result<S::Ok, S::Error> {
    let mut m = s.serialize_map(Some(pairs.len()))?;
    for (k, v) in pairs {
        m.serialize_entry(k, v)?;
    }
    m.end()
}

#[cfg(test)]
mod tests {
    use super::fold;

    #[test]
    fn fold_keeps_the_first_line_and_counts_the_rest() {
        assert_eq!(fold("one line"), "one line");
        assert_eq!(fold("a\nb"), "a (+1 line)");
        let bddl: String = (0..70).map(|i| format!("line {i}\n")).collect();
        assert_eq!(fold(&bddl), "line 0 (+69 lines)");
        assert_eq!(fold("\n\n  (define x)\r\n  (y)\n"), "(define x) (+1 line)");
        assert_eq!(fold(""), "");
    }
}
