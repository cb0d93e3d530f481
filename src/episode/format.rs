//! The episode format of FORMAT.md, read over a [`Tree`]: the same rules for HDF5 files and
//! decoded pickles. [`parse`] reads metadata only and checks that every size agrees; the
//! returned episode's [`FormatSource`] reads one step, frame or series on demand.

use std::path::Path;
use std::sync::Arc;

use ndarray::{Array2, Array3, Array4, ArrayD, Axis, Ix4};

use super::limits::check_size;
use super::tree::{join, Attr, Dtype, Node, Sel, Tree};
use super::{
    read_steps_each, BlockData, Camera, DecoderTokens, Episode, EpisodeError, FaithMeans,
    Faithfulness, Floats, Frame, Kind, Layout, MetaValue, Modality, Origin, Precomputed, Series,
    SeriesInfo, Source, SpatialMap, StepAttn, StepBlock, StepTensors, Target, Tokens,
};

/// The newest `format_version` this reader knows.
pub const FORMAT_VERSION: i64 = 1;
/// The root attr `format` of an episode file.
pub const FORMAT_NAME: &str = "attnscope.episode";

/// The per-step series FORMAT.md names, in display order, with whether each is 2-d.
const SERIES: [&str; 5] = ["proprio", "action", "action_features", "reward", "success"];

pub(crate) fn meta_value(a: &Attr) -> MetaValue {
    match a {
        Attr::Str(s) => MetaValue::Str(s.clone()),
        Attr::Int(i) => MetaValue::Int(*i),
        Attr::Float(f) => MetaValue::Float(*f),
        Attr::Bool(b) => MetaValue::Bool(*b),
        other => MetaValue::Other(other.to_string()),
    }
}

