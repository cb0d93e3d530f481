//! The app's update logic: key sequences in, state (step, method, focus, view) out.

mod common;

use attnscope::analysis::Normalisation;
use attnscope::relevancy::{Heads, Method};
use attnscope::tui::keymap::Keymap;
use attnscope::tui::layout::ColMode;
use attnscope::tui::screens::browser::SuccessFilter;
use attnscope::tui::state::{Panel, Screen};
use attnscope::tui::Action;
use common::harness::{app, keys};
use common::{baku_episode, libero_demo};

#[test]
fn stepping_keys_move_the_cursor_and_stay_in_range() {
    let mut a = app(vec![baku_episode(40)], 120, 40);
    assert_eq!(a.screen(), Screen::Inspect);
    assert_eq!(a.step(), 0);
    keys(&mut a, "<right>l");
    assert_eq!(a.step(), 2);
    keys(&mut a, "h");
    assert_eq!(a.step(), 1);
    keys(&mut a, "L");
    assert_eq!(a.step(), 11);
    keys(&mut a, "<pgdn><pgdn>");
    assert_eq!(a.step(), 31);
    keys(&mut a, "H<pgup>");
    assert_eq!(a.step(), 11);
    keys(&mut a, "G");
    assert_eq!(a.step(), 39);
    keys(&mut a, "l<right>L");
    assert_eq!(a.step(), 39, "never past the last step");
    keys(&mut a, "g");
    assert_eq!(a.step(), 0);
    keys(&mut a, "<left>h<pgup>");
    assert_eq!(a.step(), 0, "never before the first");
    keys(&mut a, "<end>");
    assert_eq!(a.step(), 39);
    keys(&mut a, "<home>");
    assert_eq!(a.step(), 0);
}

#[test]
fn digits_then_enter_jump() {
    let mut a = app(vec![baku_episode(40)], 120, 40);
    keys(&mut a, "25");
    assert_eq!(a.playback().jump, "25");
    assert_eq!(a.step(), 0);
    keys(&mut a, "<enter>");
    assert_eq!(a.step(), 25);
    assert!(a.playback().jump.is_empty());
    keys(&mut a, "999<enter>");
    assert_eq!(a.step(), 39, "a jump past the end lands on the last step");
    keys(&mut a, "12<esc>");
    assert_eq!(a.step(), 39, "esc cancels a jump");
    assert!(!a.should_quit(), "esc with a pending jump does not quit");
    keys(&mut a, "7<backspace>3<enter>");
    assert_eq!(a.step(), 3);
}

#[test]
fn method_heads_norm_and_columns_switch() {
    let mut a = app(vec![baku_episode(40)], 120, 40);
    assert_eq!(a.choice().params.method, Method::Chefer);
    keys(&mut a, "m");
    assert_eq!(a.choice().params.method, Method::Raw);
    keys(&mut a, "mmm");
    assert_eq!(a.choice().params.method, Method::GradCam);
    keys(&mut a, "m");
    assert_eq!(a.choice().params.method, Method::GradSam);
    keys(&mut a, "m");
    assert_eq!(
        a.choice().params.method,
        Method::Chefer,
        "the methods cycle"
    );
    keys(&mut a, "M");
    assert_eq!(a.choice().params.method, Method::GradSam);
    keys(&mut a, "w");
    assert_eq!(a.choice().params.heads, Heads::GradNorm);
    keys(&mut a, "ww");
    assert_eq!(a.choice().params.heads, Heads::Mean);
    keys(&mut a, "n");
    assert_eq!(a.choice().norm, Normalisation::PerEpisode);
    keys(&mut a, "n");
    assert_eq!(a.choice().norm, Normalisation::PerStep);
    keys(&mut a, "z");
    assert_eq!(a.choice().columns, ColMode::Zoom);
    keys(&mut a, "e");
    assert!(a.choice().every_token);
}

#[test]
fn focus_cycles_with_tab() {
    let mut a = app(vec![baku_episode(40)], 120, 40);
    assert_eq!(a.focus(), Panel::Heatmap(0));
    keys(&mut a, "<tab>");
    assert_eq!(a.focus(), Panel::Heatmap(1));
    keys(&mut a, "<tab><tab>");
    assert_eq!(a.focus(), Panel::Cameras);
    keys(&mut a, "<backtab><backtab><backtab>");
    assert_eq!(a.focus(), Panel::Heatmap(0));
    keys(&mut a, "<backtab>");
    assert_eq!(a.focus(), Panel::Scrubber);
}

