//! `attnscope export`.

use std::io::IsTerminal;

use attnscope::analysis::Cache;
use attnscope::episode;
use attnscope::export::animation::{self, AnimationFormat};
use attnscope::export::{self, ExportFormat, ExportOptions, FigureFormat, Progress};

use super::args::ExportArgs;
use super::{out, usage, valid_steps, Bar, Failure};

/// `A:B`, both ends included.
fn parse_range(s: &str) -> Option<(usize, usize)> {
    let (a, b) = s.split_once(':')?;
    let (a, b) = (a.trim().parse().ok()?, b.trim().parse().ok()?);
    (a <= b).then_some((a, b))
}

pub fn run(a: &ExportArgs) -> Result<u8, Failure> {
    let animation = match a.format {
        ExportFormat::Animation(f) => Some(f),
        ExportFormat::Figures(_) => None,
    };
    if animation == Some(AnimationFormat::Mp4) && animation::find_ffmpeg().is_none() {
        return Err(usage(animation::no_ffmpeg()));
    }
    let ep = episode::open_one(&a.file)?;
    let steps: Vec<usize> = if a.all_steps
        || (animation.is_some() && a.steps.is_none() && a.step.is_none())
    {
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
        format: match a.format {
            ExportFormat::Figures(f) => f,
            ExportFormat::Animation(_) => FigureFormat::Png,
        },
        frame_map: frame_map(&ep, a)?,
        ..Default::default()
    };
    let cache = Cache::new();
    let mut bar = Bar::new(std::io::stderr().is_terminal() && (steps.len() > 1 || ep.steps > 50));
    let what = if animation.is_some() {
        "drawing frames"
    } else {
        "writing steps"
    };
    let mut progress = |p: Progress| match p {
        Progress::Timeline {
            target,
            done,
            total,
        } => bar.show(&format!("relevancy {target}"), done, total),
        Progress::Step { done, total } => bar.show(what, done, total),
    };
    let written = match animation {
        Some(f) => {
            animation::export_animation(&ep, &cache, &opts, &steps, &a.out, f, a.fps, &mut progress)
                .map(|p| vec![p])
        }
        None => export::export_steps(&ep, &cache, &opts, &steps, &a.out, &mut progress),
    };
    bar.done();
    let mut s = String::new();
    for p in written? {
        s += &format!("{}\n", p.display());
    }
    out(&s);
    Ok(0)
}

/// `--frame-map`: `none`, the default (used where the file holds it), or a method the file holds
/// for some camera (else a usage error naming the ones it holds).
fn frame_map(ep: &attnscope::episode::Episode, a: &ExportArgs) -> Result<Option<String>, Failure> {
    let m = a.frame_map.as_str();
    if m == "none" {
        return Ok(None);
    }
    if m != attnscope::export::DEFAULT_FRAME_MAP && !ep.spatial.iter().any(|s| s.method == m) {
        let mut held: Vec<&str> = ep.spatial.iter().map(|s| s.method.as_str()).collect();
        held.sort_unstable();
        held.dedup();
        let held = if held.is_empty() {
            "it holds no image-space maps".to_string()
        } else {
            format!("it holds {}", held.join(", "))
        };
        return Err(usage(format!(
            "--frame-map {m:?}: {} has no image-space map by that method ({held}; or `none`)",
            ep.address
        )));
    }
    Ok(Some(m.to_string()))
}
