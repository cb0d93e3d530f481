//! The export: golden images, figures' numbers against `attnscope relevancy --json`, the file
//! name scheme, error cases and bad input.
//!
//! Golden images live in tests/golden/. A PNG matches its golden when both have the same size
//! and at most `MAX_FRACTION` of the pixels differ by more than `PIXEL_TOL` in a channel. On a
//! mismatch the test writes the new image and a diff image under the target's temp directory
//! and names them. `ATTNSCOPE_BLESS=1 cargo test --test export` rewrites the goldens.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use attnscope::analysis::views::{AttentionChoice, Heatmap, Rows};
use attnscope::analysis::{Cache, Normalisation};
use attnscope::episode::{self, Episode};
use attnscope::export::{self, ramp, ExportError, ExportOptions, FigureFormat as Format};
use attnscope::relevancy::Method;
use serde_json::Value;

const PIXEL_TOL: u8 = 24;
const MAX_FRACTION: f64 = 0.003;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[path = "common/fixtures.rs"]
mod fixtures;
use fixtures::address as fixture;
#[path = "common/gif.rs"]
mod gif;
use gif::{camera_error, decode_gif, rgb_at};

fn open(rel: &str) -> Episode {
    episode::open_one(&fixture(rel)).expect("open fixture")
}

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_attnscope"))
        .args(args)
        .output()
        .expect("run attnscope")
}