#[test]
fn views_open_and_esc_goes_back_and_never_quits() {
    let mut a = app(vec![baku_episode(40)], 120, 40);
    keys(&mut a, "c");
    assert_eq!(a.screen(), Screen::Compare);
    keys(&mut a, "<esc>");
    assert_eq!(a.screen(), Screen::Inspect);
    keys(&mut a, "a");
    assert_eq!(a.screen(), Screen::Attention);
    keys(&mut a, "]]]");
    assert_eq!(a.attention_layer(), 1, "two layers: stops at the last");
    keys(&mut a, "}");
    assert_eq!(a.attention().choice.head, Some(0));
    keys(&mut a, "}}");
    assert_eq!(
        a.attention().choice.head,
        None,
        "after the last head comes the mean"
    );
    keys(&mut a, "{");
    assert_eq!(a.attention().choice.head, Some(1));
    keys(&mut a, "A");
    assert_eq!(a.screen(), Screen::Grid);
    keys(&mut a, "<esc>");
    assert_eq!(a.screen(), Screen::Inspect);
    keys(&mut a, "?");
    assert!(a.help().open);
    keys(&mut a, "<esc>");
    assert!(!a.help().open);
    assert!(!a.should_quit());
    // Issue 13: esc at the top does not quit (a second esc lost your place); q does.
    keys(&mut a, "<esc><esc>");
    assert!(!a.should_quit());
    assert!(a.status().unwrap_or("").contains("q quits"));
    keys(&mut a, "q");
    assert!(a.should_quit());
}

#[test]
fn q_quits_from_anywhere_but_closes_the_help() {
    for seq in ["q", "cq", "aq", "bq", "?qq"] {
        let mut a = app(vec![baku_episode(40)], 120, 40);
        keys(&mut a, seq);
        assert!(a.should_quit(), "{seq}");
    }
    let mut a = app(vec![baku_episode(40)], 120, 40);
    keys(&mut a, "?q");
    assert!(
        !a.should_quit() && !a.help().open,
        "q inside the help closes it"
    );
    let mut a = app(vec![baku_episode(40)], 120, 40);
    keys(&mut a, "?");
    a.on_key(crossterm::event::KeyEvent::new(
        crossterm::event::KeyCode::Char('c'),
        crossterm::event::KeyModifiers::CONTROL,
    ));
    assert!(a.should_quit(), "ctrl-c quits from the help");
}

#[test]
fn browser_filters_and_opens() {
    let mut a = app(
        vec![baku_episode(40), libero_demo(30, 0), libero_demo(50, 1)],
        120,
        40,
    );
    assert_eq!(
        a.screen(),
        Screen::Browser,
        "several entries start in the browser"
    );
    assert_eq!(a.browser().visible, vec![0, 1, 2]);
    keys(&mut a, "j");
    assert_eq!(a.browser().selected, 1);
    keys(&mut a, "jjj");
    assert_eq!(a.browser().selected, 2);
    keys(&mut a, "/demo_1<enter>");
    assert_eq!(a.browser().filter, "demo_1");
    assert_eq!(a.browser().visible, vec![2]);
    assert_eq!(a.browser().selected, 0);
    keys(&mut a, "<esc>");
    assert!(a.browser().filter.is_empty(), "esc clears the filter");
    assert_eq!(a.browser().visible.len(), 3);
    keys(&mut a, "f");
    assert_eq!(a.browser().success, SuccessFilter::Success);
    assert_eq!(
        a.browser().visible,
        vec![0, 1, 2],
        "every synthetic episode succeeds"
    );
    keys(&mut a, "ff");
    assert_eq!(a.browser().success, SuccessFilter::All);
    keys(&mut a, "k<enter>");
    assert_eq!(a.screen(), Screen::Inspect);
    assert_eq!(a.current(), Some(0));
    keys(&mut a, "b");
    assert_eq!(a.screen(), Screen::Browser);
    keys(&mut a, "j<enter>");
    assert_eq!(a.current(), Some(1));
    assert_eq!(a.step(), 0);
}

#[test]
fn demo_without_attention_refuses_attention_views() {
    let mut a = app(vec![libero_demo(30, 0)], 120, 40);
    keys(&mut a, "a");
    assert_eq!(a.screen(), Screen::Inspect);
    assert!(a.status().unwrap_or("").contains("no attention"));
    keys(&mut a, "l");
    assert_eq!(a.step(), 1);
    keys(&mut a, "mo");
    assert!(!a.should_quit());
}

