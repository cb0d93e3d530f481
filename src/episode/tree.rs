//! A tree of groups, attributes and datasets: what HDF5 files and decoded pickles have in
//! common. The episode format ([`super::format`]) and LIBERO files ([`super::libero`]) are read
//! over it, so each rule of FORMAT.md is written once for both storages.

use std::path::Path;

use ndarray::ArrayD;

use super::chunks::{Elem, Out};
use super::{EpisodeError, Floats};

/// The element type of a dataset.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Dtype {
    /// IEEE float of this many bytes (2, 4, 8).
    Float(usize),
    Int(usize),
    UInt(usize),
    Bool,
    Str,
    Other(String),
}

impl Dtype {
    pub fn is_numeric(&self) -> bool {
        matches!(
            self,
            Dtype::Float(_) | Dtype::Int(_) | Dtype::UInt(_) | Dtype::Bool
        )
    }
    pub fn describe(&self) -> String {
        match self {
            Dtype::Float(b) => format!("float{}", b * 8),
            Dtype::Int(b) => format!("int{}", b * 8),
            Dtype::UInt(b) => format!("uint{}", b * 8),
            Dtype::Bool => "bool".into(),
            Dtype::Str => "string".into(),
            Dtype::Other(s) => s.clone(),
        }
    }
    /// Bytes per element once read as f64 (what the readers widen floats to).
    pub fn size(&self) -> usize {
        match self {
            Dtype::Float(b) | Dtype::Int(b) | Dtype::UInt(b) => *b,
            Dtype::Bool => 1,
            _ => 8,
        }
    }
}

/// What a path names.
#[derive(Debug, Clone, PartialEq)]
pub enum Node {
    Group,
    Dataset { shape: Vec<usize>, dtype: Dtype },
    Absent,
}

/// An attribute value.
#[derive(Debug, Clone, PartialEq)]
pub enum Attr {
    Str(String),
    Int(i64),
    Float(f64),
    Bool(bool),
    Ints(Vec<i64>),
    Floats(Vec<f64>),
    Strs(Vec<String>),
    /// Something this reader does not interpret, described.
    Other(String),
}

impl Attr {
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Attr::Str(s) => Some(s),
            _ => None,
        }
    }
    pub fn as_int(&self) -> Option<i64> {
        match self {
            Attr::Int(i) => Some(*i),
            Attr::Bool(b) => Some(*b as i64),
            Attr::Ints(v) if v.len() == 1 => Some(v[0]),
            Attr::Float(f) if f.fract() == 0.0 && f.abs() < 9.0e15 => Some(*f as i64),
            _ => None,
        }
    }
    /// A number (int or float).
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Attr::Float(f) => Some(*f),
            Attr::Int(i) => Some(*i as f64),
            Attr::Floats(v) if v.len() == 1 => Some(v[0]),
            Attr::Ints(v) if v.len() == 1 => Some(v[0] as f64),
            _ => None,
        }
    }
    pub fn as_ints(&self) -> Option<Vec<i64>> {
        match self {
            Attr::Ints(v) => Some(v.clone()),
            Attr::Int(i) => Some(vec![*i]),
            _ => None,
        }
    }
    /// Numbers (an int or float array, or one number).
    pub fn as_floats(&self) -> Option<Vec<f64>> {
        match self {
            Attr::Floats(v) => Some(v.clone()),
            Attr::Ints(v) => Some(v.iter().map(|&i| i as f64).collect()),
            Attr::Float(f) => Some(vec![*f]),
            Attr::Int(i) => Some(vec![*i as f64]),
            _ => None,
        }
    }
    pub fn as_strs(&self) -> Option<Vec<String>> {
        match self {
            Attr::Strs(v) => Some(v.clone()),
            Attr::Str(s) => Some(vec![s.clone()]),
            _ => None,
        }
    }
    /// A short description of the type, for error messages.
    pub fn describe(&self) -> String {
        match self {
            Attr::Str(s) => format!("string {s:?}"),
            Attr::Int(i) => format!("int {i}"),
            Attr::Float(f) => format!("float {f}"),
            Attr::Bool(b) => format!("bool {b}"),
            Attr::Ints(v) => format!("int array of {}", v.len()),
            Attr::Floats(v) => format!("float array of {}", v.len()),
            Attr::Strs(v) => format!("string array of {}", v.len()),
            Attr::Other(s) => s.clone(),
        }
    }
}

