//! The corpus of bad files (tests/fixtures/bad/, written by tests/fixtures/make_episodes.py):
//! each kind of breakage, through the binary, with the exact message and exit code expected.

use std::process::Command;

#[path = "common/python.rs"]
mod python;

fn run(args: &[&str]) -> (Option<i32>, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_attnscope"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        // The memory limit is the machine's otherwise: fixed here so the message is exact.
        .env("ATTNSCOPE_MAX_READ_BYTES", "1073741824")
        .output()
        .expect("run attnscope");
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

const CASES: &[(&str, &str)] = &[
    ("empty.h5", "not an episode file: the file is empty"),
    ("empty.pkl", "not an episode file: the file is empty"),
    (
        "not_an_episode.h5",
        "not an HDF5 file: no HDF5 signature (it is text)",
    ),
    // Random bytes whose first byte is a pickle opcode ('('): named .h5, they are not HDF5.
    ("random.h5", "not an HDF5 file: no HDF5 signature"),
    (
        "random.pkl",
        "not a pickle: it does not start as one (a pickle of protocol 2 to 5 starts with byte \
         0x80 and the protocol; this one starts with 0xcc 0x34 0x5d 0xe5)",
    ),
    (
        "gzipped.h5",
        "not an HDF5 file: no HDF5 signature (it is gzip-compressed data: decompress it first)",
    ),
    (
        "truncated.h5",
        "opening the file: the file is truncated (H5Fopen(): unable to synchronously open file: \
         truncated file: eof = 44266, sblock->base_addr = 0, stored_eof = 88532)",
    ),
    (
        "wrong_format.h5",
        "root attr 'format' is \"something.else\", expected \"attnscope.episode\"",
    ),
    (
        "no_format.h5",
        "missing root attr 'format' (\"attnscope.episode\")",
    ),
    (
        "newer_version.h5",
        "format_version 2 is newer than this attnscope reads (up to 1): upgrade attnscope",
    ),
    (
        "missing_attn.h5",
        "missing dataset 'steps/attn/self' [T, L, H, N, N] (or, for an encoder-decoder model, \
         'steps/attn/encoder', 'steps/attn/decoder' and 'steps/attn/cross')",
    ),
    (
        "missing_tokens.h5",
        "missing dataset '/tokens/label' (string[N])",
    ),
    (
        "grad_shape.h5",
        "shapes disagree: steps/grad/action/self is [12, 2, 2, 4, 4] but steps/attn/self is \
         [12, 2, 2, 5, 5] (a gradient has the shape of its attention)",
    ),
    (
        "proprio_t.h5",
        "shapes disagree: steps/proprio is [11, 9] but steps/attn/self is [12, 2, 2, 5, 5] \
         (every [T, ...] dataset has the same T)",
    ),
    (
        "terabyte.h5",
        "one step of attention and gradient would need 77309411328 bytes, more than the limit \
         of 1073741824 bytes: refusing to allocate",
    ),
];

#[test]
fn every_bad_file_has_its_exact_message() {
    for (file, msg) in CASES {
        let path = format!("tests/fixtures/bad/{file}");
        for cmd in ["info", "relevancy", "summary"] {
            let (code, out, err) = run(&[cmd, &path]);
            assert_eq!(code, Some(1), "{cmd} {file}: exit code; stderr {err}");
            let want = format!("attnscope: {path}: {msg}\n");
            assert!(
                err.ends_with(&want),
                "{cmd} {file}:\n got: {err}\nwant: {want}"
            );
            assert!(!err.contains("panicked"), "{cmd} {file}: {err}");
            if cmd == "relevancy" {
                assert!(out.is_empty(), "{cmd} {file}: nothing on stdout, got {out}");
            }
        }
    }
}

/// The pickle machine's refusals, through the binary.
const PICKLES: &[(&str, &str)] = &[
    (
        "evil_os_system.pkl",
        "refusing to load pickle: global 'os.system' is not allowed",
    ),
    (
        "evil_nested_in_episode.pkl",
        "refusing to load pickle: global 'posix.system' is not allowed",
    ),
    (
        "evil_np2_object_array.pkl",
        "refusing to load pickle: object arrays (dtype 'O') are not supported: their elements \
         would need executing pickled code (at byte 154)",
    ),
    (
        "bad_np2_frombuffer_size.pkl",
        "bad pickle at byte 120 (REDUCE): array data has 3 bytes but shape [1] of float32 needs 4",
    ),
];

#[test]
fn every_bad_pickle_has_its_exact_message() {
    for (file, msg) in PICKLES {
        let path = format!("tests/fixtures/pickles/{file}");
        for cmd in ["info", "relevancy"] {
            let (code, out, err) = run(&[cmd, &path]);
            assert_eq!(code, Some(1), "{cmd} {file}: {err}");
            assert_eq!(err, format!("attnscope: {path}: {msg}\n"), "{cmd} {file}");
            assert!(out.is_empty() || cmd == "info", "{cmd} {file}: {out}");
        }
    }
    // A pickle that ends mid-stream.
    let src = std::fs::read(format!(
        "{}/tests/fixtures/episodes/baku_small.pkl",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cut = dir.path().join("cut.pkl");
    std::fs::write(&cut, &src[..500]).unwrap();
    let cut = cut.to_string_lossy().into_owned();
    let (code, _, err) = run(&["info", &cut]);
    assert_eq!(code, Some(1));
    assert_eq!(
        err,
        format!(
            "attnscope: {cut}: pickle ends mid-stream at byte 500: expected a frame of {} bytes \
             from byte 11, only 489 left\n",
            src.len() - 11
        )
    );
}

#[test]
fn nan_in_attention_is_a_reported_step_not_a_failure() {
    let (code, out, err) = run(&["relevancy", "tests/fixtures/bad/nan_attn.h5", "--step", "4"]);
    assert_eq!(code, Some(0));
    assert!(
        out.contains("     4 invalid: NaN in attn at layer 1, head 0"),
        "{out}"
    );
    assert_eq!(
        err,
        "attnscope: tests/fixtures/bad/nan_attn.h5: step 4 is invalid: NaN in attn at layer 1, \
         head 0\n"
    );
}

/// What a file is named and what its bytes say, together: a pickle named `.h5` still opens
/// (its bytes say pickle, and decode); text that starts with a pickle opcode is text.
#[test]
fn a_file_is_reported_by_its_name_and_its_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let src = format!(
        "{}/tests/fixtures/episodes/baku_small.pkl",
        env!("CARGO_MANIFEST_DIR")
    );
    let renamed = dir.path().join("episode.h5");
    std::fs::copy(&src, &renamed).unwrap();
    let renamed = renamed.to_string_lossy().into_owned();
    let (code, out, err) = run(&["info", &renamed, "--json"]);
    assert_eq!(code, Some(0), "{err}");
    assert!(out.contains("\"steps\": 12"), "{out}");
    // 'c' is the pickle opcode GLOBAL: as a pickle this is "global 'laim...' is not allowed".
    let notes = dir.path().join("notes.txt");
    std::fs::write(&notes, "claims: the policy attends to the gripper\n").unwrap();
    let notes = notes.to_string_lossy().into_owned();
    let (code, _, err) = run(&["info", &notes]);
    assert_eq!(code, Some(1));
    assert_eq!(
        err,
        format!(
            "attnscope: {notes}: not an episode file: it is neither HDF5 nor a pickle (it is \
             text)\n"
        )
    );
    // A zip (NumPy's .npz) named as nothing in particular.
    let npz = dir.path().join("arrays.npz");
    std::fs::write(&npz, b"PK\x03\x04\x14\x00\x00\x00\x00\x00").unwrap();
    let npz = npz.to_string_lossy().into_owned();
    let (code, _, err) = run(&["info", &npz]);
    assert_eq!(code, Some(1));
    assert_eq!(
        err,
        format!(
            "attnscope: {npz}: not an episode file: it is neither HDF5 nor a pickle (it is a \
             zip archive, such as NumPy's .npz)\n"
        )
    );
    // A pickle named as one whose stream is bad keeps the pickle machine's words.
    let cut = dir.path().join("cut.pkl");
    std::fs::write(&cut, b"(\xcc").unwrap();
    let cut = cut.to_string_lossy().into_owned();
    let (code, _, err) = run(&["info", &cut]);
    assert_eq!(code, Some(1));
    assert!(err.contains("pickle") && !err.contains("HDF5"), "{err}");
}

/// A reduced recording's readouts other than the main one are read and checked when a command
/// first asks for them (a π0 file has 49): the main readout's commands do not read them, and a
/// readout whose dataset breaks the format is refused when asked for, naming the dataset.
#[test]
fn a_broken_extra_readout_is_refused_when_asked_for_naming_its_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let sample = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(
        "samples/untrained-pi0_shaped-libero_90-task30-KITCHEN_SCENE5_put_the_black_bowl_on_the_plate-ep0.h5",
    );
    let p = dir.path().join("pi0.h5");
    std::fs::copy(&sample, &p).unwrap();
    let script = r#"
import sys, h5py, numpy as np
with h5py.File(sys.argv[1], "r+") as f:
    f["steps/reduced/readout/830/action/chefer_mean"].attrs["index"] = np.array([99], dtype=np.int64)
"#;
    let st = Command::new(python::python())
        .args(["-c", script])
        .arg(&p)
        .status()
        .expect("run python");
    assert!(st.success());
    let f = p.to_str().unwrap();
    // `run`'s fixed 1 GB: less than one π0 step's full tensors, which this file does not hold
    // (a reduced file without them opens under any limit its rows fit in).
    // The main readout's numbers, and another readout's, as before.
    let (code, out, err) = run(&["summary", f, "--format", "json"]);
    assert_eq!(code, Some(0), "{err}");
    assert!(out.contains("\"groups\""), "{out}");
    let (code, _, err) = run(&["relevancy", f, "--readout", "831", "--json"]);
    assert_eq!(code, Some(0), "{err}");
    // The broken one: refused, naming the dataset and what is wrong.
    let (code, _, err) = run(&["relevancy", f, "--readout", "830", "--json"]);
    assert_ne!(code, Some(0));
    assert!(
        err.contains("attr 'index' of 'steps/reduced/readout/830/action/chefer_mean'")
            && err.contains("[99]"),
        "{err}"
    );
    // `info` names it too where it lists that readout's families, and opens the file.
    let (code, _, err) = run(&["info", f]);
    assert_eq!(code, Some(0), "{err}");
}
