//! The HDF5 and LIBERO readers on fixtures written by h5py (tests/fixtures/make_episodes.py),
//! checked against the sidecar each fixture carries.

#[path = "common/python.rs"]
mod python;
use std::path::PathBuf;

use attnscope::episode::{self, catalog, Kind, Layout, Modality, Origin, StepAttn};
use serde_json::Value;

#[path = "common/fixtures.rs"]
mod fixtures;
use fixtures::episode as fixture;

fn bad(name: &str) -> String {
    let p: PathBuf = [env!("CARGO_MANIFEST_DIR"), "tests", "fixtures", "bad", name]
        .iter()
        .collect();
    p.to_string_lossy().into_owned()
}

fn expect(name: &str) -> Value {
    let s = std::fs::read_to_string(fixture(name) + ".expect.json").expect("sidecar");
    serde_json::from_str(&s).expect("sidecar json")
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

fn close(a: &[f64], b: &[f64], tol: f64) {
    assert_eq!(a.len(), b.len(), "lengths differ");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= tol * (1.0 + y.abs()),
            "element {i}: {x} vs {y}"
        );
    }
}

#[test]
fn baku_episode_metadata_and_step() {
    let ex = expect("baku_small.h5");
    let ep = episode::open_one(&fixture("baku_small.h5")).unwrap();
    assert_eq!(ep.kind, Kind::Episode);
    assert_eq!(ep.steps as u64, ex["steps"].as_u64().unwrap());
    let tokens = ep.tokens.as_ref().unwrap();
    assert_eq!(
        tokens.label,
        vec!["lang", "agentview", "eye_in_hand", "proprio", "action"]
    );
    assert_eq!(
        tokens.modality,
        vec![
            Modality::Lang,
            Modality::Image,
            Modality::Image,
            Modality::Proprio,
            Modality::Action
        ]
    );
    assert_eq!(tokens.readout, 4);
    assert_eq!(tokens.mask.as_deref(), Some("causal"));
    assert_eq!(
        ep.layout,
        Some(Layout::SelfAttn {
            layers: 2,
            heads: 2,
            n: 5
        })
    );
    let names: Vec<&str> = ep.targets.iter().map(|t| t.name.as_str()).collect();
    assert_eq!(names, ["action", "action_features"]);
    assert!(ep.targets[0]
        .description
        .as_deref()
        .unwrap()
        .contains("predicted action"));
    assert_eq!(
        ep.t,
        floats(&ex["t"])
            .iter()
            .map(|&x| x as i64)
            .collect::<Vec<_>>()
    );
    assert_eq!(
        ep.first_success(),
        ex["first_success"].as_u64().map(|x| x as usize)
    );
    assert_eq!(
        ep.task_name().as_deref(),
        Some("KITCHEN_SCENE3_turn_on_the_stove")
    );
    assert_eq!(
        ep.language_instruction().as_deref(),
        Some("turn on the stove")
    );
    // An unknown meta attr is kept for display.
    assert_eq!(
        ep.meta_str("operator_note").as_deref(),
        Some("fixture with an extra meta attr")
    );
    assert_eq!(ep.meta("task_id"), Some(&episode::MetaValue::Int(21)));

    let step = ex["probe_step"].as_u64().unwrap() as usize;
    let st = ep.read_step(step, Some("action")).unwrap();
    let StepAttn::SelfAttn(a) = &st.attn else {
        panic!("self attention expected")
    };
    assert_eq!(a.shape(), &[2, 2, 5, 5]);
    close(
        &a.iter().copied().collect::<Vec<_>>(),
        &floats(&ex["attn_probe"]),
        0.0,
    );
    let Some(StepAttn::SelfAttn(g)) = &st.grad else {
        panic!("gradient expected")
    };
    close(
        &g.iter().copied().collect::<Vec<_>>(),
        &floats(&ex["grad_action_probe"]),
        0.0,
    );
    // Without a target, no gradient is read.
    assert!(ep.read_step(step, None).unwrap().grad.is_none());
}