impl std::fmt::Display for Attr {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Attr::Str(s) | Attr::Other(s) => f.write_str(s),
            Attr::Int(i) => write!(f, "{i}"),
            Attr::Float(x) => write!(f, "{x}"),
            Attr::Bool(b) => write!(f, "{b}"),
            Attr::Ints(v) => write!(f, "{v:?}"),
            Attr::Floats(v) => write!(f, "{v:?}"),
            Attr::Strs(v) => write!(f, "{v:?}"),
        }
    }
}

/// Which part of a dataset to read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sel {
    /// Everything.
    All,
    /// One index along the first axis (the step): the rank drops by one.
    Index(usize),
}

/// A tree of groups, datasets and attributes. Paths are `/`-separated, without a leading `/`
/// (`""` is the root).
pub trait Tree: Send + Sync + std::fmt::Debug {
    /// The file this tree was read from.
    fn file(&self) -> &Path;
    fn node(&self, path: &str) -> Result<Node, EpisodeError>;
    /// The names of a group's members, in the storage's order (HDF5: by name).
    fn members(&self, group: &str) -> Result<Vec<String>, EpisodeError>;
    /// The attributes of a group or dataset, in the storage's order.
    fn attrs(&self, path: &str) -> Result<Vec<(String, Attr)>, EpisodeError>;
    fn attr(&self, path: &str, name: &str) -> Result<Option<Attr>, EpisodeError> {
        Ok(self
            .attrs(path)?
            .into_iter()
            .find(|(k, _)| k == name)
            .map(|(_, v)| v))
    }
    /// A numeric dataset (any float, int or bool type) as f64.
    fn read_f64(&self, path: &str, sel: Sel) -> Result<ArrayD<f64>, EpisodeError>;
    /// Steps `steps` (indices along the first axis) of a float dataset, in the file's own
    /// width (float16 widened to f32, exactly), row-major; with the shape of one step.
    /// The default reads step by step as f64; HDF5 reads a block at once.
    fn read_floats(
        &self,
        path: &str,
        steps: std::ops::Range<usize>,
    ) -> Result<(Floats, Vec<usize>), EpisodeError> {
        let mut data = Vec::new();
        let mut shape = Vec::new();
        for s in steps {
            let a = self.read_f64(path, Sel::Index(s))?;
            shape = a.shape().to_vec();
            data.extend(a.iter().copied());
        }
        Ok((Floats::F64(data), shape))
    }
    /// Of a float dataset whose steps this tree reads in parts ([`Tree::read_rows`]): how.
    /// `None`: the tree reads whole steps only ([`Tree::read_floats`]).
    fn row_reads(&self, path: &str) -> Result<Option<RowReads>, EpisodeError> {
        let _ = path;
        Ok(None)
    }
    /// Rows `rows` of the second axis (a run of layers) of entry `entry` of a float dataset,
    /// in the file's width, into `out` (of the type [`Tree::row_reads`] gives). With `tokens`
    /// (where [`RowReads::token_rows`] says so), only those rows of each `[N, N]` map, packed:
    /// each map `[k, N]`; else every value. `Ok(false)`: this part cannot be read on its own (a
    /// chunk stored otherwise than the others, rows that cut a chunk): the caller reads the
    /// step whole.
    fn read_rows(
        &self,
        path: &str,
        entry: usize,
        rows: std::ops::Range<usize>,
        tokens: Option<&[usize]>,
        out: Out<'_>,
    ) -> Result<bool, EpisodeError> {
        let _ = (path, entry, rows, tokens, out);
        Ok(false)
    }
    /// Closes what the tree holds open until the next read.
    fn close(&self) {}
    /// A uint8 dataset (frames).
    fn read_u8(&self, path: &str, sel: Sel) -> Result<ArrayD<u8>, EpisodeError>;
    /// A 1-d dataset of strings (variable-length UTF-8 or fixed-length ASCII).
    fn read_strings(&self, path: &str) -> Result<Vec<String>, EpisodeError>;
    /// How the file was opened, where that says it may hold steps in part: a writer still had
    /// it open, or had it when it died, or it is shorter than it says (FORMAT.md, "Recordings
    /// that stopped"). `None`: a file that was closed (every source but HDF5).
    fn open_state(&self) -> Option<OpenState> {
        None
    }
    /// Dataset `path` along its first axis: its extent, and how many steps from the first are
    /// stored (each step's first chunk written and wholly inside the file; the steps after the
    /// first that is not are not counted). The default: all of them.
    fn stored_steps(&self, path: &str) -> Result<(usize, usize), EpisodeError> {
        match self.node(path)? {
            Node::Dataset { shape, .. } => {
                let t = shape.first().copied().unwrap_or(0);
                Ok((t, t))
            }
            _ => Ok((0, 0)),
        }
    }
    /// From now on every per-step dataset (under `steps/` and `frames/`) is `t` steps long, to
    /// [`Tree::node`] and whole reads: the steps a partial file holds whole. Sources that are
    /// never partial ignore it.
    fn limit_steps(&self, t: usize) {
        let _ = t;
    }
    /// From now on a reduced recording's datasets along its kept steps ([`is_kept_axis`]) are
    /// `k` entries long: the kept entries a partial file holds whole, of steps it holds whole.
    fn limit_kept(&self, k: usize) {
        let _ = k;
    }
    /// The file is shorter than it says: (its bytes, the bytes it says it has).
    fn cut(&self) -> Option<(u64, u64)> {
        None
    }
}

