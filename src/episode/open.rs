//! Opening what an address names: an episode file (HDF5 or pickle), `FILE#demo_<i>`, or a
//! LIBERO demonstration file; and whether a file changed since.

use std::path::Path;

use super::sniff::{pickle_failed, sniff, FileKind};
use super::{bakudata, hdf5file, libero, pytree, Episode, EpisodeError};

/// What a file is on disk now: its size and modification time (`None` where it cannot be
/// read). Compared to tell a file that changed since it was opened.
pub fn stamp(path: &Path) -> Option<Stamp> {
    let m = std::fs::metadata(path).ok()?;
    Some((m.len(), m.modified().ok()))
}

/// A file as `stamp` saw it: its length and modification time.
pub type Stamp = (u64, Option<std::time::SystemTime>);

/// Opens whatever `address` names: an episode file (HDF5 or pickle), `FILE#demo_<i>`, a
/// LIBERO demonstration file (every demo in it), or a LeRobot dataset root (every episode, or
/// `ROOT#episode_<i>`). Other directories go through [`catalog`].
pub fn open(address: &str) -> Result<Vec<Episode>, EpisodeError> {
    let (file, fragment) = split_address(address);
    let path = Path::new(file);
    if path.is_dir() && super::lerobot::is_dataset(path) {
        return super::lerobot::open(path, fragment);
    }
    let kind = sniff(path)?;
    match kind {
        FileKind::Hdf5 => {
            let tree = std::sync::Arc::new(hdf5file::H5Tree::open(path)?);
            if libero::is_demo_tree(tree.as_ref())? {
                libero::open_tree(tree, fragment)
            } else if fragment.is_some() {
                Err(EpisodeError::BadAddress {
                    address: address.to_string(),
                    reason: "only LIBERO demonstration files have #demo_<i> parts".into(),
                })
            } else {
                Ok(vec![hdf5file::open_tree(tree)?])
            }
        }
        FileKind::Pickle => {
            let (root, size) = pytree::load(path).map_err(|e| pickle_failed(path, e))?;
            if bakudata::is_baku_data(&root) {
                return bakudata::open(path, root, fragment, size);
            }
            if !pytree::is_episode(&root) {
                let keys: Vec<String> = root.str_entries().map(|(k, _)| k.to_string()).collect();
                return Err(EpisodeError::NotAnEpisode {
                    path: path.to_path_buf(),
                    reason: format!(
                        "a pickle attnscope reads is an episode tree (FORMAT.md: a dict with \
                         'format' = \"attnscope.episode\") or a BAKU data pickle (a dict with \
                         'observations' and 'actions' lists, as generate_libero.py writes); \
                         this one is a {} with keys [{}]",
                        root.type_name(),
                        keys.join(", ")
                    ),
                });
            }
            if fragment.is_some() {
                return Err(EpisodeError::BadAddress {
                    address: address.to_string(),
                    reason: "an episode pickle holds one episode: it has no #demo_<i> parts".into(),
                });
            }
            Ok(vec![pytree::open_root(path, root, size)?])
        }
    }
}

/// Opens exactly one episode: a file holding one, or `FILE#demo_<i>`.
pub fn open_one(address: &str) -> Result<Episode, EpisodeError> {
    let mut eps = open(address)?;
    match eps.len() {
        1 => Ok(eps.remove(0)),
        0 => Err(EpisodeError::BadAddress {
            address: address.into(),
            reason: "the file holds no episode".into(),
        }),
        n => Err(EpisodeError::BadAddress {
            address: address.into(),
            reason: format!(
                "the file holds {n} episodes: name one, e.g. {}",
                eps[0].address
            ),
        }),
    }
}

/// `FILE#frag` -> (`FILE`, Some(`frag`)). A `#` is only a separator when what follows it names
/// a demo or a LeRobot episode, so paths with `#` in them still open.
pub fn split_address(address: &str) -> (&str, Option<&str>) {
    if let Some(i) = address.rfind('#') {
        let frag = &address[i + 1..];
        if (frag.starts_with("demo_") || frag.starts_with("episode_"))
            && !Path::new(address).exists()
        {
            return (&address[..i], Some(frag));
        }
    }
    (address, None)
}