#[test]
fn play_advances_with_time_and_stops_at_the_end() {
    use std::time::{Duration, Instant};
    let mut a = app(vec![baku_episode(40)], 120, 40);
    keys(&mut a, " ");
    assert!(a.playing());
    let t0 = Instant::now();
    a.tick(t0);
    a.tick(t0 + Duration::from_millis(1000));
    assert_eq!(a.step(), 10, "10 steps per second by default");
    keys(&mut a, "+");
    a.tick(t0 + Duration::from_millis(1100));
    a.tick(t0 + Duration::from_secs(60));
    assert_eq!(a.step(), 39);
    assert!(!a.playing(), "stops at the end");
    keys(&mut a, " ");
    assert!(a.playing());
    assert_eq!(a.step(), 0, "play at the end starts over");
    keys(&mut a, "l");
    assert!(!a.playing(), "stepping pauses");
}

/// The app over a 40-step BAKU episode at 120 x 40 with these callbacks.
fn app_with(
    opener: Box<dyn attnscope::tui::Opener>,
    saver: Box<dyn attnscope::tui::Saver>,
) -> attnscope::tui::App {
    let theme =
        attnscope::tui::Theme::builtin("dark", attnscope::tui::ColorDepth::TrueColor).unwrap();
    attnscope::tui::App::new(
        vec![baku_episode(40)],
        attnscope::tui::AppConfig {
            theme,
            keymap: Keymap::default(),
            picker: None,
            graphics: "none".into(),
            opener,
            saver,
            unreadable: Vec::new(),
        },
        ratatui::layout::Rect::new(0, 0, 120, 40),
    )
}

#[test]
fn save_and_reload_go_through_the_callbacks() {
    use attnscope::tui::{SaveRequest, Saver};
    use std::sync::{Arc, Mutex};
    struct Rec(Arc<Mutex<Vec<String>>>);
    impl Saver for Rec {
        fn save(&self, r: &SaveRequest) -> Result<String, attnscope::tui::SaveError> {
            let s = format!("{} {} {:?}", r.screen.name(), r.step, r.target);
            self.0.lock().unwrap().push(s.clone());
            Ok(format!("out/{}.png", r.step))
        }
    }
    let saved = Arc::new(Mutex::new(vec![]));
    let reopened = Arc::new(Mutex::new(0));
    let r2 = reopened.clone();
    let opener =
        move |addr: &str| -> Result<Vec<attnscope::episode::Episode>, attnscope::tui::OpenError> {
            *r2.lock().unwrap() += 1;
            assert_eq!(addr, "runs/baku_kitchen3_seed0.h5");
            Ok(vec![baku_episode(20)])
        };
    let mut a = app_with(Box::new(opener), Box::new(Rec(saved.clone())));
    keys(&mut a, "Ls");
    // The save runs on a thread of its own; the app says so until it answers.
    assert_eq!(a.status(), Some("saving step 10 ..."));
    assert!(a.settle(std::time::Duration::from_secs(10)));
    assert_eq!(
        saved.lock().unwrap().as_slice(),
        ["inspect 10 Some(\"action\")"]
    );
    assert_eq!(a.status(), Some("saved: out/10.png"));
    keys(&mut a, "Lr");
    assert_eq!(*reopened.lock().unwrap(), 1);
    assert_eq!(a.entries()[0].steps, 20);
    assert_eq!(a.step(), 19, "the cursor stays inside the reloaded episode");
    assert!(a.status().unwrap().starts_with("reloaded"));
    a.update(Action::Quit);
    assert!(a.should_quit());
}

#[test]
fn user_keymap_overrides_only_what_it_lists() {
    let km = Keymap::with_overrides(
        "[timeline]\nstep-next = [\"n\", \"right\"]\nplay-pause = \"p\"\n",
        "test.toml",
    )
    .unwrap();
    let def = Keymap::default();
    use attnscope::tui::keymap::Section;
    assert_eq!(km.keys_for(Section::Steps, Action::StepNext), "n/→");
    assert_eq!(km.keys_for(Section::Steps, Action::PlayPause), "p");
    assert_eq!(
        km.keys_for(Section::Steps, Action::StepPrev),
        def.keys_for(Section::Steps, Action::StepPrev)
    );
    assert_eq!(
        km.keys_for(Section::Global, Action::Quit),
        def.keys_for(Section::Global, Action::Quit)
    );
    let e = Keymap::with_overrides("[timeline]\nfly = \"x\"\n", "k.toml").unwrap_err();
    assert!(e.to_string().contains("k.toml") && e.to_string().contains("unknown action"));
    let e = Keymap::with_overrides("[nowhere]\nquit = \"x\"\n", "k.toml").unwrap_err();
    assert!(e.to_string().contains("unknown section"));
    let e = Keymap::with_overrides("[global]\nquit = \"hyper-q\"\n", "k.toml").unwrap_err();
    assert!(e.to_string().contains("unknown key"));
}

