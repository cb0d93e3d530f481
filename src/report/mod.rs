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
pub mod study;
pub mod summary;

pub use diff::DiffReport;
pub use faithfulness::FaithReport;
pub use info::{EpisodeInfo, InfoEntry};
pub use relevancy::{RelevancyReport, RelevancyStep, StepResult};
pub use spatial::SpatialReport;
pub use step::StepReport;
pub use summary::SummaryReport;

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
