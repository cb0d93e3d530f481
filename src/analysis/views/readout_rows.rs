//! The readout rows of one step, per target and method: what a step's text and JSON print.

use crate::analysis::{step_row, AnalysisError};
use crate::episode::Episode;
use crate::relevancy::{Method, Params};

/// One readout row of a step: whose, by which method, and the row or why the core refused it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ReadoutRow {
    /// `None` for methods without a gradient (one row whatever the target).
    pub target: Option<String>,
    pub method: Method,
    /// The row (the readout's own entry 0), or why the core refused the step.
    #[serde(flatten, with = "row_or_invalid")]
    pub row: Result<Vec<f64>, String>,
}

/// `"row": [...]` or `"invalid": "..."`, as `relevancy --json` prints a step.
mod row_or_invalid {
    use serde::ser::SerializeMap;
    use serde::Serializer;

    pub fn serialize<S: Serializer>(r: &Result<Vec<f64>, String>, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(1))?;
        match r {
            Ok(row) => m.serialize_entry("row", row)?,
            Err(e) => m.serialize_entry("invalid", e)?,
        }
        m.end()
    }
}

/// The readout rows of `step`: for each target, each method with a gradient, then once each
/// method without one (precomputed maps included), all under `params` (its head weighting, fusion, start layer and layer
/// apply to every method; only the method changes). Episodes without attention have none.
pub fn readout_rows(
    ep: &Episode,
    params: &Params,
    step: usize,
) -> Result<Vec<ReadoutRow>, AnalysisError> {
    let mut rows = Vec::new();
    if ep.layout.is_none() {
        return Ok(rows);
    }
    let mut add = |target: Option<&str>, method: Method| -> Result<(), AnalysisError> {
        let p = Params { method, ..*params };
        let row = match step_row(ep, step, target.unwrap_or(""), &p) {
            Ok(r) => Ok(r.to_vec()),
            Err(AnalysisError::Step { error, .. }) => Err(error.to_string()),
            // A reduced recording's step without its full tensors, for a method its rows do
            // not hold (FORMAT.md "Reduced steps"): that row says so; the others are served.
            Err(
                e @ (AnalysisError::Episode(crate::episode::EpisodeError::NotKept { .. })
                | AnalysisError::NotHeld { .. }
                | AnalysisError::Refused { .. }),
            ) => Err(e.to_string()),
            Err(e) => return Err(e),
        };
        rows.push(ReadoutRow {
            target: target.map(str::to_string),
            method,
            row,
        });
        Ok(())
    };
    // Per target: the gradient methods, and the Shapley values where the file has them.
    let all = crate::analysis::methods(ep);
    for t in &ep.targets {
        let evaluated = |m: &Method| {
            *m != Method::Shapley
                || ep
                    .faithfulness
                    .as_ref()
                    .is_some_and(|f| f.targets.contains(&t.name))
        };
        for m in all
            .iter()
            .copied()
            .filter(|m| m.per_target() && evaluated(m))
        {
            add(Some(&t.name), m)?;
        }
    }
    for m in all.into_iter().filter(|m| !m.per_target()) {
        add(None, m)?;
    }
    Ok(rows)
}
