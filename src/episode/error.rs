//! What can be wrong with an input, each case with the file, the dataset or key, and what was
//! expected.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// Neither HDF5 nor a pickle, or a directory where a file was expected.
    #[error("{}: not an episode file: {reason}", path.display())]
    NotAnEpisode { path: PathBuf, reason: String },
    /// The file's name says what it is (`.h5`, `.pkl`) and its bytes say it is not.
    #[error("{}: not {what}: {reason}", path.display())]
    NotWhatItsNameSays {
        path: PathBuf,
        /// `an HDF5 file`, `a pickle`.
        what: &'static str,
        reason: String,
    },
    /// HDF5 refused the file (truncated, corrupt).
    #[error("{}: {what}: {message}", path.display())]
    Hdf5 {
        path: PathBuf,
        what: String,
        message: String,
    },
    /// The pickle machine refused the stream.
    #[error("{}: {message}", path.display())]
    Pickle { path: PathBuf, message: String },
    /// Root attr `format` is not `attnscope.episode`.
    #[error("{}: root attr 'format' is {found:?}, expected \"attnscope.episode\"", path.display())]
    WrongFormat { path: PathBuf, found: String },
    /// A newer major `format_version` than this reader knows.
    #[error(
        "{}: format_version {found} is newer than this attnscope reads (up to {known}): \
         upgrade attnscope",
        path.display()
    )]
    NewerVersion {
        path: PathBuf,
        found: i64,
        known: i64,
    },
    /// A required dataset, group or attribute is absent.
    #[error("{}: missing {what}", path.display())]
    Missing { path: PathBuf, what: String },
    /// A dataset or attribute whose type, rank or values are not what FORMAT.md says.
    #[error("{}: {what}: expected {expected}, found {found}", path.display())]
    Invalid {
        path: PathBuf,
        what: String,
        expected: String,
        found: String,
    },
    /// Two datasets whose sizes must agree and do not.
    #[error(
        "{}: shapes disagree: {a} is {} but {b} is {} ({reason})",
        path.display(),
        shape(a_shape),
        shape(b_shape)
    )]
    ShapeMismatch {
        path: PathBuf,
        a: String,
        a_shape: Vec<usize>,
        b: String,
        b_shape: Vec<usize>,
        reason: String,
    },
    /// A declared size that would need more memory than allowed, refused before allocating.
    #[error(
        "{}: {what} would need {bytes} bytes, more than the limit of {limit} bytes: \
         refusing to allocate",
        path.display()
    )]
    TooLarge {
        path: PathBuf,
        what: String,
        bytes: u128,
        limit: u128,
    },
    /// A target, camera, series or step the episode does not have.
    #[error("{address}: unknown {what} {name:?} (valid: {})", list_or_none(valid))]
    NotFound {
        address: String,
        what: &'static str,
        name: String,
        valid: Vec<String>,
    },
    #[error("{address}: step {step} out of range{}", step_range(*steps))]
    StepOutOfRange {
        address: String,
        step: usize,
        steps: usize,
    },
    #[error("{address}: {reason}")]
    BadAddress { address: String, reason: String },
    /// A step whose full tensors the file does not keep (a reduced recording: FORMAT.md
    /// `steps/reduced`, `steps/kept`).
    #[error("{address}: step {step} keeps no full tensors ({kept}): what it needs is not in its reduced rows")]
    NotKept {
        address: String,
        step: usize,
        /// Which steps keep them, in words.
        kept: String,
    },
}

impl EpisodeError {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        EpisodeError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
    pub fn missing(path: &Path, what: impl Into<String>) -> Self {
        EpisodeError::Missing {
            path: path.to_path_buf(),
            what: what.into(),
        }
    }
    pub fn invalid(
        path: &Path,
        what: impl Into<String>,
        expected: impl Into<String>,
        found: impl Into<String>,
    ) -> Self {
        EpisodeError::Invalid {
            path: path.to_path_buf(),
            what: what.into(),
            expected: expected.into(),
            found: found.into(),
        }
    }
    /// `name` is not among the `valid` names of this kind (`what`: "camera", "target", ...).
    pub fn not_found(
        address: impl Into<String>,
        what: &'static str,
        name: &str,
        valid: Vec<String>,
    ) -> Self {
        EpisodeError::NotFound {
            address: address.into(),
            what,
            name: name.to_string(),
            valid,
        }
    }
    /// Whether the error is about what the user asked for (a name or step), not the file.
    pub fn is_usage(&self) -> bool {
        matches!(
            self,
            EpisodeError::NotFound { .. }
                | EpisodeError::StepOutOfRange { .. }
                | EpisodeError::BadAddress { .. }
        )
    }
}

fn shape(s: &[usize]) -> String {
    let parts: Vec<String> = s.iter().map(|d| d.to_string()).collect();
    format!("[{}]", parts.join(", "))
}

fn list_or_none(v: &[String]) -> String {
    if v.is_empty() {
        "none".to_string()
    } else {
        v.join(", ")
    }
}

fn step_range(steps: usize) -> String {
    if steps == 0 {
        ": the episode has no steps".to_string()
    } else {
        format!(" (valid: 0..={})", steps - 1)
    }
}
