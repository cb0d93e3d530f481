//! Real fixture files, mutated and truncated: every reader returns an error or an episode, and
//! reading everything of that episode never panics.

use std::path::Path;

use attnscope::episode::{self, Episode};
use proptest::prelude::*;

#[path = "common/fixtures.rs"]
mod fixtures;
#[path = "common/python.rs"]
mod python;
use fixtures::episode_path as fixture;

/// Reads every part of an episode, ignoring errors: only panics fail.
fn exercise(ep: &Episode) {
    // The block reader too (HDF5 chunks decoded by attnscope), whole and in parts.
    let names: Vec<&str> = ep.targets.iter().map(|t| t.name.as_str()).collect();
    let t = ep.steps.min(16);
    let _ = ep.read_steps(0..t, &names);
    let _ = ep.read_steps(t / 2..t, &names[..names.len().min(1)]);
    for s in 0..ep.steps.min(16) {
        let _ = ep.read_step(s, None);
        for t in &ep.targets {
            let _ = ep.read_step(s, Some(&t.name));
        }
        for c in &ep.cameras {
            let _ = ep.read_frame(&c.name, s);
        }
    }
    for s in &ep.series {
        let _ = ep.read_series(&s.name);
    }
    for p in &ep.precomputed {
        let _ = ep.read_precomputed(p);
    }
}

fn open_and_exercise(path: &Path) {
    if let Ok(eps) = episode::open(&path.to_string_lossy()) {
        for ep in &eps {
            exercise(ep);
        }
    }
}

fn mutated(src: &[u8], edits: &[(usize, u8)], cut: Option<usize>) -> Vec<u8> {
    let mut b = src.to_vec();
    for &(pos, val) in edits {
        if !b.is_empty() {
            let i = pos % b.len();
            b[i] = val;
        }
    }
    if let Some(c) = cut {
        b.truncate(c % (src.len() + 1));
    }
    b
}

const FILES: [&str; 5] = [
    "baku_small.h5",
    "baku_small.pkl",
    "baku_f16_lzf.h5",
    "encdec.h5",
    "KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5",
];

proptest! {
    // A fixed seed: the HDF5 C library can loop forever on some corrupt files (a group
    // listing did, during development); CI runs the same 256 mutations every time, and a
    // hang found by another seed (PROPTEST_RNG_SEED) becomes a case to guard against.
    #![proptest_config(ProptestConfig {
        cases: 256,
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x5eed_a77e),
        .. ProptestConfig::default()
    })]

    #[test]
    fn mutated_hdf5_never_panics(
        which in 0..FILES.len(),
        edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..24),
        cut in proptest::option::of(any::<usize>()),
    ) {
        let src = std::fs::read(fixture(FILES[which])).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join(FILES[which]);
        std::fs::write(&p, mutated(&src, &edits, cut)).unwrap();
        open_and_exercise(&p);
    }
}

/// Truncation at many lengths through the file: always an error naming the file, or (for cuts
/// past the last byte HDF5 needs) an episode.
#[test]
fn truncated_hdf5_is_refused() {
    for name in FILES {
        let src = std::fs::read(fixture(name)).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join(name);
        let step = (src.len() / 60).max(1);
        for len in (0..src.len()).step_by(step) {
            std::fs::write(&p, &src[..len]).unwrap();
            match episode::open(&p.to_string_lossy()) {
                Ok(eps) => eps.iter().for_each(exercise),
                Err(e) => {
                    let msg = e.to_string();
                    assert!(msg.contains(name), "{len}: {msg}");
                }
            }
        }
    }
}

