//! The per-step datasets beside the attention: valid tokens, the token mask, the environment
//! step, the series, precomputed maps, image-space maps and the FiLM attribution. Each is
//! checked against the step axis the attention fixes.

use ndarray::Array2;

use crate::episode::tree::{join, Node, Sel, Tree};
use crate::episode::{EpisodeError, SeriesInfo, SpatialMap};

use super::checks::{mismatch, read_ints, require_float, require_rank, shape_of, StepAxis};

/// The per-step series FORMAT.md names, in display order.
const SERIES: [&str; 5] = ["proprio", "action", "action_features", "reward", "success"];

/// `steps/n_tokens` [T]: the valid tokens of each step, where they vary (padding past them).
pub(super) fn read_n_tokens(
    tr: &dyn Tree,
    axis: &StepAxis,
    n: usize,
) -> Result<Option<Vec<usize>>, EpisodeError> {
    let file = tr.file();
    Ok(match shape_of(tr, "steps/n_tokens")? {
        None => None,
        Some((shape, _)) => {
            require_rank(tr, "steps/n_tokens", &shape, 1, "[T]")?;
            axis.check(tr, "steps/n_tokens", &shape)?;
            let v = read_ints(tr, "steps/n_tokens")?;
            let mut out = Vec::with_capacity(v.len());
            for (i, x) in v.into_iter().enumerate() {
                if x < 1 || x as usize > n {
                    return Err(EpisodeError::invalid(
                        file,
                        format!("dataset 'steps/n_tokens' at step {i}"),
                        format!("a token count in 1..={n}"),
                        x.to_string(),
                    ));
                }
                out.push(x as usize);
            }
            Some(out)
        }
    })
}

/// `steps/token_mask` [T, N]: which tokens each step has, where some are absent.
pub(super) fn read_token_mask(
    tr: &dyn Tree,
    axis: &StepAxis,
    n: usize,
) -> Result<Option<Array2<bool>>, EpisodeError> {
    let file = tr.file();
    Ok(match shape_of(tr, "steps/token_mask")? {
        None => None,
        Some((shape, dtype)) => {
            let p = "steps/token_mask";
            require_rank(tr, p, &shape, 2, "[T, N]")?;
            axis.check(tr, p, &shape)?;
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
                    file,
                    format!("dataset '{p}'"),
                    "uint8 or bool flags",
                    dtype.describe(),
                ));
            }
            let v = tr.read_f64(p, Sel::All)?;
            let mut m = Array2::from_elem((axis.t, n), false);
            for ((i, j), x) in m.indexed_iter_mut() {
                *x = v[[i, j]] != 0.0;
            }
            for (i, row) in m.rows().into_iter().enumerate() {
                if !row.iter().any(|&x| x) {
                    return Err(EpisodeError::invalid(
                        file,
                        format!("dataset '{p}' at step {i}"),
                        "at least one token present",
                        "none",
                    ));
                }
            }
            Some(m)
        }
    })
}

/// `steps/t` [T]: the environment step of each step (by default the step itself).
pub(super) fn read_t(tr: &dyn Tree, axis: &StepAxis) -> Result<Vec<i64>, EpisodeError> {
    Ok(match shape_of(tr, "steps/t")? {
        None => (0..axis.t as i64).collect(),
        Some((shape, _)) => {
            require_rank(tr, "steps/t", &shape, 1, "[T]")?;
            axis.check(tr, "steps/t", &shape)?;
            read_ints(tr, "steps/t")?
        }
    })
}

/// The series beside the attention (`steps/proprio`, `action`, ...; `action_chunk` [T, K, D]),
/// with `steps/success` as flags, and the target values `steps/target/<name>` [T] as series
/// `target/<name>`.
pub(super) fn read_series(
    tr: &dyn Tree,
    axis: &StepAxis,
) -> Result<(Vec<SeriesInfo>, Option<Vec<bool>>), EpisodeError> {
    let file = tr.file();
    let mut series: Vec<SeriesInfo> = Vec::new();
    let mut success = None;
    for name in SERIES.iter().chain(["action_chunk"].iter()) {
        let p = join("steps", name);
        let Some((shape, dtype)) = shape_of(tr, &p)? else {
            continue;
        };
        if !dtype.is_numeric() {
            return Err(EpisodeError::invalid(
                file,
                format!("dataset '{p}'"),
                "numbers",
                dtype.describe(),
            ));
        }
        axis.check(tr, &p, &shape)?;
        let max_rank = if *name == "action_chunk" { 3 } else { 2 };
        if shape.len() > max_rank {
            return Err(EpisodeError::invalid(
                file,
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
            axis.check(tr, &p, &shape)?;
            series.push(SeriesInfo::plain(format!("target/{name}"), vec![name]));
        }
    }
    Ok((series, success))
}

/// `steps/relevancy/<name>` [T, N] or [T, N, N]: maps the file holds, by name.
pub(super) fn read_precomputed(
    tr: &dyn Tree,
    axis: &StepAxis,
    n: usize,
) -> Result<Vec<String>, EpisodeError> {
    let mut precomputed = Vec::new();
    if tr.node("steps/relevancy")? == Node::Group {
        for name in tr.members("steps/relevancy")? {
            let p = join("steps/relevancy", &name);
            let Some((shape, dtype)) = shape_of(tr, &p)? else {
                continue;
            };
            require_float(tr, &p, &dtype)?;
            axis.check(tr, &p, &shape)?;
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
    Ok(precomputed)
}

/// `steps/spatial/<method>/<target>/<camera>` [T, h, w]: image-space maps.
pub(super) fn read_spatial(
    tr: &dyn Tree,
    axis: &StepAxis,
) -> Result<Vec<SpatialMap>, EpisodeError> {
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
                    axis.check(tr, &p, &shape)?;
                    let module = tr
                        .attr(&p, "module")?
                        .and_then(|a| a.as_str().map(str::to_string));
                    let degenerate = tr
                        .attr(&p, "degenerate")?
                        .and_then(|a| a.as_str().map(str::to_string));
                    spatial.push(SpatialMap {
                        method: method.clone(),
                        target: target.clone(),
                        camera,
                        height: shape[1],
                        width: shape[2],
                        module,
                        degenerate,
                    });
                }
            }
        }
    }
    Ok(spatial)
}

/// `steps/film/<target>/share` [T]: the FiLM attribution's share of the language, per target.
pub(super) fn read_film(tr: &dyn Tree, axis: &StepAxis) -> Result<Vec<String>, EpisodeError> {
    let mut film = Vec::new();
    if tr.node("steps/film")? == Node::Group {
        for target in tr.members("steps/film")? {
            let p = join(&join("steps/film", &target), "share");
            if let Some((shape, dtype)) = shape_of(tr, &p)? {
                require_float(tr, &p, &dtype)?;
                axis.check(tr, &p, &shape)?;
                film.push(target);
            }
        }
    }
    Ok(film)
}
