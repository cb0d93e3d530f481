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
mod faithfulness;
mod frames;
mod source;
mod steps;
mod tokens;

use std::path::Path;
use std::sync::Arc;

use super::tree::{Attr, Node, Tree};
use super::{Episode, EpisodeError, Kind, MetaValue};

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
    let (layout, t, decoder_tokens) = read_layout(tr, &tokens)?;
    check_step_size(&file, &layout)?;
    let mut targets = read_targets(tr, &layout, t)?;
    if let Some(inc) = incomplete.as_mut() {
        if !inc.closed {
            completeness::recompute_warnings(tr, &mut targets, inc)?;
        }
    }
    let axis = StepAxis::of(&layout, t);
    let n = tokens.len();
    let n_tokens = steps::read_n_tokens(tr, &axis, n)?;
    let token_mask = steps::read_token_mask(tr, &axis, n)?;
    let steps_t = steps::read_t(tr, &axis)?;
    let (series, success) = steps::read_series(tr, &axis)?;
    let precomputed = steps::read_precomputed(tr, &axis, n)?;
    let spatial = steps::read_spatial(tr, &axis)?;
    let faithfulness = faithfulness::read_faithfulness(tr)?;
    let film = steps::read_film(tr, &axis)?;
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
        incomplete,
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
