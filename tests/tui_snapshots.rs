//! Whole-screen snapshots on a TestBackend, with colours: the screen's text, a grid of style
//! letters and their legend (see `attnscope::tui::snapshot`). Plus per-cell colour assertions
//! on the heatmap against the numbers of `analysis`.

mod common;

use attnscope::analysis::{self, Normalisation};
use attnscope::relevancy::Params;
use attnscope::tui::app::App;
use attnscope::tui::layout::{self as heatmap, ColMode};
use attnscope::tui::{ColorDepth, Theme};
use common::harness::{app, app_with, draw, keys, screen, settle};
use common::{baku_episode, baku_episode_with, libero_demo};

/// The sizes people's terminals have (issue 13): every screen is snapshotted at each.
const SIZES: [(u16, u16); 3] = [(80, 24), (120, 40), (200, 60)];

fn snap(name: &str, a: &App) {
    let (w, h) = (a.area().width, a.area().height);
    insta::assert_snapshot!(format!("{name}_{w}x{h}"), screen(a));
}

#[test]
fn inspect_episode_with_attention() {
    for (w, h) in SIZES {
        let mut a = app(vec![baku_episode(40)], w, h);
        keys(&mut a, "L");
        settle(&mut a);
        snap("inspect", &a);
    }
}

#[test]
fn inspect_libero_demo_without_attention() {
    for (w, h) in SIZES {
        let mut a = app(vec![libero_demo(60, 3)], w, h);
        keys(&mut a, "35<enter>");
        settle(&mut a);
        snap("demo", &a);
    }
}

#[test]
fn browser() {
    for (w, h) in SIZES {
        let mut a = app(
            vec![baku_episode(40), libero_demo(60, 0), libero_demo(45, 1)],
            w,
            h,
        );
        keys(&mut a, "j");
        snap("browser", &a);
    }
}

#[test]
fn help() {
    for (w, h) in SIZES {
        let mut a = app(vec![baku_episode(40)], w, h);
        keys(&mut a, "?");
        snap("help", &a);
    }
}

#[test]
fn attention_view_and_grid() {
    for (w, h) in SIZES {
        let mut a = app(vec![baku_episode(40)], w, h);
        keys(&mut a, "5<enter>a]}");
        settle(&mut a);
        snap("attention", &a);
        keys(&mut a, "A");
        settle(&mut a);
        snap("grid", &a);
    }
}

#[test]
fn comparison_view() {
    for (w, h) in SIZES {
        let mut a = app(vec![baku_episode(40)], w, h);
        keys(&mut a, "20<enter>c");
        settle(&mut a);
        snap("compare", &a);
    }
}

#[test]
fn monochrome_theme_draws_glyphs() {
    let mut a = app_with(vec![baku_episode(40)], "mono", 120, 40);
    keys(&mut a, "L");
    settle(&mut a);
    snap("mono", &a);
}

#[test]
fn long_episode_fits_and_zooms() {
    // Issue 13: the whole episode by default (binned, the bin width said), z zooms and scrolls.
    let mut a = app(vec![baku_episode(600)], 120, 40);
    keys(&mut a, "300<enter>");
    settle(&mut a);
    let t = attnscope::tui::snapshot::text(&draw(&a));
    assert!(t.contains("fit ≤11/col · z: zoom"), "{t}");
    keys(&mut a, "z");
    let t = attnscope::tui::snapshot::text(&draw(&a));
    assert!(t.contains("· zoom ") && t.contains("/600 · z: fit"), "{t}");
}

#[test]
fn too_small_says_so() {
    let a = app(vec![baku_episode(40)], 60, 20);
    let t = attnscope::tui::snapshot::text(&draw(&a));
    assert!(t.contains("terminal too small: 60×20"), "{t}");
}

#[test]
fn invalid_steps_are_shown_as_such() {
    let mut a = app(vec![baku_episode_with(40, Some(7))], 120, 40);
    settle(&mut a);
    let buf = draw(&a);
    let t = attnscope::tui::snapshot::text(&buf);
    assert!(t.contains("× 1 invalid"), "{t}");
    let (_, r) = a.areas().heatmaps[0];
    let grid = heatmap::heatmap_grid(r);
    let cols = heatmap::columns(40, grid.width, a.step(), ColMode::Zoom);
    let x = grid.x + 7 * cols.cell_w;
    assert_eq!(buf[(x, grid.y)].symbol(), "×");
}

