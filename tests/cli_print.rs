//! `attnscope print`: the inspector's screen once, plain when asked (or not a terminal), with
//! truecolor SGR sequences when asked, the same characters either way.

use std::process::Command;

fn print(args: &[&str], envs: &[(&str, &str)]) -> (Option<i32>, String, String) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_attnscope"));
    c.arg("print").args(args);
    for (k, v) in envs {
        c.env(k, v);
    }
    let o = c.output().expect("run attnscope");
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[path = "common/fixtures.rs"]
mod fixtures;
use fixtures::episode as fixture;

/// Removes SGR sequences.
fn strip(s: &str) -> String {
    let mut out = String::new();
    let mut it = s.chars().peekable();
    while let Some(c) = it.next() {
        if c == '\x1b' && it.peek() == Some(&'[') {
            for d in it.by_ref() {
                if d == 'm' {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

#[test]
fn plain_print_is_the_screen_at_the_step() {
    let f = fixture("baku_small.h5");
    let (code, out, err) = print(
        &[&f, "--step", "5", "--width", "140", "--height", "44"],
        &[],
    );
    assert_eq!(code, Some(0), "{err}");
    // Not a terminal: no escapes at all.
    assert!(!out.contains('\x1b'), "escapes in plain output");
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), 44);
    assert!(lines.iter().all(|l| l.chars().count() <= 140));
    assert!(out.contains("step    5/11"), "{out}");
    assert!(out.contains("KITCHEN_SCENE3_turn_on_the_stove"));
    assert!(out.contains("action_features"));
    assert!(out.contains("modality relevance"));
    // Without colour the heatmap is drawn as a glyph ramp: its legend shows.
    assert!(out.contains(".::-=+*##%@"), "{out}");
}

#[test]
fn colour_print_has_truecolor_and_the_same_characters() {
    let f = fixture("baku_small.h5");
    let args = [&f[..], "--step", "5", "--width", "140", "--height", "44"];
    let (code, coloured, _) = print(
        &[&args[..], &["--color", "always", "--theme", "viridis"]].concat(),
        &[("COLORTERM", "truecolor")],
    );
    assert_eq!(code, Some(0));
    assert!(coloured.contains("\x1b[0;38;2;"), "no truecolor sequences");
    assert!(
        coloured.lines().all(|l| l.ends_with("\x1b[0m")),
        "lines end reset"
    );
    let c = strip(&coloured);
    let lines: Vec<&str> = c.lines().collect();
    assert_eq!(lines.len(), 44);
    assert!(lines.iter().all(|l| l.chars().count() <= 140));
    assert!(c.contains("step    5/11"));
    // The heatmap rows are coloured cells: backgrounds in truecolor on the token rows.
    let lang_row = coloured
        .lines()
        .find(|l| strip(l).contains("          lang "))
        .expect("the heatmap's lang row");
    assert!(lang_row.matches(";48;2;").count() >= 5, "{lang_row:?}");
    // 256 colours where COLORTERM does not say truecolor.
    let (_, c256, _) = print(
        &[&args[..], &["--color", "always"]].concat(),
        &[("COLORTERM", "")],
    );
    assert!(
        c256.contains(";38;5;") && !c256.contains("38;2;"),
        "expected 256-colour SGR"
    );
}

#[test]
fn print_of_a_demo_and_bad_requests() {
    let demo = format!(
        "{}#demo_1",
        fixture("KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5")
    );
    let (code, out, err) = print(
        &[&demo, "--step", "3", "--width", "120", "--height", "40"],
        &[],
    );
    assert_eq!(code, Some(0), "{err}");
    assert!(out.contains("put the black bowl on the plate"), "{out}");
    assert!(out.contains("step    3/10"), "{out}");
    let (code, _, err) = print(&[&fixture("baku_small.h5"), "--step", "99"], &[]);
    assert_eq!(code, Some(2));
    assert!(
        err.contains("step 99 out of range (valid: 0..=11)"),
        "{err}"
    );
    let (code, _, err) = print(&[&fixture("../bad/truncated.h5")], &[]);
    assert_eq!(code, Some(1));
    assert!(err.contains("truncated"), "{err}");
}

/// `--method` and `--heads` set the screen's parameters (as the app's own action), so the
/// heatmaps and the header show the map asked for.
#[test]
fn print_shows_the_method_and_heads_asked_for() {
    let f = fixture("baku_small.h5");
    let (code, out, err) = print(
        &[
            &f, "--step", "5", "--width", "140", "--height", "44", "--method", "rollout",
            "--heads", "max",
        ],
        &[],
    );
    assert_eq!(code, Some(0), "{err}");
    assert!(out.contains("action → rollout·max"), "{out}");
    assert!(out.contains("action_features → rollout·max"), "{out}");
    assert!(out.contains("method rollout"), "{out}");
}

/// A printed screen's cells: (character, foreground, background) as RGB (`None`: the
/// terminal's default), the 256 palette's entries as xterm draws them.
/// A printed cell: its character, foreground and background.
type Cell = (char, Option<[f64; 3]>, Option<[f64; 3]>);

fn cells(ansi: &str) -> Vec<Vec<Cell>> {
    let palette = |i: u32| {
        let (r, g, b) = attnscope::analysis::palette::rgb_of(i as u8);
        [r as f64, g as f64, b as f64]
    };
    let mut rows = Vec::new();
    for line in ansi.lines() {
        let (mut fg, mut bg) = (None, None);
        let mut row = Vec::new();
        let mut it = line.chars().peekable();
        while let Some(c) = it.next() {
            if c != '\x1b' {
                row.push((c, fg, bg));
                continue;
            }
            it.next(); // '['
            let mut seq = String::new();
            for d in it.by_ref() {
                if d == 'm' {
                    break;
                }
                seq.push(d);
            }
            let p: Vec<u32> = seq.split(';').map(|v| v.parse().unwrap_or(0)).collect();
            let mut k = 0;
            while k < p.len() {
                match p[k] {
                    0 => (fg, bg) = (None, None),
                    n @ (38 | 48) if p.get(k + 1) == Some(&2) => {
                        let c = Some([p[k + 2] as f64, p[k + 3] as f64, p[k + 4] as f64]);
                        if n == 38 {
                            fg = c
                        } else {
                            bg = c
                        }
                        k += 4;
                    }
                    n @ (38 | 48) if p.get(k + 1) == Some(&5) => {
                        let c = Some(palette(p[k + 2]));
                        if n == 38 {
                            fg = c
                        } else {
                            bg = c
                        }
                        k += 2;
                    }
                    _ => {}
                }
                k += 1;
            }
        }
        rows.push(row);
    }
    rows
}

/// The halfblock pixels of the camera frame under `label` in a printed screen.
fn frame_pixels(ansi: &str, label: &str) -> Vec<[f64; 3]> {
    let rows = cells(ansi);
    let (y, x) = rows
        .iter()
        .enumerate()
        .find_map(|(y, r)| {
            let s: String = r.iter().map(|c| c.0).collect();
            s.find(label).map(|b| (y, s[..b].chars().count()))
        })
        .unwrap_or_else(|| panic!("{label:?} in the printed screen"));
    let pixel = |c: &Cell| c.2.is_some() && (c.0 == '▀' || c.0 == ' ');
    let w = rows[y + 1][x..].iter().take_while(|c| pixel(c)).count();
    let mut out = Vec::new();
    for r in &rows[y + 1..] {
        if r.len() <= x || !pixel(&r[x]) {
            break;
        }
        let (mut up, mut low) = (Vec::new(), Vec::new());
        for c in &r[x..x + w] {
            let (u, l) = if c.0 == '▀' { (c.1, c.2) } else { (c.2, c.2) };
            up.push(u.expect("a coloured upper half"));
            low.push(l.expect("a coloured lower half"));
        }
        out.extend(up);
        out.extend(low);
    }
    assert!(
        out.len() > 200,
        "a frame under {label:?}: {} pixels",
        out.len()
    );
    out
}

/// `print` in 256 colours draws the frames as the app does: dithered to the palette in
/// CIELAB, so the LIBERO table (a beige around (197, 179, 159)) keeps its colour: its mean
/// G - B within 3 of the true-colour frame's (the nearest entry in RGB turned it pink, G - B
/// about 2 against 13).
#[test]
fn print_in_256_colours_keeps_the_tables_beige() {
    let sample = std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/samples"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| {
            let n = p.file_name().unwrap().to_string_lossy();
            n.starts_with("libero_90-task20-") && n.ends_with(".h5")
        })
        .expect("the stove sample");
    let s = sample.display().to_string();
    let args = [
        &s[..],
        "--step",
        "40",
        "--width",
        "120",
        "--height",
        "40",
        "--color",
        "always",
    ];
    let run = |depth: &str| {
        let (code, out, err) = print(&[&args[..], &["--color-depth", depth]].concat(), &[]);
        assert_eq!(code, Some(0), "{err}");
        out
    };
    let true_out = run("truecolor");
    let out256 = run("256");
    assert!(
        !out256.contains("38;2;") && !out256.contains("48;2;"),
        "24-bit SGR in 256 colours"
    );
    let truth = frame_pixels(&true_out, "agentview 64×64");
    let seen = frame_pixels(&out256, "agentview 64×64");
    assert_eq!(truth.len(), seen.len());
    let beige = [197.0, 179.0, 159.0];
    let table = |c: &[f64; 3]| {
        (0..3).all(|k| (c[k] - beige[k]).abs() <= 30.0) && c[0] > c[1] && c[1] > c[2]
    };
    let (mut t, mut p, mut n) = (0.0, 0.0, 0.0);
    for (a, b) in truth.iter().zip(&seen) {
        if table(a) {
            t += a[1] - a[2];
            p += b[1] - b[2];
            n += 1.0;
        }
    }
    assert!(n > 100.0, "the table in the frame: {n} pixels");
    let (t, p) = (t / n, p / n);
    eprintln!("the table's G - B: {p:.1} in 256 colours, {t:.1} in 24-bit ({n} pixels)");
    assert!(
        (t - p).abs() <= 3.0,
        "the table's G - B: {p:.1} in 256 colours, {t:.1} true"
    );
    // And the frame as a whole keeps its mean colour.
    for k in 0..3 {
        let m = |v: &[[f64; 3]]| v.iter().map(|c| c[k]).sum::<f64>() / v.len() as f64;
        assert!(
            (m(&truth) - m(&seen)).abs() <= 4.0,
            "channel {k}: {} against {}",
            m(&seen),
            m(&truth)
        );
    }
}
