//! LIBERO / robomimic demonstration files.
use std::path::Path;

use super::{Episode, EpisodeError};

pub fn is_demo_file(_path: &Path) -> Result<bool, EpisodeError> {
    Ok(false)
}

pub fn open(path: &Path, _demo: Option<&str>) -> Result<Vec<Episode>, EpisodeError> {
    Err(EpisodeError::missing(path, "LIBERO reader (in progress)"))
}
