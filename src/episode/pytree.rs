//! The episode format over a decoded pickle.
use std::path::Path;

use super::{Episode, EpisodeError};

pub fn open(path: &Path) -> Result<Episode, EpisodeError> {
    Err(EpisodeError::missing(path, "pickle reader (in progress)"))
}
