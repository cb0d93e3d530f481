//! `steps/attn` and `steps/grad`: the layout of the attention (one stack, or an encoder-decoder's
//! three), every size checked against the tokens, and the targets whose gradients the file holds.

use std::path::Path;

use crate::episode::limits::check_size;
use crate::episode::tree::{join, Node, Tree};
use crate::episode::{DecoderTokens, EpisodeError, Layout, Target, Tokens};

use super::checks::{mismatch, require_float, require_rank, shape_of};
use super::tokens::read_readout;

/// The attention datasets of a layout, relative to `steps/attn` or `steps/grad/<target>`.
pub(super) fn layout_parts(layout: &Layout) -> &'static [&'static str] {
    match layout {
        Layout::SelfAttn { .. } => &["self"],
        Layout::EncDec { .. } => &["encoder", "decoder", "cross"],
    }
}

/// Reads the layout from `steps/attn`, checking every size against the tokens.
pub(super) fn read_layout(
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

/// That one step of attention and gradient, widened to f64, with room for the work, is within
/// the limits.
pub(super) fn check_step_size(file: &Path, layout: &Layout) -> Result<(), EpisodeError> {
    let step_elems: usize = layout_parts(layout)
        .iter()
        .map(|p| expected_shape(layout, 1, p).iter().product::<usize>())
        .sum();
    check_size(
        file,
        "one step of attention and gradient",
        &[step_elems, 3],
        8,
    )?;
    Ok(())
}

pub(super) fn expected_shape(layout: &Layout, t: usize, part: &str) -> Vec<usize> {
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

/// `full`: whether the file keeps gradients at all (a file of reduced rows alone names its
/// targets in `steps/grad/<target>` groups without them, or only in `steps/reduced`).
pub(super) fn read_targets(
    tree: &dyn Tree,
    layout: &Layout,
    t: usize,
    full: bool,
) -> Result<Vec<Target>, EpisodeError> {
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
        for part in layout_parts(layout).iter().filter(|_| full) {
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
