//! Why an export failed.

use std::path::PathBuf;

use crate::analysis::request::RequestError;
use crate::analysis::AnalysisError;

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// A wrong request: an unknown target, a step, layer or head out of range. The message
    /// lists the valid ones.
    #[error("{0}")]
    Usage(RequestError),
    /// A right request the episode cannot answer: the method needs a target's gradient and the
    /// file has none.
    #[error("{0}")]
    Unmet(RequestError),
    /// The episode could not be read, or a number not computed (boxed: it is large).
    #[error("{0}")]
    Analysis(Box<AnalysisError>),
    /// A file could not be written.
    #[error("{}: cannot write: {message}", path.display())]
    Write { path: PathBuf, message: String },
    /// A figure could not be drawn.
    #[error("{}: cannot draw: {message}", path.display())]
    Draw { path: PathBuf, message: String },
}

impl ExportError {
    /// Whether the request was wrong (rather than the input unreadable).
    pub fn is_usage(&self) -> bool {
        match self {
            ExportError::Usage(_) => true,
            ExportError::Analysis(a) => match a.as_ref() {
                AnalysisError::Episode(e) => e.is_usage(),
                _ => false,
            },
            _ => false,
        }
    }
}

impl From<RequestError> for ExportError {
    fn from(e: RequestError) -> Self {
        if e.is_usage() {
            ExportError::Usage(e)
        } else {
            ExportError::Unmet(e)
        }
    }
}

impl From<AnalysisError> for ExportError {
    fn from(e: AnalysisError) -> Self {
        ExportError::Analysis(Box::new(e))
    }
}