fn shape_of(tree: &dyn Tree, path: &str) -> Result<Option<(Vec<usize>, Dtype)>, EpisodeError> {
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

fn require_float(tree: &dyn Tree, path: &str, dtype: &Dtype) -> Result<(), EpisodeError> {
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

fn require_rank(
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

fn mismatch(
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
fn read_ints(tree: &dyn Tree, path: &str) -> Result<Vec<i64>, EpisodeError> {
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

fn strings_of_len(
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

fn read_tokens(tree: &dyn Tree) -> Result<Tokens, EpisodeError> {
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
        readout,
        mask,
    })
}

fn read_readout(tree: &dyn Tree, group: &str, n: usize) -> Result<usize, EpisodeError> {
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

/// The attention datasets of a layout, relative to `steps/attn` or `steps/grad/<target>`.
fn layout_parts(layout: &Layout) -> &'static [&'static str] {
    match layout {
        Layout::SelfAttn { .. } => &["self"],
        Layout::EncDec { .. } => &["encoder", "decoder", "cross"],
    }
}

/// Reads the layout from `steps/attn`, checking every size against the tokens.
fn read_layout(
    tree: &dyn Tree,
    tokens: &Tokens,
) -> Result<(Layout, usize, Option<DecoderTokens>), EpisodeError> {
    let file = tree.file();
    let n = tokens.len();
    if let Some((shape, dtype)) = shape_of(tree, "steps/attn/self")? {
        require_float(tree, "steps/attn/self", &dtype)?;
        require_rank(tree, "steps/attn/self", &shape, 5, "[T, L, H, N, N]")?;
        if shape[3] != shape[4] {
            return Err(EpisodeError::invalid(
                file,
                "dataset 'steps/attn/self'",
                "square attention [T, L, H, N, N]",
                format!("shape {shape:?}"),
            ));
        }
        if shape[3] != n {
            return Err(mismatch(
                tree,
                "steps/attn/self",
                &shape,
                "tokens/label",
                &[n],
                "N must equal the number of tokens",
            ));
        }
        let layout = Layout::SelfAttn {
            layers: shape[1],
            heads: shape[2],
            n,
        };
        return Ok((layout, shape[0], None));
    }
    let enc = shape_of(tree, "steps/attn/encoder")?;
    let dec = shape_of(tree, "steps/attn/decoder")?;
    let cross = shape_of(tree, "steps/attn/cross")?;
    match (enc, dec, cross) {
        (None, None, None) => Err(EpisodeError::missing(
            file,
            "dataset 'steps/attn/self' [T, L, H, N, N] (or, for an encoder-decoder model, \
             'steps/attn/encoder', 'steps/attn/decoder' and 'steps/attn/cross')",
        )),
        (Some((es, ed)), Some((ds, dd)), Some((cs, cd))) => {
            for (p, s, d, form) in [
                ("steps/attn/encoder", &es, &ed, "[T, Le, H, N, N]"),
                ("steps/attn/decoder", &ds, &dd, "[T, Ld, H, Q, Q]"),
                ("steps/attn/cross", &cs, &cd, "[T, Ld, H, Q, N]"),
            ] {
                require_float(tree, p, d)?;
                require_rank(tree, p, s, 5, form)?;
            }
            if es[3] != n || es[4] != n {
                return Err(mismatch(
                    tree,
                    "steps/attn/encoder",
                    &es,
                    "tokens/label",
                    &[n],
                    "encoder attention must be N x N over the tokens",
                ));
            }
            if ds[3] != ds[4] {
                return Err(EpisodeError::invalid(
                    file,
                    "dataset 'steps/attn/decoder'",
                    "square attention [T, Ld, H, Q, Q]",
                    format!("shape {ds:?}"),
                ));
            }
            let q = ds[3];
            if cs[1] != ds[1] || cs[3] != q || cs[4] != n {
                return Err(mismatch(
                    tree,
                    "steps/attn/cross",
                    &cs,
                    "steps/attn/decoder",
                    &ds,
                    "cross must be [T, Ld, H, Q, N]",
                ));
            }
            for (p, s) in [("steps/attn/decoder", &ds), ("steps/attn/cross", &cs)] {
                if s[0] != es[0] {
                    return Err(mismatch(
                        tree,
                        p,
                        s,
                        "steps/attn/encoder",
                        &es,
                        "T must agree",
                    ));
                }
                if s[2] != es[2] {
                    return Err(mismatch(
                        tree,
                        p,
                        s,
                        "steps/attn/encoder",
                        &es,
                        "H must agree",
                    ));
                }
            }
            if shape_of(tree, "tokens/decoder/label")?.is_none() {
                return Err(EpisodeError::missing(
                    file,
                    "dataset '/tokens/decoder/label' (string[Q]) for the decoder queries",
                ));
            }
            let label = tree.read_strings("tokens/decoder/label")?;
            if label.len() != q {
                return Err(mismatch(
                    tree,
                    "tokens/decoder/label",
                    &[label.len()],
                    "steps/attn/decoder",
                    &ds,
                    "one label per decoder query",
                ));
            }
            let readout = read_readout(tree, "tokens/decoder", q)?;
            let layout = Layout::EncDec {
                enc_layers: es[1],
                dec_layers: ds[1],
                heads: es[2],
                n,
                q,
            };
            Ok((layout, es[0], Some(DecoderTokens { label, readout })))
        }
        _ => Err(EpisodeError::missing(
            file,
            "part of the encoder-decoder attention: 'steps/attn/encoder', 'steps/attn/decoder' \
             and 'steps/attn/cross' go together",
        )),
    }
}

fn expected_shape(layout: &Layout, t: usize, part: &str) -> Vec<usize> {
    match *layout {
        Layout::SelfAttn { layers, heads, n } => vec![t, layers, heads, n, n],
        Layout::EncDec {
            enc_layers,
            dec_layers,
            heads,
            n,
            q,
        } => match part {
            "encoder" => vec![t, enc_layers, heads, n, n],
            "decoder" => vec![t, dec_layers, heads, q, q],
            _ => vec![t, dec_layers, heads, q, n],
        },
    }
}

fn read_targets(tree: &dyn Tree, layout: &Layout, t: usize) -> Result<Vec<Target>, EpisodeError> {
    let file = tree.file();
    match tree.node("steps/grad")? {
        Node::Absent => return Ok(Vec::new()),
        Node::Dataset { .. } => {
            return Err(EpisodeError::invalid(
                file,
                "'steps/grad'",
                "a group of targets",
                "a dataset",
            ))
        }
        Node::Group => {}
    }
    let members = tree.members("steps/grad")?;
    let names = match tree.attr("steps/grad", "targets")? {
        None => members.clone(),
        Some(a) => {
            let listed = a.as_strs().ok_or_else(|| {
                EpisodeError::invalid(
                    file,
                    "attr 'targets' of 'steps/grad'",
                    "string[]",
                    a.describe(),
                )
            })?;
            for name in &listed {
                if !members.contains(name) {
                    return Err(EpisodeError::missing(
                        file,
                        format!(
                            "group 'steps/grad/{name}' (listed in attr 'targets' of 'steps/grad')"
                        ),
                    ));
                }
            }
            // Listed first, in their order; any others after, by name.
            let mut names = listed.clone();
            names.extend(members.iter().filter(|m| !listed.contains(m)).cloned());
            names
        }
    };
    let mut targets = Vec::new();
    for name in names {
        let g = join("steps/grad", &name);
        if tree.node(&g)? != Node::Group {
            continue;
        }
        for part in layout_parts(layout) {
            let p = join(&g, part);
            let want = expected_shape(layout, t, part);
            match shape_of(tree, &p)? {
                None => {
                    return Err(EpisodeError::missing(
                        file,
                        format!("dataset '{p}' (the gradient of target '{name}', shape {want:?})"),
                    ))
                }
                Some((shape, dtype)) => {
                    require_float(tree, &p, &dtype)?;
                    if shape != want {
                        return Err(mismatch(
                            tree,
                            &p,
                            &shape,
                            &format!("steps/attn/{part}"),
                            &want,
                            "a gradient has the shape of its attention",
                        ));
                    }
                }
            }
        }
        let text = |attr: &str| -> Result<Option<String>, EpisodeError> {
            Ok(tree
                .attr(&g, attr)?
                .and_then(|a| a.as_str().map(str::to_string)))
        };
        targets.push(Target {
            description: text("description")?,
            warning: text("warning")?,
            name,
        });
    }
    Ok(targets)
}

fn check_t(
    tree: &dyn Tree,
    path: &str,
    shape: &[usize],
    t: usize,
    attn: &str,
    attn_shape: &[usize],
) -> Result<(), EpisodeError> {
    if shape.first() != Some(&t) {
        return Err(mismatch(
            tree,
            path,
            shape,
            attn,
            attn_shape,
            "every [T, ...] dataset has the same T",
        ));
    }
    Ok(())
}

/// What the source needs to read a step.
#[derive(Debug)]
pub struct FormatSource {
    tree: Arc<dyn Tree>,
    address: String,
    layout: Layout,
    n_tokens: Option<Vec<usize>>,
    token_mask: Option<ndarray::Array2<bool>>,
    targets: Vec<String>,
    cameras: Vec<Camera>,
    series: Vec<SeriesInfo>,
    precomputed: Vec<String>,
    spatial: Vec<SpatialMap>,
}

/// Parses an episode file's metadata and checks its sizes.
pub fn parse(tree: Arc<dyn Tree>, file_size: u64) -> Result<Episode, EpisodeError> {
    let tr: &dyn Tree = tree.as_ref();
    let file = tr.file().to_path_buf();
    // Root attrs.
    let format = tr.attr("", "format")?.ok_or_else(|| {
        EpisodeError::missing(&file, "root attr 'format' (\"attnscope.episode\")")
    })?;
    match format.as_str() {
        Some(FORMAT_NAME) => {}
        _ => {
            return Err(EpisodeError::WrongFormat {
                path: file,
                found: format.to_string(),
            })
        }
    }
    let version = tr
        .attr("", "format_version")?
        .ok_or_else(|| EpisodeError::missing(&file, "root attr 'format_version' (int)"))?;
    let version = version.as_int().ok_or_else(|| {
        EpisodeError::invalid(
            &file,
            "root attr 'format_version'",
            "an int",
            version.describe(),
        )
    })?;
    if version > FORMAT_VERSION {
        return Err(EpisodeError::NewerVersion {
            path: file,
            found: version,
            known: FORMAT_VERSION,
        });
    }
    if version < 1 {
        return Err(EpisodeError::invalid(
            &file,
            "root attr 'format_version'",
            "1",
            version.to_string(),
        ));
    }
    // /meta
    let meta = match tr.node("meta")? {
        Node::Group => tr
            .attrs("meta")?
            .iter()
            .map(|(k, v)| (k.clone(), meta_value(v)))
            .collect(),
        _ => Vec::new(),
    };
    let tokens = read_tokens(tr)?;
    match tr.node("steps")? {
        Node::Group => {}
        _ => return Err(EpisodeError::missing(&file, "group '/steps'")),
    }
    let (layout, t, decoder_tokens) = read_layout(tr, &tokens)?;
    let attn_name = match layout {
        Layout::SelfAttn { .. } => "steps/attn/self",
        Layout::EncDec { .. } => "steps/attn/encoder",
    };
    let attn_shape = expected_shape(&layout, t, layout_parts(&layout)[0]);
    // One step of attention and gradient, widened to f64, with room for the work.
    let step_elems: usize = layout_parts(&layout)
        .iter()
        .map(|p| expected_shape(&layout, 1, p).iter().product::<usize>())
        .sum();
    check_size(
        &file,
        "one step of attention and gradient",
        &[step_elems, 3],
        8,
    )?;
    let targets = read_targets(tr, &layout, t)?;

    let n = tokens.len();
    let n_tokens = match shape_of(tr, "steps/n_tokens")? {
        None => None,
        Some((shape, _)) => {
            require_rank(tr, "steps/n_tokens", &shape, 1, "[T]")?;
            check_t(tr, "steps/n_tokens", &shape, t, attn_name, &attn_shape)?;
            let v = read_ints(tr, "steps/n_tokens")?;
            let mut out = Vec::with_capacity(v.len());
            for (i, x) in v.into_iter().enumerate() {
                if x < 1 || x as usize > n {
                    return Err(EpisodeError::invalid(
                        &file,
                        format!("dataset 'steps/n_tokens' at step {i}"),
                        format!("a token count in 1..={n}"),
                        x.to_string(),
                    ));
                }
                out.push(x as usize);
            }
            Some(out)
        }
    };
    let token_mask = match shape_of(tr, "steps/token_mask")? {
        None => None,
        Some((shape, dtype)) => {
            let p = "steps/token_mask";
            require_rank(tr, p, &shape, 2, "[T, N]")?;
            check_t(tr, p, &shape, t, attn_name, &attn_shape)?;
            if shape[1] != n {
                return Err(mismatch(
                    tr,
                    p,
                    &shape,
                    "tokens/label",
                    &[n],
                    "a flag per token",
                ));
            }
            if !dtype.is_numeric() {
                return Err(EpisodeError::invalid(
                    &file,
                    format!("dataset '{p}'"),
                    "uint8 or bool flags",
                    dtype.describe(),
                ));
            }
            let v = tr.read_f64(p, Sel::All)?;
            let mut m = ndarray::Array2::from_elem((t, n), false);
            for ((i, j), x) in m.indexed_iter_mut() {
                *x = v[[i, j]] != 0.0;
            }
            for (i, row) in m.rows().into_iter().enumerate() {
                if !row.iter().any(|&x| x) {
                    return Err(EpisodeError::invalid(
                        &file,
                        format!("dataset '{p}' at step {i}"),
                        "at least one token present",
                        "none",
                    ));
                }
            }
            Some(m)
        }
    };
    let steps_t = match shape_of(tr, "steps/t")? {
        None => (0..t as i64).collect(),
        Some((shape, _)) => {
            require_rank(tr, "steps/t", &shape, 1, "[T]")?;
            check_t(tr, "steps/t", &shape, t, attn_name, &attn_shape)?;
            read_ints(tr, "steps/t")?
        }
    };
    // Series.
    let mut series: Vec<SeriesInfo> = Vec::new();
    let mut success = None;
    for name in SERIES.iter().chain(["action_chunk"].iter()) {
        let p = join("steps", name);
        let Some((shape, dtype)) = shape_of(tr, &p)? else {
            continue;
        };
        if !dtype.is_numeric() {
            return Err(EpisodeError::invalid(
                &file,
                format!("dataset '{p}'"),
                "numbers",
                dtype.describe(),
            ));
        }
        check_t(tr, &p, &shape, t, attn_name, &attn_shape)?;
        let max_rank = if *name == "action_chunk" { 3 } else { 2 };
        if shape.len() > max_rank {
            return Err(EpisodeError::invalid(
                &file,
                format!("dataset '{p}'"),
                format!("at most {max_rank} dimensions"),
                format!("shape {shape:?}"),
            ));
        }
        if *name == "success" {
            let v = tr.read_f64(&p, Sel::All)?;
            success = Some(v.iter().map(|&x| x != 0.0).collect::<Vec<bool>>());
        }
        let (rows, width) = if *name == "action_chunk" {
            (
                shape.get(1).copied().unwrap_or(1),
                shape.get(2).copied().unwrap_or(1),
            )
        } else {
            (1, shape.get(1).copied().unwrap_or(1))
        };
        let columns = match tr.attr(&p, "names")?.and_then(|a| a.as_strs()) {
            Some(c) if c.len() == width => c,
            Some(c) => {
                return Err(mismatch(
                    tr,
                    &format!("attr 'names' of '{p}'"),
                    &[c.len()],
                    &p,
                    &shape,
                    "one name per column",
                ))
            }
            // A chunk's columns are the executed action's, where those are named.
            None if *name == "action_chunk" => match series.iter().find(|s| s.name == "action") {
                Some(a) if a.width == width => a.columns.clone(),
                _ => (0..width).map(|i| format!("action[{i}]")).collect(),
            },
            None if width == 1 => vec![name.to_string()],
            None => (0..width).map(|i| format!("{name}[{i}]")).collect(),
        };
        series.push(SeriesInfo {
            name: name.to_string(),
            width,
            rows,
            columns,
        });
    }
    // Target values: `steps/target/<name>` [T], a series `target/<name>` each.
    if tr.node("steps/target")? == Node::Group {
        for name in tr.members("steps/target")? {
            let p = join("steps/target", &name);
            let Some((shape, dtype)) = shape_of(tr, &p)? else {
                continue;
            };
            require_float(tr, &p, &dtype)?;
            require_rank(tr, &p, &shape, 1, "[T]")?;
            check_t(tr, &p, &shape, t, attn_name, &attn_shape)?;
            series.push(SeriesInfo::plain(format!("target/{name}"), vec![name]));
        }
    }
    // Precomputed relevancy.
    let mut precomputed = Vec::new();
    if tr.node("steps/relevancy")? == Node::Group {
        for name in tr.members("steps/relevancy")? {
            let p = join("steps/relevancy", &name);
            let Some((shape, dtype)) = shape_of(tr, &p)? else {
                continue;
            };
            require_float(tr, &p, &dtype)?;
            check_t(tr, &p, &shape, t, attn_name, &attn_shape)?;
            let ok = match shape.len() {
                2 => shape[1] == n,
                3 => shape[1] == n && shape[2] == n,
                _ => false,
            };
            if !ok {
                return Err(mismatch(
                    tr,
                    &p,
                    &shape,
                    "tokens/label",
                    &[n],
                    "a precomputed relevancy is [T, N] or [T, N, N]",
                ));
            }
            precomputed.push(name);
        }
    }
    // Image-space maps: steps/spatial/<method>/<target>/<camera> [T, h, w].
    let mut spatial = Vec::new();
    if tr.node("steps/spatial")? == Node::Group {
        for method in tr.members("steps/spatial")? {
            let mg = join("steps/spatial", &method);
            if tr.node(&mg)? != Node::Group {
                continue;
            }
            for target in tr.members(&mg)? {
                let tg = join(&mg, &target);
                if tr.node(&tg)? != Node::Group {
                    continue;
                }
                for camera in tr.members(&tg)? {
                    let p = join(&tg, &camera);
                    let Some((shape, dtype)) = shape_of(tr, &p)? else {
                        continue;
                    };
                    require_float(tr, &p, &dtype)?;
                    require_rank(tr, &p, &shape, 3, "[T, h, w]")?;
                    check_t(tr, &p, &shape, t, attn_name, &attn_shape)?;
                    let module = tr
                        .attr(&p, "module")?
                        .and_then(|a| a.as_str().map(str::to_string));
                    spatial.push(SpatialMap {
                        method: method.clone(),
                        target: target.clone(),
                        camera,
                        height: shape[1],
                        width: shape[2],
                        module,
                    });
                }
            }
        }
    }
    let faithfulness = read_faithfulness(tr)?;
    // FiLM attribution: steps/film/<target>/share [T].
    let mut film = Vec::new();
    if tr.node("steps/film")? == Node::Group {
        for target in tr.members("steps/film")? {
            let p = join(&join("steps/film", &target), "share");
            if let Some((shape, dtype)) = shape_of(tr, &p)? {
                require_float(tr, &p, &dtype)?;
                check_t(tr, &p, &shape, t, attn_name, &attn_shape)?;
                film.push(target);
            }
        }
    }
    // Frames.
    let mut cameras = Vec::new();
    if tr.node("frames")? == Node::Group {
        for name in tr.members("frames")? {
            let p = join("frames", &name);
            let Some((shape, dtype)) = shape_of(tr, &p)? else {
                continue;
            };
            if dtype != Dtype::UInt(1) {
                return Err(EpisodeError::invalid(
                    &file,
                    format!("dataset '{p}'"),
                    "uint8 pixels",
                    dtype.describe(),
                ));
            }
            let channels = match shape.len() {
                3 => 1,
                4 if shape[3] == 3 => 3,
                4 if shape[3] == 1 => 1,
                _ => {
                    return Err(EpisodeError::invalid(
                        &file,
                        format!("dataset '{p}'"),
                        "[T, H, W, 3] or [T, H, W]",
                        format!("shape {shape:?}"),
                    ))
                }
            };
            check_t(tr, &p, &shape, t, attn_name, &attn_shape)?;
            let origin = read_origin(tr, &p)?;
            cameras.push(Camera {
                name,
                height: shape[1],
                width: shape[2],
                channels,
                origin,
            });
        }
    }
    let address = file.display().to_string();
    let source = FormatSource {
        tree: tree.clone(),
        address: address.clone(),
        layout,
        n_tokens: n_tokens.clone(),
        token_mask: token_mask.clone(),
        targets: targets.iter().map(|t| t.name.clone()).collect(),
        cameras: cameras.clone(),
        series: series.clone(),
        precomputed: precomputed.clone(),
        spatial: spatial.clone(),
    };
    Ok(Episode {
        path: file,
        address,
        kind: Kind::Episode,
        file_size,
        meta,
        tokens: Some(tokens),
        decoder_tokens,
        layout: Some(layout),
        targets,
        steps: t,
        t: steps_t,
        n_tokens,
        token_mask,
        series,
        cameras,
        precomputed,
        spatial,
        faithfulness,
        film,
        success,
        source: Arc::new(source),
    })
}

/// The faithfulness group's metadata (FORMAT.md `/faithfulness`); its arrays are read on
/// demand. `None` where the file has none.
fn read_faithfulness(tr: &dyn Tree) -> Result<Option<Faithfulness>, EpisodeError> {
    if tr.node("faithfulness")? != Node::Group {
        return Ok(None);
    }
    let g = "faithfulness";
    let strs = |path: &str, name: &str| -> Result<Vec<String>, EpisodeError> {
        Ok(tr
            .attr(path, name)?
            .and_then(|a| a.as_strs())
            .unwrap_or_default())
    };
    let num = |path: &str, name: &str| -> Result<f64, EpisodeError> {
        Ok(tr
            .attr(path, name)?
            .and_then(|a| a.as_f64())
            .unwrap_or(f64::NAN))
    };
    let targets = strs(g, "targets")?;
    let methods = strs(g, "methods")?;
    let mut f = Faithfulness {
        points: num(g, "points")? as usize,
        random_orders: num(g, "random_orders")?.max(0.0) as usize,
        policy: tr
            .attr(g, "policy")?
            .and_then(|a| a.as_str().map(str::to_string))
            .unwrap_or_default(),
        steps_evaluated: num(g, "steps_evaluated")?.max(0.0) as usize,
        action: tr
            .attr(g, "action")?
            .and_then(|a| a.as_str().map(|s| s == "yes"))
            .unwrap_or(false),
        ..Default::default()
    };
    for target in &targets {
        let tg = join(g, target);
        if tr.node(&tg)? != Node::Group {
            return Err(EpisodeError::missing(
                tr.file(),
                format!("group '{tg}' (listed in attr 'targets' of '/faithfulness')"),
            ));
        }
        f.ranking.push((target.clone(), strs(&tg, "ranking")?));
        let rg = join(&tg, "random");
        if tr.node(&rg)? == Node::Group {
            f.random.push((
                target.clone(),
                num(&rg, "area_mean")?,
                num(&rg, "area_std")?,
            ));
        }
        for key in &methods {
            let mg = join(&tg, key);
            if tr.node(&mg)? != Node::Group {
                continue;
            }
            let rank = tr.attr(&mg, "rank")?.and_then(|a| a.as_int());
            f.means.push(FaithMeans {
                target: target.clone(),
                key: key.clone(),
                deletion_area: num(&mg, "deletion_area")?,
                insertion_area: num(&mg, "insertion_area")?,
                gap: num(&mg, "gap")?,
                spearman: num(&mg, "spearman")?,
                top1: num(&mg, "top1")?,
                deletion_area_action: num(&mg, "deletion_area_action")?,
                insertion_area_action: num(&mg, "insertion_area_action")?,
                gap_action: num(&mg, "gap_action")?,
                rank,
            });
        }
    }
    f.targets = targets;
    f.methods = methods;
    Ok(Some(f))
}

/// A camera's `origin`; where the dataset has none, an `origin` attr on `/frames` applies to
/// every camera (how a pickle, whose arrays carry no attributes, says it).
pub(crate) fn read_origin(tree: &dyn Tree, path: &str) -> Result<Origin, EpisodeError> {
    let own = tree.attr(path, "origin")?;
    let own = match own {
        Some(a) => Some(a),
        None => match path.rsplit_once('/') {
            Some((parent, _)) => tree.attr(parent, "origin")?,
            None => None,
        },
    };
    match own {
        None => Ok(Origin::Upper),
        Some(a) => match a.as_str() {
            Some("upper") => Ok(Origin::Upper),
            Some("lower") => Ok(Origin::Lower),
            _ => Err(EpisodeError::invalid(
                tree.file(),
                format!("attr 'origin' of '{path}'"),
                "\"upper\" or \"lower\"",
                a.describe(),
            )),
        },
    }
}

fn to4(tree: &dyn Tree, path: &str, a: ArrayD<f64>) -> Result<Array4<f64>, EpisodeError> {
    let shape = a.shape().to_vec();
    a.into_dimensionality::<Ix4>().map_err(|_| {
        EpisodeError::invalid(
            tree.file(),
            format!("one step of '{path}'"),
            "[L, H, *, *]",
            format!("shape {shape:?}"),
        )
    })
}

/// Cuts padding: rows and columns at or past `n` along the axes given.
fn cut(a: Array4<f64>, rows: Option<usize>, cols: Option<usize>) -> Array4<f64> {
    let r = rows.unwrap_or(a.shape()[2]).min(a.shape()[2]);
    let c = cols.unwrap_or(a.shape()[3]).min(a.shape()[3]);
    if r == a.shape()[2] && c == a.shape()[3] {
        return a;
    }
    a.slice(ndarray::s![.., .., ..r, ..c]).to_owned()
}

/// Reads one frame and turns it upright: `[H, W, C]`.
pub(crate) fn read_frame_upright(
    tree: &dyn Tree,
    path: &str,
    camera: &str,
    step: usize,
    origin: Origin,
) -> Result<Frame, EpisodeError> {
    let a = tree.read_u8(path, Sel::Index(step))?;
    let shape = a.shape().to_vec();
    let a: Array3<u8> = match shape.len() {
        2 => a
            .into_shape_with_order((shape[0], shape[1], 1))
            .map_err(|e| EpisodeError::invalid(tree.file(), path, "[H, W]", e.to_string()))?,
        3 => a
            .into_dimensionality()
            .map_err(|e| EpisodeError::invalid(tree.file(), path, "[H, W, C]", e.to_string()))?,
        _ => {
            return Err(EpisodeError::invalid(
                tree.file(),
                format!("one frame of '{path}'"),
                "[H, W, 3] or [H, W]",
                format!("shape {shape:?}"),
            ))
        }
    };
    let pixels = match origin {
        Origin::Upper => a,
        Origin::Lower => {
            let mut a = a;
            a.invert_axis(Axis(0));
            a.as_standard_layout().to_owned()
        }
    };
    Ok(Frame {
        camera: camera.to_string(),
        step,
        pixels,
    })
}

/// Reads a [T], [T, D] or [T, K, D] series as [T, D] or [T, K * D].
pub(crate) fn read_series_2d(
    tree: &dyn Tree,
    path: &str,
    info: &SeriesInfo,
) -> Result<Series, EpisodeError> {
    let a = tree.read_f64(path, Sel::All)?;
    let shape = a.shape().to_vec();
    let t = shape.first().copied().unwrap_or(0);
    let data: Array2<f64> = a
        .into_shape_with_order((t, info.rows * info.width))
        .map_err(|e| EpisodeError::invalid(tree.file(), path, "[T, D]", e.to_string()))?;
    Ok(Series {
        info: info.clone(),
        data,
    })
}

impl FormatSource {
    fn read_attn(&self, base: &str, step: usize) -> Result<StepAttn, EpisodeError> {
        let tree = self.tree.as_ref();
        let nt = self.n_tokens.as_ref().map(|v| v[step]);
        let read = |part: &str| -> Result<Array4<f64>, EpisodeError> {
            let p = join(base, part);
            to4(tree, &p, tree.read_f64(&p, Sel::Index(step))?)
        };
        Ok(match self.layout {
            Layout::SelfAttn { .. } => StepAttn::SelfAttn(cut(read("self")?, nt, nt)),
            Layout::EncDec { .. } => StepAttn::EncDec {
                encoder: cut(read("encoder")?, nt, nt),
                decoder: read("decoder")?,
                cross: cut(read("cross")?, None, nt),
            },
        })
    }
}

impl FormatSource {
    /// The tokens `step` has, where `token_mask` says some are absent.
    fn present(&self, step: usize) -> Option<Vec<usize>> {
        self.token_mask.as_ref().and_then(|m| {
            let row = m.row(step);
            let idx: Vec<usize> = (0..row.len()).filter(|&i| row[i]).collect();
            (idx.len() < row.len()).then_some(idx)
        })
    }

    fn check_target(&self, name: &str) -> Result<(), EpisodeError> {
        if self.targets.iter().any(|t| t == name) {
            return Ok(());
        }
        Err(EpisodeError::not_found(
            &self.address,
            "target",
            name,
            self.targets.clone(),
        ))
    }
}

impl Source for FormatSource {
    fn read_steps(
        &self,
        steps: std::ops::Range<usize>,
        targets: &[&str],
    ) -> Result<StepBlock, EpisodeError> {
        let Layout::SelfAttn { layers, heads, n } = self.layout else {
            return read_steps_each(self, steps, targets);
        };
        for t in targets {
            self.check_target(t)?;
        }
        let tree = self.tree.as_ref();
        let shape = [layers, heads, n, n];
        let read = |p: &str| -> Result<Floats, EpisodeError> {
            let (data, got) = tree.read_floats(p, steps.clone())?;
            if !steps.is_empty() && got != shape {
                return Err(EpisodeError::invalid(
                    tree.file(),
                    format!("one step of '{p}'"),
                    format!("{shape:?}"),
                    format!("shape {got:?}"),
                ));
            }
            Ok(data)
        };
        let attn = read("steps/attn/self")?;
        let mut grads = targets
            .iter()
            .map(|t| read(&join(&join("steps/grad", t), "self")))
            .collect::<Result<Vec<_>, _>>()?;
        // One width for the step: a float64 tensor beside float32 ones widens them.
        let mut attn = attn;
        if matches!(attn, Floats::F64(_)) || grads.iter().any(|g| matches!(g, Floats::F64(_))) {
            attn = widen(attn);
            grads = grads.into_iter().map(widen).collect();
        }
        let n_tokens = match &self.n_tokens {
            Some(v) => v[steps.clone()].to_vec(),
            None => vec![n; steps.len()],
        };
        let present = steps.clone().map(|s| self.present(s)).collect();
        Ok(StepBlock {
            start: steps.start,
            n_tokens,
            present,
            data: BlockData::SelfAttn { shape, attn, grads },
        })
    }

    fn close(&self) {
        self.tree.close();
    }

    fn read_step(&self, step: usize, target: Option<&str>) -> Result<StepTensors, EpisodeError> {
        let attn = self.read_attn("steps/attn", step)?;
        let grad = match target {
            None => None,
            Some(name) => {
                if !self.targets.iter().any(|t| t == name) {
                    return Err(EpisodeError::not_found(
                        &self.address,
                        "target",
                        name,
                        self.targets.clone(),
                    ));
                }
                Some(self.read_attn(&join("steps/grad", name), step)?)
            }
        };
        let n_tokens = match (&self.n_tokens, self.layout) {
            (Some(v), _) => v[step],
            (None, Layout::SelfAttn { n, .. } | Layout::EncDec { n, .. }) => n,
        };
        let present = self.present(step);
        Ok(StepTensors {
            step,
            n_tokens,
            present,
            attn,
            grad,
        })
    }

    fn read_frame(&self, camera: &str, step: usize) -> Result<Frame, EpisodeError> {
        let cam = self
            .cameras
            .iter()
            .find(|c| c.name == camera)
            .ok_or_else(|| {
                EpisodeError::not_found(
                    &self.address,
                    "camera",
                    camera,
                    self.cameras.iter().map(|c| c.name.clone()).collect(),
                )
            })?;
        read_frame_upright(
            self.tree.as_ref(),
            &join("frames", camera),
            camera,
            step,
            cam.origin,
        )
    }

    fn read_series(&self, name: &str) -> Result<Series, EpisodeError> {
        let info = self.series.iter().find(|s| s.name == name).ok_or_else(|| {
            EpisodeError::not_found(
                &self.address,
                "series",
                name,
                self.series.iter().map(|s| s.name.clone()).collect(),
            )
        })?;
        read_series_2d(self.tree.as_ref(), &join("steps", name), info)
    }

    fn read_array(&self, path: &str) -> Result<ArrayD<f64>, EpisodeError> {
        match self.tree.node(path)? {
            Node::Dataset { .. } => self.tree.read_f64(path, Sel::All),
            _ => Err(EpisodeError::missing(
                self.tree.file(),
                format!("dataset '{path}'"),
            )),
        }
    }

    fn read_spatial(&self, map: &SpatialMap, step: usize) -> Result<Array2<f64>, EpisodeError> {
        if !self.spatial.contains(map) {
            return Err(EpisodeError::not_found(
                &self.address,
                "image-space map",
                &format!("{}/{}/{}", map.method, map.target, map.camera),
                self.spatial
                    .iter()
                    .map(|m| format!("{}/{}/{}", m.method, m.target, m.camera))
                    .collect(),
            ));
        }
        let p = join(
            &join(&join("steps/spatial", &map.method), &map.target),
            &map.camera,
        );
        let tree = self.tree.as_ref();
        let a = tree.read_f64(&p, Sel::Index(step))?;
        let mut a: Array2<f64> = a.into_dimensionality().map_err(|e| {
            EpisodeError::invalid(
                tree.file(),
                format!("one step of '{p}'"),
                "[h, w]",
                e.to_string(),
            )
        })?;
        // A map follows its frame's orientation: a camera stored upside down has its maps so.
        let lower = self
            .cameras
            .iter()
            .find(|c| c.name == map.camera)
            .is_some_and(|c| c.origin == Origin::Lower);
        if lower {
            a.invert_axis(Axis(0));
            a = a.as_standard_layout().to_owned();
        }
        Ok(a)
    }

    fn read_precomputed(&self, name: &str) -> Result<Precomputed, EpisodeError> {
        if !self.precomputed.iter().any(|p| p == name) {
            return Err(EpisodeError::not_found(
                &self.address,
                "precomputed relevancy",
                name,
                self.precomputed.clone(),
            ));
        }
        let data = self
            .tree
            .read_f64(&join("steps/relevancy", name), Sel::All)?;
        Ok(Precomputed {
            name: name.to_string(),
            data,
        })
    }
}

fn widen(f: Floats) -> Floats {
    match f {
        Floats::F32(v) => Floats::F64(v.into_iter().map(f64::from).collect()),
        f => f,
    }
}

/// Whether a path looks like an episode file by name (for catalogs).
pub fn is_candidate(path: &Path) -> bool {
    matches!(
        path.extension().and_then(|e| e.to_str()),
        Some("h5" | "hdf5" | "he5" | "pkl" | "pickle" | "p")
    )
}
