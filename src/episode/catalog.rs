//! A directory, recursively, as the list of its episodes, from metadata only.
//!
//! Files are opened in parallel (a thread per core); a file that does not open is listed with
//! its error rather than stopping the listing.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use super::{format, open, Episode, EpisodeError};

/// One file of a catalog: its episodes, or why it did not open.
#[derive(Debug)]
pub struct Entry {
    pub path: PathBuf,
    pub result: Result<Vec<Episode>, EpisodeError>,
}

/// The files below `dir` that look like episodes or demonstrations, sorted by path.
/// Hidden directories and symlinked directories are skipped (no cycles).
pub fn candidates(dir: &Path) -> Result<Vec<PathBuf>, EpisodeError> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let rd = std::fs::read_dir(&d).map_err(|e| EpisodeError::io(&d, e))?;
        for ent in rd.flatten() {
            let p = ent.path();
            let Ok(ft) = ent.file_type() else { continue };
            let hidden = p
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with('.'));
            if ft.is_dir() {
                if !hidden {
                    stack.push(p);
                }
            } else if (ft.is_file() || ft.is_symlink()) && format::is_candidate(&p) {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Opens every candidate file below `dir`, in parallel, keeping the order of [`candidates`].
pub fn scan(dir: &Path) -> Result<Vec<Entry>, EpisodeError> {
    let files = candidates(dir)?;
    Ok(open_all(&files))
}

/// Opens the given files; one entry per file, in order. The HDF5 library serialises every
/// call behind one global lock, so HDF5 files are opened on one thread (two threads only
/// contend: measured 2.4x slower on 1,000 files); pickles, decoded in Rust, in parallel.
pub fn open_all(files: &[PathBuf]) -> Vec<Entry> {
    let is_pickle = |p: &PathBuf| {
        matches!(
            p.extension().and_then(|e| e.to_str()),
            Some("pkl" | "pickle" | "p")
        )
    };
    let (pickles, others): (Vec<usize>, Vec<usize>) =
        (0..files.len()).partition(|&i| is_pickle(&files[i]));
    let threads = std::env::var("ATTNSCOPE_THREADS")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(2)
        })
        .clamp(1, 8);
    let results: Mutex<Vec<Option<Entry>>> = Mutex::new((0..files.len()).map(|_| None).collect());
    let put = |i: usize| {
        let path = &files[i];
        let result = open(&path.to_string_lossy());
        if let Ok(mut r) = results.lock() {
            r[i] = Some(Entry {
                path: path.clone(),
                result,
            });
        }
    };
    let next = AtomicUsize::new(0);
    std::thread::scope(|s| {
        for _ in 0..threads.min(pickles.len()) {
            s.spawn(|| loop {
                let k = next.fetch_add(1, Ordering::Relaxed);
                let Some(&i) = pickles.get(k) else { break };
                put(i);
            });
        }
        for &i in &others {
            put(i);
        }
    });
    results
        .into_inner()
        .unwrap_or_default()
        .into_iter()
        .flatten()
        .collect()
}

/// Expands what the user named (files, `FILE#demo_<i>`, directories) into catalog entries.
pub fn expand(paths: &[String]) -> Vec<Entry> {
    let mut out = Vec::new();
    for p in paths {
        let path = Path::new(p);
        if path.is_dir() {
            match scan(path) {
                Ok(entries) => out.extend(entries),
                Err(e) => out.push(Entry {
                    path: path.to_path_buf(),
                    result: Err(e),
                }),
            }
        } else {
            out.push(Entry {
                path: path.to_path_buf(),
                result: open(p),
            });
        }
    }
    out
}