fn out_dir(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("export")
        .join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn names(paths: &[PathBuf]) -> BTreeSet<String> {
    paths
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect()
}

/// Compares a PNG with its golden; returns a message (naming the diff image) on a mismatch.
fn compare_golden(out: &Path, golden: &Path) -> Result<(), String> {
    let bless = std::env::var("ATTNSCOPE_BLESS").is_ok_and(|v| v == "1");
    if bless {
        std::fs::create_dir_all(golden.parent().unwrap()).unwrap();
        std::fs::copy(out, golden).unwrap();
        return Ok(());
    }
    let got = image::open(out)
        .map_err(|e| format!("{}: {e}", out.display()))?
        .to_rgb8();
    let want = image::open(golden)
        .map_err(|e| {
            format!(
                "{}: {e} (run with ATTNSCOPE_BLESS=1 to write it)",
                golden.display()
            )
        })?
        .to_rgb8();
    if got.dimensions() != want.dimensions() {
        return Err(format!(
            "{}: size {:?}, golden {} has {:?}",
            out.display(),
            got.dimensions(),
            golden.display(),
            want.dimensions()
        ));
    }
    let (w, h) = got.dimensions();
    let mut diff = image::RgbImage::new(w, h);
    let mut bad = 0usize;
    let mut worst = 0u8;
    for (x, y, p) in got.enumerate_pixels() {
        let q = want.get_pixel(x, y);
        let d = (0..3).map(|c| p[c].abs_diff(q[c])).max().unwrap();
        worst = worst.max(d);
        if d > PIXEL_TOL {
            bad += 1;
            diff.put_pixel(x, y, image::Rgb([255, 0, 0]));
        } else {
            let g = 255 - (255 - p[0].min(p[1]).min(p[2])) / 4;
            diff.put_pixel(x, y, image::Rgb([g, g, g]));
        }
    }
    let fraction = bad as f64 / (w as f64 * h as f64);
    if fraction > MAX_FRACTION {
        let diff_path = out.with_extension("diff.png");
        diff.save(&diff_path).unwrap();
        return Err(format!(
            "{} differs from {}: {bad} pixels ({:.3}%) differ by more than {PIXEL_TOL} (worst \
             {worst}); diff image: {}",
            out.display(),
            golden.display(),
            fraction * 100.0,
            diff_path.display()
        ));
    }
    Ok(())
}

fn check_goldens(dir: &Path, prefix: &str, files: &[&str]) {
    let mut errors = Vec::new();
    for f in files {
        let golden = root().join("tests/golden").join(format!("{prefix}{f}"));
        if let Err(e) = compare_golden(&dir.join(f), &golden) {
            errors.push(e);
        }
    }
    assert!(errors.is_empty(), "{}", errors.join("\n"));
}

#[test]
fn pngs_match_their_goldens() {
    let cache = Cache::new();
    let opts = ExportOptions::default();
    let dir = out_dir("golden_baku");
    let ep = open("episodes/baku_small.h5");
    export::export_step(&ep, &cache, &opts, 3, &dir).unwrap();
    check_goldens(
        &dir,
        "baku_small_",
        &[
            "heatmap_action_chefer_mean_step0003.png",
            "modality_action_chefer_mean_step0003.png",
            "action_step0003.png",
            "frame_agentview_step0003.png",
            "frame_eye_in_hand_step0003.png",
            "attention_layer1_headmean_step0003.png",
        ],
    );
    // Invalid steps hatched, padding, a patch overlay.
    let dir = out_dir("golden_nan");
    let ep = open("bad/nan_attn.h5");
    export::export_step(&ep, &cache, &opts, 4, &dir).unwrap();
    check_goldens(
        &dir,
        "nan_attn_",
        &["heatmap_action_chefer_mean_step0004.png"],
    );
    let dir = out_dir("golden_padded");
    let ep = open("episodes/baku_f64_padded.h5");
    let per_episode = ExportOptions {
        norm: Normalisation::PerEpisode,
        ..Default::default()
    };
    export::export_step(&ep, &cache, &per_episode, 3, &dir).unwrap();
    check_goldens(
        &dir,
        "padded_",
        &["heatmap_action_chefer_mean_step0003.png"],
    );
    let dir = out_dir("golden_patches");
    let ep = open("export/patches.h5");
    export::export_step(&ep, &cache, &opts, 1, &dir).unwrap();
    check_goldens(&dir, "patches_", &["frame_agentview_step0001.png"]);
}

#[test]
fn the_golden_comparison_catches_a_changed_image() {
    let dir = out_dir("golden_self");
    let ep = open("episodes/baku_small.h5");
    let opts = ExportOptions::default();
    let files = export::export_step(&ep, &Cache::new(), &opts, 3, &dir).unwrap();
    let png = files
        .iter()
        .find(|p| p.ends_with("heatmap_action_chefer_mean_step0003.png"))
        .unwrap();
    let mut img = image::open(png).unwrap().to_rgb8();
    let (w, h) = img.dimensions();
    for y in h / 4..h / 2 {
        for x in w / 4..w / 2 {
            img.put_pixel(x, y, image::Rgb([255, 0, 255]));
        }
    }
    let changed = dir.join("changed.png");
    img.save(&changed).unwrap();
    if std::env::var("ATTNSCOPE_BLESS").is_ok_and(|v| v == "1") {
        return;
    }
    let golden = root().join("tests/golden/baku_small_heatmap_action_chefer_mean_step0003.png");
    let err = compare_golden(&changed, &golden).unwrap_err();
    assert!(err.contains("diff image"), "{err}");
    assert!(dir.join("changed.diff.png").exists());
}

fn relevancy_json(file: &str, method: &str, target: &str, steps: Option<usize>) -> Value {
    let mut args = vec![
        "relevancy",
        file,
        "--json",
        "--method",
        method,
        "--target",
        target,
    ];
    let s;
    if let Some(step) = steps {
        s = step.to_string();
        args.extend(["--step", s.as_str()]);
    }
    let o = run(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

/// The readout rows of a step's text file: (target, method) -> numbers.
fn text_rows(txt: &str) -> Vec<(String, String, Vec<f64>)> {
    let mut rows = Vec::new();
    let mut in_rows = false;
    for line in txt.lines() {
        if line.starts_with("## readout rows") {
            in_rows = true;
            continue;
        }
        if !in_rows || line.starts_with("target ") || line.trim().is_empty() {
            continue;
        }
        let parts: Vec<&str> = line.split_whitespace().collect();
        let nums: Vec<f64> = parts[2..].iter().filter_map(|x| x.parse().ok()).collect();
        rows.push((parts[0].to_string(), parts[1].to_string(), nums));
    }
    rows
}

#[test]
fn the_text_files_rows_equal_relevancy_json() {
    for (rel, step) in [
        ("episodes/baku_small.h5", 3usize),
        ("episodes/encdec.h5", 2),
        ("episodes/baku_f64_padded.h5", 3),
    ] {
        let file = fixture(rel);
        let dir = out_dir(&format!("text_{}", rel.replace('/', "_")));
        let o = run(&["export", &file, "--step", &step.to_string(), "--out"])
            .status
            .code();
        assert_eq!(o, Some(2), "--out without a value is a usage error");
        let d = dir.to_string_lossy().into_owned();
        let o = run(&["export", &file, "--step", &step.to_string(), "--out", &d]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let txt = std::fs::read_to_string(dir.join(format!("step{step:04}.txt"))).unwrap();
        let rows = text_rows(&txt);
        let ep = open(rel);
        let targets: Vec<String> = ep.targets.iter().map(|t| t.name.clone()).collect();
        let mut seen = 0;
        for t in &targets {
            // The core's methods and the file's precomputed maps (issue 13).
            for m in attnscope::analysis::methods(&ep) {
                let shown = if m.needs_grad() { t.as_str() } else { "-" };
                if !m.needs_grad() && t != &targets[0] {
                    continue;
                }
                let row = rows
                    .iter()
                    .find(|(rt, rm, _)| rt == shown && rm == m.name())
                    .unwrap_or_else(|| panic!("{rel}: no row {shown} {} in\n{txt}", m.name()));
                let j = relevancy_json(&file, m.name(), t, Some(step));
                let want: Vec<f64> = j["steps"][0]["row"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect();
                assert_eq!(row.2.len(), want.len(), "{rel} {t} {}", m.name());
                for (a, b) in row.2.iter().zip(&want) {
                    assert!((a - b).abs() <= 1e-12, "{rel} {t} {}: {a} vs {b}", m.name());
                }
                seen += 1;
            }
        }
        assert_eq!(seen, rows.len(), "{rel}: rows listed once each");
        assert!(txt.contains("first success step"), "{txt}");
        for (k, v) in &ep.meta {
            assert!(
                txt.contains(k.as_str()) && txt.contains(&v.to_string()),
                "{k}"
            );
        }
    }
}

/// Samples every heatmap cell of an exported PNG and maps it back through the ramp.
#[test]
fn heatmap_cells_are_the_normalised_values_of_relevancy_json() {
    for (rel, norm, step) in [
        ("episodes/baku_small.h5", Normalisation::PerStep, 3usize),
        ("episodes/baku_small.h5", Normalisation::PerEpisode, 0),
        ("bad/nan_attn.h5", Normalisation::PerStep, 4),
        ("episodes/baku_f64_padded.h5", Normalisation::PerEpisode, 2),
    ] {
        let ep = open(rel);
        let cache = Cache::new();
        let opts = ExportOptions {
            norm,
            ..Default::default()
        };
        let dir = out_dir(&format!("cells_{}_{step}", rel.replace('/', "_")));
        export::export_step(&ep, &cache, &opts, step, &dir).unwrap();
        for target in ["action", "action_features"] {
            let j = relevancy_json(&fixture(rel), "chefer", target, None);
            let steps = j["steps"].as_array().unwrap();
            let rows: Vec<Option<Vec<f64>>> = steps
                .iter()
                .map(|s| {
                    s["row"]
                        .as_array()
                        .map(|r| r.iter().map(|x| x.as_f64().unwrap()).collect())
                })
                .collect();
            let ep_max = rows
                .iter()
                .flatten()
                .flatten()
                .fold(0.0f64, |a, &b| a.max(b));
            let tl = cache.timeline(&ep, target, &opts.params).unwrap();
            let map = Heatmap::new(&ep, &tl, opts.norm, Rows::Tokens);
            let fig = export::heatmap_figure(&ep, &map, step, opts.ramp);
            let grid = fig.grid();
            let png = dir.join(format!(
                "{}.png",
                export::heatmap_stem(target, &opts.params, step, ep.steps)
            ));
            let img = image::open(&png).unwrap().to_rgb8();
            let n = ep.tokens.as_ref().unwrap().len();
            for (t, row) in rows.iter().enumerate() {
                for i in 0..n {
                    let (x, y) = grid.centre(t, i);
                    let p = img.get_pixel(x as u32, y as u32);
                    let px = (p[0], p[1], p[2]);
                    let what = format!("{rel} {target} step {t} token {i}: pixel {px:?}");
                    match row {
                        None => assert_eq!(px, ramp::INVALID, "{what}: invalid step"),
                        Some(r) if i >= r.len() => {
                            assert_eq!(px, ramp::PADDING, "{what}: padding")
                        }
                        Some(r) => {
                            let max = match norm {
                                Normalisation::PerStep => r.iter().fold(0.0f64, |a, &b| a.max(b)),
                                Normalisation::PerEpisode => ep_max,
                            };
                            let want = if max > 0.0 { r[i] / max } else { r[i] };
                            let (got, d) = ramp::VIRIDIS.invert(px);
                            assert!(d <= 1, "{what}: not a ramp colour");
                            assert!((got - want).abs() < 0.01, "{what}: {got} vs {want}");
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn the_overlay_blends_the_patch_relevancy_over_the_frame() {
    let ep = open("export/patches.h5");
    let dir = out_dir("overlay");
    let opts = ExportOptions::default();
    export::export_step(&ep, &Cache::new(), &opts, 1, &dir).unwrap();
    let j = relevancy_json(&fixture("export/patches.h5"), "chefer", "action", Some(1));
    let row: Vec<f64> = j["steps"][0]["row"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    let patches = &row[1..5];
    let max = patches.iter().fold(0.0f64, |a, &b| a.max(b));
    let img = image::open(dir.join("frame_agentview_step0001.png"))
        .unwrap()
        .to_rgb8();
    // 8 x 12 frame scaled by 32 under a 24-pixel caption; patch (r, c) covers a 4 x 6 block.
    let scale = export::figure::FrameFig::scale_for(8, 12) as u32;
    assert_eq!(img.dimensions(), (12 * scale, 8 * scale + 24));
    for (k, v) in patches.iter().enumerate() {
        let (r, c) = ((k / 2) as u32, (k % 2) as u32);
        let p = img.get_pixel(c * 6 * scale + 3 * scale, 24 + r * 4 * scale + 2 * scale);
        let o = ramp::VIRIDIS.rgb(v / max);
        let mix = |a: u8| ((128.0 + a as f64) / 2.0).round() as u8;
        assert_eq!(
            (p[0], p[1], p[2]),
            (mix(o.0), mix(o.1), mix(o.2)),
            "patch {k}"
        );
    }
}

#[test]
fn file_names_follow_the_scheme() {
    let ep = open("episodes/baku_small.h5");
    let dir = out_dir("names");
    let opts = ExportOptions {
        format: Format::Both,
        ..Default::default()
    };
    let files = export::export_step(&ep, &Cache::new(), &opts, 7, &dir).unwrap();
    let mut want: BTreeSet<String> = BTreeSet::new();
    for stem in [
        "heatmap_action_chefer_mean_step0007",
        "heatmap_action_features_chefer_mean_step0007",
        "modality_action_chefer_mean_step0007",
        "proprio_step0007",
        "action_step0007",
        "action_chunk_step0007",
        "attention_layer1_headmean_step0007",
    ] {
        want.insert(format!("{stem}.png"));
        want.insert(format!("{stem}.svg"));
    }
    want.insert("frame_agentview_step0007.png".into());
    want.insert("frame_eye_in_hand_step0007.png".into());
    want.insert("step0007.txt".into());
    want.insert("step0007.json".into());
    assert_eq!(names(&files), want);
    for f in &files {
        assert!(f.exists(), "{}", f.display());
        if f.extension().is_some_and(|e| e == "svg") {
            let s = std::fs::read_to_string(f).unwrap();
            assert!(
                s.starts_with("<svg") && s.trim_end().ends_with("</svg>"),
                "{}",
                f.display()
            );
        }
    }
    let svg = std::fs::read_to_string(dir.join("heatmap_action_chefer_mean_step0007.svg")).unwrap();
    assert!(
        svg.contains("relevancy of action"),
        "the title is text in the SVG"
    );

    // Other methods, heads and layers; a chosen third target; a demo without attention.
    let opts = ExportOptions {
        params: attnscope::relevancy::Params {
            method: Method::Rollout,
            ..Default::default()
        },
        attention: AttentionChoice {
            layer: 0,
            head: Some(1),
        },
        ..Default::default()
    };
    let files = export::export_step(&ep, &Cache::new(), &opts, 11, &dir).unwrap();
    let got = names(&files);
    for n in [
        "heatmap_rollout_step0011.png",
        "modality_rollout_step0011.png",
        "attention_layer0_head1_step0011.png",
    ] {
        assert!(got.contains(n), "{n} in {got:?}");
    }
    assert_eq!(got.iter().filter(|n| n.starts_with("heatmap_")).count(), 1);
    let demo = open("episodes/KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5#demo_0");
    let files =
        export::export_step(&demo, &Cache::new(), &ExportOptions::default(), 2, &dir).unwrap();
    let got = names(&files);
    let want: BTreeSet<String> = [
        "proprio_step0002.png",
        "action_step0002.png",
        "frame_agentview_step0002.png",
        "step0002.json",
        "frame_eye_in_hand_step0002.png",
        "step0002.txt",
    ]
    .into_iter()
    .map(String::from)
    .collect();
    assert_eq!(got, want);
    assert_eq!(export::step_part(3, 12), "step0003");
    assert_eq!(export::step_part(3, 123_457), "step000003");
}

#[test]
fn a_range_of_steps_writes_each_step_and_reports_progress() {
    let ep = open("episodes/baku_small.h5");
    let dir = out_dir("range");
    let mut timeline_calls = 0;
    let mut step_done = Vec::new();
    let files = export::export_steps(
        &ep,
        &Cache::new(),
        &ExportOptions::default(),
        &[2, 3, 4],
        &dir,
        &mut |p| match p {
            export::Progress::Timeline { .. } => timeline_calls += 1,
            export::Progress::Step { done, total } => step_done.push((done, total)),
            export::Progress::NotExported { what, .. } => panic!("not exported: {what}"),
        },
    )
    .unwrap();
    assert_eq!(step_done, vec![(1, 3), (2, 3), (3, 3)]);
    assert_eq!(
        timeline_calls,
        2 * ep.steps,
        "two main targets, one call per step"
    );
    for s in ["step0002.txt", "step0003.txt", "step0004.txt"] {
        assert!(names(&files).contains(s));
    }
    // Through the binary: --steps A:B includes both ends; nothing on stderr off a terminal.
    let d = out_dir("range_cli");
    let o = run(&[
        "export",
        &fixture("episodes/baku_small.h5"),
        "--steps",
        "9:11",
        "--out",
        d.to_str().unwrap(),
    ]);
    assert!(o.status.success());
    assert!(
        o.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let listed = String::from_utf8_lossy(&o.stdout);
    for s in ["step0009.txt", "step0010.txt", "step0011.txt"] {
        assert!(listed.contains(s) && d.join(s).exists(), "{s}");
    }
    assert!(!d.join("step0008.txt").exists());
}

#[test]
fn wrong_requests_exit_2_listing_the_valid_values() {
    let f = fixture("episodes/baku_small.h5");
    let d = out_dir("errors");
    let d = d.to_str().unwrap();
    for (args, needle) in [
        (vec!["--step", "12"], "valid: 0..=11"),
        (vec!["--steps", "10:12"], "valid: 0..=11"),
        (vec!["--steps", "3-4"], "A:B"),
        (vec!["--target", "nope"], "valid: action, action_features"),
        (vec!["--layer", "2"], "valid: 0..=1"),
        (vec!["--head", "2"], "valid: 0..=1 or mean"),
        (vec!["--head", "first"], "mean"),
        (vec!["--method", "lrp"], "chefer"),
        (vec!["--format", "jpg"], "png"),
        (vec!["--step", "1", "--all-steps"], "cannot be used"),
    ] {
        let mut a = vec!["export", f.as_str(), "--out", d];
        a.extend(args.iter().copied());
        let o = run(&a);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
    assert!(
        std::fs::read_dir(d).unwrap().next().is_none(),
        "nothing written on a wrong request"
    );
    // The library says the same, without a process.
    let ep = open("episodes/baku_small.h5");
    let bad_target = ExportOptions {
        target: Some("nope".into()),
        ..Default::default()
    };
    let e = export::export_step(&ep, &Cache::new(), &bad_target, 0, Path::new(d)).unwrap_err();
    assert!(matches!(e, ExportError::Usage(_)) && e.is_usage(), "{e}");
    let e = export::export_step(
        &ep,
        &Cache::new(),
        &ExportOptions::default(),
        12,
        Path::new(d),
    )
    .unwrap_err();
    assert!(e.is_usage() && e.to_string().contains("0..=11"), "{e}");
}

#[test]
fn unreadable_input_exits_1_and_bad_files_never_panic() {
    let d = out_dir("bad");
    let d = d.to_str().unwrap();
    let o = run(&["export", &fixture("bad/truncated.h5"), "--out", d]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("truncated.h5"));
    let o = run(&[
        "export",
        &fixture("episodes/baku_small.h5"),
        "--out",
        "/dev/null/x",
    ]);
    assert_eq!(o.status.code(), Some(1));
    for entry in std::fs::read_dir(root().join("tests/fixtures/bad")).unwrap() {
        let p = entry.unwrap().path();
        if p.extension().is_some_and(|e| e == "json") {
            continue;
        }
        let o = run(&[
            "export",
            p.to_str().unwrap(),
            "--all-steps",
            "--out",
            d,
            "--format",
            "both",
        ]);
        let code = o.status.code();
        assert!(
            matches!(code, Some(0) | Some(1)),
            "{}: exit {code:?}: {}",
            p.display(),
            String::from_utf8_lossy(&o.stderr)
        );
    }
    // NaN steps export (hatched), every step, both formats.
    let o = run(&[
        "export",
        &fixture("bad/nan_attn.h5"),
        "--all-steps",
        "--out",
        d,
        "--format",
        "both",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// `stepNNNN.json`'s readout rows are `relevancy --json`'s, bit for bit, for every method and
/// head weighting, and under a changed fusion, start layer and layer.
#[test]
fn the_step_json_rows_equal_relevancy_json_bit_for_bit() {
    for (rel, step) in [
        ("episodes/baku_small.h5", 3usize),
        ("episodes/encdec.h5", 2),
        ("episodes/baku_f64_padded.h5", 3),
    ] {
        let file = fixture(rel);
        let ep = open(rel);
        let mut variants: Vec<Vec<String>> = ["mean", "gradnorm", "max"]
            .iter()
            .map(|h| vec!["--heads".to_string(), h.to_string()])
            .collect();
        variants.push(
            [
                "--heads",
                "max",
                "--fusion",
                "min",
                "--start-layer",
                "1",
                "--layer",
                "0",
            ]
            .map(String::from)
            .to_vec(),
        );
        for flags in variants {
            let dir = out_dir(&format!(
                "json_{}_{}",
                rel.replace('/', "_"),
                flags.join("")
            ));
            let d = dir.to_string_lossy().into_owned();
            let s = step.to_string();
            let mut args = vec!["export", &file, "--step", &s, "--out", &d];
            args.extend(flags.iter().map(String::as_str));
            let o = run(&args);
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            let report: Value = serde_json::from_str(
                &std::fs::read_to_string(dir.join(format!("step{step:04}.json"))).unwrap(),
            )
            .unwrap();
            let rows = report["rows"].as_array().unwrap();
            let all = attnscope::analysis::methods(&ep);
            let grad_methods = all.iter().filter(|m| m.needs_grad()).count();
            let others = all.len() - grad_methods;
            assert_eq!(
                rows.len(),
                ep.targets.len() * grad_methods + others,
                "{rel} {flags:?}: a row per target and gradient method, and one per other method"
            );
            for row in rows {
                let method = row["method"].as_str().unwrap();
                let target = row["target"]
                    .as_str()
                    .map(str::to_string)
                    .unwrap_or_else(|| ep.targets[0].name.clone());
                let mut rargs = vec![
                    "relevancy",
                    &file,
                    "--json",
                    "--method",
                    method,
                    "--target",
                    &target,
                    "--step",
                    &s,
                ];
                rargs.extend(flags.iter().map(String::as_str));
                let o = run(&rargs);
                assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
                let j: Value = serde_json::from_slice(&o.stdout).unwrap();
                let want = &j["steps"][0]["row"];
                assert!(want.is_array(), "{rel} {method}: {j}");
                let bits = |v: &Value| -> Vec<u64> {
                    v.as_array()
                        .unwrap()
                        .iter()
                        .map(|x| x.as_f64().unwrap().to_bits())
                        .collect()
                };
                assert_eq!(
                    bits(&row["row"]),
                    bits(want),
                    "{rel} {method} {target} {flags:?}"
                );
                for k in ["heads", "fusion", "start_layer", "layer"] {
                    assert_eq!(report["params"][k], j[k], "{rel} {flags:?}: {k}");
                }
            }
        }
    }
}

/// An encoder-decoder export writes one attention figure per stack, named after it, each
/// labelled with its own queries and keys; the cross-attention is among them.
#[test]
fn an_encoder_decoder_export_names_and_labels_each_stack() {
    use attnscope::analysis::views::{attention_matrix, stacks, Stack};
    let ep = open("episodes/encdec.h5");
    let dir = out_dir("encdec_stacks");
    let opts = ExportOptions {
        format: Format::Both,
        ..Default::default()
    };
    let files = names(&export::export_step(&ep, &Cache::new(), &opts, 2, &dir).unwrap());
    for stem in [
        "attention_encoder_layer1_headmean_step0002",
        "attention_decoder_layer1_headmean_step0002",
        "attention_cross_layer1_headmean_step0002",
    ] {
        assert!(
            files.contains(&format!("{stem}.png")),
            "{stem} in {files:?}"
        );
    }
    assert!(
        !files.iter().any(|f| f.starts_with("attention_layer")),
        "{files:?}"
    );
    let enc: Vec<String> = (0..6).map(|i| format!("enc{i}")).collect();
    let queries: Vec<String> = (0..3).map(|i| format!("query{i}")).collect();
    let st = ep.read_step(2, None).unwrap();
    for info in stacks(&ep) {
        let m = attention_matrix(&info, &st, 1, None).unwrap();
        let fig = export::attention_figure(&ep, &m, ramp::VIRIDIS);
        let (rows, cols) = match info.stack {
            Stack::Encoder => (&enc, &enc),
            Stack::Decoder => (&queries, &queries),
            Stack::Cross => (&queries, &enc),
            Stack::SelfAttn => panic!("an encoder-decoder has no self stack"),
        };
        assert_eq!(&fig.row_labels, rows, "{:?}", info.stack);
        assert_eq!(&fig.col_labels, cols, "{:?}", info.stack);
        assert_eq!(fig.values.dim(), (rows.len(), cols.len()));
        assert!(fig
            .title
            .starts_with(&format!("{} attention", info.stack.name())));
        let svg = std::fs::read_to_string(dir.join(format!(
            "attention_{}_layer1_headmean_step0002.svg",
            info.stack.name()
        )))
        .unwrap();
        assert!(svg.contains(&rows[0]) && svg.contains(&cols[cols.len() - 1]));
    }
}

/// `export --format gif`: one GIF, a frame per step of the figures' size; frame k marks step k
/// on every heatmap and shows step k's camera frames.
#[test]
fn an_animation_has_a_frame_per_step_with_that_step_marked() {
    use attnscope::export::animation::{self, AnimationFormat};
    let ep = open("episodes/baku_small.h5");
    let dir = out_dir("gif");
    let cache = Cache::new();
    let opts = ExportOptions::default();
    let steps: Vec<usize> = (0..ep.steps).collect();
    let mut done = Vec::new();
    let path = animation::export_animation(
        &ep,
        &cache,
        &opts,
        &steps,
        &dir,
        AnimationFormat::Gif,
        10,
        &mut |p| {
            if let export::Progress::Step { done: d, .. } = p {
                done.push(d)
            }
        },
    )
    .unwrap();
    assert_eq!(done, (1..=ep.steps).collect::<Vec<_>>());
    assert_eq!(
        path.file_name().unwrap(),
        "animation_action_chefer_mean_step0000-0011.gif"
    );
    let frames = decode_gif(&path);
    assert_eq!(frames.len(), ep.steps, "a frame per step");
    let figs: Vec<_> = steps
        .iter()
        .map(|&k| animation::episode_frame(&ep, &cache, &opts, k).unwrap())
        .collect();
    for (k, frame) in frames.iter().enumerate() {
        let fig = &figs[k];
        let l = fig.layout();
        let img = frame.buffer();
        assert_eq!(img.dimensions(), (l.width, l.height), "frame {k}");
        assert_eq!(
            frame.delay().numer_denom_ms(),
            (100, 1),
            "10 frames a second"
        );
        assert_eq!(fig.heatmaps.len(), 2, "both main targets");
        assert_eq!(fig.lines.len(), 1, "the modality plot");
        for (h, &(ox, oy)) in fig.heatmaps.iter().zip(&l.heatmaps) {
            // The triangle above the marked column, 8 pixels above the cells.
            let g = h.grid();
            let marked: Vec<usize> = (0..g.cols)
                .filter(|&c| {
                    let (xs, _, xe, _) = g.cell(c, 0);
                    rgb_at(img, ox + (xs + xe - 1) / 2, oy + g.y0 - 8) == ramp::MARK
                })
                .collect();
            assert_eq!(marked, vec![k], "frame {k}: {}", h.title);
            // Every cell of the marked step's column, inside the outline, is the heatmap's own.
            let (xs, _, xe, _) = g.cell(k, 0);
            for i in 0..g.rows {
                let (_, ys, _, ye) = g.cell(k, i);
                let got = rgb_at(img, ox + (xs + xe - 1) / 2, oy + (ys + ye - 1) / 2);
                let want = ramp::VIRIDIS.rgb(h.values[[k, i]]);
                let d = ramp::distance(got, want);
                assert!(d < 16.0, "frame {k} cell {i}: {got:?} vs {want:?}");
            }
        }
        // The cameras are step k's: nearer to its frames than to any other step's.
        for (c, (cam, &at)) in fig.cameras.iter().zip(&l.cameras).enumerate() {
            let own = camera_error(img, at, cam);
            for (j, other) in figs.iter().enumerate() {
                if j != k {
                    let e = camera_error(img, at, &other.cameras[c]);
                    assert!(
                        own < 0.5 * e,
                        "frame {k} camera {c}: {own} vs step {j}'s {e}"
                    );
                }
            }
        }
    }
}

/// Through the binary: `--format gif` animates every step by default, `--steps` a range.
#[test]
fn export_format_gif_through_the_binary() {
    let d = out_dir("gif_cli");
    let file = fixture("episodes/baku_small.h5");
    let o = run(&[
        "export",
        &file,
        "--format",
        "gif",
        "--out",
        d.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let listed = String::from_utf8_lossy(&o.stdout);
    let path = d.join("animation_action_chefer_mean_step0000-0011.gif");
    assert_eq!(listed.trim(), path.to_string_lossy());
    assert_eq!(decode_gif(&path).len(), 12);
    let o = run(&[
        "export",
        &file,
        "--format",
        "gif",
        "--steps",
        "3:5",
        "--fps",
        "5",
        "--method",
        "rollout",
        "--out",
        d.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let frames = decode_gif(&d.join("animation_rollout_step0003-0005.gif"));
    assert_eq!(frames.len(), 3);
    assert_eq!(frames[0].delay().numer_denom_ms(), (200, 1));
    // A demonstration without attention: its cameras and series.
    let demo = fixture("episodes/KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5#demo_1");
    let o = run(&[
        "export",
        &demo,
        "--format",
        "gif",
        "--out",
        d.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(decode_gif(&d.join("animation_step0000-0010.gif")).len(), 11);
    for bad in [["--fps", "0"], ["--steps", "5:99"]] {
        let o = run(&[
            "export",
            &file,
            "--format",
            "gif",
            bad[0],
            bad[1],
            "--out",
            d.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(2), "{bad:?}");
    }
}

/// `--format mp4` pipes raw RGB frames to ffmpeg (here a stand-in that keeps them), and says
/// clearly, with exit 2, where there is no ffmpeg.
#[test]
fn export_format_mp4_pipes_frames_to_ffmpeg() {
    use attnscope::export::animation;
    use std::os::unix::fs::PermissionsExt;
    let d = out_dir("mp4");
    let file = fixture("episodes/baku_small.h5");
    let bin_dir = d.join("bin");
    std::fs::create_dir_all(&bin_dir).unwrap();
    let fake = bin_dir.join("ffmpeg");
    // PATH holds only this directory: the stand-in names what it runs by full path.
    let cat = ["/bin/cat", "/usr/bin/cat"]
        .into_iter()
        .find(|p| Path::new(p).exists())
        .unwrap();
    std::fs::write(
        &fake,
        format!(
            "#!/bin/sh\necho \"$@\" > '{}'\nfor last; do :; done\n{cat} > \"$last\"\n",
            bin_dir.join("args.txt").display()
        ),
    )
    .unwrap();
    std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).unwrap();
    let out = d.join("out");
    let o = Command::new(env!("CARGO_BIN_EXE_attnscope"))
        .args([
            "export",
            &file,
            "--format",
            "mp4",
            "--out",
            out.to_str().unwrap(),
        ])
        .env("PATH", &bin_dir)
        .env_remove("ATTNSCOPE_FFMPEG")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mp4 = out.join("animation_action_chefer_mean_step0000-0011.mp4");
    let ep = open("episodes/baku_small.h5");
    let l = animation::episode_frame(&ep, &Cache::new(), &ExportOptions::default(), 0)
        .unwrap()
        .layout();
    let raw = std::fs::read(&mp4).unwrap();
    assert_eq!(raw.len(), (l.width * l.height * 3) as usize * ep.steps);
    assert!(
        l.width.is_multiple_of(2) && l.height.is_multiple_of(2),
        "even, for yuv420p"
    );
    let args = std::fs::read_to_string(bin_dir.join("args.txt")).unwrap();
    for a in [
        "-f rawvideo -pix_fmt rgb24".to_string(),
        format!("-s {}x{}", l.width, l.height),
        "-framerate 10".into(),
        "-i -".into(),
    ] {
        assert!(args.contains(&a), "{a} in {args}");
    }
    // Frame k of the stream is the figure of step k, byte for byte.
    for k in [0usize, 7] {
        let fig =
            animation::episode_frame(&ep, &Cache::new(), &ExportOptions::default(), k).unwrap();
        let (_, _, rgb) = animation::render_rgb(&fig).unwrap();
        let n = rgb.len();
        assert!(raw[k * n..(k + 1) * n] == rgb[..], "frame {k}");
    }
    // An ffmpeg that fails: its words, exit 1.
    std::fs::write(&fake, "#!/bin/sh\necho 'Unknown encoder' >&2\nexit 1\n").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_attnscope"))
        .args([
            "export",
            &file,
            "--format",
            "mp4",
            "--out",
            out.to_str().unwrap(),
        ])
        .env("PATH", &bin_dir)
        .env_remove("ATTNSCOPE_FFMPEG")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("ffmpeg said: Unknown encoder"), "{err}");
    // No ffmpeg at all: a wrong command line for this machine, said before anything is read.
    let empty = d.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_attnscope"))
        .args([
            "export",
            "no-such-file.h5",
            "--format",
            "mp4",
            "--out",
            out.to_str().unwrap(),
        ])
        .env("PATH", &empty)
        .env_remove("ATTNSCOPE_FFMPEG")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert_eq!(
        String::from_utf8_lossy(&o.stderr),
        format!("attnscope: {}\n", animation::no_ffmpeg())
    );
}

/// The text of every `<text>` element of an SVG, trimmed.
fn svg_texts(svg: &str) -> Vec<String> {
    svg.split("</text>")
        .filter_map(|t| t.rsplit_once('>').map(|(_, s)| s.trim().to_string()))
        .collect()
}

/// Every row of a heatmap figure is labelled up to 120 rows (BAKU with history has 35 tokens
/// and more), each label once in the SVG's text; above that they are thinned.
#[test]
fn a_heatmap_figure_labels_every_row() {
    use attnscope::export::figure::HeatmapFig;
    let dir = out_dir("labels");
    for n in [5usize, 35, 41, 100, 120, 200] {
        let labels: Vec<String> = (0..n).map(|i| format!("tok{i}")).collect();
        let fig = HeatmapFig {
            title: "t".into(),
            subtitle: "s".into(),
            labels: labels.clone(),
            values: ndarray::Array2::from_shape_fn((6, n), |(t, i)| ((t + i) % 7) as f64 / 6.0),
            range: (0.0, 1.0),
            present: None,
            step: 2,
            ramp: ramp::VIRIDIS,
        };
        let stem = format!("rows{n}");
        export::write_figure(&fig, &dir, &stem, Format::Svg).unwrap();
        let svg = std::fs::read_to_string(dir.join(format!("{stem}.svg"))).unwrap();
        let texts = svg_texts(&svg);
        let drawn = labels
            .iter()
            .filter(|l| texts.iter().filter(|t| t == l).count() == 1)
            .count();
        if n <= 120 {
            assert_eq!(drawn, n, "{n} rows: every label drawn");
            // Rows at least as tall as the labels' font.
            let g = fig.grid();
            assert!(g.h / n as i32 >= 10, "{n} rows of {} px", g.h / n as i32);
        } else {
            assert!(drawn < n && drawn >= n / 3, "{n} rows: {drawn} labels");
        }
    }
}

/// A tick at zero reads `0`, not the float residue of summed steps (`-2.22e-16`), on the ±1
/// gripper action's axis and any other.
#[test]
fn a_tick_at_zero_reads_zero() {
    use attnscope::export::figure::{fmt_tick, LinesFig};
    assert_eq!(fmt_tick(-2.220446049250313e-16, 2.2), "0");
    assert_eq!(fmt_tick(-5.551115123125783e-17, 0.5), "0");
    assert_eq!(fmt_tick(0.25, 0.5), "0.25");
    assert_eq!(
        fmt_tick(1e-5, 1e-4),
        "1.00e-5",
        "a real small value keeps its digits"
    );
    let dir = out_dir("ticks");
    let gripper = ndarray::Array2::from_shape_fn((40, 2), |(t, d)| {
        if d == 0 {
            if (t / 7) % 2 == 0 {
                -1.0
            } else {
                1.0
            }
        } else {
            0.3 * (t as f64 / 5.0).sin()
        }
    });
    for (stem, data) in [
        ("gripper", gripper.clone()),
        ("tenths", gripper.mapv(|x| x * 0.1 + 0.05)),
    ] {
        let fig = LinesFig {
            title: "action".into(),
            x_desc: "step",
            y_desc: "action".into(),
            names: vec!["gripper".into(), "dz".into()],
            data,
            step: 3,
            invalid: Vec::new(),
            y_range: None,
        };
        export::write_figure(&fig, &dir, stem, Format::Svg).unwrap();
        let svg = std::fs::read_to_string(dir.join(format!("{stem}.svg"))).unwrap();
        let texts = svg_texts(&svg);
        assert!(
            !texts.iter().any(|t| t.contains("e-1") || t.contains("e-2")),
            "{stem}: {texts:?}"
        );
        if stem == "gripper" {
            assert!(texts.iter().any(|t| t == "0"), "{stem}: {texts:?}");
        }
    }
}

/// A line figure's title longer than its plot is cut at its end with an ellipsis (its start,
/// what the figure is of, kept), a short one drawn whole.
#[test]
fn a_long_line_figure_title_is_cut_at_its_end() {
    use attnscope::export::figure::LinesFig;
    let dir = out_dir("long_title");
    let long = format!(
        "deletion curves · target action · {}",
        "a_long_file_name_".repeat(12)
    );
    for (stem, title) in [("long", long.clone()), ("short", "action".to_string())] {
        let fig = LinesFig {
            title: title.clone(),
            x_desc: "step",
            y_desc: "action".into(),
            names: vec!["dx".into()],
            data: ndarray::Array2::from_shape_fn((10, 1), |(t, _)| t as f64),
            step: 3,
            invalid: Vec::new(),
            y_range: None,
        };
        export::write_figure(&fig, &dir, stem, Format::Svg).unwrap();
        let svg = std::fs::read_to_string(dir.join(format!("{stem}.svg"))).unwrap();
        let texts = svg_texts(&svg);
        if stem == "short" {
            assert!(texts.contains(&title), "{texts:?}");
        } else {
            let cut = texts
                .iter()
                .find(|t| t.starts_with("deletion curves · target action · a_long"))
                .unwrap_or_else(|| panic!("{texts:?}"));
            assert!(cut.ends_with('…') && cut.len() < long.len() / 2, "{cut}");
        }
    }
}
