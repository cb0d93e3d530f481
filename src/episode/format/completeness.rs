//! Whether the recording finished (FORMAT.md, "Recordings that stopped"): for a file that may
//! not have (its `/meta` says so, or HDF5 had to open it in SWMR read mode or past its checks),
//! the steps it holds whole, and what it says of why it stops; the targets' warnings its writer
//! never wrote, worked out as the recorder works them out.

use super::super::checks::{target_warnings, TargetSteps};
use super::super::tree::{is_kept_axis, is_per_step, join, Node, OpenState, Sel, Tree};
use super::super::{EpisodeError, Incomplete, MetaValue, Target};
use super::meta_value;

/// Whether the recording finished (FORMAT.md, "Recordings that stopped"), and, for one that may
/// not have, the steps it holds whole: each per-step dataset's stored steps counted
/// ([`Tree::stored_steps`]), the least of them the episode's, every per-step dataset cut to it
/// ([`Tree::limit_steps`]). `None`: a finished recording (attr `complete` true, or absent in a
/// file closed as any other; the files of earlier recorders).
pub(super) fn read_completeness(
    tr: &dyn Tree,
    meta: &[(String, MetaValue)],
) -> Result<Option<Incomplete>, EpisodeError> {
    let file = tr.file();
    let get = |k: &str| meta.iter().find(|(n, _)| n == k).map(|(_, v)| v);
    let complete = match get("complete") {
        Some(MetaValue::Bool(b)) => Some(*b),
        Some(MetaValue::Int(i)) => Some(*i != 0),
        _ => None,
    };
    let stopped = match get("stopped") {
        Some(MetaValue::Str(s)) if !s.is_empty() => Some(s.clone()),
        _ => None,
    };
    let state = tr.open_state();
    let held = matches!(state, Some(OpenState::Swmr | OpenState::Salvaged));
    if complete != Some(false) && !held {
        return Ok(None);
    }
    // Every per-step dataset, and the steps each holds whole.
    let mut sets = Vec::new();
    per_step_datasets(tr, "steps", 0, &mut sets)?;
    per_step_datasets(tr, "frames", 0, &mut sets)?;
    let mut whole = usize::MAX;
    let mut longest: Option<(String, usize)> = None;
    // A reduced recording's full tensors and `steps/kept` run along its kept steps, not its
    // steps: the kept entries held whole, counted apart.
    let reduced = tr.node("steps/reduced")? == Node::Group;
    let mut kept_whole = usize::MAX;
    for p in &sets {
        let (extent, stored) = tr.stored_steps(p)?;
        if reduced && is_kept_axis(p) {
            kept_whole = kept_whole.min(stored);
            continue;
        }
        whole = whole.min(stored);
        if longest.as_ref().is_none_or(|(_, n)| extent > *n) {
            longest = Some((p.clone(), extent));
        }
    }
    let cut = tr.cut();
    let closed = complete == Some(true) || stopped.is_some();
    let root: Vec<(String, MetaValue)> = tr
        .attrs("")?
        .iter()
        .map(|(k, v)| (k.clone(), meta_value(v)))
        .collect();
    let inc = Incomplete {
        stopped,
        last_step: match get("last_step") {
            Some(MetaValue::Int(i)) => Some(*i),
            _ => None,
        },
        writer: super::super::writer::from_attrs(&root),
        partial: None,
        cut,
        warnings_recomputed: false,
        closed,
    };
    if whole == usize::MAX {
        // No per-step dataset: the layout's check says what is missing.
        return Ok(Some(inc));
    }
    if whole == 0 {
        return Err(EpisodeError::missing(
            file,
            format!(
                "any whole step: {}, before its first step was stored",
                inc.reason()
            ),
        ));
    }
    tr.limit_steps(whole);
    if kept_whole != usize::MAX {
        // The kept entries stored whole, and of those the ones of steps held whole (a kept
        // step's entry is written with its step, which may be the step in progress).
        tr.limit_kept(kept_whole);
        let k = match tr.node("steps/kept")? {
            Node::Dataset { .. } => super::checks::read_ints(tr, "steps/kept")?
                .iter()
                .take_while(|&&s| s >= 0 && (s as usize) < whole)
                .count(),
            _ => kept_whole,
        };
        tr.limit_kept(k);
    }
    let partial = longest.filter(|(_, n)| *n > whole);
    if complete == Some(true) && partial.is_none() && cut.is_none() {
        return Ok(None); // a writer that had closed it, and every step there
    }
    Ok(Some(Incomplete { partial, ..inc }))
}

/// The `[T, ...]` datasets below `group` (FORMAT.md's `/steps` and `/frames`), depth first.
fn per_step_datasets(
    tr: &dyn Tree,
    group: &str,
    depth: usize,
    out: &mut Vec<String>,
) -> Result<(), EpisodeError> {
    if depth > 8 || tr.node(group)? != Node::Group {
        return Ok(());
    }
    for name in tr.members(group)? {
        let p = join(group, &name);
        match tr.node(&p)? {
            Node::Group => per_step_datasets(tr, &p, depth + 1, out)?,
            Node::Dataset { shape, .. } if !shape.is_empty() && is_per_step(&p) => out.push(p),
            _ => {}
        }
    }
    Ok(())
}

/// The targets' two checks (`checks`), for a file whose writer never wrote them: on the stored
/// values (`steps/target/<name>`) and each step's gradient RMS (`steps/grad/<name>/rms`) of the
/// steps there are.
pub(super) fn recompute_warnings(
    tr: &dyn Tree,
    targets: &mut [Target],
    inc: &mut Incomplete,
) -> Result<(), EpisodeError> {
    if targets.is_empty() || targets.iter().any(|t| t.warning.is_some()) {
        return Ok(()); // none to check, or the writer's own
    }
    let read = |p: &str| -> Result<Option<Vec<f64>>, EpisodeError> {
        match tr.node(p)? {
            Node::Dataset { shape, dtype } if shape.len() == 1 && dtype.is_numeric() => {
                Ok(Some(tr.read_f64(p, Sel::All)?.iter().copied().collect()))
            }
            _ => Ok(None),
        }
    };
    let mut steps = Vec::new();
    for t in targets.iter() {
        steps.push(TargetSteps {
            name: t.name.clone(),
            values: read(&join("steps/target", &t.name))?,
            rms: read(&join(&join("steps/grad", &t.name), "rms"))?,
        });
    }
    for (name, msg) in target_warnings(&steps) {
        if let Some(t) = targets.iter_mut().find(|t| t.name == name) {
            t.warning = Some(msg);
        }
    }
    inc.warnings_recomputed = true;
    Ok(())
}
