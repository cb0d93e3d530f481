//! Paths of the committed fixtures. Include with
//! `#[path = "common/fixtures.rs"] mod fixtures;`.
#![allow(dead_code)] // each test crate uses some of these

use std::path::PathBuf;

/// `tests/fixtures/<rel>`.
pub fn path(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel)
}

/// `tests/fixtures/<rel>` as an address for `episode::open` and the command line.
pub fn address(rel: &str) -> String {
    path(rel).to_string_lossy().into_owned()
}

/// The episode fixture `name` (`tests/fixtures/episodes/<name>`).
pub fn episode_path(name: &str) -> PathBuf {
    path("episodes").join(name)
}

/// [`episode_path`] as an address.
pub fn episode(name: &str) -> String {
    episode_path(name).to_string_lossy().into_owned()
}