/// Every heatmap cell's colour is the theme's ramp at the value `analysis` computes.
#[test]
fn heatmap_cells_are_coloured_by_the_analysis_numbers() {
    for norm_key in ["", "n"] {
        let ep = baku_episode(40);
        let mut a = app(vec![ep.clone()], 200, 60);
        keys(&mut a, &format!("7<enter>{norm_key}"));
        settle(&mut a);
        let norm = if norm_key.is_empty() {
            Normalisation::PerStep
        } else {
            Normalisation::PerEpisode
        };
        let buf = draw(&a);
        for (ti, target) in ["action", "action_features"].iter().enumerate() {
            let tl = analysis::timeline(&ep, target, &Params::default(), |_, _| true)
                .unwrap()
                .unwrap();
            let (vals, _) = analysis::normalised(&tl, norm);
            let (_, r) = a.areas().heatmaps[ti];
            let grid = heatmap::heatmap_grid(r);
            let cols = heatmap::columns(40, grid.width, a.step(), ColMode::Zoom);
            assert_eq!(cols.count, 40);
            for s in 0..40 {
                for tok in 0..4 {
                    let x = grid.x + s as u16 * cols.cell_w;
                    let y = grid.y + tok as u16;
                    let want = a.theme().ramp_color(vals[[s, tok]]);
                    assert_eq!(
                        buf[(x, y)].bg,
                        want,
                        "{target} step {s} token {tok} ({norm:?})"
                    );
                }
            }
            // The cursor's column is marked inside the cells, their colour kept (issue 13).
            let x = grid.x + 7 * cols.cell_w;
            for tok in 0..4 {
                assert_eq!(buf[(x, grid.y + tok)].symbol(), "┃");
            }
            assert_ne!(buf[(grid.x, grid.y)].symbol(), "┃");
        }
    }
}

#[test]
fn monochrome_cells_are_glyphs_of_the_analysis_numbers() {
    let ep = baku_episode(40);
    let mut a = app_with(vec![ep.clone()], "mono", 120, 40);
    settle(&mut a);
    let buf = draw(&a);
    let tl = analysis::timeline(&ep, "action", &Params::default(), |_, _| true)
        .unwrap()
        .unwrap();
    let (vals, _) = analysis::normalised(&tl, Normalisation::PerStep);
    let (_, r) = a.areas().heatmaps[0];
    let grid = heatmap::heatmap_grid(r);
    let cols = heatmap::columns(40, grid.width, 0, ColMode::Zoom);
    for s in 0..40 {
        for tok in 0..4 {
            let x = grid.x + s as u16 * cols.cell_w;
            let c = &buf[(x, grid.y + tok as u16)];
            assert_eq!(
                c.symbol(),
                a.theme().ramp_glyph(vals[[s, tok]]).to_string(),
                "step {s} token {tok}"
            );
            assert_eq!(c.bg, ratatui::style::Color::Reset);
        }
    }
}

#[test]
fn colours_convert_in_one_place() {
    let t = Theme::builtin("viridis", ColorDepth::Ansi256).unwrap();
    assert!(matches!(
        t.ramp_color(0.5),
        ratatui::style::Color::Indexed(_)
    ));
    let t = Theme::builtin("viridis", ColorDepth::TrueColor).unwrap();
    assert_eq!(
        t.ramp_color(0.0),
        ratatui::style::Color::Rgb(0x44, 0x01, 0x54)
    );
    assert_eq!(
        t.ramp_color(1.0),
        ratatui::style::Color::Rgb(0xfd, 0xe7, 0x25)
    );
    let t = Theme::builtin("dark", ColorDepth::None).unwrap();
    assert!(t.glyph_mode(), "NO_COLOR draws the heatmap as glyphs");
    assert_eq!(t.ramp_color(0.7), ratatui::style::Color::Reset);
    assert_eq!(attnscope::tui::theme::to_ansi256(0, 0, 0), 16);
    assert_eq!(attnscope::tui::theme::to_ansi256(255, 255, 255), 231);
    assert_eq!(attnscope::tui::theme::to_ansi256(128, 128, 128), 244);
    assert_eq!(
        ColorDepth::from_vars(None, Some("truecolor")),
        ColorDepth::TrueColor
    );
    assert_eq!(ColorDepth::from_vars(None, None), ColorDepth::Ansi256);
    assert_eq!(
        ColorDepth::from_vars(Some("1"), Some("truecolor")),
        ColorDepth::None
    );
    for (name, _) in attnscope::tui::theme::BUILTIN {
        assert!(
            Theme::builtin(name, ColorDepth::TrueColor).is_some(),
            "{name}"
        );
    }
}

