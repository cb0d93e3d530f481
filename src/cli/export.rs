//! `attnscope export`.

use std::io::IsTerminal;

use attnscope::analysis::request::{parse_head, Request, RequestError, Steps};
use attnscope::analysis::views::AttentionChoice;
use attnscope::analysis::Cache;
use attnscope::episode;
use attnscope::export::animation::{self, AnimationFormat};
use attnscope::export::{self, ExportFormat, ExportOptions, FigureFormat, Progress};

use super::args::ExportArgs;
use super::{choose_faith, out, usage, warn, Bar, Failure};

pub fn run(a: &ExportArgs) -> Result<u8, Failure> {
    let animation = match a.format {
        ExportFormat::Animation(f) => Some(f),
        ExportFormat::Figures(_) => None,
    };
    if animation == Some(AnimationFormat::Mp4) && animation::find_ffmpeg().is_none() {
        return Err(RequestError::NoFfmpeg.into());
    }
    let mut ep = episode::open_one(&a.file)?;
    let asked = a.strategy.is_some() || a.measure.is_some();
    if !choose_faith(&mut ep, a.strategy.as_deref(), a.measure.as_deref()).map_err(usage)? && asked
    {
        return Err(usage(format!(
            "{}: --strategy/--measure: no faithfulness group: {}",
            ep.address,
            attnscope::analysis::faith::NO_GROUP.trim_start_matches("no faithfulness group: ")
        )));
    }
    // An animation is of every step unless told otherwise; figures of step 0.
    let steps = if a.all_steps || (animation.is_some() && a.steps.is_none() && a.step.is_none()) {
        Steps::All
    } else if let Some(r) = &a.steps {
        Steps::Range(r.clone())
    } else {
        Steps::Listed(vec![a.step.unwrap_or(0)])
    };
    let attention = AttentionChoice {
        layer: a.m.layer,
        head: parse_head(&a.head)?,
    };
    let r = Request {
        steps,
        target: a.target.clone(),
        map: Some(a.m.asked()),
        gradient: true,
        attention: Some(attention),
        frame_map: Some(a.frame_map.clone()),
        ..Request::default()
    }
    .resolve(&ep)?;
    let opts = ExportOptions {
        params: r.params,
        target: a.target.clone(),
        attention,
        norm: a.norm,
        format: match a.format {
            ExportFormat::Figures(f) => f,
            ExportFormat::Animation(_) => FigureFormat::Png,
        },
        frame_map: r.frame_map.clone(),
        ..Default::default()
    };
    let steps = r.steps;
    let cache = Cache::new();
    let mut bar = Bar::new(std::io::stderr().is_terminal() && (steps.len() > 1 || ep.steps > 50));
    let what = if animation.is_some() {
        "drawing frames"
    } else {
        "writing steps"
    };
    // What the episode cannot serve, with the steps it was asked at (said after the files).
    let mut not_exported: Vec<(String, Vec<usize>)> = Vec::new();
    let mut progress = |p: Progress| match p {
        Progress::Timeline {
            target,
            done,
            total,
        } => bar.show(&format!("relevancy {target}"), done, total),
        Progress::Step { done, total } => bar.show(what, done, total),
        Progress::NotExported { step, what, .. } => match not_exported.last_mut() {
            Some((w, steps)) if *w == what => steps.push(step),
            _ => not_exported.push((what.to_string(), vec![step])),
        },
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
    for (what, steps) in &not_exported {
        let at = match steps.as_slice() {
            [s] => format!("step {s}"),
            [first, .., last] => format!("{} steps ({first} to {last})", steps.len()),
            [] => continue,
        };
        warn(&format!(
            "{}: not exported: {what} at {at}: {}",
            ep.address,
            ep.no_full_words(steps)
        ));
    }
    Ok(0)
}