#[test]
fn mouse_clicks_on_the_timeline_jump() {
    use crossterm::event::{KeyModifiers, MouseButton, MouseEvent, MouseEventKind};
    let mut a = app(vec![baku_episode(40)], 120, 40);
    let r = a.areas().scrubber.unwrap();
    let bar = attnscope::tui::layout::scrubber_bar(r);
    a.on_mouse(MouseEvent {
        kind: MouseEventKind::Down(MouseButton::Left),
        column: bar.right() - 1,
        row: r.y,
        modifiers: KeyModifiers::NONE,
    });
    assert_eq!(a.step(), 39);
    a.on_mouse(MouseEvent {
        kind: MouseEventKind::Down(MouseButton::Left),
        column: bar.x,
        row: r.y,
        modifiers: KeyModifiers::NONE,
    });
    assert_eq!(a.step(), 0);
    assert_eq!(a.focus(), Panel::Scrubber);
    // A heatmap column: 40 steps in a wide panel are 1-3 cells each.
    let (_, hr) = a.areas().heatmaps[1];
    let grid = attnscope::tui::layout::heatmap_grid(hr);
    let cols = attnscope::tui::layout::columns(40, grid.width, 0, ColMode::Zoom);
    a.on_mouse(MouseEvent {
        kind: MouseEventKind::Down(MouseButton::Left),
        column: grid.x + 17 * cols.cell_w,
        row: grid.y + 2,
        modifiers: KeyModifiers::NONE,
    });
    assert_eq!(a.step(), 17);
    assert_eq!(a.focus(), Panel::Heatmap(1));
}

#[test]
fn action_names_are_the_serde_names() {
    for (a, name) in Action::ALL {
        assert_eq!(serde_json::to_value(&a).unwrap(), serde_json::json!(name));
        assert_eq!(Action::parse(name), Some(a));
    }
}

/// `s` runs the saver off the UI thread: while a slow save is in flight the app steps on, a
/// second `s` is refused with a message, and a saver that panics is reported, not fatal.
#[test]
fn a_slow_or_panicking_save_does_not_hold_the_app() {
    use attnscope::tui::{SaveRequest, Saver};
    use std::sync::{mpsc, Mutex};
    use std::time::Duration;
    /// Waits for a go from the test before answering; panics on step 3.
    struct Slow(Mutex<mpsc::Receiver<()>>);
    impl Saver for Slow {
        fn save(&self, r: &SaveRequest) -> Result<String, attnscope::tui::SaveError> {
            if r.step == 3 {
                panic!("a saver bug");
            }
            self.0.lock().unwrap().recv().ok();
            Ok(format!("step {}", r.step))
        }
    }
    let (go, wait) = mpsc::channel();
    let no_reopening =
        |a: &str| -> Result<Vec<attnscope::episode::Episode>, attnscope::tui::OpenError> {
            Err(attnscope::tui::OpenError::Unavailable(a.to_string()))
        };
    let mut a = app_with(Box::new(no_reopening), Box::new(Slow(Mutex::new(wait))));
    keys(&mut a, "s");
    assert_eq!(a.status(), Some("saving step 0 ..."));
    keys(&mut a, "ll");
    assert_eq!(a.step(), 2, "the app steps while the save is in flight");
    keys(&mut a, "s");
    assert_eq!(
        a.status(),
        Some("still saving the last screen: one save at a time")
    );
    std::thread::sleep(Duration::from_millis(50));
    a.pump();
    assert!(a.pending_jobs() > 0, "still waiting for the go");
    assert!(a.saving());
    assert!(
        !a.wait_save(Duration::from_millis(20)),
        "no go yet: still saving"
    );
    go.send(()).unwrap();
    // What quitting does: wait for the files.
    assert!(a.wait_save(Duration::from_secs(10)));
    assert!(!a.saving());
    assert_eq!(a.status(), Some("saved: step 0"));
    keys(&mut a, "ls");
    assert!(a.settle(Duration::from_secs(10)));
    assert_eq!(a.status(), Some("save failed: internal error: a saver bug"));
}

