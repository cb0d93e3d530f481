//! `/tokens`: the labels, modalities and cameras of the attention sequence, and the readout.

use crate::episode::tree::{Node, Sel, Tree};
use crate::episode::{EpisodeError, Modality, Tokens};

use super::checks::{mismatch, read_ints, shape_of, strings_of_len};

pub(super) fn read_tokens(tree: &dyn Tree) -> Result<Tokens, EpisodeError> {
    let file = tree.file();
    match tree.node("tokens")? {
        Node::Group => {}
        Node::Absent => return Err(EpisodeError::missing(file, "group '/tokens'")),
        Node::Dataset { .. } => {
            return Err(EpisodeError::invalid(
                file,
                "'/tokens'",
                "a group",
                "a dataset",
            ))
        }
    }
    if shape_of(tree, "tokens/label")?.is_none() {
        return Err(EpisodeError::missing(
            file,
            "dataset '/tokens/label' (string[N])",
        ));
    }
    let label = tree.read_strings("tokens/label")?;
    let n = label.len();
    if n == 0 {
        return Err(EpisodeError::invalid(
            file,
            "dataset '/tokens/label'",
            "at least one token",
            "none",
        ));
    }
    let modality = match strings_of_len(tree, "tokens/modality", n, "tokens/label")? {
        None => vec![Modality::Other; n],
        Some(v) => v
            .iter()
            .map(|s| {
                Modality::parse(s).ok_or_else(|| {
                    EpisodeError::invalid(
                        file,
                        "dataset '/tokens/modality'",
                        "one of lang, image, proprio, action, other",
                        format!("{s:?}"),
                    )
                })
            })
            .collect::<Result<_, _>>()?,
    };
    let camera = strings_of_len(tree, "tokens/camera", n, "tokens/label")?
        .unwrap_or_else(|| vec![String::new(); n]);
    let patch = match shape_of(tree, "tokens/patch")? {
        None => vec![None; n],
        Some((shape, _)) => {
            if shape != [n, 2] {
                return Err(mismatch(
                    tree,
                    "tokens/patch",
                    &shape,
                    "tokens/label",
                    &[n],
                    "patch must be int[N, 2]",
                ));
            }
            let a = tree.read_f64("tokens/patch", Sel::All)?;
            (0..n)
                .map(|i| {
                    let (r, c) = (a[[i, 0]], a[[i, 1]]);
                    if r >= 0.0 && c >= 0.0 {
                        Some((r as usize, c as usize))
                    } else {
                        None
                    }
                })
                .collect()
        }
    };
    let patch_grid = match tree.attr("tokens", "patch_grid")? {
        None => None,
        Some(a) => match a.as_ints().as_deref() {
            Some([r, c]) if *r > 0 && *c > 0 => Some((*r as usize, *c as usize)),
            _ => {
                return Err(EpisodeError::invalid(
                    file,
                    "attr 'patch_grid' of '/tokens'",
                    "int[2] (rows, cols)",
                    a.describe(),
                ))
            }
        },
    };
    let step_offset = match shape_of(tree, "tokens/step_offset")? {
        None => vec![0; n],
        Some((shape, _)) => {
            let v = read_ints(tree, "tokens/step_offset")?;
            if v.len() != n {
                return Err(mismatch(
                    tree,
                    "tokens/step_offset",
                    &shape,
                    "tokens/label",
                    &[n],
                    "one per token",
                ));
            }
            v
        }
    };
    let chunk_index = match shape_of(tree, "tokens/chunk_index")? {
        None => vec![-1; n],
        Some((shape, _)) => {
            let v = read_ints(tree, "tokens/chunk_index")?;
            if v.len() != n {
                return Err(mismatch(
                    tree,
                    "tokens/chunk_index",
                    &shape,
                    "tokens/label",
                    &[n],
                    "one per token",
                ));
            }
            if let Some(&bad) = v.iter().find(|&&k| k < -1) {
                return Err(EpisodeError::invalid(
                    file,
                    "dataset '/tokens/chunk_index'",
                    "a position in the chunk (0, 1, ...) or -1",
                    bad.to_string(),
                ));
            }
            v
        }
    };
    let readout = read_readout(tree, "tokens", n)?;
    let mask = tree
        .attr("tokens", "mask")?
        .and_then(|a| a.as_str().map(str::to_string));
    Ok(Tokens {
        label,
        modality,
        camera,
        patch,
        patch_grid,
        step_offset,
        chunk_index,
        readout,
        file_readout: readout,
        mask,
    })
}

pub(super) fn read_readout(tree: &dyn Tree, group: &str, n: usize) -> Result<usize, EpisodeError> {
    match tree.attr(group, "readout")? {
        None => Ok(n - 1),
        Some(a) => match a.as_int() {
            Some(r) if r >= 0 && (r as usize) < n => Ok(r as usize),
            Some(r) if r < 0 && r >= -(n as i64) => Ok((n as i64 + r) as usize),
            _ => Err(EpisodeError::invalid(
                tree.file(),
                format!("attr 'readout' of '/{group}'"),
                format!("a token index in 0..{n}"),
                a.describe(),
            )),
        },
    }
}