/// Issue 21: a recording cut short (copied while it was written, a disk that filled up), at 50
/// random byte offsets of the durable writer's files (tests/fixtures/make_durable.py): each
/// either opens with steps that are, every one, the finished recording's, bit for bit (and says
/// that it stops short), or is refused with an error naming the file; never a panic, never a step
/// that differs. Printed: how many steps the cuts kept, against the steps whose chunks lie wholly
/// before the cut (what a reader could at best recover).
#[test]
fn a_recording_cut_anywhere_keeps_whole_steps_only() {
    use proptest::test_runner::{Config, RngSeed, TestRunner};
    let whole =
        episode::open_one(&fixtures::path("durable/complete.h5").to_string_lossy()).unwrap();
    let names: Vec<&str> = whole.targets.iter().map(|t| t.name.as_str()).collect();
    let full = whole.read_steps(0..whole.steps, &names).unwrap();
    let mut runner = TestRunner::new(Config {
        cases: 50,
        rng_seed: RngSeed::Fixed(0x21c0_75ed),
        ..Config::default()
    });
    let dir = tempfile::tempdir().unwrap();
    let stats = std::sync::Mutex::new(Vec::new());
    let ends = [
        chunk_ends(&fixtures::path("durable/complete.h5")),
        chunk_ends(&fixtures::path("durable/killed.h5")),
    ];
    runner
        .run(&(0..2usize, 0.0f64..1.0), |(which, frac)| {
            let name = ["complete.h5", "killed.h5"][which];
            let src = std::fs::read(fixtures::path(&format!("durable/{name}"))).unwrap();
            let cut = (frac * src.len() as f64) as usize;
            let p = dir.path().join(format!("cut-{cut}-{name}"));
            std::fs::write(&p, &src[..cut]).unwrap();
            let best = ends[which]
                .iter()
                .position(|&e| e > cut as u64)
                .unwrap_or(ends[which].len());
            match episode::open_one(&p.to_string_lossy()) {
                Ok(ep) => {
                    assert!(
                        ep.steps <= best,
                        "{name} cut at {cut}: {} steps, {best} before the cut",
                        ep.steps
                    );
                    assert!(
                        ep.incomplete.is_some(),
                        "{name} cut at {cut}: said to be complete"
                    );
                    let got = ep.read_steps(0..ep.steps, &names).unwrap();
                    for s in 0..ep.steps {
                        for t in 0..names.len() {
                            assert!(
                                same_step(&got, &full, s, t),
                                "{name} cut at {cut}: step {s} differs"
                            );
                        }
                        match ep.read_frame("agentview", s) {
                            Ok(f) => assert_eq!(f, whole.read_frame("agentview", s).unwrap()),
                            Err(e) => assert!(e.to_string().contains("cut-"), "{e}"),
                        }
                    }
                    exercise(&ep);
                    stats.lock().unwrap().push((name, cut, ep.steps, best));
                }
                Err(e) => {
                    let msg = e.to_string();
                    assert!(msg.contains(&format!("cut-{cut}-{name}")), "{msg}");
                    stats.lock().unwrap().push((name, cut, 0, best));
                }
            }
            Ok(())
        })
        .unwrap();
    let stats = stats.into_inner().unwrap();
    let kept: usize = stats.iter().map(|s| s.2).sum();
    let best: usize = stats.iter().map(|s| s.3).sum();
    eprintln!(
        "cut files: {} cuts, {kept} steps kept of the {best} whose chunks lie before their cut \
         ({:.0}%); opened: {}",
        stats.len(),
        100.0 * kept as f64 / best.max(1) as f64,
        stats.iter().filter(|s| s.2 > 0).count()
    );
}

fn same_step(a: &episode::StepBlock, b: &episode::StepBlock, s: usize, t: usize) -> bool {
    match (a.step(s, Some(t)), b.step(s, Some(t))) {
        (episode::StepRef::F32(x, gx), episode::StepRef::F32(y, gy)) => x == y && gx == gy,
        (episode::StepRef::F64(x, gx), episode::StepRef::F64(y, gy)) => x == y && gx == gy,
        _ => false,
    }
}

/// For each step of an episode file, the byte its last chunk ends at (over every per-step
/// dataset: the step is in a copy cut at that byte or later), from h5py's chunk table of the
/// whole file (the .venv's Python).
fn chunk_ends(path: &Path) -> Vec<u64> {
    let code = r#"
import sys, h5py
with h5py.File(sys.argv[1], "r", swmr=True) as f:
    sets = []
    for top in ("steps", "frames"):
        f[top].visititems(lambda n, o: sets.append(o) if isinstance(o, h5py.Dataset) and o.ndim > 0 else None)
    t = min(d.shape[0] for d in sets)
    ends = [0] * t
    for d in sets:
        for k in range(t):
            c = d.id.get_chunk_info_by_coord((k,) + (0,) * (d.ndim - 1))
            ends[k] = max(ends[k], 1 << 62 if c.byte_offset is None else c.byte_offset + c.size)
    print(" ".join(map(str, ends)))
"#;
    let out = std::process::Command::new(python::python())
        .args(["-c", code, &path.to_string_lossy()])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .split_whitespace()
        .map(|x| x.parse().unwrap())
        .collect()
}
