//! HDF5 episode files.
use std::path::Path;

use super::{Episode, EpisodeError};

pub fn open(path: &Path) -> Result<Episode, EpisodeError> {
    Err(EpisodeError::missing(path, "HDF5 reader (in progress)"))
}
