//! Limits on what a reader allocates, in one place, used by every source: a read that would
//! pass them is refused before allocating, with the dataset and the size named.

use std::path::Path;

use super::EpisodeError;

/// The most bytes one read may allocate: refused before allocating past it. Half the
/// available memory, at most 16 GiB; `ATTNSCOPE_MAX_READ_BYTES` overrides.
pub fn max_read_bytes() -> u128 {
    static LIMIT: std::sync::OnceLock<u128> = std::sync::OnceLock::new();
    *LIMIT.get_or_init(read_limit)
}

fn read_limit() -> u128 {
    if let Some(v) = std::env::var("ATTNSCOPE_MAX_READ_BYTES")
        .ok()
        .and_then(|v| v.parse::<u128>().ok())
    {
        return v;
    }
    let avail = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("MemAvailable:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<u128>().ok())
        })
        .map(|kb| kb * 1024)
        .unwrap_or(8 << 30);
    (avail / 2).min(16 << 30)
}

/// Checks that reading `shape` elements of `elem` bytes stays within [`max_read_bytes`].
pub fn check_size(
    path: &Path,
    what: &str,
    shape: &[usize],
    elem: usize,
) -> Result<(), EpisodeError> {
    let bytes = shape
        .iter()
        .fold(elem as u128, |acc, &d| acc.saturating_mul(d as u128));
    let limit = max_read_bytes();
    if bytes > limit {
        return Err(EpisodeError::TooLarge {
            path: path.to_path_buf(),
            what: what.to_string(),
            bytes,
            limit,
        });
    }
    Ok(())
}
