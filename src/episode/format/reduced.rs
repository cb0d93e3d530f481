//! `steps/reduced` and `steps/kept` (FORMAT.md "Reduced steps"): what a recorder keeps of each
//! step where the full tensors are too large to keep, and which steps keep them all the same.
//! Every size is checked here, against the tokens, the layers and the step axis.

use std::sync::Arc;

use crate::episode::tree::{join, Attr, Dtype, Node, Tree};
use crate::episode::{
    EpisodeError, ExtraReadouts, Layout, LoadReadout, ReadoutRows, Reduced, ReducedRows,
};

use super::checks::{read_ints, require_float, shape_of};

const GROUP: &str = "steps/reduced";

/// The newest `format_version` of `steps/reduced` this reader knows.
pub const REDUCED_VERSION: i64 = 1;

/// An int or int[] attr as a list (h5py writes a one-element array as a scalar).
fn ints(tree: &dyn Tree, path: &str, name: &str) -> Result<Option<Vec<i64>>, EpisodeError> {
    Ok(match tree.attr(path, name)? {
        None => None,
        Some(a) => Some(
            a.as_ints()
                .or_else(|| a.as_int().map(|i| vec![i]))
                .ok_or_else(|| {
                    EpisodeError::invalid(
                        tree.file(),
                        format!("attr '{name}' of '{path}'"),
                        "int[]",
                        a.describe(),
                    )
                })?,
        ),
    })
}

fn int(tree: &dyn Tree, path: &str, name: &str) -> Result<i64, EpisodeError> {
    let a = tree.attr(path, name)?.ok_or_else(|| {
        EpisodeError::missing(tree.file(), format!("attr '{name}' (int) of '{path}'"))
    })?;
    a.as_int().ok_or_else(|| {
        EpisodeError::invalid(
            tree.file(),
            format!("attr '{name}' of '{path}'"),
            "an int",
            a.describe(),
        )
    })
}

fn count(tree: &dyn Tree, path: &str, name: &str) -> Result<usize, EpisodeError> {
    let v = int(tree, path, name)?;
    usize::try_from(v).map_err(|_| {
        EpisodeError::invalid(
            tree.file(),
            format!("attr '{name}' of '{path}'"),
            "a count (>= 0)",
            v.to_string(),
        )
    })
}

fn strs(tree: &dyn Tree, path: &str, name: &str) -> Result<Vec<String>, EpisodeError> {
    Ok(match tree.attr(path, name)? {
        None => Vec::new(),
        Some(Attr::Str(s)) => vec![s],
        Some(a) => a.as_strs().ok_or_else(|| {
            EpisodeError::invalid(
                tree.file(),
                format!("attr '{name}' of '{path}'"),
                "string[]",
                a.describe(),
            )
        })?,
    })
}

/// The steps' datasets' common first axis, checked as each is met.
#[derive(Debug, Clone)]
struct Axis {
    t: Option<(usize, String)>,
}

impl Axis {
    fn check(&mut self, tree: &dyn Tree, path: &str, shape: &[usize]) -> Result<(), EpisodeError> {
        let t = shape.first().copied().unwrap_or(0);
        match &self.t {
            None => self.t = Some((t, path.to_string())),
            Some((t0, p0)) if *t0 != t => {
                return Err(EpisodeError::invalid(
                    tree.file(),
                    format!("dataset '{path}'"),
                    format!("{t0} steps, as '{p0}' has"),
                    format!("shape {shape:?}"),
                ))
            }
            _ => {}
        }
        Ok(())
    }
}

/// A dataset of the group with the shape `[T] + want` (`None` in `want`: any size there).
fn dataset(
    tree: &dyn Tree,
    path: &str,
    want: &[Option<usize>],
    form: &str,
    axis: &mut Axis,
) -> Result<(Vec<usize>, Dtype), EpisodeError> {
    let (shape, dtype) = shape_of(tree, path)?
        .ok_or_else(|| EpisodeError::missing(tree.file(), format!("dataset '{path}' {form}")))?;
    require_float(tree, path, &dtype)?;
    let fits = shape.len() == want.len() + 1
        && want
            .iter()
            .zip(&shape[1..])
            .all(|(w, s)| w.is_none_or(|w| w == *s));
    if !fits {
        return Err(EpisodeError::invalid(
            tree.file(),
            format!("dataset '{path}'"),
            form.to_string(),
            format!("shape {shape:?}"),
        ));
    }
    axis.check(tree, path, &shape)?;
    Ok((shape, dtype))
}

