//! Real fixture files, mutated and truncated: every reader returns an error or an episode, and
//! reading everything of that episode never panics.

use std::path::Path;

use attnscope::episode::{self, Episode};
use proptest::prelude::*;

#[path = "common/fixtures.rs"]
mod fixtures;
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
