//! What can be wrong with an input, each case with the file, the dataset or key, and what was
//! expected.

use std::path::{Path, PathBuf};

#[derive(Debug)]
pub enum EpisodeError {
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// Neither HDF5 nor a pickle, or a directory where a file was expected.
    NotAnEpisode {
        path: PathBuf,
        reason: String,
    },
    /// HDF5 refused the file (truncated, corrupt).
    Hdf5 {
        path: PathBuf,
        what: String,
        message: String,
    },
    /// The pickle machine refused the stream.
    Pickle {
        path: PathBuf,
        message: String,
    },
    /// Root attr `format` is not `attnscope.episode`.
    WrongFormat {
        path: PathBuf,
        found: String,
    },
    /// A newer major `format_version` than this reader knows.
    NewerVersion {
        path: PathBuf,
        found: i64,
        known: i64,
    },
    /// A required dataset, group or attribute is absent.
    Missing {
        path: PathBuf,
        what: String,
    },
    /// A dataset or attribute whose type, rank or values are not what FORMAT.md says.
    Invalid {
        path: PathBuf,
        what: String,
        expected: String,
        found: String,
    },
    /// Two datasets whose sizes must agree and do not.
    ShapeMismatch {
        path: PathBuf,
        a: String,
        a_shape: Vec<usize>,
        b: String,
        b_shape: Vec<usize>,
        reason: String,
    },
    /// A declared size that would need more memory than allowed, refused before allocating.
    TooLarge {
        path: PathBuf,
        what: String,
        bytes: u128,
        limit: u128,
    },
    /// A target, camera, series or step the episode does not have.
    NotFound {
        address: String,
        what: &'static str,
        name: String,
        valid: Vec<String>,
    },
    StepOutOfRange {
        address: String,
        step: usize,
        steps: usize,
    },
    BadAddress {
        address: String,
        reason: String,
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

impl std::fmt::Display for EpisodeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        use EpisodeError::*;
        match self {
            Io { path, source } => write!(f, "{}: {source}", path.display()),
            NotAnEpisode { path, reason } => {
                write!(f, "{}: not an episode file: {reason}", path.display())
            }
            Hdf5 {
                path,
                what,
                message,
            } => write!(f, "{}: {what}: {message}", path.display()),
            Pickle { path, message } => write!(f, "{}: {message}", path.display()),
            WrongFormat { path, found } => write!(
                f,
                "{}: root attr 'format' is {found:?}, expected \"attnscope.episode\"",
                path.display()
            ),
            NewerVersion { path, found, known } => write!(
                f,
                "{}: format_version {found} is newer than this attnscope reads (up to {known}): \
                 upgrade attnscope",
                path.display()
            ),
            Missing { path, what } => write!(f, "{}: missing {what}", path.display()),
            Invalid {
                path,
                what,
                expected,
                found,
            } => write!(
                f,
                "{}: {what}: expected {expected}, found {found}",
                path.display()
            ),
            ShapeMismatch {
                path,
                a,
                a_shape,
                b,
                b_shape,
                reason,
            } => write!(
                f,
                "{}: shapes disagree: {a} is {} but {b} is {} ({reason})",
                path.display(),
                shape(a_shape),
                shape(b_shape)
            ),
            TooLarge {
                path,
                what,
                bytes,
                limit,
            } => write!(
                f,
                "{}: {what} would need {bytes} bytes, more than the limit of {limit} bytes: \
                 refusing to allocate",
                path.display()
            ),
            NotFound {
                address,
                what,
                name,
                valid,
            } => {
                let valid = if valid.is_empty() {
                    "none".to_string()
                } else {
                    valid.join(", ")
                };
                write!(f, "{address}: unknown {what} {name:?} (valid: {valid})")
            }
            StepOutOfRange {
                address,
                step,
                steps,
            } => {
                if *steps == 0 {
                    write!(
                        f,
                        "{address}: step {step} out of range: the episode has no steps"
                    )
                } else {
                    write!(
                        f,
                        "{address}: step {step} out of range (valid: 0..={})",
                        steps - 1
                    )
                }
            }
            BadAddress { address, reason } => write!(f, "{address}: {reason}"),
        }
    }
}

impl std::error::Error for EpisodeError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            EpisodeError::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}
