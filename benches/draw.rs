//! Drawing a full 200×60 screen on a TestBackend (target: under 5 ms), and stepping through a
//! 600-step episode (update + draw per step).

#[path = "../tests/common/mod.rs"]
mod common;

use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use ratatui::backend::TestBackend;
use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::Terminal;

use attnscope::tui::{self, Action};
use common::harness::{app, keys, settle};
use common::{baku_episode, libero_demo};

fn draw_full_screen(c: &mut Criterion) {
    let mut a = app(vec![baku_episode(40)], 200, 60);
    keys(&mut a, "10<enter>");
    settle(&mut a);
    let mut term = Terminal::new(TestBackend::new(200, 60)).unwrap();
    c.bench_function("draw 200x60 inspect (TestBackend)", |b| {
        b.iter(|| {
            term.draw(|f| tui::draw(&a, f)).unwrap();
        })
    });
    let mut buf = Buffer::empty(Rect::new(0, 0, 200, 60));
    c.bench_function("draw 200x60 inspect (buffer only)", |b| {
        b.iter(|| tui::draw::draw_buffer(&a, buf.area, &mut buf))
    });
    let mut long = app(vec![baku_episode(600)], 200, 60);
    keys(&mut long, "300<enter>");
    settle(&mut long);
    c.bench_function("draw 200x60 inspect, 600 steps", |b| {
        b.iter(|| {
            term.draw(|f| tui::draw(&long, f)).unwrap();
        })
    });
    keys(&mut a, "c");
    settle(&mut a);
    c.bench_function("draw 200x60 compare", |b| {
        b.iter(|| {
            term.draw(|f| tui::draw(&a, f)).unwrap();
        })
    });
    let mut d = app(vec![libero_demo(600, 0)], 200, 60);
    settle(&mut d);
    c.bench_function("draw 200x60 libero demo", |b| {
        b.iter(|| {
            term.draw(|f| tui::draw(&d, f)).unwrap();
        })
    });
}

fn step_through(c: &mut Criterion) {
    // The timelines are computed once, off the UI thread; stepping then only draws.
    let t0 = Instant::now();
    let mut a = app(vec![baku_episode(600)], 200, 60);
    settle(&mut a);
    eprintln!(
        "two 600-step timelines (chefer, mean) computed and derived in {:?}",
        t0.elapsed()
    );
    let mut term = Terminal::new(TestBackend::new(200, 60)).unwrap();
    let mut g = c.benchmark_group("step through 600 steps");
    g.sample_size(10);
    g.measurement_time(Duration::from_secs(10));
    g.bench_function("update + draw, 600 steps", |b| {
        b.iter(|| {
            a.update(Action::First);
            for _ in 0..600 {
                a.update(Action::StepNext);
                a.pump();
                term.draw(|f| tui::draw(&a, f)).unwrap();
            }
        })
    });
    g.finish();
}

criterion_group!(benches, draw_full_screen, step_through);
criterion_main!(benches);