/// The attention screen and `attnscope export` share one default (the last layer, head mean),
/// so `s` saves what the command line would draw.
#[test]
fn the_attention_screen_starts_where_the_command_line_does() {
    use attnscope::analysis::views::{resolve_layer, AttentionChoice};
    let mut a = app(vec![baku_episode(40)], 120, 40);
    keys(&mut a, "a");
    let layers = a.stack().unwrap().layers;
    let d = AttentionChoice::default();
    assert_eq!(Some(a.attention_layer()), resolve_layer(d.layer, layers));
    assert_eq!(a.attention_layer(), layers - 1);
    let req = a.save_request().unwrap();
    assert_eq!(req.attention.layer, (layers - 1) as i64);
    assert_eq!(req.attention.head, d.head);
    keys(&mut a, "[}");
    let req = a.save_request().unwrap();
    assert_eq!(
        (req.attention.layer, req.attention.head),
        (layers as i64 - 2, Some(0))
    );
}

/// Issue 13: a keymap file that binds one key to two actions is refused with both named; the
/// defaults never do.
#[test]
fn a_keymap_binding_one_key_twice_is_refused_naming_both() {
    assert!(
        Keymap::default().clash(None).is_none(),
        "the defaults are unambiguous"
    );
    let e = Keymap::with_overrides("[steps]\nstep-next = \"x\"\nplay-pause = \"x\"\n", "k.toml")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("k.toml") && e.contains("step-next") && e.contains("play-pause"),
        "{e}"
    );
    let e = Keymap::with_overrides(
        "[global]\nquit = \"x\"\n[steps]\nstep-next = \"x\"\n",
        "k.toml",
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("[global] quit") && e.contains("[steps] step-next"),
        "{e}"
    );
    // A default of another section that works at the same time gives the key up.
    let km = Keymap::with_overrides("[steps]\nstep-next = \"n\"\n", "k.toml").unwrap();
    assert!(km.clash(None).is_none());
    // Rebinding within a section still takes the key from the default owner.
    let km = Keymap::with_overrides("[steps]\nstep-next = \"h\"\n", "k.toml").unwrap();
    use attnscope::tui::keymap::Section;
    assert_eq!(km.keys_for(Section::Steps, Action::StepNext), "h");
    assert_eq!(km.keys_for(Section::Steps, Action::StepPrev), "←");
}

/// Files that did not open are listed in the browser with why, and the status line names them
/// when the inspector opens straight into an episode.
#[test]
fn unreadable_files_are_listed_with_their_reason() {
    use attnscope::tui::{self, AppConfig, ColorDepth, Theme};
    let make = |entries| {
        let mut a = attnscope::tui::App::new(
            entries,
            AppConfig {
                theme: Theme::builtin("dark", ColorDepth::TrueColor).unwrap(),
                keymap: Keymap::default(),
                picker: None,
                graphics: "none".into(),
                opener: Box::new(tui::NoOpener),
                saver: Box::new(tui::NoSaver),
                unreadable: vec![(
                    "bad/x.h5".into(),
                    "not an HDF5 file: no HDF5 signature".into(),
                )],
            },
            ratatui::layout::Rect::new(0, 0, 120, 40),
        );
        a.on_resize(120, 40);
        a
    };
    let a = make(vec![baku_episode(40)]);
    assert_eq!(a.screen(), Screen::Inspect);
    assert_eq!(
        a.status(),
        Some("did not open bad/x.h5: not an HDF5 file: no HDF5 signature")
    );
    let a = make(vec![baku_episode(40), libero_demo(20, 0)]);
    let t = common::harness::text(&a);
    assert!(t.contains("2/2 shown · 1 unreadable"), "{t}");
    assert!(
        t.contains("✗ unreadable") && t.contains("bad/x.h5: not an HDF5 file"),
        "{t}"
    );
}

/// The layers x heads grid prints every probability of its maps where a slot is wide enough
/// (120x40 for a 2-layer, 2-head, 5-token episode: three 5x5 maps across, each value 5
/// columns; 200x60 for BAKU's 8 x 4), and draws them as pixels where it is not (80x24).
#[test]
fn the_grid_shows_the_values_where_its_slots_have_room() {
    let values = |ep: attnscope::episode::Episode, w, h| {
        let mut a = app(vec![ep], w, h);
        keys(&mut a, "<enter>A");
        common::harness::settle(&mut a);
        let t = common::harness::text(&a);
        // Numbers like 0.42 or .42 (two decimals after a point).
        let b = t.as_bytes();
        (1..b.len().saturating_sub(2))
            .filter(|&i| b[i] == b'.' && b[i + 1].is_ascii_digit() && b[i + 2].is_ascii_digit())
            .count()
    };
    let (layers, heads, n) = match baku_episode(40).layout {
        Some(attnscope::episode::Layout::SelfAttn { layers, heads, n }) => (layers, heads, n),
        other => panic!("{other:?}"),
    };
    let wide = values(baku_episode(40), 120, 40);
    assert!(
        wide >= layers * (heads + 1) * n * n,
        "every value of every map (heads and their mean) at 120x40: {wide}"
    );
    assert_eq!(values(baku_episode(40), 80, 24), 0, "pixels only at 80x24");
    // A BAKU-size sample (8 layers x 4 heads, 5 tokens) at 200x60: five maps across, a row
    // per map row, every layer on screen with its values.
    let sample = attnscope::episode::open_one(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/samples/libero_90-task20-KITCHEN_SCENE3_turn_on_the_stove-ep0.h5"
    ))
    .unwrap();
    let got = values(sample, 200, 60);
    assert!(got >= 8 * 5 * 25, "all 40 maps' values at 200x60: {got}");
}

