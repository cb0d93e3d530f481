//! `/faithfulness`: the metadata of the file's faithfulness evaluation (its arrays are read on
//! demand, by `analysis::faith`).

use crate::episode::tree::{join, Node, Tree};
use crate::episode::{EpisodeError, FaithMeans, Faithfulness};

/// The faithfulness group's metadata (FORMAT.md `/faithfulness`); its arrays are read on
/// demand. `None` where the file has none.
pub(super) fn read_faithfulness(tr: &dyn Tree) -> Result<Option<Faithfulness>, EpisodeError> {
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