#[test]
fn series_have_names_and_values() {
    let ex = expect("baku_small.h5");
    let ep = episode::open_one(&fixture("baku_small.h5")).unwrap();
    let p = ep.read_series("proprio").unwrap();
    assert_eq!(p.data.shape(), &[12, 9]);
    assert_eq!(p.info.columns[0], "joint_0");
    assert_eq!(p.info.columns[8], "gripper_1");
    let sum: f64 = p.data.sum();
    assert!((sum - ex["proprio_sum"].as_f64().unwrap()).abs() < 1e-9);
    let a = ep.read_series("action").unwrap();
    assert_eq!(
        a.info.columns,
        ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
    );
    let r = ep.read_series("reward").unwrap();
    assert_eq!(r.data.shape(), &[12, 1]);
    let err = ep.read_series("nope").unwrap_err().to_string();
    assert!(
        err.contains("unknown series \"nope\"") && err.contains("proprio"),
        "{err}"
    );
}

#[test]
fn frames_are_upright_colour_and_grey() {
    let ex = expect("baku_small.h5");
    let ep = episode::open_one(&fixture("baku_small.h5")).unwrap();
    let step = ex["probe_step"].as_u64().unwrap() as usize;
    let av = ep.camera("agentview").unwrap();
    assert_eq!((av.height, av.width, av.channels), (16, 20, 3));
    assert_eq!(av.origin, Origin::Lower);
    let f = ep.read_frame("agentview", step).unwrap();
    assert_eq!(f.pixels.shape(), &[16, 20, 3]);
    // Stored upside down; read upright: the upright image's top row is 255.
    let px: Vec<f64> = f.pixels.iter().map(|&x| x as f64).collect();
    close(&px, &floats(&ex["agentview_step"]), 0.0);
    assert!(f
        .pixels
        .index_axis(ndarray::Axis(0), 0)
        .iter()
        .all(|&x| x == 255));
    let g = ep.read_frame("eye_in_hand", step).unwrap();
    assert_eq!(g.pixels.shape(), &[12, 12, 1]);
    let px: Vec<f64> = g.pixels.iter().map(|&x| x as f64).collect();
    close(&px, &floats(&ex["eye_in_hand_step"]), 0.0);
    assert!(ep.read_frame("agentview", 99).is_err());
}

#[test]
fn float16_lzf_fixed_strings_latest_libver() {
    let ex = expect("baku_f16_lzf.h5");
    let ep = episode::open_one(&fixture("baku_f16_lzf.h5")).unwrap();
    assert_eq!(ep.tokens.as_ref().unwrap().label[2], "eye_in_hand");
    assert_eq!(ep.tokens.as_ref().unwrap().modality[1], Modality::Image);
    let step = ex["probe_step"].as_u64().unwrap() as usize;
    let st = ep.read_step(step, Some("action")).unwrap();
    let StepAttn::SelfAttn(a) = &st.attn else {
        panic!()
    };
    // float16 widened exactly: the sidecar holds the float16 values as float64.
    close(
        &a.iter().copied().collect::<Vec<_>>(),
        &floats(&ex["attn_probe"]),
        0.0,
    );
    assert_eq!(ep.succeeded(), Some(false));
    assert_eq!(ep.first_success(), None);
}

#[test]
fn padding_is_cut_and_precomputed_listed() {
    let ex = expect("baku_f64_padded.h5");
    let ep = episode::open_one(&fixture("baku_f64_padded.h5")).unwrap();
    let nt: Vec<usize> = floats(&ex["n_tokens"])
        .iter()
        .map(|&x| x as usize)
        .collect();
    assert_eq!(ep.n_tokens.as_ref().unwrap(), &nt);
    for (s, &n) in nt.iter().enumerate() {
        let st = ep.read_step(s, Some("action")).unwrap();
        assert_eq!(st.n_tokens, n);
        let StepAttn::SelfAttn(a) = &st.attn else {
            panic!()
        };
        assert_eq!(a.shape(), &[2, 2, n, n]);
        // The padding held 7.0: none of it may leave the reader.
        assert!(a.iter().all(|&x| x <= 1.0), "padding leaked at step {s}");
    }
    assert_eq!(ep.precomputed, ["lrp"]);
    let p = ep.read_precomputed("lrp").unwrap();
    assert_eq!(p.data.shape(), &[8, 5]);
}

