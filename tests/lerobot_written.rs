//! Datasets written by LeRobot's own code (LeRobotDataset.create, add_frame, save_episode:
//! python/scripts/write_lerobot_dataset.py, from the scripted LIBERO demonstrations), read back
//! by attnscope and compared value by value with what was written: codebase v3.0 (lerobot
//! 0.4.4) with AV1 video and with PNG images, and v2.1 (lerobot 0.3.3) with video. Video
//! frames are compared with what LeRobotDataset itself decodes from the same files (FFmpeg's
//! libdav1d under it) and, loosely, with the frames given to add_frame (the encoding is lossy).
//!
//! Needs LeRobot's venv (python/lerobot_venv.sh): `$ATTNSCOPE_LEROBOT_PYTHON`, else
//! `<crate>/.venv-lerobot/bin/python`. Without it the tests say so and pass, unless
//! `ATTNSCOPE_REQUIRE_LEROBOT=1` (python/ci.sh sets it after making the venv).

use std::path::{Path, PathBuf};
use std::process::Command;

use attnscope::episode;

fn lerobot_python() -> Option<PathBuf> {
    let p = std::env::var_os("ATTNSCOPE_LEROBOT_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv-lerobot/bin/python")
        });
    if p.exists() {
        return Some(p);
    }
    if std::env::var("ATTNSCOPE_REQUIRE_LEROBOT").as_deref() == Ok("1") {
        panic!(
            "no LeRobot venv at {} (python/lerobot_venv.sh makes it)",
            p.display()
        );
    }
    eprintln!(
        "SKIPPED: no LeRobot venv at {} (python/lerobot_venv.sh makes it)",
        p.display()
    );
    None
}

/// Writes a dataset with LeRobot; `v21`: with lerobot 0.3.3 (installed beside 0.4.4).
fn write(py: &Path, out: &Path, images: bool, v21: bool) {
    let script =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("python/scripts/write_lerobot_dataset.py");
    let mut c = Command::new(py);
    c.arg(&script).arg("--out").arg(out);
    if images {
        c.arg("--images");
    }
    if v21 {
        let venv = py.parent().and_then(|b| b.parent()).expect("a venv");
        c.env("PYTHONPATH", venv.join("lerobot-0.3.3"));
    }
    let o = c.output().expect("run the LeRobot writer");
    assert!(
        o.status.success(),
        "the LeRobot writer failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn rgb(path: &Path, dims: (usize, usize)) -> Vec<u8> {
    let b = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(b.len() % (dims.0 * dims.1 * 3), 0);
    b
}

fn check(images: bool, v21: bool) {
    let Some(py) = lerobot_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    write(&py, dir.path(), images, v21);
    let expected: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("expected.json")).unwrap()).unwrap();
    let root = dir.path().join("dataset");
    let eps = episode::open(&root.to_string_lossy()).unwrap_or_else(|e| panic!("{e}"));
    let exp_eps = expected["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), exp_eps.len());
    let version = expected["codebase_version"].as_str().unwrap();
    assert_eq!(version, if v21 { "v2.1" } else { "v3.0" });
    for (e, (ep, x)) in eps.iter().zip(exp_eps).enumerate() {
        assert_eq!(ep.meta_str("codebase_version").as_deref(), Some(version));
        assert_eq!(ep.address, format!("{}#episode_{e}", root.display()));
        assert_eq!(ep.steps, x["length"].as_u64().unwrap() as usize);
        assert_eq!(ep.task_name().as_deref(), x["task"].as_str());
        for (series, key) in [("proprio", "state"), ("action", "action")] {
            let s = ep.read_series(series).unwrap();
            let want = x[key].as_array().unwrap();
            assert_eq!(s.data.nrows(), want.len());
            for (t, row) in want.iter().enumerate() {
                let row: Vec<f64> = row
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect();
                assert_eq!(s.data.row(t).to_vec(), row, "{series} episode {e} step {t}");
            }
        }
        for cam in ["image", "wrist_image"] {
            let written = rgb(
                &dir.path().join(format!("written/{cam}/episode_{e}.rgb")),
                (64, 64),
            );
            let lerobot = rgb(
                &dir.path().join(format!("lerobot/{cam}/episode_{e}.rgb")),
                (64, 64),
            );
            let n = 64 * 64 * 3;
            assert_eq!(written.len(), ep.steps * n);
            // Forward, then backwards: every frame.
            let order: Vec<usize> = (0..ep.steps).chain((0..ep.steps).rev()).collect();
            for t in order {
                let f = ep.read_frame(cam, t).unwrap_or_else(|err| panic!("{err}"));
                assert_eq!(f.pixels.dim(), (64, 64, 3));
                let ours = f.pixels.as_slice().unwrap();
                let w = &written[t * n..(t + 1) * n];
                let l = &lerobot[t * n..(t + 1) * n];
                if images {
                    assert_eq!(ours, w, "{cam} episode {e} frame {t}: PNG is lossless");
                    assert_eq!(ours, l, "{cam} episode {e} frame {t}");
                } else {
                    let stats = |b: &[u8]| {
                        let d: Vec<u8> = ours.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).collect();
                        let max = d.iter().copied().max().unwrap();
                        (
                            max,
                            d.iter().map(|&v| v as f64).sum::<f64>() / d.len() as f64,
                        )
                    };
                    let (max, mean) = stats(l);
                    assert!(
                        max <= 4 && mean < 1.0,
                        "{cam} episode {e} frame {t}: {max} max, {mean:.2} mean off LeRobot's decoding"
                    );
                    let (_, mean) = stats(w);
                    assert!(
                        mean < 12.0,
                        "{cam} episode {e} frame {t}: {mean:.2} off the written frame"
                    );
                }
            }
        }
    }
}

#[test]
fn v3_with_av1_video_written_by_lerobot() {
    check(false, false);
}

#[test]
fn v3_with_png_images_written_by_lerobot() {
    check(true, false);
}

#[test]
fn v21_with_video_written_by_lerobot_0_3_3() {
    check(false, true);
}
