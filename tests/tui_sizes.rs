//! Every view drawn at every small size and around the minimum (TestBackend): no size panics,
//! below the minimum the app says it is too small, and the request/hit-testing side
//! (`on_resize`, a click) copes with the same sizes. The tmux tests check the real terminal;
//! this sweeps the sizes they cannot.

mod common;

use crossterm::event::{KeyModifiers, MouseButton, MouseEvent, MouseEventKind};
use ratatui::buffer::Buffer;
use ratatui::layout::Rect;

use attnscope::tui::layout::MIN_SIZE;
use attnscope::tui::{draw, App};
use common::harness::{app, keys, settle};
use common::{baku_episode, libero_demo, patch_episode};

fn sizes() -> Vec<(u16, u16)> {
    let mut out = vec![];
    for w in 0..=130 {
        for h in [0, 1, 2, 3, 5, 12, 23, 24, 25, 40] {
            out.push((w, h));
        }
    }
    for h in 0..=45 {
        for w in [0, 1, 2, 3, 10, 40, 79, 80, 81, 120] {
            out.push((w, h));
        }
    }
    out
}

fn sweep(a: &mut App, what: &str) {
    for (w, h) in sizes() {
        a.on_resize(w, h);
        let area = Rect::new(0, 0, w, h);
        let mut buf = Buffer::empty(area);
        draw::draw_buffer(a, area, &mut buf);
        let text: String = buf.content().iter().map(|c| c.symbol()).collect();
        if (w < MIN_SIZE.0 || h < MIN_SIZE.1) && w >= 9 && h >= 1 {
            assert!(text.contains("too small"), "{what} at {w}×{h}: {text:?}");
        }
        // A click anywhere the screen has, the corners included.
        for (x, y) in [
            (0, 0),
            (w.saturating_sub(1), h.saturating_sub(1)),
            (w / 2, h / 2),
        ] {
            a.on_mouse(MouseEvent {
                kind: MouseEventKind::Down(MouseButton::Left),
                column: x,
                row: y,
                modifiers: KeyModifiers::NONE,
            });
        }
    }
}

#[test]
fn every_view_draws_at_every_small_size() {
    for (name, eps) in [
        ("baku", vec![baku_episode(40)]),
        ("patches", vec![patch_episode(12)]),
        ("libero demo", vec![libero_demo(20, 0)]),
        ("two episodes", vec![baku_episode(8), libero_demo(8, 1)]),
    ] {
        let mut a = app(eps, 120, 40);
        for (view, seq) in [
            ("first view", ""),
            ("compare", "c"),
            ("attention", "<esc>a"),
            ("grid", "<esc>A"),
            ("help", "<esc>?"),
            ("browser", "?b"),
            ("overlay, expanded, binned", "<enter>oez"),
        ] {
            keys(&mut a, seq);
            settle(&mut a);
            sweep(&mut a, &format!("{name}, {view}"));
        }
    }
}
