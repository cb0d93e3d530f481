//! The command line's side of a request: its flags as an [`attnscope::analysis::request`]
//! request, resolved against the episode once by the library's one request layer (which the
//! export uses too), and that layer's errors as exit codes. Each command builds its request
//! here, and takes every step, target and map from what it resolves to.

use attnscope::analysis::request::{MapAsked, RequestError, Steps};

use super::args::MethodArgs;
use super::Failure;

impl From<RequestError> for Failure {
    fn from(e: RequestError) -> Self {
        Failure {
            code: if e.is_usage() { 2 } else { 1 },
            message: e.to_string(),
        }
    }
}

impl MethodArgs {
    /// The map these flags ask for.
    pub fn asked(&self) -> MapAsked {
        MapAsked {
            method: self.method.clone(),
            heads: self.heads,
            fusion: self.fusion,
            start_layer: self.start_layer,
            layer: self.layer,
        }
    }
}

/// Repeated `--step`s: those, or `otherwise` where none was given.
pub fn listed(steps: &[usize], otherwise: Steps) -> Steps {
    if steps.is_empty() {
        otherwise
    } else {
        Steps::Listed(steps.to_vec())
    }
}
