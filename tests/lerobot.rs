//! LeRobot datasets as episodes, on the tiny committed datasets of tests/fixtures/lerobot/
//! (tests/fixtures/make_lerobot_fixtures.py: pyarrow's Parquet in LeRobot's layouts, clips
//! encoded by Debian's ffmpeg): the episode index of v2.1 and v3.0, both spellings of the task
//! column, state and action with and without the `observation.` prefix, PNG inside the
//! Parquet, AV1 (LeRobot's libsvtav1 settings, two episodes joined in one MP4) and H.264 with
//! B-frames against ffmpeg's own decoding of the same clips, an HEVC camera named as not
//! decoded while the episode still opens, and bad input (a missing video, a cut MP4, a Parquet
//! without the columns, an info.json of an unknown version) each named in its error.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use attnscope::episode::{self, catalog, Episode, Kind};
use ndarray::Array3;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/lerobot")
        .join(name)
}

fn open(name: &str) -> Vec<Episode> {
    episode::open(&fixture(name).to_string_lossy()).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// The fixture script's source frame: a ramp, white top rows, a moving square.
fn source_frame(e: usize, t: usize, size: usize) -> Array3<u8> {
    let ramp = |i: usize| (i as f64 * 255.0 / (size - 1) as f64) as u8;
    let s = size / 4;
    let c = (8 * t) % (size - s);
    Array3::from_shape_fn((size, size, 3), |(y, x, ch)| {
        if y < size / 8 {
            255
        } else if (size / 2..size / 2 + s).contains(&y) && (c..c + s).contains(&x) {
            [250, 250, 40][ch]
        } else {
            [ramp(x), ramp(size - 1 - x), (60 + 40 * e) as u8][ch]
        }
    })
}

fn png(path: &Path) -> Array3<u8> {
    let img = image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    Array3::from_shape_vec((h, w, 3), img.into_raw()).unwrap()
}

/// (max, mean) absolute difference.
fn diff(a: &Array3<u8>, b: &Array3<u8>) -> (u8, f64) {
    assert_eq!(a.dim(), b.dim());
    let d: Vec<u8> = a
        .iter()
        .zip(b.iter())
        .map(|(x, y)| x.abs_diff(*y))
        .collect();
    let max = d.iter().copied().max().unwrap_or(0);
    (
        max,
        d.iter().map(|&x| x as f64).sum::<f64>() / d.len() as f64,
    )
}

#[test]
fn a_v3_dataset_lists_its_episodes_with_task_length_reward_and_success() {
    let eps = open("v3_av1");
    assert_eq!(eps.len(), 2);
    let root = fixture("v3_av1");
    assert_eq!(eps[0].address, format!("{}#episode_0", root.display()));
    assert_eq!(eps[1].address, format!("{}#episode_1", root.display()));
    assert_eq!(eps[0].kind, Kind::LerobotEpisode);
    assert_eq!(eps[0].kind.as_str(), "lerobot");
    assert_eq!((eps[0].steps, eps[1].steps), (5, 4));
    assert_eq!(
        eps[0].task_name().as_deref(),
        Some("put the bowl on the plate")
    );
    assert_eq!(eps[1].task_name().as_deref(), Some("open the top drawer"));
    // next.success: episode 0 succeeds at its last step, episode 1 never.
    assert_eq!(eps[0].succeeded(), Some(true));
    assert_eq!(eps[0].first_success(), Some(4));
    assert_eq!(eps[1].succeeded(), Some(false));
    assert_eq!(eps[0].meta_str("reward").as_deref(), Some("1"));
    assert_eq!(eps[0].meta_str("codebase_version").as_deref(), Some("v3.0"));
    let cams: Vec<&str> = eps[0].cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(cams, ["image", "wrist_image"]);
    let names: Vec<&str> = eps[0].series.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["proprio", "action", "reward", "success"]);
    assert_eq!(eps[0].series[0].columns, ["x", "y"]);
    assert_eq!(eps[0].series[1].columns, ["dx", "dy"]);
}

