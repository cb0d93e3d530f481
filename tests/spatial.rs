//! Issue 15: image-space maps inside the camera tokens (FORMAT.md `steps/spatial`). The fixture
//! (`tests/fixtures/make_spatial_episode.py`) puts every map's mass in the top-left quarter of
//! the frame as shown; agentview is stored upside down, its maps with it.

mod common;
#[path = "common/gif.rs"]
mod gif;
#[path = "common/python.rs"]
mod python;

use std::process::Command;

use attnscope::analysis::views::{frame_overlay, OverlayScale, OverlaySource};
use attnscope::export::{self, ramp, ExportOptions};
use common::harness::{app, keys, settle};
use serde_json::Value;

fn file() -> String {
    format!(
        "{}/tests/fixtures/spatial/spatial.h5",
        env!("CARGO_MANIFEST_DIR")
    )
}

fn run(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_attnscope"))
        .args(args)
        .output()
        .unwrap()
}

/// The share of a map's mass in its top-left quarter.
fn top_left(map: &[Vec<f64>]) -> f64 {
    let (h, w) = (map.len(), map[0].len());
    let all: f64 = map.iter().flatten().sum();
    let tl: f64 = map[..h / 2]
        .iter()
        .map(|r| r[..w / 2].iter().sum::<f64>())
        .sum();
    tl / all
}

