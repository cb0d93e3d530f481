//! Pickled episodes: the same tree as HDF5 (tests/fixtures/make_episodes.py pickles the h5py
//! fixtures' contents) reads the same in every part; NumPy 1 and 2 pickles of every protocol
//! open; unsafe pickles are refused by name.

use std::path::PathBuf;

use attnscope::episode::{self, Episode};

fn path(dir: &str, name: &str) -> String {
    let p: PathBuf = [env!("CARGO_MANIFEST_DIR"), "tests", "fixtures", dir, name]
        .iter()
        .collect();
    p.to_string_lossy().into_owned()
}

fn same_episode(a: &Episode, b: &Episode) {
    assert_eq!(a.meta, b.meta);
    assert_eq!(a.tokens, b.tokens);
    assert_eq!(a.layout, b.layout);
    assert_eq!(a.targets, b.targets);
    assert_eq!(a.steps, b.steps);
    assert_eq!(a.t, b.t);
    assert_eq!(a.n_tokens, b.n_tokens);
    assert_eq!(a.series, b.series);
    assert_eq!(a.cameras, b.cameras);
    assert_eq!(a.precomputed, b.precomputed);
    assert_eq!(a.success, b.success);
    for s in 0..a.steps {
        for t in a
            .targets
            .iter()
            .map(|t| Some(t.name.as_str()))
            .chain([None])
        {
            assert_eq!(
                a.read_step(s, t).unwrap(),
                b.read_step(s, t).unwrap(),
                "step {s}"
            );
        }
        for c in &a.cameras {
            assert_eq!(
                a.read_frame(&c.name, s).unwrap(),
                b.read_frame(&c.name, s).unwrap()
            );
        }
    }
    for s in &a.series {
        assert_eq!(
            a.read_series(&s.name).unwrap(),
            b.read_series(&s.name).unwrap()
        );
    }
    for p in &a.precomputed {
        assert_eq!(
            a.read_precomputed(p).unwrap(),
            b.read_precomputed(p).unwrap()
        );
    }
}

#[test]
fn pickle_reads_as_its_hdf5_twin() {
    for name in ["baku_small", "baku_f64_padded"] {
        let h = episode::open_one(&path("episodes", &format!("{name}.h5"))).unwrap();
        let p = episode::open_one(&path("episodes", &format!("{name}.pkl"))).unwrap();
        same_episode(&h, &p);
    }
}

#[test]
fn numpy_1_and_2_episode_pickles_of_every_protocol_open() {
    for np in ["np1", "np2"] {
        for proto in 0..=5 {
            let f = path("pickles", &format!("{np}_episode_p{proto}.pkl"));
            let ep = episode::open_one(&f).unwrap_or_else(|e| panic!("{f}: {e}"));
            assert_eq!(ep.steps, 3);
            assert_eq!(ep.tokens.as_ref().unwrap().len(), 5);
            assert_eq!(ep.targets[0].name, "action");
            assert_eq!(ep.meta_str("episode_index").as_deref(), Some("3"));
            let st = ep.read_step(2, Some("action")).unwrap();
            assert_eq!(st.n_tokens, 5);
            let f0 = ep.read_frame("agentview", 0).unwrap();
            assert_eq!(f0.pixels.shape(), &[8, 8, 3]);
            assert_eq!(ep.first_success(), Some(2));
        }
    }
}

#[test]
fn unsafe_pickles_are_refused_by_name() {
    for (file, global) in [
        ("evil_os_system.pkl", "os.system"),
        ("evil_subprocess_popen.pkl", "subprocess.Popen"),
        ("evil_builtins_eval.pkl", "builtins.eval"),
        ("evil_nested_in_episode.pkl", "posix.system"),
    ] {
        let err = episode::open(&path("pickles", file))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(file)
                && err.contains(&format!(
                    "refusing to load pickle: global '{global}' is not allowed"
                )),
            "{file}: {err}"
        );
    }
}

#[test]
fn truncated_episode_pickles_are_refused() {
    let src = std::fs::read(path("episodes", "baku_small.pkl")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("cut.pkl");
    for len in (1..src.len()).step_by(97) {
        std::fs::write(&p, &src[..len]).unwrap();
        let err = episode::open(&p.to_string_lossy()).unwrap_err().to_string();
        assert!(err.contains("cut.pkl"), "{len}: {err}");
    }
}

#[test]
fn a_pickle_that_is_not_an_episode_tree_says_so() {
    let err = episode::open(&path("pickles", "np2_containers_p4.pkl"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("np2_containers_p4.pkl"), "{err}");
}
