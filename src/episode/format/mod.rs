//! The episode format of FORMAT.md, read over a [`Tree`]: the same rules for HDF5 files and
//! decoded pickles. [`parse`] reads metadata only and checks that every size agrees; the
//! returned episode's [`FormatSource`] reads one step, frame or series on demand.
//!
//! One file per part of the format: [`checks`] (shapes, types, the step axis), `tokens`,
//! `attention` (layout and targets), `steps` (the per-step datasets beside the attention),
//! `frames`, `faithfulness`, `completeness` (whether the recording finished; the steps a file
//! that did not holds whole), and `source` (reading on demand).

mod attention;
mod checks;
mod completeness;
pub mod faithfulness;
mod frames;
mod reduced;
mod source;
mod steps;
mod tokens;

use std::path::Path;
use std::sync::Arc;

use super::tree::{Attr, Node, Tree};
use super::{Episode, EpisodeError, Kind, Layout, MetaValue};

pub(crate) use frames::read_frame_upright;
pub(crate) use source::read_series_2d;
pub use source::FormatSource;

use attention::{check_step_size, read_layout, read_targets};
use checks::StepAxis;

/// The newest `format_version` this reader knows.
pub const FORMAT_VERSION: i64 = 1;
/// The root attr `format` of an episode file.
pub const FORMAT_NAME: &str = "attnscope.episode";

/// A metadata attr as the episode keeps it.
pub(crate) fn meta_value(a: &Attr) -> MetaValue {
    match a {
        Attr::Str(s) => MetaValue::Str(s.clone()),
        Attr::Int(i) => MetaValue::Int(*i),
        Attr::Float(f) => MetaValue::Float(*f),
        Attr::Bool(b) => MetaValue::Bool(*b),
        other => MetaValue::Other(other.to_string()),
    }
}

/// The root attrs: `format` is FORMAT.md's, `format_version` one this reader knows.
fn check_root(tr: &dyn Tree) -> Result<(), EpisodeError> {
    let file = tr.file().to_path_buf();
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
    Ok(())
}

/// `/meta`'s attrs, in file order.
fn read_meta(tr: &dyn Tree) -> Result<Vec<(String, MetaValue)>, EpisodeError> {
    Ok(match tr.node("meta")? {
        Node::Group => tr
            .attrs("meta")?
            .iter()
            .map(|(k, v)| (k.clone(), meta_value(v)))
            .collect(),
        _ => Vec::new(),
    })
}

/// Parses an episode file's metadata and checks its sizes: each part of the format in turn, in
/// the order the checks are reported.
pub fn parse(tree: Arc<dyn Tree>, file_size: u64) -> Result<Episode, EpisodeError> {
    let tr: &dyn Tree = tree.as_ref();
    let file = tr.file().to_path_buf();
    check_root(tr)?;
    let meta = read_meta(tr)?;
    let tokens = tokens::read_tokens(tr)?;
    match tr.node("steps")? {
        Node::Group => {}
        _ => return Err(EpisodeError::missing(&file, "group '/steps'")),
    }
    let mut incomplete = completeness::read_completeness(tr, &meta)?;
    let n = tokens.len();
    // A reduced recording (FORMAT.md `steps/reduced`) may keep no full tensors, or some steps'
    // (`steps/kept`): the steps are then its T, and the full tensors hold one entry per kept step.
    let reduced = reduced::read_reduced(&tree, n)?;
    let (layout, entries, decoder_tokens) = match (read_layout(tr, &tokens), &reduced) {
        (Ok((l, e, d)), _) => (l, Some(e), d),
        (Err(EpisodeError::Missing { .. }), Some((r, _))) => (reduced::layout_of(r, n), None, None),
        (Err(e), _) => return Err(e),
    };
    // One step's full tensors must fit in memory where the file holds them; a reduced file
    // without them never reads a whole step (its rows are checked as they are read).
    if entries.is_some() {
        check_step_size(&file, &layout)?;
    }
    let (t, kept, axis) = match (&reduced, entries) {
        (Some((r, t)), entries) => {
            if let Layout::SelfAttn { layers, heads, .. } = layout {
                if (layers, heads) != (r.layers, r.heads) {
                    return Err(EpisodeError::invalid(
                        &file,
                        "attrs 'layers' and 'heads' of 'steps/reduced'",
                        format!("{layers} and {heads}, as 'steps/attn/self' has them"),
                        format!("{} and {}", r.layers, r.heads),
                    ));
                }
            }
            let kept = match (reduced::read_kept(tr, *t, entries)?, entries) {
                (Some(k), _) => Some(k),
                (None, None) => Some(Vec::new()),
                (None, Some(e)) if e == *t => None,
                (None, Some(e)) => {
                    return Err(EpisodeError::invalid(
                        &file,
                        "dataset 'steps/attn/self'",
                        format!(
                            "{t} steps, as 'steps/reduced' has (or 'steps/kept' listing its steps)"
                        ),
                        format!("{e} steps"),
                    ))
                }
            };
            (*t, kept, StepAxis::named(*t, "steps/reduced", vec![*t]))
        }
        (None, Some(e)) => {
            if tr.node("steps/kept")? != Node::Absent {
                return Err(EpisodeError::missing(
                    &file,
                    "group 'steps/reduced' ('steps/kept' lists the steps that keep full tensors \
                     beside a reduced recording)",
                ));
            }
            (e, None, StepAxis::of(&layout, e))
        }
        (None, None) => unreachable!("a layout without attention comes from steps/reduced"),
    };
    let full = entries.is_some();
    let mut targets = read_targets(tr, &layout, entries.unwrap_or(0), full)?;
    if let Some(inc) = incomplete.as_mut() {
        if !inc.closed {
            completeness::recompute_warnings(tr, &mut targets, inc)?;
        }
    }
    if let Some((r, _)) = &reduced {
        for name in &r.targets {
            if !targets.iter().any(|x| &x.name == name) {
                targets.push(crate::episode::Target {
                    name: name.clone(),
                    description: None,
                    warning: None,
                });
            }
        }
    }
    let n_tokens = steps::read_n_tokens(tr, &axis, n)?;
    let token_mask = steps::read_token_mask(tr, &axis, n)?;
    let steps_t = steps::read_t(tr, &axis)?;
    let (series, success) = steps::read_series(tr, &axis)?;
    let precomputed = steps::read_precomputed(tr, &axis, n)?;
    let spatial = steps::read_spatial(tr, &axis)?;
    let faithfulness = faithfulness::read_faithfulness(tr)?;
    let film = steps::read_film(tr, &axis)?;
    let layer_tokens = faithfulness::read_layer_tokens(tr, t, n)?;
    let attributions = faithfulness::read_attributions(tr, t, n)?;
    let cameras = frames::read_cameras(tr, &axis)?;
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
        kept: kept.clone(),
        full,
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
        layer_tokens,
        attributions,
        success,
        incomplete,
        reduced: reduced.map(|(r, _)| r),
        kept,
        source: Arc::new(source),
    })
}

/// Whether a path looks like an episode file by name (for catalogs).
pub fn is_candidate(path: &Path) -> bool {
    matches!(
        path.extension().and_then(|e| e.to_str()),
        Some("h5" | "hdf5" | "he5" | "pkl" | "pickle" | "p")
    )
}