/// A catalog longer than the browser says which rows it shows and how to reach the rest; the
/// window follows the selection.
#[test]
fn a_long_catalog_says_which_rows_it_shows() {
    let entries: Vec<_> = (0..30).map(|i| libero_demo(10, i)).collect();
    let mut a = app(entries, 80, 24);
    let t = common::harness::text(&a);
    assert!(t.contains("rows 1–18 of 30, j/k · 30/30 shown"), "{t}");
    keys(&mut a, &"j".repeat(25));
    let t = common::harness::text(&a);
    assert!(t.contains("of 30, j/k") && !t.contains("rows 1–18"), "{t}");
    let a = app((0..3).map(|i| libero_demo(10, i)).collect(), 80, 24);
    let t = common::harness::text(&a);
    assert!(t.contains("3/3 shown") && !t.contains("rows "), "{t}");
}

/// Issue 13: f jumps to the first success; > and < to the steps where the readout row changes
/// most; the start layer, fusion and raw/gradcam layer are set in the app.
#[test]
fn jumps_and_relevancy_settings_in_the_app() {
    let ep = baku_episode(40);
    let mut a = app(vec![ep.clone()], 120, 40);
    keys(&mut a, "f");
    assert_eq!(Some(a.step()), ep.first_success());
    // The change into each step, computed here from the rows: L1 between consecutive shares.
    let tl = attnscope::analysis::timeline(&ep, "action", &Default::default(), |_, _| true)
        .unwrap()
        .unwrap();
    let share = |t: usize| {
        let r = tl.rows.row(t);
        let s: f64 = r.iter().sum();
        r.iter().map(|x| x / s).collect::<Vec<f64>>()
    };
    let change: Vec<f64> = (0..40)
        .map(|t| {
            if t == 0 {
                0.0
            } else {
                share(t)
                    .iter()
                    .zip(share(t - 1))
                    .map(|(x, y)| (x - y).abs())
                    .sum()
            }
        })
        .collect();
    let mut sorted = change.clone();
    sorted.sort_by(|x, y| y.total_cmp(x));
    let top_tenth = 39 / 10; // 39 positive changes
    let threshold = sorted[top_tenth - 1];
    keys(&mut a, "g>");
    let s = a.step();
    assert!(
        s > 0 && change[s] >= threshold,
        "step {s}: {} < {threshold}",
        change[s]
    );
    assert!((1..s).all(|t| change[t] < threshold), "the first such step");
    keys(&mut a, "G<<>");
    assert!(change[a.step()] >= threshold && a.step() < 39);
    // Start layer, fusion, layer.
    keys(&mut a, "}");
    assert_eq!(a.choice().params.start_layer, 1);
    keys(&mut a, "}}");
    assert_eq!(
        a.choice().params.start_layer,
        1,
        "two layers: 1 is the last"
    );
    keys(&mut a, "{");
    assert_eq!(a.choice().params.start_layer, 0);
    keys(&mut a, "u");
    assert_eq!(a.choice().params.fusion, attnscope::relevancy::Fusion::Max);
    keys(&mut a, "[");
    assert_eq!(
        a.choice().params.layer,
        0,
        "from the last layer (-1) down one"
    );
    assert!(!common::harness::text(&a).contains("from layer"));
    keys(&mut a, "}");
    assert!(common::harness::text(&a).contains("from layer 1"));
}

