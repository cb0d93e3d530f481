//! A directory, recursively, as the list of its episodes, from metadata only.
//!
//! Pickles are decoded in parallel, HDF5 files opened on one thread beside them (the HDF5
//! library serialises every call); a file that does not open is listed with its error rather
//! than stopping the listing.

use std::path::{Path, PathBuf};

use super::{format, open, Episode, EpisodeError};

/// One file of a catalog: its episodes, or why it did not open.
#[derive(Debug)]
pub struct Entry {
    pub path: PathBuf,
    pub result: Result<Vec<Episode>, EpisodeError>,
}

/// The files below `dir` that look like episodes or demonstrations, and the LeRobot datasets
/// (their roots), sorted by path. Hidden directories and symlinked directories are skipped (no
/// cycles).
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
                // A LeRobot dataset is one entry: its root.
                if !hidden && super::lerobot::is_dataset(&p) {
                    out.push(p);
                } else if !hidden {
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
    let entry = |&i: &usize| {
        let path = &files[i];
        Entry {
            path: path.clone(),
            result: open(&path.to_string_lossy()),
        }
    };
    // Pickles on worker threads while this one opens the HDF5 files.
    let (mut out, hdf5) = std::thread::scope(|s| {
        let p = s.spawn(|| crate::par::map(&pickles, crate::par::threads(), entry));
        let hdf5: Vec<Entry> = others.iter().map(entry).collect();
        let p = p.join().unwrap_or_else(|e| std::panic::resume_unwind(e));
        (p, hdf5)
    });
    let mut order: Vec<usize> = pickles;
    order.extend(others);
    out.extend(hdf5);
    let mut indexed: Vec<(usize, Entry)> = order.into_iter().zip(out).collect();
    indexed.sort_by_key(|(i, _)| *i);
    indexed.into_iter().map(|(_, e)| e).collect()
}

/// Expands what the user named (files, `FILE#demo_<i>`, directories) into catalog entries.
pub fn expand(paths: &[String]) -> Vec<Entry> {
    let mut out = Vec::new();
    for p in paths {
        let path = Path::new(p);
        if path.is_dir() && !super::lerobot::is_dataset(path) {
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
