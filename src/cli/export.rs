//! `attnscope export`.

use std::io::IsTerminal;

use attnscope::analysis::Cache;
use attnscope::episode;
use attnscope::export::{self, ExportOptions, Progress};

use super::args::ExportArgs;
use super::{out, usage, valid_steps, Bar, Failure};

/// `A:B`, both ends included.
fn parse_range(s: &str) -> Option<(usize, usize)> {
    let (a, b) = s.split_once(':')?;
    let (a, b) = (a.trim().parse().ok()?, b.trim().parse().ok()?);
    (a <= b).then_some((a, b))
}

pub fn run(a: &ExportArgs) -> Result<u8, Failure> {
    let ep = episode::open_one(&a.file)?;
    let steps: Vec<usize> = if a.all_steps {
        (0..ep.steps).collect()
    } else if let Some(r) = &a.steps {
        let Some((lo, hi)) = parse_range(r) else {
            return Err(usage(format!(
                "--steps {r:?}: expected A:B with A <= B, e.g. 0:9 (both included; valid steps: {})",
                valid_steps(&ep)
            )));
        };
        (lo..=hi).collect()
    } else {
        vec![a.step.unwrap_or(0)]
    };
    let opts = ExportOptions {
        params: a.m.params(&ep)?,
        target: a.target.clone(),
        attention: a.attention().map_err(usage)?,
        norm: a.norm,
        format: a.format,
        ..Default::default()
    };
    let cache = Cache::new();
    let mut bar = Bar::new(std::io::stderr().is_terminal() && (steps.len() > 1 || ep.steps > 50));
    let written = export::export_steps(&ep, &cache, &opts, &steps, &a.out, &mut |p| match p {
        Progress::Timeline {
            target,
            done,
            total,
        } => bar.show(&format!("relevancy {target}"), done, total),
        Progress::Step { done, total } => bar.show("writing steps", done, total),
    });
    bar.done();
    let mut s = String::new();
    for p in written? {
        s += &format!("{}\n", p.display());
    }
    out(&s);
    Ok(0)
}