/// One family's rows: shape `[T, K, N]`, attrs `index` int[K] (each below L) and `by`;
/// `(layers, n)`: the group's layers and tokens.
fn family(
    tree: &dyn Tree,
    path: &str,
    (readout, target, key): (usize, Option<&str>, &str),
    (layers, n): (usize, usize),
    axis: &mut Axis,
) -> Result<ReducedRows, EpisodeError> {
    let (shape, _) = dataset(tree, path, &[None, Some(n)], "[T, K, N] (float)", axis)?;
    let index = ints(tree, path, "index")?
        .ok_or_else(|| EpisodeError::missing(tree.file(), format!("attr 'index' of '{path}'")))?;
    if index.len() != shape[1] || index.iter().any(|&i| i < 0 || i as usize >= layers) {
        return Err(EpisodeError::invalid(
            tree.file(),
            format!("attr 'index' of '{path}'"),
            format!("{} layer indices, each in 0..{layers}", shape[1]),
            format!("{index:?}"),
        ));
    }
    let by = tree
        .attr(path, "by")?
        .and_then(|a| a.as_str().map(str::to_string));
    let by_layer = match by.as_deref() {
        Some("layer") => true,
        Some("start_layer") => false,
        other => {
            return Err(EpisodeError::invalid(
                tree.file(),
                format!("attr 'by' of '{path}'"),
                "\"start_layer\" or \"layer\"",
                format!("{other:?}"),
            ))
        }
    };
    Ok(ReducedRows {
        readout,
        target: target.map(str::to_string),
        key: key.to_string(),
        index: index.into_iter().map(|i| i as usize).collect(),
        by_layer,
        path: path.to_string(),
    })
}

/// `steps/reduced`, where the file has it: its rows and statistics, checked against the `n`
/// tokens, and its steps (T).
pub(super) fn read_reduced(
    shared: &Arc<dyn Tree>,
    n: usize,
) -> Result<Option<(Reduced, usize)>, EpisodeError> {
    let tree = shared.as_ref();
    match tree.node(GROUP)? {
        Node::Absent => return Ok(None),
        Node::Dataset { .. } => {
            return Err(EpisodeError::invalid(
                tree.file(),
                format!("'{GROUP}'"),
                "a group",
                "a dataset",
            ))
        }
        Node::Group => {}
    }
    let version = int(tree, GROUP, "format_version")?;
    if !(1..=REDUCED_VERSION).contains(&version) {
        return Err(EpisodeError::invalid(
            tree.file(),
            format!("attr 'format_version' of '{GROUP}'"),
            format!("1..={REDUCED_VERSION} (a newer recorder? update attnscope)"),
            version.to_string(),
        ));
    }
    let layers = count(tree, GROUP, "layers")?;
    let heads = count(tree, GROUP, "heads")?;
    let tokens = count(tree, GROUP, "tokens")?;
    if tokens != n {
        return Err(EpisodeError::invalid(
            tree.file(),
            format!("attr 'tokens' of '{GROUP}'"),
            format!("{n}, the number of tokens (tokens/label)"),
            tokens.to_string(),
        ));
    }
    let readout = count(tree, GROUP, "readout")?;
    let readouts: Vec<usize> = ints(tree, GROUP, "readouts")?
        .unwrap_or_else(|| vec![readout as i64])
        .into_iter()
        .map(|r| usize::try_from(r).unwrap_or(usize::MAX))
        .collect();
    if let Some(&bad) = readouts.iter().find(|&&r| r >= n) {
        return Err(EpisodeError::invalid(
            tree.file(),
            format!("attr 'readouts' of '{GROUP}'"),
            format!("token indices below {n}"),
            if bad == usize::MAX {
                "a negative index".to_string()
            } else {
                bad.to_string()
            },
        ));
    }
    if readouts.first() != Some(&readout) {
        return Err(EpisodeError::invalid(
            tree.file(),
            format!("attr 'readouts' of '{GROUP}'"),
            format!("the main readout {readout} first"),
            format!("{readouts:?}"),
        ));
    }
    let targets = strs(tree, GROUP, "targets")?;
    let dtype = tree
        .attr(GROUP, "dtype")?
        .and_then(|a| a.as_str().map(str::to_string))
        .unwrap_or_default();
    let core = tree
        .attr(GROUP, "core")?
        .and_then(|a| a.as_str().map(str::to_string));
    let mut axis = Axis { t: None };
    for &r in &readouts {
        let g = format!("{GROUP}/readout/{r}");
        if tree.node(&g)? != Node::Group {
            return Err(EpisodeError::missing(
                tree.file(),
                format!("group '{g}' (readout {r}, listed in attr 'readouts' of '{GROUP}')"),
            ));
        }
    }
    let sizes = Sizes {
        layers,
        heads,
        n,
        targets: targets.clone(),
    };
    // The main readout's datasets now; the others' when first asked for (`Reduced::families`).
    let main = readout_rows(tree, &sizes, readout, &mut axis)?;
    let received_path = format!("{GROUP}/received");
    let received = shape_of(tree, &received_path)?.is_some();
    if received {
        dataset(
            tree,
            &received_path,
            &[Some(layers), Some(n)],
            &format!("[T, {layers}, {n}] (L, N)"),
            &mut axis,
        )?;
    }
    let extra: Vec<usize> = readouts.iter().copied().filter(|&r| r != readout).collect();
    if axis.t.is_none() {
        // Nothing of the main readout's to give the steps: the other readouts say it.
        for &r in &extra {
            readout_rows(tree, &sizes, r, &mut axis)?;
        }
    }
    let Some((t, _)) = axis.t.clone() else {
        return Err(EpisodeError::missing(
            tree.file(),
            format!("a dataset under '{GROUP}' (the group holds none)"),
        ));
    };
    let loader = Lazy {
        tree: shared.clone(),
        sizes,
        axis,
    };
    Ok(Some((
        Reduced {
            readout,
            readouts,
            layers,
            heads,
            targets,
            dtype,
            core,
            rows: main.rows,
            attention: main.attention,
            received,
            extra: Arc::new(ExtraReadouts::new(Arc::new(loader), &extra)),
        },
        t,
    )))
}

