//! The checks every part of the format shares: a dataset's shape and type, the rank it must
//! have, the sizes that must agree, and the step axis all `[T, ...]` datasets share.

use crate::episode::tree::{Dtype, Node, Sel, Tree};
use crate::episode::{EpisodeError, Layout};

use super::attention::{expected_shape, layout_parts};

pub(super) fn shape_of(
    tree: &dyn Tree,
    path: &str,
) -> Result<Option<(Vec<usize>, Dtype)>, EpisodeError> {
    Ok(match tree.node(path)? {
        Node::Dataset { shape, dtype } => Some((shape, dtype)),
        Node::Group => {
            return Err(EpisodeError::invalid(
                tree.file(),
                format!("'{path}'"),
                "a dataset",
                "a group",
            ))
        }
        Node::Absent => None,
    })
}

pub(super) fn require_float(
    tree: &dyn Tree,
    path: &str,
    dtype: &Dtype,
) -> Result<(), EpisodeError> {
    match dtype {
        Dtype::Float(_) => Ok(()),
        other => Err(EpisodeError::invalid(
            tree.file(),
            format!("dataset '{path}'"),
            "float16, float32 or float64",
            other.describe(),
        )),
    }
}

pub(super) fn require_rank(
    tree: &dyn Tree,
    path: &str,
    shape: &[usize],
    rank: usize,
    form: &str,
) -> Result<(), EpisodeError> {
    if shape.len() != rank {
        return Err(EpisodeError::invalid(
            tree.file(),
            format!("dataset '{path}'"),
            format!("{rank} dimensions {form}"),
            format!("shape {shape:?}"),
        ));
    }
    Ok(())
}

pub(super) fn mismatch(
    tree: &dyn Tree,
    a: &str,
    a_shape: &[usize],
    b: &str,
    b_shape: &[usize],
    reason: &str,
) -> EpisodeError {
    EpisodeError::ShapeMismatch {
        path: tree.file().to_path_buf(),
        a: a.to_string(),
        a_shape: a_shape.to_vec(),
        b: b.to_string(),
        b_shape: b_shape.to_vec(),
        reason: reason.to_string(),
    }
}

/// A 1-d integer dataset.
pub(super) fn read_ints(tree: &dyn Tree, path: &str) -> Result<Vec<i64>, EpisodeError> {
    let a = tree.read_f64(path, Sel::All)?;
    a.iter()
        .map(|&x| {
            if x.is_finite() && x.fract() == 0.0 {
                Ok(x as i64)
            } else {
                Err(EpisodeError::invalid(
                    tree.file(),
                    format!("dataset '{path}'"),
                    "integers",
                    format!("{x}"),
                ))
            }
        })
        .collect()
}

pub(super) fn strings_of_len(
    tree: &dyn Tree,
    path: &str,
    n: usize,
    label_path: &str,
) -> Result<Option<Vec<String>>, EpisodeError> {
    match shape_of(tree, path)? {
        None => Ok(None),
        Some((shape, _)) => {
            let v = tree.read_strings(path)?;
            if v.len() != n {
                return Err(mismatch(
                    tree,
                    path,
                    &shape,
                    label_path,
                    &[n],
                    "one per token",
                ));
            }
            Ok(Some(v))
        }
    }
}

/// The step axis every `[T, ...]` dataset shares with the attention: `T`, and the attention
/// dataset a disagreeing one is named beside.
pub(super) struct StepAxis {
    pub(super) t: usize,
    name: &'static str,
    shape: Vec<usize>,
}

impl StepAxis {
    pub(super) fn of(layout: &Layout, t: usize) -> StepAxis {
        StepAxis {
            t,
            name: match layout {
                Layout::SelfAttn { .. } => "steps/attn/self",
                Layout::EncDec { .. } => "steps/attn/encoder",
            },
            shape: expected_shape(layout, t, layout_parts(layout)[0]),
        }
    }

    /// The step axis of a reduced recording: `T` of `path` (a dataset of `steps/reduced`).
    pub(super) fn named(t: usize, name: &'static str, shape: Vec<usize>) -> StepAxis {
        StepAxis { t, name, shape }
    }

    /// That `path`, of `shape`, has the attention's `T` first.
    pub(super) fn check(
        &self,
        tree: &dyn Tree,
        path: &str,
        shape: &[usize],
    ) -> Result<(), EpisodeError> {
        if shape.first() != Some(&self.t) {
            return Err(mismatch(
                tree,
                path,
                shape,
                self.name,
                &self.shape,
                "every [T, ...] dataset has the same T",
            ));
        }
        Ok(())
    }
}
