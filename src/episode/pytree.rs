//! The episode format over a decoded pickle (FORMAT.md, "The same tree as a pickle"): a dict
//! per group, keyed by name. A str, int, float or bool entry of a dict is an attribute of that
//! group; an ndarray or a list of str is a dataset; a dict is a group.
//!
//! Datasets with attributes (`names` of a series, `origin` of a camera) may be written as a dict
//! holding the array under `data` and the attributes beside it:
//! `{"proprio": {"data": arr, "names": ["j0", ...]}}`. Anything else the spec does not name
//! (None, tuples, sets) is ignored, never guessed at.
//!
//! The whole pickle is in memory (a pickle cannot be read a step at a time); steps are sliced
//! out of the decoded arrays on demand.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use ndarray::ArrayD;

use super::format;
use super::limits::check_size;
use super::pickle::{self, DType, NdArray, Value};
use super::tree::{Attr, Dtype, Node, Sel, Tree};
use super::{Episode, EpisodeError};

/// Decodes a pickle file (never executing anything) and returns its top-level object and the
/// file's size.
pub fn load(path: &Path) -> Result<(Value, u64), EpisodeError> {
    let meta = std::fs::metadata(path).map_err(|e| EpisodeError::io(path, e))?;
    // The decoded tree is at most a small multiple of the file: refuse what cannot fit.
    check_size(path, "loading the pickle", &[meta.len() as usize], 2)?;
    let bytes = std::fs::read(path).map_err(|e| EpisodeError::io(path, e))?;
    let root = pickle::load(&bytes).map_err(|e| EpisodeError::Pickle {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    Ok((root, meta.len()))
}

/// Whether a decoded pickle says it is an attnscope episode (a dict with `format`).
pub fn is_episode(root: &Value) -> bool {
    root.is_dict() && root.get("format").is_some()
}

/// The episode of a decoded episode pickle.
pub fn open_root(path: &Path, root: Value, file_size: u64) -> Result<Episode, EpisodeError> {
    if !root.is_dict() {
        return Err(EpisodeError::invalid(
            path,
            "the pickle's top-level object",
            "a dict (the episode tree of FORMAT.md)",
            root.type_name(),
        ));
    }
    let tree = PyTree {
        path: path.to_path_buf(),
        root,
    };
    format::parse(Arc::new(tree), file_size)
}

/// Opens a pickled episode.
pub fn open(path: &Path) -> Result<Episode, EpisodeError> {
    let (root, size) = load(path)?;
    open_root(path, root, size)
}

/// A decoded pickle as a [`Tree`].
#[derive(Debug)]
pub struct PyTree {
    path: PathBuf,
    root: Value,
}

impl PyTree {
    pub fn new(path: PathBuf, root: Value) -> PyTree {
        PyTree { path, root }
    }

    fn lookup(&self, path: &str) -> Option<&Value> {
        let mut v = &self.root;
        if path.is_empty() {
            return Some(v);
        }
        for part in path.split('/') {
            v = v.get(part)?;
        }
        Some(v)
    }

    fn key(&self, path: &str) -> String {
        if path.is_empty() {
            "the top-level dict".to_string()
        } else {
            format!("key '{path}'")
        }
    }
}

/// The array of a dataset value: an ndarray, or the `data` of a dataset dict.
fn array_of(v: &Value) -> Option<&NdArray> {
    match v {
        Value::Array(a) => Some(a),
        Value::Dict(_) => match v.get("data") {
            Some(Value::Array(a)) => Some(a),
            _ => None,
        },
        _ => None,
    }
}

/// A list of str (a string dataset), also as a dataset dict's `data`.
fn strings_of(v: &Value) -> Option<Vec<String>> {
    let v = match v {
        Value::Dict(_) => v.get("data")?,
        other => other,
    };
    match v {
        Value::List(items) | Value::Tuple(items) => items
            .iter()
            .map(|x| x.as_str().map(str::to_string))
            .collect(),
        Value::Array(a) if a.dtype().is_string() => a.to_strings().ok(),
        _ => None,
    }
}

/// A list of numbers (lenient: a dataset the spec would write as an ndarray).
fn number_list(v: &Value) -> Option<Vec<f64>> {
    match v {
        Value::List(items) if !items.is_empty() => items
            .iter()
            .map(|x| match x {
                Value::Bool(b) => Some(*b as i64 as f64),
                Value::Int(i) => Some(*i as f64),
                Value::Float(f) => Some(*f),
                _ => None,
            })
            .collect(),
        _ => None,
    }
}

fn is_dataset_dict(v: &Value) -> bool {
    matches!(v, Value::Dict(_))
        && v.get("data")
            .is_some_and(|d| array_of(d).is_some() || strings_of(d).is_some())
}

fn dtype_of(d: DType) -> Dtype {
    match d {
        DType::Bool => Dtype::Bool,
        DType::I8 => Dtype::Int(1),
        DType::I16 => Dtype::Int(2),
        DType::I32 => Dtype::Int(4),
        DType::I64 => Dtype::Int(8),
        DType::U8 => Dtype::UInt(1),
        DType::U16 => Dtype::UInt(2),
        DType::U32 => Dtype::UInt(4),
        DType::U64 => Dtype::UInt(8),
        DType::F16 => Dtype::Float(2),
        DType::F32 => Dtype::Float(4),
        DType::F64 => Dtype::Float(8),
        DType::Str { .. } | DType::Bytes { .. } => Dtype::Str,
    }
}

fn attr_of(v: &Value) -> Option<Attr> {
    Some(match v {
        Value::Str(s) => Attr::Str(s.clone()),
        Value::Int(i) => Attr::Int(*i),
        Value::Float(f) => Attr::Float(*f),
        Value::Bool(b) => Attr::Bool(*b),
        Value::BigInt(s) => Attr::Other(s.clone()),
        _ => return None,
    })
}

/// The attributes FORMAT.md gives as arrays: `targets` (on steps/grad), `patch_grid` (on
/// tokens), and in a dataset dict any list (`names`).
fn list_attr(key: &str, v: &Value, in_dataset_dict: bool) -> Option<Attr> {
    match key {
        "patch_grid" => match v {
            Value::Array(a) => a
                .to_i64()
                .ok()
                .map(|x| Attr::Ints(x.iter().copied().collect())),
            Value::List(items) | Value::Tuple(items) => items
                .iter()
                .map(Value::as_i64)
                .collect::<Option<Vec<_>>>()
                .map(Attr::Ints),
            _ => None,
        },
        "targets" | "names" => strings_of(v).map(Attr::Strs),
        _ if in_dataset_dict => strings_of(v).map(Attr::Strs),
        _ => None,
    }
}

impl Tree for PyTree {
    fn file(&self) -> &Path {
        &self.path
    }

    fn node(&self, path: &str) -> Result<Node, EpisodeError> {
        let Some(v) = self.lookup(path) else {
            return Ok(Node::Absent);
        };
        if let Some(a) = array_of(v) {
            return Ok(Node::Dataset {
                shape: a.shape().to_vec(),
                dtype: dtype_of(a.dtype()),
            });
        }
        if let Some(s) = strings_of(v) {
            return Ok(Node::Dataset {
                shape: vec![s.len()],
                dtype: Dtype::Str,
            });
        }
        if let Some(n) = number_list(v) {
            return Ok(Node::Dataset {
                shape: vec![n.len()],
                dtype: Dtype::Float(8),
            });
        }
        Ok(match v {
            Value::Dict(_) => Node::Group,
            _ => Node::Absent,
        })
    }

    fn members(&self, group: &str) -> Result<Vec<String>, EpisodeError> {
        let v = self
            .lookup(group)
            .filter(|v| v.is_dict() && !is_dataset_dict(v))
            .ok_or_else(|| {
                EpisodeError::missing(&self.path, format!("dict at {}", self.key(group)))
            })?;
        let mut names: Vec<String> = v
            .str_entries()
            .filter(|(_, x)| {
                x.is_dict()
                    || array_of(x).is_some()
                    || strings_of(x).is_some()
                    || number_list(x).is_some()
            })
            .map(|(k, _)| k.to_string())
            .collect();
        names.sort();
        Ok(names)
    }

    fn attrs(&self, path: &str) -> Result<Vec<(String, Attr)>, EpisodeError> {
        let Some(v) = self.lookup(path) else {
            return Err(EpisodeError::missing(&self.path, self.key(path)));
        };
        if !v.is_dict() {
            return Ok(Vec::new());
        }
        let dataset = is_dataset_dict(v);
        Ok(v.str_entries()
            .filter(|(k, _)| !(dataset && *k == "data"))
            .filter_map(|(k, x)| {
                attr_of(x)
                    .or_else(|| list_attr(k, x, dataset))
                    .map(|a| (k.to_string(), a))
            })
            .collect())
    }

    fn read_f64(&self, path: &str, sel: Sel) -> Result<ArrayD<f64>, EpisodeError> {
        let v = self
            .lookup(path)
            .ok_or_else(|| EpisodeError::missing(&self.path, self.key(path)))?;
        let bad = |e: String| EpisodeError::invalid(&self.path, self.key(path), "numbers", e);
        if let Some(a) = array_of(v) {
            return match sel {
                Sel::All => a.to_f64().map_err(|e| bad(e.to_string())),
                Sel::Index(i) => a.to_f64_at(i).map_err(|e| bad(e.to_string())),
            };
        }
        if let Some(n) = number_list(v) {
            let a = ArrayD::from_shape_vec(vec![n.len()], n).map_err(|e| bad(e.to_string()))?;
            return match sel {
                Sel::All => Ok(a),
                Sel::Index(i) => a
                    .get(i)
                    .map(|&x| ArrayD::from_elem(vec![], x))
                    .ok_or_else(|| bad(format!("no index {i}"))),
            };
        }
        Err(bad(format!("a {}", v.type_name())))
    }

    fn read_u8(&self, path: &str, sel: Sel) -> Result<ArrayD<u8>, EpisodeError> {
        let v = self
            .lookup(path)
            .ok_or_else(|| EpisodeError::missing(&self.path, self.key(path)))?;
        let a = array_of(v).ok_or_else(|| {
            EpisodeError::invalid(&self.path, self.key(path), "a uint8 ndarray", v.type_name())
        })?;
        let bad = |e: String| EpisodeError::invalid(&self.path, self.key(path), "uint8 pixels", e);
        match sel {
            Sel::All => a.to_u8().map_err(|e| bad(e.to_string())),
            Sel::Index(i) => a.to_u8_at(i).map_err(|e| bad(e.to_string())),
        }
    }

    fn read_strings(&self, path: &str) -> Result<Vec<String>, EpisodeError> {
        let v = self
            .lookup(path)
            .ok_or_else(|| EpisodeError::missing(&self.path, self.key(path)))?;
        strings_of(v).ok_or_else(|| {
            EpisodeError::invalid(&self.path, self.key(path), "a list of str", v.type_name())
        })
    }
}