#[test]
fn encoder_decoder_layout() {
    let ep = episode::open_one(&fixture("encdec.h5")).unwrap();
    assert_eq!(
        ep.layout,
        Some(Layout::EncDec {
            enc_layers: 2,
            dec_layers: 2,
            heads: 2,
            n: 6,
            q: 3
        })
    );
    let d = ep.decoder_tokens.as_ref().unwrap();
    assert_eq!(d.label, ["query0", "query1", "query2"]);
    assert_eq!(d.readout, 0);
    let st = ep.read_step(1, Some("action")).unwrap();
    let StepAttn::EncDec {
        encoder,
        decoder,
        cross,
    } = &st.attn
    else {
        panic!()
    };
    assert_eq!(encoder.shape(), &[2, 2, 6, 6]);
    assert_eq!(decoder.shape(), &[2, 2, 3, 3]);
    assert_eq!(cross.shape(), &[2, 2, 3, 6]);
}

#[test]
fn libero_demos() {
    let name = "KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5";
    let ex = expect(name);
    let eps = episode::open(&fixture(name)).unwrap();
    let demos: Vec<&str> = ex["demos"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["name"].as_str().unwrap())
        .collect();
    // Ordered by number: demo_10 after demo_1.
    let got: Vec<String> = eps
        .iter()
        .map(|e| e.address.rsplit('#').next().unwrap().to_string())
        .collect();
    assert_eq!(got, demos);
    for (ep, d) in eps.iter().zip(ex["demos"].as_array().unwrap()) {
        assert_eq!(ep.kind, Kind::LiberoDemo);
        assert!(ep.tokens.is_none() && ep.layout.is_none());
        assert_eq!(ep.steps as u64, d["steps"].as_u64().unwrap());
        assert_eq!(
            ep.language_instruction().as_deref(),
            Some("put the black bowl on the plate")
        );
        assert_eq!(
            ep.meta_str("env_name").as_deref(),
            Some("KITCHEN_SCENE1_put_the_black_bowl_on_the_plate")
        );
        assert_eq!(ep.first_success(), Some(ep.steps - 1));
        let f = ep.read_frame("agentview", 1).unwrap();
        let px: Vec<f64> = f.pixels.iter().map(|&x| x as f64).collect();
        close(&px, &floats(&d["agentview_step1"]), 0.0);
        assert!(
            f.pixels
                .index_axis(ndarray::Axis(0), 0)
                .iter()
                .all(|&x| x == 255),
            "not upright"
        );
        let p = ep.read_series("proprio").unwrap();
        assert_eq!(p.data.shape()[1], 9);
        assert_eq!(p.info.columns[0], "joint_0");
        assert_eq!(p.info.columns[7], "gripper_0");
        close(&p.data.row(0).to_vec(), &floats(&d["proprio_row0"]), 0.0);
        let a = ep.read_series("action").unwrap();
        assert!((a.data.sum() - d["actions_sum"].as_f64().unwrap()).abs() < 1e-9);
        assert!(ep.read_step(0, None).is_err());
    }
    let one = episode::open_one(&format!("{}#demo_1", fixture(name))).unwrap();
    assert!(one.address.ends_with("#demo_1"));
    let err = episode::open(&format!("{}#demo_7", fixture(name)))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("unknown demo \"demo_7\"") && err.contains("demo_10"),
        "{err}"
    );
}