/// What a readout's datasets are checked against: the group's layers, heads, tokens, targets.
#[derive(Debug, Clone)]
struct Sizes {
    layers: usize,
    heads: usize,
    n: usize,
    targets: Vec<String>,
}

/// One readout's group, `steps/reduced/readout/<r>`: its families and attention row, each
/// dataset's size checked (its steps against `axis`).
fn readout_rows(
    tree: &dyn Tree,
    sizes: &Sizes,
    r: usize,
    axis: &mut Axis,
) -> Result<ReadoutRows, EpisodeError> {
    let Sizes {
        layers,
        heads,
        n,
        targets,
    } = sizes;
    let (layers, heads, n) = (*layers, *heads, *n);
    let g = format!("{GROUP}/readout/{r}");
    let mut out = ReadoutRows::default();
    for name in tree.members(&g)? {
        let p = join(&g, &name);
        match tree.node(&p)? {
            Node::Dataset { .. } if name == "attention" => {
                dataset(
                    tree,
                    &p,
                    &[Some(layers), Some(heads), Some(n)],
                    &format!("[T, {layers}, {heads}, {n}] (L, H, N)"),
                    axis,
                )?;
                out.attention = true;
            }
            Node::Dataset { .. } => {
                out.rows
                    .push(family(tree, &p, (r, None, &name), (layers, n), axis)?)
            }
            Node::Group => {
                if !targets.contains(&name) {
                    return Err(EpisodeError::invalid(
                        tree.file(),
                        format!("group '{p}'"),
                        format!("a target listed in attr 'targets' of '{GROUP}' ({targets:?})"),
                        format!("{name:?}"),
                    ));
                }
                for key in tree.members(&p)? {
                    let q = join(&p, &key);
                    let id = (r, Some(name.as_str()), key.as_str());
                    out.rows.push(family(tree, &q, id, (layers, n), axis)?);
                }
            }
            Node::Absent => {}
        }
    }
    Ok(out)
}

/// The other readouts' groups, read when first asked for, checked as at open (their steps
/// against those of the datasets read then).
#[derive(Debug)]
struct Lazy {
    tree: Arc<dyn Tree>,
    sizes: Sizes,
    axis: Axis,
}

impl LoadReadout for Lazy {
    fn load(&self, readout: usize) -> Result<ReadoutRows, EpisodeError> {
        let mut axis = self.axis.clone();
        readout_rows(self.tree.as_ref(), &self.sizes, readout, &mut axis)
    }
}

/// `steps/kept`: the steps whose full tensors the file keeps (increasing, each below `t`), and
/// that the full tensors hold exactly that many entries (`entries`).
pub(super) fn read_kept(
    tree: &dyn Tree,
    t: usize,
    entries: Option<usize>,
) -> Result<Option<Vec<usize>>, EpisodeError> {
    if shape_of(tree, "steps/kept")?.is_none() {
        return Ok(None);
    }
    let v = read_ints(tree, "steps/kept")?;
    let ok = v.windows(2).all(|w| w[0] < w[1]) && v.iter().all(|&s| s >= 0 && (s as usize) < t);
    if !ok {
        return Err(EpisodeError::invalid(
            tree.file(),
            "dataset 'steps/kept'",
            format!("increasing steps, each in 0..{t}"),
            format!("{v:?}"),
        ));
    }
    let kept: Vec<usize> = v.into_iter().map(|s| s as usize).collect();
    if let Some(e) = entries {
        if e != kept.len() {
            return Err(EpisodeError::invalid(
                tree.file(),
                "dataset 'steps/kept'",
                format!("one step per entry of 'steps/attn' ({e})"),
                format!("{} steps", kept.len()),
            ));
        }
    }
    Ok(Some(kept))
}

/// The layout of a file of reduced rows alone (no `steps/attn`): single-stream, from the
/// group's attrs.
pub(super) fn layout_of(r: &Reduced, n: usize) -> Layout {
    Layout::SelfAttn {
        layers: r.layers,
        heads: r.heads,
        n,
    }
}