#[test]
fn series_are_the_written_values_row_by_row() {
    for name in ["v3_av1", "v3_h264", "v21_images"] {
        for (e, ep) in open(name).iter().enumerate() {
            let p = ep.read_series("proprio").unwrap();
            let a = ep.read_series("action").unwrap();
            let r = ep.read_series("reward").unwrap();
            assert_eq!(p.data.nrows(), ep.steps, "{name}");
            for t in 0..ep.steps {
                let (e, tf) = (e as f64, t as f64);
                assert_eq!(p.data.row(t).to_vec(), [e + 0.25 * tf, -tf], "{name} {t}");
                assert_eq!(
                    a.data.row(t).to_vec(),
                    [0.5 * tf, e - 0.125 * tf],
                    "{name} {t}"
                );
                assert_eq!(r.data[[t, 0]], if t == ep.steps - 1 { 1.0 } else { 0.0 });
            }
        }
    }
}

#[test]
fn the_other_spellings_open_alike() {
    // v3_h264: tasks.parquet with a `task` column, fps 10.0, `video_info`, `state`/`actions`.
    let eps = open("v3_h264");
    assert_eq!(eps[1].task_name().as_deref(), Some("open the top drawer"));
    assert_eq!(eps[0].meta_str("fps").as_deref(), Some("10"));
    let names: Vec<&str> = eps[0].series.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names[..2], ["proprio", "action"]);
    // v2.1: one Parquet per episode, the jsonl index.
    let eps = open("v21_images");
    assert_eq!(eps.len(), 2);
    assert_eq!(
        eps[1].address,
        format!("{}#episode_1", fixture("v21_images").display())
    );
    assert_eq!(eps[1].steps, 4);
    assert_eq!(eps[0].meta_str("codebase_version").as_deref(), Some("v2.1"));
    assert_eq!(eps[0].succeeded(), Some(true));
}