/// Any key at any point of a NaN-laden or empty episode draws without panicking.
#[test]
fn no_panic_on_odd_input() {
    let mut eps = vec![baku_episode_with(3, Some(1)), libero_demo(1, 0)];
    let mut empty = libero_demo(1, 9);
    empty.steps = 0;
    empty.t.clear();
    empty.success = Some(vec![]);
    eps.push(empty);
    let mut a = app(eps, 80, 24);
    for i in 0..3 {
        for seq in [
            "<enter>", "lLhHgG", "mmwwnze", "c", "<esc>", "a]]}}{{", "A", "<esc>", "o?", "<esc>",
            " ", "b",
        ] {
            keys(&mut a, seq);
            settle(&mut a);
            let _ = draw(&a);
        }
        keys(&mut a, &"j".repeat(i + 1));
    }
    for (w, h) in [(80, 24), (79, 23), (1, 1), (300, 90)] {
        a.on_resize(w, h);
        settle(&mut a);
        let _ = draw(&a);
    }
}

#[test]
fn many_tokens_are_grouped_expandable_and_patches_overlay_the_frame() {
    use attnscope::analysis::views::Rows;
    use attnscope::tui::state::FrameState;
    let mut a = app(vec![common::patch_episode(30)], 120, 40);
    keys(&mut a, "4<enter>");
    settle(&mut a);
    let d = a.heatmap("action", a.choice().params).expect("heat data");
    assert!(d.rows == Rows::Groups);
    assert_eq!(d.labels, ["lang", "agentview", "proprio", "action"]);
    let t = attnscope::tui::snapshot::text(&draw(&a));
    assert!(t.contains("grouped (e: expand)"), "{t}");
    snap("patches_grouped", &a);

    keys(&mut a, "e");
    settle(&mut a);
    let d = a.heatmap("action", a.choice().params).unwrap();
    assert!(d.rows != Rows::Groups);
    assert_eq!(d.labels.len(), 19);
    assert_eq!(d.labels[1], "av_00");

    let (_, cam) = a.areas().cameras[0].clone();
    let plain = draw(&a);
    assert!(matches!(
        a.frame_state("agentview", cam.width, cam.height),
        Some(FrameState::Ready(_))
    ));
    keys(&mut a, "o");
    assert!(a.inspect().overlay.on);
    assert_ne!(a.overlay_id(), 0);
    settle(&mut a);
    assert!(matches!(
        a.frame_state("agentview", cam.width, cam.height),
        Some(FrameState::Ready(_))
    ));
    let over = draw(&a);
    let differs = (cam.y..cam.bottom())
        .flat_map(|y| (cam.x..cam.right()).map(move |x| (x, y)))
        .any(|p| plain[p].fg != over[p].fg || plain[p].bg != over[p].bg);
    assert!(differs, "the overlay changes the frame's colours");
}

#[test]
fn overlay_needs_patch_tokens() {
    let mut a = app(vec![baku_episode(10)], 120, 40);
    keys(&mut a, "o");
    assert!(!a.inspect().overlay.on);
    assert!(a.status().unwrap_or("").contains("no image-patch tokens"));
}

/// The overlay the app lays over a frame is the figure's: the same patches, each the theme's
/// colour of the figure's value.
#[test]
fn the_apps_overlay_cells_are_the_figures_overlay() {
    use attnscope::export::{self, ExportOptions};
    let ep = common::patch_episode(30);
    let mut a = app(vec![ep.clone()], 120, 40);
    keys(&mut a, "4<enter>o");
    settle(&mut a);
    let tl = analysis::timeline(&ep, "action", &Params::default(), |_, _| true)
        .unwrap()
        .unwrap();
    let fig =
        export::frame_figure(&ep, "agentview", Some(&tl), &ExportOptions::default(), 4).unwrap();
    let want = fig.overlay.expect("the figure has an overlay");
    // What the frame job lays over the camera's frame at step 4.
    let got = a
        .overlay_spec()
        .expect("the app has an overlay")
        .resolve(&ep, "agentview", 4)
        .unwrap()
        .expect("the camera has patch tokens");
    assert_eq!(got.grid, want.dim());
    let finite = want.iter().filter(|v| v.is_finite()).count();
    assert!(finite > 0);
    assert_eq!(got.cells.len(), finite, "one cell per patch with a value");
    for ((r, c), rgb, alpha) in &got.cells {
        let v = want[[*r, *c]];
        assert_eq!(Some(*rgb), a.theme().ramp_rgb(v), "patch ({r}, {c}) = {v}");
        assert_eq!(
            *alpha as f64,
            attnscope::analysis::views::overlay::ALPHA as f32 as f64
        );
    }
}

#[test]
fn pair_view() {
    for (w, h) in SIZES {
        let mut b = baku_episode(30);
        b.address = "paired.h5".into();
        let mut a = app(vec![baku_episode(40), b], w, h);
        keys(&mut a, "<enter>12<enter>p");
        settle(&mut a);
        snap("pair", &a);
    }
}