/// Issue 13: two episodes side by side. With two open, p pairs them; with more, p picks the
/// pair in the browser. Both sides' heatmaps come from their own timelines, aligned by step.
#[test]
fn p_pairs_two_episodes_side_by_side() {
    let short = || {
        let mut e = baku_episode(25);
        e.address = "short-episode.h5".into();
        e
    };
    let mut a = app(vec![baku_episode(40), short()], 120, 40);
    keys(&mut a, "<enter>");
    assert_eq!(a.current(), Some(0));
    keys(&mut a, "p");
    assert_eq!(a.screen(), Screen::Pair);
    assert_eq!(a.pair(), Some(1));
    common::harness::settle(&mut a);
    let params = a.choice().params;
    assert!(a.heatmap("action", params).is_some());
    let b = a
        .pair_heatmap("action", params)
        .expect("the pair's heatmap");
    assert_eq!(b.steps(), 25, "the pair's own timeline");
    keys(&mut a, "30<enter>");
    let t = common::harness::text(&a);
    assert!(t.contains("A: ") && t.contains("B: "), "{t}");
    assert!(t.contains("ends at step 24"), "B is shorter: {t}");
    keys(&mut a, "<esc>");
    assert_eq!(a.screen(), Screen::Inspect);
    // Three episodes: p opens the browser to pick; enter pairs.
    let mut a = app(vec![baku_episode(40), short(), libero_demo(20, 0)], 120, 40);
    keys(&mut a, "<enter>p");
    assert_eq!(a.screen(), Screen::Browser);
    assert!(a.browser().picking);
    keys(&mut a, "j<enter>");
    assert_eq!(
        (a.screen(), a.pair(), a.current()),
        (Screen::Pair, Some(1), Some(0))
    );
    // A demo without attention cannot be the pair.
    keys(&mut a, "p");
    keys(&mut a, "jj<enter>");
    assert_ne!(a.screen(), Screen::Pair);
    assert!(a.status().unwrap_or("").contains("no attention"));
}

/// The pair screen shares one step axis: the cursor runs to the longer episode's end (the
/// open one may be the shorter), both plots mark the same step on the same axis, the shorter
/// says where it ends; back on the open episode alone the step is its own again. The picker's
/// prompt gives way to what was paired.
#[test]
fn the_pair_screen_runs_to_the_longer_episodes_end() {
    let mut short = baku_episode(25);
    short.address = "/d/short.h5".into();
    let mut long = baku_episode(40);
    long.address = "/d/long.h5".into();
    let mut a = app(vec![short, long, baku_episode(10)], 120, 40);
    keys(&mut a, "<enter>p");
    assert!(a.status().unwrap_or("").contains("pick the episode"));
    keys(&mut a, "j<enter>");
    assert_eq!((a.screen(), a.pair()), (Screen::Pair, Some(1)));
    let status = a.status().map(str::to_string).unwrap_or_default();
    assert!(status.contains("B: long.h5, aligned by step"), "{status}");
    common::harness::settle(&mut a);
    keys(&mut a, "<end>");
    assert_eq!(a.step(), 39, "the longer episode's last step");
    let t = common::harness::text(&a);
    assert!(t.contains("A · action (ends at step 24)"), "{t}");
    assert_eq!(t.matches("▲39").count(), 2, "both plots mark step 39: {t}");
    assert!(t.contains("39/39"), "{t}");
    keys(&mut a, "<esc>");
    assert_eq!(a.screen(), Screen::Inspect);
    assert_eq!(a.step(), 24, "back to the open episode's own steps");
}

/// J/K scroll a panel's rows as far as its widget says its content goes: at the end of the
/// episode panel one K moves back up at once (the app once counted a row the panel does not
/// draw, so the first K after the end did nothing).
#[test]
fn the_episode_panel_scrolls_to_its_last_row_and_back() {
    // The panel's rows as drawn, inside its borders.
    let panel = |a: &attnscope::tui::App| -> Vec<String> {
        let r = a.areas().episode.expect("the episode panel");
        common::harness::text(a)
            .lines()
            .skip(r.y as usize + 1)
            .take(r.height as usize - 2)
            .map(|l| {
                l.chars()
                    .skip(r.x as usize + 1)
                    .take(r.width as usize - 2)
                    .collect()
            })
            .collect()
    };
    let first_shown = |a: &attnscope::tui::App| panel(a)[0].clone();
    let mut ep = baku_episode(40);
    for i in 0..12 {
        ep.meta.push((
            format!("extra_{i:02}"),
            attnscope::episode::MetaValue::Str(format!("v{i}")),
        ));
    }
    let mut a = app(vec![ep], 80, 24);
    keys(&mut a, "<tab><tab><tab><tab>");
    assert_eq!(a.focus(), Panel::Episode);
    let top = first_shown(&a);
    keys(&mut a, &"J".repeat(60));
    let rows = panel(&a);
    assert!(
        rows.iter().any(|r| r.contains("extra_11 = v11")),
        "the last row is shown: {rows:?}"
    );
    assert!(
        rows.iter().all(|r| !r.contains("more, J/K")),
        "nothing is hidden below: {rows:?}"
    );
    let bottom = first_shown(&a);
    keys(&mut a, "K");
    assert_ne!(first_shown(&a), bottom, "one K moves up from the end");
    keys(&mut a, &"K".repeat(60));
    assert_eq!(first_shown(&a), top);
}