#[test]
fn one_episode_by_its_address() {
    let a = format!("{}#episode_1", fixture("v3_av1").display());
    let ep = episode::open_one(&a).unwrap();
    assert_eq!(ep.address, a);
    assert_eq!(ep.steps, 4);
    let e = episode::open(&format!("{}#episode_7", fixture("v3_av1").display()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("episode_7") && e.contains("episode_0"), "{e}");
}

#[test]
fn png_frames_inside_the_parquet_are_exact() {
    for (name, cam) in [("v3_av1", "wrist_image"), ("v21_images", "image")] {
        for (e, ep) in open(name).iter().enumerate() {
            for t in (0..ep.steps).rev() {
                let f = ep.read_frame(cam, t).unwrap();
                assert_eq!(
                    f.pixels,
                    source_frame(e, t, 8),
                    "{name} episode {e} frame {t}"
                );
            }
        }
    }
}

/// Every frame of a video camera, in an order that steps forward, back and jumps, against
/// ffmpeg's decoding of the same file (the YUV is decoded exactly by both; the RGB conversion
/// may round differently) and against the source frame (a lossy encoding: loosely).
fn check_video(name: &str) {
    let eps = open(name);
    let mut order: Vec<(usize, usize)> = Vec::new();
    for (e, ep) in eps.iter().enumerate() {
        order.extend((0..ep.steps).map(|t| (e, t)));
    }
    let back: Vec<(usize, usize)> = order.iter().rev().copied().collect();
    let jumps: Vec<(usize, usize)> = [3usize, 0, 7, 2, 8, 1]
        .iter()
        .filter_map(|&i| order.get(i).copied())
        .collect();
    for (e, t) in order.iter().chain(&back).chain(&jumps).copied() {
        let f = eps[e]
            .read_frame("image", t)
            .unwrap_or_else(|err| panic!("{err}"));
        let reference =
            png(&fixture(name).join(format!("reference/image/episode_{e}_frame_{t}.png")));
        let (max, mean) = diff(&f.pixels, &reference);
        assert!(
            max <= 3 && mean < 1.0,
            "{name} episode {e} frame {t}: {max} max, {mean:.2} mean off ffmpeg's decoding"
        );
        let (_, mean) = diff(&f.pixels, &source_frame(e, t, 64));
        assert!(
            mean < 12.0,
            "{name} episode {e} frame {t}: {mean:.2} off the source"
        );
    }
}

#[test]
fn av1_frames_decode_as_ffmpeg_decodes_them() {
    check_video("v3_av1");
}

#[test]
fn h264_frames_with_b_frames_decode_as_ffmpeg_decodes_them() {
    check_video("v3_h264");
}

/// The cameras' decoders run on threads of their own, decoding ahead of the frames read:
/// frames read at once from several threads, in different orders, after a close and with a
/// camera hinted by the other's reads, are the frames read one by one.
#[test]
fn frames_read_from_several_threads_at_once_are_those_read_one_by_one() {
    let eps = open("v3_av1");
    let mut one_by_one = Vec::new();
    for ep in &eps {
        for cam in ["image", "wrist_image"] {
            for t in 0..ep.steps {
                one_by_one.push(((ep.address.clone(), cam, t), ep.read_frame(cam, t).unwrap()));
            }
        }
        ep.release();
    }
    let eps = open("v3_av1");
    std::thread::scope(|s| {
        for (n, order) in [false, true, false, true].into_iter().enumerate() {
            let (eps, one_by_one) = (&eps, &one_by_one);
            s.spawn(move || {
                let mut all: Vec<_> = one_by_one.iter().collect();
                if order {
                    all.reverse();
                }
                let turn = n * 3 % all.len();
                all.rotate_left(turn);
                for ((address, cam, t), want) in all {
                    let ep = eps.iter().find(|e| &e.address == address).unwrap();
                    let got = ep.read_frame(cam, *t).unwrap();
                    assert_eq!(got.pixels, want.pixels, "{address} {cam} {t}");
                }
            });
        }
    });
    // Past the last frame: an error, and the camera still reads after it.
    let ep = &eps[0];
    assert!(ep.read_frame("image", ep.steps).is_err());
    assert_eq!(
        ep.read_frame("image", 1).unwrap().pixels,
        one_by_one[1].1.pixels
    );
}

#[test]
fn an_hevc_camera_is_named_and_the_rest_still_opens() {
    let eps = open("v3_hevc");
    let ep = &eps[0];
    assert_eq!(ep.steps, 3);
    assert!(ep.read_frame("image", 2).is_ok());
    let e = ep.read_frame("wrist_image", 0).unwrap_err().to_string();
    assert!(
        e.contains("HEVC") && e.contains("wrist_image") && e.contains("file-000.mp4"),
        "{e}"
    );
    assert_eq!(ep.read_series("proprio").unwrap().data.nrows(), 3);
}

/// A copy of a fixture dataset to break.
fn copy(name: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let to = dir.path().join(name);
    let status = Command::new("cp")
        .args([
            "-r",
            &fixture(name).to_string_lossy(),
            &to.to_string_lossy(),
        ])
        .status()
        .unwrap();
    assert!(status.success());
    (dir, to)
}

fn mp4_of(root: &Path) -> PathBuf {
    root.join("videos/observation.images.image/chunk-000/file-000.mp4")
}

#[test]
fn a_missing_video_file_is_named_and_the_episode_still_opens() {
    let (_d, root) = copy("v3_av1");
    std::fs::remove_file(mp4_of(&root)).unwrap();
    let eps = episode::open(&root.to_string_lossy()).unwrap();
    assert_eq!(eps[0].read_series("action").unwrap().data.nrows(), 5);
    assert!(eps[0].read_frame("wrist_image", 1).is_ok());
    let e = eps[0].read_frame("image", 1).unwrap_err().to_string();
    assert!(e.contains("file-000.mp4") && e.contains("missing"), "{e}");
}

#[test]
fn a_cut_mp4_is_named() {
    let (_d, root) = copy("v3_av1");
    let p = mp4_of(&root);
    let bytes = std::fs::read(&p).unwrap();
    for keep in [bytes.len() / 2, bytes.len() - 10, 40] {
        std::fs::write(&p, &bytes[..keep]).unwrap();
        let eps = episode::open(&root.to_string_lossy()).unwrap();
        let e = eps[1].read_frame("image", 3).unwrap_err().to_string();
        assert!(
            e.contains("file-000.mp4") && e.contains("cut"),
            "{keep}: {e}"
        );
    }
}

#[test]
fn a_parquet_without_the_columns_is_named() {
    // The episode index replaced by a table without its columns.
    let (_d, root) = copy("v3_av1");
    let index = root.join("meta/episodes/chunk-000/file-000.parquet");
    std::fs::copy(root.join("meta/tasks.parquet"), &index).unwrap();
    let e = episode::open(&root.to_string_lossy())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("meta/episodes/chunk-000/file-000.parquet"),
        "{e}"
    );
    assert!(e.contains("missing column 'episode_index'"), "{e}");
    // The data file replaced by one without the state: the episodes open, the read says.
    let (_d, root) = copy("v3_h264");
    let data = root.join("data/chunk-000/file-000.parquet");
    std::fs::copy(root.join("meta/episodes/chunk-000/file-000.parquet"), &data).unwrap();
    let eps = episode::open(&root.to_string_lossy());
    let e = match eps {
        Ok(eps) => eps[0].read_series("proprio").unwrap_err().to_string(),
        Err(e) => e.to_string(),
    };
    assert!(
        e.contains("data/chunk-000/file-000.parquet") && e.contains("missing column"),
        "{e}"
    );
    // Not a Parquet file at all.
    std::fs::write(&data, b"PAR1 not really").unwrap();
    let e = match episode::open(&root.to_string_lossy()) {
        Ok(eps) => eps[0].read_series("proprio").unwrap_err().to_string(),
        Err(e) => e.to_string(),
    };
    assert!(
        e.contains("data/chunk-000/file-000.parquet") && e.contains("Parquet"),
        "{e}"
    );
}