#[test]
fn catalog_lists_every_episode() {
    let dir: PathBuf = [env!("CARGO_MANIFEST_DIR"), "tests", "fixtures", "episodes"]
        .iter()
        .collect();
    let entries = catalog::scan(&dir).unwrap();
    assert_eq!(entries.len(), 7, "seven files");
    let eps: usize = entries
        .iter()
        .map(|e| e.result.as_ref().map(|v| v.len()).unwrap_or(0))
        .sum();
    assert_eq!(eps, 6 + 3);
    assert!(entries.iter().all(|e| e.result.is_ok()));
}

/// Each kind of breakage gets its own message naming the file, the dataset and what was
/// expected.
#[test]
fn bad_files_are_refused_by_name() {
    let cases = [
        ("empty.h5", "the file is empty"),
        (
            "not_an_episode.h5",
            "not an HDF5 file: no HDF5 signature (it is text)",
        ),
        ("random.h5", "not an HDF5 file: no HDF5 signature"),
        (
            "gzipped.h5",
            "no HDF5 signature (it is gzip-compressed data",
        ),
        ("truncated.h5", "the file is truncated"),
        (
            "wrong_format.h5",
            "root attr 'format' is \"something.else\"",
        ),
        ("no_format.h5", "missing root attr 'format'"),
        ("newer_version.h5", "format_version 2 is newer"),
        ("missing_attn.h5", "missing dataset 'steps/attn/self'"),
        ("missing_tokens.h5", "missing dataset '/tokens/label'"),
        (
            "grad_shape.h5",
            "steps/grad/action/self is [12, 2, 2, 4, 4] but steps/attn/self is [12, 2, 2, 5, 5]",
        ),
        (
            "proprio_t.h5",
            "steps/proprio is [11, 9] but steps/attn/self is [12, 2, 2, 5, 5]",
        ),
        ("terabyte.h5", "refusing to allocate"),
    ];
    for (file, msg) in cases {
        let err = episode::open(&bad(file)).unwrap_err().to_string();
        assert!(
            err.contains(file),
            "{file}: message does not name the file: {err}"
        );
        assert!(err.contains(msg), "{file}: expected {msg:?} in {err:?}");
    }
}

/// A file another process still has open for writing (h5py's lock): a clear message, not a
/// crash or a hang.
#[test]
fn a_file_being_written_is_refused_clearly() {
    use std::io::BufRead;
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("being_written.h5");
    let py = python::python();
    let mut child = std::process::Command::new(py)
        .args([
            "-c",
            "import h5py, sys, time\n\
             f = h5py.File(sys.argv[1], 'w')\n\
             f.attrs['format'] = 'attnscope.episode'\n\
             f.flush()\n\
             print('ready', flush=True)\n\
             time.sleep(60)\n",
        ])
        .arg(&p)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("python with h5py");
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert_eq!(line.trim(), "ready");
    let err = episode::open(&p.to_string_lossy());
    let _ = child.kill();
    let _ = child.wait();
    let msg = err.unwrap_err().to_string();
    assert!(
        msg.contains("being_written.h5") && msg.contains("locked by another process"),
        "{msg}"
    );
}

/// Empty attributes (h5py's `Empty`: a null dataspace) are shown as such, not indexed.
#[test]
fn empty_attributes_do_not_panic() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("empty_attr.h5");
    std::fs::copy(fixture("baku_small.h5"), &p).unwrap();
    let py = python::python();
    let ok = std::process::Command::new(py)
        .args([
            "-c",
            "import h5py, sys\n\
             with h5py.File(sys.argv[1], 'r+') as f:\n\
             \x20   f['meta'].attrs['nothing'] = h5py.Empty('f8')\n\
             \x20   f['meta'].attrs['nostr'] = h5py.Empty(h5py.string_dtype())\n",
        ])
        .arg(&p)
        .status()
        .expect("python with h5py");
    assert!(ok.success());
    let ep = episode::open_one(&p.to_string_lossy()).unwrap();
    for key in ["nothing", "nostr"] {
        let v = ep.meta_str(key).unwrap();
        assert_eq!(v, "<empty>", "{key}");
    }
    assert_eq!(
        ep.language_instruction().as_deref(),
        Some("turn on the stove")
    );
}