#[test]
fn the_map_is_read_upright_with_its_frame_and_its_mass_is_where_the_target_looked() {
    for cam in ["agentview", "eye_in_hand"] {
        let o = run(&[
            "relevancy",
            &file(),
            "--spatial",
            cam,
            "--step",
            "1",
            "--json",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(
            (v["height"].as_u64(), v["width"].as_u64()),
            (Some(8), Some(8))
        );
        assert_eq!(v["method"], "grad_x_act");
        let map: Vec<Vec<f64>> = serde_json::from_value(v["map"].clone()).unwrap();
        let share = top_left(&map);
        assert!(
            share > 0.9,
            "{cam}: {share} of the mass in the top-left quarter"
        );
    }
    // A camera without the map says so, naming what the file has.
    let o = run(&[
        "relevancy",
        &file(),
        "--spatial",
        "eye_in_hand",
        "--spatial-method",
        "gradcam",
    ]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("gradcam/action/eye_in_hand") && e.contains("gradcam/action/agentview"),
        "{e}"
    );
}

/// The export's spatial frame is the frame with the stored map resampled over it: each pixel
/// the blend of the frame's pixel and the ramp at the map's value (over its max) at the cell
/// the pixel falls in. The map is read here by h5py, flipped as its frame is.
#[test]
fn the_exported_overlay_is_the_stored_map_resampled() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_string_lossy().into_owned();
    let o = run(&["export", &file(), "--step", "2", "--out", &d]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for name in [
        "frame_agentview_spatial_action_step0002.png",
        "frame_agentview_spatial_gradcam_action_step0002.png",
        "frame_eye_in_hand_spatial_action_step0002.png",
    ] {
        assert!(dir.path().join(name).exists(), "{name}");
    }
    assert!(!dir
        .path()
        .join("frame_eye_in_hand_spatial_gradcam_action_step0002.png")
        .exists());
    let script = format!(
        "import h5py, json, numpy as np\n\
         f = h5py.File({:?})\n\
         m = f['steps/spatial/grad_x_act/action/agentview'][2].astype(float)[::-1]\n\
         px = f['frames/agentview'][2][::-1]\n\
         print(json.dumps({{'map': (m / m.max()).tolist(), 'px': px.astype(int).tolist()}}))",
        file()
    );
    let o = Command::new(python::python())
        .args(["-c", &script])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    let map: Vec<Vec<f64>> = serde_json::from_value(v["map"].clone()).unwrap();
    let px: Vec<Vec<Vec<i64>>> = serde_json::from_value(v["px"].clone()).unwrap();
    let img = image::open(
        dir.path()
            .join("frame_agentview_spatial_action_step0002.png"),
    )
    .unwrap()
    .to_rgb8();
    let scale = export::figure::FrameFig::scale_for(32, 32) as u32;
    for (y, x) in [
        (0usize, 0usize),
        (5, 9),
        (12, 3),
        (20, 20),
        (31, 31),
        (15, 16),
    ] {
        let v = map[y * 8 / 32][x * 8 / 32];
        let o = ramp::VIRIDIS.rgb(v);
        let p = &px[y][x];
        let mix = |a: i64, b: u8| ((a as f64 + b as f64) / 2.0).round() as u8;
        let want = (mix(p[0], o.0), mix(p[1], o.1), mix(p[2], o.2));
        let got = img.get_pixel(
            x as u32 * scale + scale / 2,
            24 + y as u32 * scale + scale / 2,
        );
        assert_eq!(
            (got[0], got[1], got[2]),
            want,
            "pixel ({y}, {x}), map value {v}"
        );
    }
}

/// In the app: o lays the map over the frames, O cycles the sources, a camera without that
/// map says so, i scales by the camera's share; the view model is the export's.
#[test]
fn the_app_overlays_the_map_and_says_where_there_is_none() {
    let ep = attnscope::episode::open_one(&file()).unwrap();
    let mut a = app(vec![ep.clone()], 120, 40);
    settle(&mut a);
    keys(&mut a, "o");
    assert_eq!(
        a.overlay_source(),
        Some(OverlaySource::Spatial("grad_x_act"))
    );
    settle(&mut a);
    let t = common::harness::text(&a);
    assert!(t.contains("overlay grad_x_act · max"), "{t}");
    keys(&mut a, "O");
    assert_eq!(a.overlay_source(), Some(OverlaySource::Spatial("gradcam")));
    settle(&mut a);
    let t = common::harness::text(&a);
    assert!(t.contains("eye_in_hand · no map"), "{t}");
    // Share scaling: the camera with the smaller share of the readout row is dimmer.
    let tl = attnscope::analysis::timeline(&ep, "action", &Default::default(), |_, _| true)
        .unwrap()
        .unwrap();
    let src = OverlaySource::Spatial("grad_x_act");
    let plain = frame_overlay(
        &ep,
        Some(&tl),
        src,
        OverlayScale::CameraMax,
        "action",
        "eye_in_hand",
        1,
    )
    .unwrap()
    .unwrap();
    let shared = frame_overlay(
        &ep,
        Some(&tl),
        src,
        OverlayScale::Share,
        "action",
        "eye_in_hand",
        1,
    )
    .unwrap()
    .unwrap();
    let row = tl.rows.row(1);
    let (av, eih) = (row[1], row[2]);
    let want = eih / av.max(eih);
    assert!(
        (shared.factor - want).abs() < 1e-12,
        "{} vs {want}",
        shared.factor
    );
    let max = |m: &ndarray::Array2<f64>| m.iter().fold(0.0f64, |x, &y| x.max(y));
    assert!((max(&plain.values) - 1.0).abs() < 1e-12);
    assert!((max(&shared.values) - want).abs() < 1e-12);
    let _ = ExportOptions::default();
}

/// A GIF whose map is 0 everywhere at one step only, with the recorder's long words of why:
/// that frame says them whole under its camera ("zero everywhere: ..." in lines of their own),
/// and is not cut to the first frame's size: every frame has the same layout, the camera row
/// as tall as the words need, and the frame written is the frame drawn, to its last row.
#[test]
fn the_animation_says_zero_everywhere_whole_and_cuts_no_frame() {
    use attnscope::analysis::Cache;
    use attnscope::export::animation::{self, AnimationFormat};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("zero2.h5");
    std::fs::copy(file(), &path).unwrap();
    let p = path.to_string_lossy().into_owned();
    let why = "Grad-CAM's channel weights (the spatial mean of dy/dF_c of encoder.net.4) are 0 at \
               every step: F feeds a spatial softmax, which ignores a constant added to a channel, \
               so each channel's gradient sums to 0 over the positions; take Grad-CAM before it \
               (the spec's gradcam_module, the encoder's last convolution)";
    let script = format!(
        "import h5py\n\
         f = h5py.File({p:?}, 'r+')\n\
         d = f['steps/spatial/gradcam/action/agentview']\n\
         d[2] = 0\n\
         d.attrs['degenerate'] = {why:?}\n"
    );
    let o = Command::new(python::python())
        .args(["-c", &script])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ep = attnscope::episode::open_one(&p).unwrap();
    let cache = Cache::new();
    let opts = ExportOptions {
        frame_map: Some("gradcam".into()),
        ..Default::default()
    };
    let steps: Vec<usize> = (0..ep.steps).collect();
    let gif_path = animation::export_animation(
        &ep,
        &cache,
        &opts,
        &steps,
        dir.path(),
        AnimationFormat::Gif,
        10,
        &mut |_| {},
    )
    .unwrap();
    let frames = gif::decode_gif(&gif_path);
    let figs: Vec<_> = steps
        .iter()
        .map(|&k| animation::episode_frame(&ep, &cache, &opts, k).unwrap())
        .collect();
    let cam = ep
        .cameras
        .iter()
        .position(|c| c.name == "agentview")
        .unwrap();
    assert_eq!(
        figs[2].cameras[cam].legend.as_deref(),
        Some(format!("zero everywhere: {why}").as_str())
    );
    assert!(figs[2].cameras[cam].overlay.is_none());
    assert!(figs[0].cameras[cam].overlay.is_some(), "step 0 has its map");
    let l0 = figs[0].layout();
    for (k, (fig, frame)) in figs.iter().zip(&frames).enumerate() {
        let l = fig.layout();
        assert_eq!(l, l0, "step {k}: the layout of every frame is the first's");
        let (w, h, rgb) = animation::render_rgb(fig).unwrap();
        assert_eq!((w, h), (l.width, l.height));
        let img = frame.buffer();
        assert_eq!(
            img.dimensions(),
            (w, h),
            "step {k}: the GIF's frame is the frame drawn"
        );
        // The GIF's pixels are the drawing's (within its palette), to the last row.
        let mut err = 0u64;
        let rows = 40;
        for y in h - rows..h {
            for x in 0..w {
                let i = (y * w + x) as usize * 3;
                let g = img.get_pixel(x, y);
                err += (0..3)
                    .map(|c| rgb[i + c].abs_diff(g[c]) as u64)
                    .sum::<u64>();
            }
        }
        let mean = err as f64 / (rows * w * 3) as f64;
        assert!(
            mean < 4.0,
            "step {k}: the bottom rows differ by {mean} on average"
        );
    }
    // Frame 2's words: ink in each of the lines under the camera, the last one too.
    let (cx, cy) = l0.cameras[cam];
    let f = &figs[2].cameras[cam];
    let (fh, _, _) = f.pixels.dim();
    let (fw, total_h) = {
        use attnscope::export::figure::Figure;
        f.size()
    };
    let below = cy + 24 + (fh * f.scale) as i32;
    let bottom = cy + total_h as i32;
    let img = frames[2].buffer();
    let ink = |y0: i32, y1: i32| {
        (y0..y1)
            .flat_map(|y| (cx..cx + fw as i32).map(move |x| (x, y)))
            .filter(|&(x, y)| {
                let (r, g, b) = gif::rgb_at(img, x, y);
                (r as u32 + g as u32 + b as u32) < 300
            })
            .count()
    };
    let lines = ((bottom - below - 8) / 15) as usize;
    assert!(lines >= 3, "the words take several lines: {lines}");
    for i in 0..lines as i32 {
        let y0 = below + 6 + 15 * i;
        assert!(ink(y0, y0 + 14) > 30, "line {i} of the words is drawn");
    }
    // Frame 0 under the same camera: its colour bar, no words.
    assert!(figs[0].cameras[cam]
        .legend
        .as_deref()
        .is_some_and(|l| !l.starts_with("zero")));
}

/// The GIF of an episode carries the image-space map over its frames (issue 15): each camera of
/// an animation frame is the spatial figure of that step (the stored map over the frame, the
/// export's one view), nearer to it than to the plain frame; `--frame-map none` draws the plain
/// frame; a method the file does not hold is refused, naming the ones it does.
#[test]
fn the_animation_carries_the_map_over_the_frames() {
    use attnscope::analysis::Cache;
    use attnscope::export::animation::{self, AnimationFormat};
    let ep = attnscope::episode::open_one(&file()).unwrap();
    let cache = Cache::new();
    let opts = ExportOptions::default();
    let plain = ExportOptions {
        frame_map: None,
        ..Default::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let steps: Vec<usize> = (0..ep.steps).collect();
    let path = animation::export_animation(
        &ep,
        &cache,
        &opts,
        &steps,
        dir.path(),
        AnimationFormat::Gif,
        10,
        &mut |_| {},
    )
    .unwrap();
    let frames = gif::decode_gif(&path);
    assert_eq!(frames.len(), ep.steps);
    for (k, frame) in frames.iter().enumerate() {
        let fig = animation::episode_frame(&ep, &cache, &opts, k).unwrap();
        let bare = animation::episode_frame(&ep, &cache, &plain, k).unwrap();
        let l = fig.layout();
        for (c, cam) in ep.cameras.iter().enumerate() {
            let want = frame_overlay(
                &ep,
                None,
                OverlaySource::Spatial(attnscope::episode::intern("grad_x_act")),
                OverlayScale::CameraMax,
                "action",
                &cam.name,
                k,
            )
            .unwrap()
            .expect("the fixture has grad_x_act maps of both cameras")
            .values;
            assert_eq!(
                fig.cameras[c].overlay.as_ref(),
                Some(&want),
                "step {k} {}",
                cam.name
            );
            assert!(
                bare.cameras[c].overlay.is_none(),
                "frame_map none: the plain frame"
            );
            let own = gif::camera_error(frame.buffer(), l.cameras[c], &fig.cameras[c]);
            let other = gif::camera_error(frame.buffer(), l.cameras[c], &bare.cameras[c]);
            assert!(
                own < 0.5 * other,
                "step {k} {}: {own} vs the plain frame's {other}",
                cam.name
            );
        }
    }
    let d = dir.path().to_string_lossy().into_owned();
    let o = run(&[
        "export",
        &file(),
        "--format",
        "gif",
        "--frame-map",
        "none",
        "--out",
        &d,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run(&[
        "export",
        &file(),
        "--format",
        "gif",
        "--frame-map",
        "saliency",
        "--out",
        &d,
    ]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("--frame-map \"saliency\"") && e.contains("it holds grad_x_act, gradcam"),
        "{e}"
    );
}

/// A map that is 0 at every position (Grad-CAM at a spatial softmax's input: the recorder's
/// attr `degenerate` says so) is not drawn as a map: `relevancy --spatial` prints "zero
/// everywhere:" and the file's words in place of the grid (JSON: `zero`), the overlay is none,
/// the export's spatial frame is the plain frame with the words as its legend, and the app's
/// camera panel says it.
#[test]
fn a_map_zero_everywhere_says_why_instead_of_being_drawn() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("zero.h5");
    std::fs::copy(file(), &path).unwrap();
    let p = path.to_string_lossy().into_owned();
    let why = "Grad-CAM at the spatial softmax's input: its weights are 0";
    let script = format!(
        "import h5py\n\
         f = h5py.File({p:?}, 'r+')\n\
         d = f['steps/spatial/gradcam/action/agentview']\n\
         d[...] = 0\n\
         d.attrs['degenerate'] = {why:?}\n"
    );
    let o = Command::new(python::python())
        .args(["-c", &script])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let args = [
        "relevancy",
        &p,
        "--spatial",
        "agentview",
        "--spatial-method",
        "gradcam",
        "--step",
        "2",
    ];
    let o = run(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t = String::from_utf8_lossy(&o.stdout);
    assert!(t.contains(&format!("zero everywhere: {why}")), "{t}");
    assert!(!t.contains("0.000e0"), "no grid of zeros: {t}");
    let mut json = args.to_vec();
    json.push("--json");
    let o = run(&json);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["zero"], format!("zero everywhere: {why}"));
    // The other camera's map is untouched: no words.
    let o = run(&[
        "relevancy",
        &p,
        "--spatial",
        "agentview",
        "--step",
        "2",
        "--json",
    ]);
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["zero"].is_null(), "{v}");

    let ep = attnscope::episode::open_one(&p).unwrap();
    let src = OverlaySource::Spatial(attnscope::episode::intern("gradcam"));
    let ov = frame_overlay(
        &ep,
        None,
        src,
        OverlayScale::CameraMax,
        "action",
        "agentview",
        2,
    )
    .unwrap();
    assert!(ov.is_none(), "no overlay for a map of zeros");
    let fig = export::spatial_frame_figure(
        &ep,
        "agentview",
        "gradcam",
        "action",
        &ExportOptions::default(),
        2,
    )
    .unwrap()
    .expect("the frame with the words");
    assert!(fig.overlay.is_none());
    assert_eq!(
        fig.legend.as_deref(),
        Some(format!("zero everywhere: {why}").as_str())
    );
    let out = tempfile::tempdir().unwrap();
    let d = out.path().to_string_lossy().into_owned();
    let o = run(&["export", &p, "--step", "2", "--out", &d]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out
        .path()
        .join("frame_agentview_spatial_gradcam_action_step0002.png")
        .exists());

    let mut a = app(vec![ep], 200, 60);
    settle(&mut a);
    keys(&mut a, "oO");
    assert_eq!(a.overlay_source(), Some(OverlaySource::Spatial("gradcam")));
    settle(&mut a);
    let t = common::harness::text(&a);
    assert!(t.contains("zero everywhere"), "{t}");
}