/// Time, resizes, the threads' answers and `print`'s parameters are actions too, internal
/// ones: no keymap file names them, and they change the app only through `update`.
#[test]
fn time_resizes_and_answers_are_internal_actions() {
    use attnscope::relevancy::Params;
    use attnscope::tui::SaveError;
    use std::time::{Duration, Instant};
    let now = Instant::now();
    let internal = [
        Action::Tick(now),
        Action::Resize(80, 24),
        Action::SetParams(Params::default()),
        Action::Saved(Ok("x".into())),
    ];
    for a in &internal {
        assert_eq!(a.name(), "", "{a:?}");
        assert!(serde_json::to_value(a).is_err(), "{a:?} has a name");
        assert!(!Action::ALL.iter().any(|(b, _)| b == a));
    }
    let mut a = app(vec![baku_episode(40)], 120, 40);
    a.update(Action::Resize(80, 24));
    assert_eq!((a.area().width, a.area().height), (80, 24));
    a.update(Action::Resize(120, 40));
    keys(&mut a, " ");
    a.update(Action::Tick(now));
    a.update(Action::Tick(now + Duration::from_millis(500)));
    assert_eq!(a.step(), 5, "ten steps a second");
    let params = Params {
        method: Method::Rollout,
        heads: Heads::Max,
        ..Params::default()
    };
    a.update(Action::SetParams(params));
    assert_eq!(a.choice().params, params);
    a.update(Action::Saved(Err(SaveError::Export("disk full".into()))));
    assert_eq!(a.status(), Some("save failed: disk full"));
    // Answers come in through pump/settle, each as an action.
    assert!(a.settle(Duration::from_secs(30)));
    assert!(a.heatmap("action", params).is_some());
}

/// On the pair screen both sides follow the parameters: after m, A's timeline is computed as
/// well as B's (A's heatmap once waited for a timeline no one asked for).
#[test]
fn the_pair_screen_computes_both_sides_for_new_parameters() {
    let mut b = baku_episode(30);
    b.address = "paired.h5".into();
    let mut a = app(vec![baku_episode(40), b], 120, 40);
    keys(&mut a, "<enter>p");
    assert_eq!(a.screen(), Screen::Pair);
    common::harness::settle(&mut a);
    keys(&mut a, "m");
    common::harness::settle(&mut a);
    let params = a.choice().params;
    assert_eq!(params.method, Method::Raw);
    assert!(a.heatmap("action", params).is_some(), "A's heatmap");
    assert!(a.pair_heatmap("action", params).is_some(), "B's heatmap");
    let t = common::harness::text(&a);
    assert!(!t.contains("computing…"), "{t}");
    assert_eq!(t.matches("raw·mean").count(), 2, "{t}");
}

/// Recordings that did not finish (FORMAT.md, "Recordings that stopped"): marked in the browser
/// (`◌` before the task), the selected one's reason at the browser's foot, and a `complete` row
/// in the episode panel once it is open; a finished one has no mark.
#[test]
fn recordings_that_stopped_are_marked_and_say_why() {
    use common::harness::{settle, text};
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/durable/");
    let eps: Vec<_> = ["complete.h5", "stopped.h5"]
        .iter()
        .map(|n| attnscope::episode::open_one(&format!("{dir}{n}")).unwrap())
        .collect();
    let mut a = app(eps, 200, 60);
    assert_eq!(a.screen(), Screen::Browser);
    let s = text(&a);
    assert_eq!(s.matches('◌').count(), 1, "{s}");
    assert!(s.contains("(/ text, f success, enter open)"), "{s}");
    keys(&mut a, "j");
    let s = text(&a);
    assert!(
        s.contains("◌ complete: no, stopped after step 8: RuntimeError: the simulation diverged"),
        "{s}"
    );
    keys(&mut a, "<enter>");
    settle(&mut a);
    let s = text(&a);
    assert!(
        s.contains("│complete no, stopped after step 8: RuntimeError: the simulation"),
        "{s}"
    );
}
