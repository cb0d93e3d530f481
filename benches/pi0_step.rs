//! A step to the next in the inspector at π0 size (issue 22: target <= 50 ms), against the same
//! on a BAKU-size episode and against the floor (drawing the screen once, nothing changed).
//!
//!     cargo bench --bench pi0_step -- FILE.h5 [STEPS]
//!
//! FILE: a π0-size episode (the recorded LIBERO one of docs/LIBERO.md, or
//! benches/make_pi0_episode.py's, or make_pi0_reduced_set.py's). The app at 200x60 with
//! halfblock frames, its timelines computed first (both heatmaps), then for each step: the key
//! (`StepNext`) and the screen drawn (what the key costs on the UI thread: the frames of the new
//! step not there yet), then the worker's answers taken (its frames read, decoded and encoded)
//! and the screen drawn again (the step complete). Median and 90th percentile over the steps,
//! and each against the BAKU fixture's (tests/common: 5 tokens, 600 steps) and against one draw.

#[path = "../tests/common/mod.rs"]
mod common;

use std::time::{Duration, Instant};

use ratatui::backend::TestBackend;
use ratatui::Terminal;

use attnscope::tui::{self, Action, App};
use common::baku_episode;
use common::harness::{app, settle};

struct Figures {
    ui: Vec<Duration>,
    full: Vec<Duration>,
    draw: Vec<Duration>,
}

fn q(v: &[Duration], p: f64) -> f64 {
    let mut s: Vec<f64> = v.iter().map(|d| d.as_secs_f64() * 1e3).collect();
    s.sort_by(|a, b| a.total_cmp(b));
    s[((s.len() - 1) as f64 * p).round() as usize]
}

fn measure(a: &mut App, steps: usize) -> Figures {
    let mut term = Terminal::new(TestBackend::new(200, 60)).unwrap();
    let mut f = Figures {
        ui: Vec::new(),
        full: Vec::new(),
        draw: Vec::new(),
    };
    a.update(Action::First);
    settle(a);
    for _ in 0..steps {
        let t = Instant::now();
        term.draw(|fr| tui::draw(a, fr)).unwrap();
        f.draw.push(t.elapsed());
        let t = Instant::now();
        a.update(Action::StepNext);
        a.pump();
        term.draw(|fr| tui::draw(a, fr)).unwrap();
        f.ui.push(t.elapsed());
        settle(a);
        term.draw(|fr| tui::draw(a, fr)).unwrap();
        f.full.push(t.elapsed());
    }
    f
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let Some(file) = args.first() else {
        eprintln!("usage: cargo bench --bench pi0_step -- FILE.h5 [STEPS]");
        return;
    };
    let ep = attnscope::episode::open_one(file).unwrap_or_else(|e| panic!("{file}: {e}"));
    let steps = args
        .get(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(ep.steps.saturating_sub(1))
        .min(ep.steps.saturating_sub(1))
        .max(1);
    let n = ep.tokens.as_ref().map_or(0, |t| t.len());
    let t0 = Instant::now();
    let mut a = app(vec![ep], 200, 60);
    let opened = t0.elapsed();
    let pi0 = measure(&mut a, steps);
    let mut b = app(vec![baku_episode(600)], 200, 60);
    let baku = measure(&mut b, steps);
    println!(
        "{file}: N = {n}, {steps} steps; app made and its timelines computed in {:.0} ms",
        opened.as_secs_f64() * 1e3
    );
    println!(
        "{:<44} {:>12} {:>12} {:>12} {:>12}",
        "ms per step (median / p90)", "π0", "BAKU", "π0 / BAKU", "π0 / draw"
    );
    for (name, p, b) in [
        ("key + draw (UI thread)", &pi0.ui, &baku.ui),
        (
            "key + draw + frames + draw (step complete)",
            &pi0.full,
            &baku.full,
        ),
        ("one draw, nothing changed (floor)", &pi0.draw, &baku.draw),
    ] {
        println!(
            "{:<44} {:>5.1} / {:>4.1} {:>5.1} / {:>4.1} {:>11.1}x {:>11.1}x",
            name,
            q(p, 0.5),
            q(p, 0.9),
            q(b, 0.5),
            q(b, 0.9),
            q(p, 0.5) / q(b, 0.5),
            q(p, 0.5) / q(&pi0.draw, 0.5)
        );
    }
    println!("target (issue 22): a step to the next <= 50 ms");
}