#[test]
fn an_info_json_of_an_unknown_version_is_named() {
    let (_d, root) = copy("v3_av1");
    let p = root.join("meta/info.json");
    let text = std::fs::read_to_string(&p).unwrap();
    std::fs::write(&p, text.replace("\"v3.0\"", "\"v9.9\"")).unwrap();
    let e = episode::open(&root.to_string_lossy())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("meta/info.json") && e.contains("v9.9") && e.contains("v3.0"),
        "{e}"
    );
    std::fs::write(&p, "{ not json").unwrap();
    let e = episode::open(&root.to_string_lossy())
        .unwrap_err()
        .to_string();
    assert!(e.contains("meta/info.json") && e.contains("JSON"), "{e}");
}

#[test]
fn a_directory_of_datasets_is_a_catalog_of_their_episodes() {
    let entries = catalog::expand(&[fixture("").to_string_lossy().into_owned()]);
    let roots: Vec<String> = entries
        .iter()
        .map(|e| e.path.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(roots, ["v21_images", "v3_av1", "v3_h264", "v3_hevc"]);
    let n: usize = entries
        .iter()
        .map(|e| e.result.as_ref().map(|v| v.len()).unwrap_or(0))
        .sum();
    assert_eq!(n, 7);
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_attnscope"))
}

#[test]
fn info_summary_and_export_on_a_dataset() {
    let root = fixture("v3_av1").to_string_lossy().into_owned();
    let o = bin().args(["info", &root]).output().unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        text.contains("#episode_0") && text.contains("lerobot"),
        "{text}"
    );
    assert!(text.contains("put the bowl on the plate"), "{text}");
    assert!(text.contains("total: 2 episodes"), "{text}");
    let o = bin()
        .args(["summary", &root, "--format", "json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let rows = v["episodes"].as_array().expect("a list of episodes");
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0]["steps"], 5);
    assert_eq!(rows[0]["success"], true);
    let out = tempfile::tempdir().unwrap();
    let o = bin()
        .args([
            "export",
            &format!("{root}#episode_1"),
            "--all-steps",
            "--out",
            &out.path().to_string_lossy(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let files: Vec<String> = std::fs::read_dir(out.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        files
            .iter()
            .any(|f| f.contains("image") && f.ends_with(".png")),
        "{files:?}"
    );
}

#[test]
fn the_browser_lists_task_steps_reward_and_success_and_opens_an_episode() {
    use common::harness::{app, keys, settle, text};
    let mut a = app(open("v3_av1"), 120, 30);
    let t = text(&a);
    assert!(t.contains("reward") && t.contains("outcome"), "{t}");
    let row = t
        .lines()
        .find(|l| l.contains("#episode_0"))
        .unwrap_or_else(|| panic!("{t}"));
    assert!(
        row.contains("lerobot") && row.contains("put the bowl on the plate") && row.contains('5'),
        "{row}"
    );
    assert!(row.contains("1") && row.contains("success"), "{row}");
    let row1 = t.lines().find(|l| l.contains("#episode_1")).unwrap();
    assert!(row1.contains("failure"), "{row1}");
    keys(&mut a, "<enter>");
    settle(&mut a);
    keys(&mut a, "<right><right>");
    settle(&mut a);
    let t = text(&a);
    assert!(t.contains("no attention in this episode (lerobot)"), "{t}");
    assert!(
        t.contains("image 64×64") && t.contains("wrist_image 8×8"),
        "{t}"
    );
    assert!(!t.contains("decoding"), "the frames were decoded: {t}");
    assert!(t.contains("proprio") && t.contains("action"), "{t}");
}
