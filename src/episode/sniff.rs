//! What a file is, by its first bytes and its name: HDF5 or a pickle, or else what it is
//! instead, said in the error (gzip, zip, .npy, HDF4, text, ...).

use std::path::Path;

use super::{pickle, EpisodeError};

/// What a file's first bytes say it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileKind {
    Hdf5,
    Pickle,
}

/// The HDF5 file signature (at byte 0, or after a user block at 512, 1024, 2048, ...).
pub(super) const HDF5_SIGNATURE: &[u8; 8] = b"\x89HDF\r\n\x1a\n";

/// What a file's name says it is, by its extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Named {
    Hdf5,
    Pickle,
    Other,
}

fn named(path: &Path) -> Named {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase());
    match ext.as_deref() {
        Some("h5" | "hdf5" | "he5" | "hdf") => Named::Hdf5,
        Some("pkl" | "pickle" | "p" | "pk") => Named::Pickle,
        _ => Named::Other,
    }
}

/// What a file's first bytes are, where they are something known that attnscope does not read
/// (`(it is gzip-compressed data)`); empty when they are nothing known (random bytes).
fn what_the_bytes_are(head: &[u8]) -> String {
    let is = |what: &str| format!(" (it is {what})");
    if head.starts_with(b"\x1f\x8b") {
        is("gzip-compressed data: decompress it first")
    } else if head.starts_with(b"PK\x03\x04") {
        is("a zip archive, such as NumPy's .npz")
    } else if head.starts_with(b"\x93NUMPY") {
        is("a NumPy .npy array")
    } else if head.starts_with(b"\x0e\x03\x13\x01") {
        is("HDF4, which attnscope does not read")
    } else if head.starts_with(b"CDF\x01") || head.starts_with(b"CDF\x02") {
        is("netCDF-3 (classic), which attnscope does not read")
    } else if head.starts_with(b"\x89PNG") {
        is("a PNG image")
    } else if looks_like_text(head) {
        is("text")
    } else {
        String::new()
    }
}

/// Whether bytes read as text: valid UTF-8 (a character cut at the end allowed) without
/// control characters other than tab, CR, LF and FF.
fn looks_like_text(head: &[u8]) -> bool {
    let s = match std::str::from_utf8(head) {
        Ok(s) => s,
        Err(e) if e.error_len().is_none() => {
            std::str::from_utf8(&head[..e.valid_up_to()]).unwrap_or("")
        }
        Err(_) => return false,
    };
    !s.is_empty()
        && s.chars()
            .all(|c| !c.is_control() || matches!(c, '\t' | '\n' | '\r' | '\x0c'))
}

/// The error of a file named as HDF5 (`.h5`, `.hdf5`) without the HDF5 signature.
fn not_hdf5(path: &Path, head: &[u8]) -> EpisodeError {
    EpisodeError::NotWhatItsNameSays {
        path: path.to_path_buf(),
        what: "an HDF5 file",
        reason: format!("no HDF5 signature{}", what_the_bytes_are(head)),
    }
}

/// Tells HDF5 from pickle by the first bytes, and says what else a file is by its name and
/// bytes: an empty file is empty; a file named `.h5`/`.hdf5` without the HDF5 signature is "not
/// an HDF5 file: no HDF5 signature" (even where its first byte happens to be a pickle opcode:
/// a pickle of that name is still tried, and what it says if it fails is the name's error);
/// a `.pkl` that does not start as a pickle is "not a pickle"; anything else is "neither HDF5
/// nor a pickle". Known formats attnscope does not read (gzip, zip, .npy, HDF4, text, ...) are
/// named.
pub fn sniff(path: &Path) -> Result<FileKind, EpisodeError> {
    use std::io::{Read, Seek};
    let mut f = std::fs::File::open(path).map_err(|e| EpisodeError::io(path, e))?;
    let meta = f.metadata().map_err(|e| EpisodeError::io(path, e))?;
    if meta.is_dir() {
        return Err(EpisodeError::NotAnEpisode {
            path: path.to_path_buf(),
            reason: "it is a directory (open it as a catalog)".into(),
        });
    }
    let mut buf = [0u8; 512];
    let mut n = 0;
    while n < buf.len() {
        match f.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(EpisodeError::io(path, e)),
        }
    }
    let head = &buf[..n];
    if n == 0 {
        return Err(EpisodeError::NotAnEpisode {
            path: path.to_path_buf(),
            reason: "the file is empty".into(),
        });
    }
    if head.starts_with(HDF5_SIGNATURE) {
        return Ok(FileKind::Hdf5);
    }
    // HDF5 allows a user block: the signature may sit at 512, 1024, 2048, ...
    let mut off = 512u64;
    while off < meta.len() {
        let mut sig = [0u8; 8];
        if f.seek(std::io::SeekFrom::Start(off)).is_ok()
            && f.read_exact(&mut sig).is_ok()
            && &sig == HDF5_SIGNATURE
        {
            return Ok(FileKind::Hdf5);
        }
        off *= 2;
    }
    let name = named(path);
    if pickle::looks_like_pickle(head) {
        return Ok(FileKind::Pickle);
    }
    Err(match name {
        Named::Hdf5 => not_hdf5(path, head),
        Named::Pickle => EpisodeError::NotWhatItsNameSays {
            path: path.to_path_buf(),
            what: "a pickle",
            reason: format!(
                "it does not start as one (a pickle of protocol 2 to 5 starts with byte 0x80 \
                 and the protocol; this one starts with {}){}",
                hex(&head[..head.len().min(4)]),
                what_the_bytes_are(head)
            ),
        },
        Named::Other => EpisodeError::NotAnEpisode {
            path: path.to_path_buf(),
            reason: format!(
                "it is neither HDF5 nor a pickle{}",
                what_the_bytes_are(head)
            ),
        },
    })
}

/// `0x12 0x34`.
fn hex(b: &[u8]) -> String {
    b.iter()
        .map(|x| format!("0x{x:02x}"))
        .collect::<Vec<_>>()
        .join(" ")
}

/// The error of a file whose bytes started like a pickle and did not decode: the pickle
/// machine's for a file named as a pickle; for a file named as HDF5, that it is not one (the
/// name said what it should be; the bytes only happened to start with a pickle opcode); for
/// any other name, the pickle machine's unless the file is text (a protocol 0 pickle is text
/// too, so text is tried first), when it is "neither HDF5 nor a pickle (it is text)".
pub(super) fn pickle_failed(path: &Path, e: EpisodeError) -> EpisodeError {
    if !matches!(e, EpisodeError::Pickle { .. }) {
        return e;
    }
    let name = named(path);
    if name == Named::Pickle {
        return e;
    }
    use std::io::Read;
    let mut head = Vec::new();
    let read = std::fs::File::open(path).and_then(|f| f.take(512).read_to_end(&mut head));
    match (read, name) {
        (Err(_), _) => e,
        (Ok(_), Named::Hdf5) => not_hdf5(path, &head),
        (Ok(_), _) if looks_like_text(&head) => EpisodeError::NotAnEpisode {
            path: path.to_path_buf(),
            reason: format!(
                "it is neither HDF5 nor a pickle{}",
                what_the_bytes_are(&head)
            ),
        },
        (Ok(_), _) => e,
    }
}