/// How a tree reads parts of the steps of a dataset ([`Tree::row_reads`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RowReads {
    /// The element type the values are read in.
    pub elem: Elem,
    /// Rows of the second axis (layers) one read best takes: a chunk's, or enough for a few MB.
    pub unit: usize,
    /// Whether a read can take some rows of each map alone (unfiltered chunks, read by `pread`).
    pub token_rows: bool,
}

/// How an HDF5 file had to be opened (FORMAT.md, "Recordings that stopped").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OpenState {
    /// As any file: a writer closed it.
    Closed,
    /// Its superblock says a SWMR writer has it open (one is writing it, or was when it died):
    /// read in HDF5's SWMR read mode.
    Swmr,
    /// HDF5 refused it as it is (a writer that is not SWMR had it open when it died, or the file
    /// is shorter than its superblock says) and it was opened past those checks, read-only.
    Salvaged,
}

/// Whether `path` names a per-step dataset's place in an episode file: under `steps/` or
/// `frames/`.
pub fn is_per_step(path: &str) -> bool {
    path.starts_with("steps/") || path.starts_with("frames/")
}

/// Whether `path` names, in a reduced recording (FORMAT.md `steps/reduced`), a dataset along
/// its kept steps rather than its steps: `steps/kept` and the full tensors (`steps/attn/*`,
/// `steps/grad/<target>/{self,encoder,decoder,cross}`), one entry per kept step.
pub fn is_kept_axis(path: &str) -> bool {
    path == "steps/kept"
        || path.starts_with("steps/attn/")
        || (path.starts_with("steps/grad/")
            && matches!(
                path.rsplit('/').next(),
                Some("self" | "encoder" | "decoder" | "cross")
            ))
}

/// Joins tree paths.
pub fn join(a: &str, b: &str) -> String {
    if a.is_empty() {
        b.to_string()
    } else {
        format!("{a}/{b}")
    }
}