/// LIBERO's actions are end-effector deltas where the file's env_args says the controller takes
/// them (`control_delta`, as create_dataset.py writes LIBERO's OSC_POSE config), absolute
/// otherwise; the 70-odd-line `bddl_file_content` is kept whole.
#[test]
fn libero_actions_are_named_as_deltas_where_env_args_says_so() {
    let name = "KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5";
    let ex = expect(name);
    assert_eq!(ex["control_delta"], true);
    let ep = episode::open_one(&format!("{}#demo_0", fixture(name))).unwrap();
    let cols = &ep.series_info("action").unwrap().columns;
    assert_eq!(
        cols,
        &["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
    );
    assert_eq!(
        ep.meta_str("controller").as_deref(),
        Some("OSC_POSE (actions are deltas)")
    );
    assert_eq!(
        ep.meta_str("bddl_file_content").as_deref(),
        ex["bddl_file_content"].as_str()
    );
    // The same file with control_delta false, and with env_args gone.
    let dir = tempfile::tempdir().unwrap();
    for (case, script, want, controller) in [
        (
            "absolute",
            "import h5py, json, sys\n\
             with h5py.File(sys.argv[1], 'r+') as f:\n\
             \x20   a = json.loads(f['data'].attrs['env_args'])\n\
             \x20   a['env_kwargs']['controller_configs']['control_delta'] = False\n\
             \x20   f['data'].attrs['env_args'] = json.dumps(a)\n",
            ["x", "y", "z", "roll", "pitch", "yaw", "gripper"],
            Some("OSC_POSE (actions are absolute)"),
        ),
        (
            "robosuite15",
            "import h5py, json, sys\n\
             with h5py.File(sys.argv[1], 'r+') as f:\n\
             \x20   a = json.loads(f['data'].attrs['env_args'])\n\
             \x20   c = a['env_kwargs']['controller_configs']\n\
             \x20   del c['control_delta']\n\
             \x20   c['body_parts'] = {'right': {'type': 'OSC_POSE', 'input_type': 'delta'}}\n\
             \x20   f['data'].attrs['env_args'] = json.dumps(a)\n",
            ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"],
            Some("OSC_POSE (actions are deltas)"),
        ),
        (
            "controller_kwarg",
            "import h5py, json, sys\n\
             with h5py.File(sys.argv[1], 'r+') as f:\n\
             \x20   a = json.loads(f['data'].attrs['env_args'])\n\
             \x20   del a['env_kwargs']['controller_configs']\n\
             \x20   a['env_kwargs']['controller'] = 'OSC_POSE'\n\
             \x20   f['data'].attrs['env_args'] = json.dumps(a)\n",
            ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"],
            Some("OSC_POSE (actions are deltas)"),
        ),
        (
            "no_env_args",
            "import h5py, sys\n\
             with h5py.File(sys.argv[1], 'r+') as f:\n\
             \x20   del f['data'].attrs['env_args']\n",
            ["x", "y", "z", "roll", "pitch", "yaw", "gripper"],
            None,
        ),
    ] {
        let p = dir.path().join(format!("{case}_demo.hdf5"));
        std::fs::copy(fixture(name), &p).unwrap();
        let ok = std::process::Command::new(python::python())
            .args(["-c", script])
            .arg(&p)
            .status()
            .expect("python with h5py");
        assert!(ok.success(), "{case}");
        let ep = episode::open_one(&format!("{}#demo_0", p.display())).unwrap();
        assert_eq!(ep.series_info("action").unwrap().columns, want, "{case}");
        assert_eq!(ep.meta_str("controller").as_deref(), controller, "{case}");
    }
}
