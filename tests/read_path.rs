//! The block reader (`Episode::read_steps`: HDF5 chunks read as stored bytes and decoded by
//! attnscope, or HDF5's own read of a block where it must) against the step-by-step read
//! (`Episode::read_step`, HDF5 widening to f64), on every committed fixture and on one episode
//! per dtype, filter pipeline and chunk layout h5py writes (tests/fixtures/make_layouts.py):
//! the same values, bit for bit. And the timelines computed from float32 blocks against the
//! f64 path, for every method: the same bits (the core widens each f32 value exactly and
//! accumulates in f64, so "within 1e-12 relative" holds with equality).

use std::path::{Path, PathBuf};

use attnscope::analysis;
use attnscope::episode::{self, Episode, StepAttn};
use attnscope::relevancy::{Heads, Method, Params};

#[path = "common/fixtures.rs"]
mod fixtures;
#[path = "common/python.rs"]
mod python;

fn bits(a: &StepAttn) -> Vec<Vec<u64>> {
    let b = |x: &ndarray::Array4<f64>| x.iter().map(|v| v.to_bits()).collect::<Vec<u64>>();
    match a {
        StepAttn::SelfAttn(x) => vec![b(x)],
        StepAttn::EncDec {
            encoder,
            decoder,
            cross,
        } => vec![b(encoder), b(decoder), b(cross)],
    }
}

fn shape(a: &StepAttn) -> Vec<Vec<usize>> {
    match a {
        StepAttn::SelfAttn(x) => vec![x.shape().to_vec()],
        StepAttn::EncDec {
            encoder,
            decoder,
            cross,
        } => vec![
            encoder.shape().to_vec(),
            decoder.shape().to_vec(),
            cross.shape().to_vec(),
        ],
    }
}

/// Every block of `ep` (whole, single steps, and blocks that start and end mid-episode) equals
/// the step-by-step read; returns how many steps were compared.
fn check_blocks(ep: &Episode) -> usize {
    let t = ep.steps;
    let names: Vec<&str> = ep.targets.iter().map(|t| t.name.as_str()).collect();
    let mut ranges = vec![0..t, 0..1.min(t), t / 2..t];
    if t > 2 {
        ranges.push(1..t - 1);
        ranges.push(t - 1..t);
    }
    let mut compared = 0;
    for r in ranges {
        let block = ep
            .read_steps(r.clone(), &names)
            .unwrap_or_else(|e| panic!("{} {r:?}: {e}", ep.address));
        assert_eq!(block.len(), r.len(), "{}", ep.address);
        assert_eq!(block.start, r.start);
        for (i, s) in r.clone().enumerate() {
            let want = absent_zero(ep.read_step(s, None).unwrap());
            let got = block.tensors(i, None);
            let at = format!("{} step {s} (block {r:?})", ep.address);
            assert_eq!(got.step, s, "{at}");
            assert_eq!(got.n_tokens, want.n_tokens, "{at}");
            assert_eq!(shape(&got.attn), shape(&want.attn), "{at}");
            assert!(
                bits(&got.attn) == bits(&want.attn),
                "{at}: attention differs"
            );
            assert!(got.grad.is_none());
            for (k, name) in names.iter().enumerate() {
                let want = absent_zero(ep.read_step(s, Some(name)).unwrap());
                let got = block.tensors(i, Some(k));
                let (g, w) = (got.grad.as_ref().unwrap(), want.grad.as_ref().unwrap());
                assert_eq!(shape(g), shape(w), "{at} {name}");
                assert!(bits(g) == bits(w), "{at}: gradient of {name} differs");
            }
            compared += 1;
        }
    }
    compared
}

/// A step with the values of its absent tokens' rows and columns set to 0, as a block gives
/// them (it cuts such a step to its tokens as it reads it; padding may hold values in its own
/// rows, which nothing reads).
fn absent_zero(mut t: episode::StepTensors) -> episode::StepTensors {
    let Some(idx) = t.present.clone() else {
        return t;
    };
    let zero = |a: &mut StepAttn| {
        if let StepAttn::SelfAttn(x) = a {
            let n = x.shape()[2];
            for j in (0..n).filter(|j| !idx.contains(j)) {
                x.slice_mut(ndarray::s![.., .., j, ..]).fill(0.0);
                x.slice_mut(ndarray::s![.., .., .., j]).fill(0.0);
            }
        }
    };
    zero(&mut t.attn);
    if let Some(g) = t.grad.as_mut() {
        zero(g);
    }
    t
}

const METHODS: [(Method, Heads); 7] = [
    (Method::Chefer, Heads::Mean),
    (Method::Chefer, Heads::GradNorm),
    (Method::Chefer, Heads::Max),
    (Method::Raw, Heads::Mean),
    (Method::Rollout, Heads::Mean),
    (Method::GradRollout, Heads::Mean),
    (Method::GradCam, Heads::Mean),
];

/// The timelines of every target and method (computed from blocks, f32 where the file is)
/// equal the rows of the f64 step-by-step path, bit for bit; a step the core refuses is
/// refused by both.
fn check_timelines(ep: &Episode) {
    let names: Vec<String> = analysis::main_targets(ep);
    for name in &names {
        for (method, heads) in METHODS {
            let p = Params {
                method,
                heads,
                ..Params::DEFAULT
            };
            if method.needs_grad() && name.is_empty() {
                continue;
            }
            let tl = analysis::timeline(ep, name, &p, |_, _| true)
                .unwrap_or_else(|e| panic!("{}: {e}", ep.address))
                .expect("not stopped");
            for s in 0..ep.steps {
                let at = format!("{} {name} {method:?} {heads:?} step {s}", ep.address);
                match analysis::step_row(ep, s, name, &p) {
                    Ok(row) => {
                        assert!(tl.is_valid(s), "{at}: refused by the block path only");
                        let got = tl.rows.row(s);
                        for (j, (&a, &b)) in got.iter().zip(row.iter()).enumerate() {
                            let rel = (a - b).abs() / b.abs().max(f64::MIN_POSITIVE);
                            assert!(rel <= 1e-12, "{at} token {j}: {a} vs {b}");
                            assert_eq!(a.to_bits(), b.to_bits(), "{at} token {j}");
                        }
                    }
                    Err(analysis::AnalysisError::Step { .. }) => {
                        assert!(!tl.is_valid(s), "{at}: refused by the f64 path only")
                    }
                    Err(e) => panic!("{at}: {e}"),
                }
            }
        }
    }
}

/// tests/fixtures/make_layouts.py into a new directory, with `args` after it (`--big`: the
/// steps of many layer chunks).
fn make_layouts(args: &[&str]) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let st = std::process::Command::new(python::python())
        .arg(fixtures::path("make_layouts.py"))
        .arg(dir.path())
        .args(args)
        .status()
        .expect("run make_layouts.py");
    assert!(st.success(), "make_layouts.py {args:?} failed");
    dir
}

fn layouts() -> (tempfile::TempDir, Vec<PathBuf>) {
    let dir = make_layouts(&[]);
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    (dir, files)
}

#[test]
fn steps_of_many_layer_chunks_read_on_several_threads_read_the_same() {
    let dir = make_layouts(&["--big"]);
    for name in ["f16_big_layer_chunks.h5", "f16_big_layer_chunks_gzip.h5"] {
        for ep in open(&dir.path().join(name)) {
            assert_eq!(check_blocks(&ep), 3 + 1 + 2 + 1 + 1, "{name}");
            check_timelines(&ep);
        }
    }
}

/// A parameter set of each method the streamed row path computes, each head weighting, a
/// start layer past the first, a layer before the last.
fn streamed_params() -> Vec<Params> {
    let p = |method, heads, start_layer, layer| Params {
        method,
        heads,
        start_layer,
        layer,
        ..Params::DEFAULT
    };
    vec![
        p(Method::Chefer, Heads::Mean, 0, -1),
        p(Method::Chefer, Heads::Max, 2, -1),
        p(Method::Chefer, Heads::GradNorm, -1, -1),
        p(Method::Rollout, Heads::Mean, 0, -1),
        p(Method::GradRollout, Heads::Mean, 3, -1),
        p(Method::Raw, Heads::Mean, 0, 2),
        p(Method::GradCam, Heads::Mean, 0, -1),
        p(Method::GradSam, Heads::Mean, 0, -1),
    ]
}

/// The readout row of every step and parameter set, read a run of layers at a time
/// (`analysis::streamed_row`), against the row from the step read whole (`block_row`, what
/// `attnscope relevancy` computed before): the same bits. Returns how many rows were compared.
fn check_streamed(ep: &Episode) -> usize {
    let last = analysis::readout(ep).unwrap();
    // The file's readout (the last token, absent at a masked step) and a token every step has.
    let early = analysis::Readout {
        index: 10,
        ..last.clone()
    };
    let mut compared = 0;
    for s in 0..ep.steps {
        for p in streamed_params() {
            for (target, ro) in [("action", &last), ("aux", &early)] {
                let grads: Vec<&str> = if p.method.needs_grad() {
                    vec![target]
                } else {
                    Vec::new()
                };
                let block = ep.read_steps(s..s + 1, &grads).unwrap();
                let grad = p.method.needs_grad().then_some(0);
                let want = match analysis::block_row(&block, 0, grad, &p, ro) {
                    Ok(r) => r,
                    Err(e) => {
                        // The readout absent at this step: the whole-step way says so.
                        assert!(e.to_string().contains("absent"), "{e}");
                        assert!(analysis::streamed_row(ep, s, target, &p, ro).is_none());
                        continue;
                    }
                };
                let Some(got) = analysis::streamed_row(ep, s, target, &p, ro) else {
                    panic!("{}: step {s} {p:?}: not streamed", ep.address)
                };
                let got = got.unwrap();
                let b =
                    |r: &ndarray::Array1<f64>| r.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(b(&got), b(&want), "{}: step {s} {p:?} {target}", ep.address);
                compared += 1;
                if ep.token_mask.is_some() && s == 1 {
                    // The masked step is computed over its tokens: 0 at the absent ones.
                    assert!(got.iter().skip(200).all(|&x| x == 0.0));
                }
            }
        }
    }
    compared
}

#[test]
fn readout_rows_read_a_run_of_layers_at_a_time_equal_the_whole_steps() {
    let dir = make_layouts(&["--big"]);
    let per_file = |masked: bool| (3 * 2 - masked as usize) * streamed_params().len();
    // A chunk of 3 layers (the last cut to 2) with a masked step; a layer per chunk, shuffled
    // and gzipped; a whole step per chunk, unfiltered, float16 (masked) and float32.
    for name in [
        "f16_big_layer_chunks.h5",
        "f16_big_layer_chunks_gzip.h5",
        "f16_big_step_chunks_raw.h5",
        "f32_big_step_chunks_raw.h5",
    ] {
        for ep in open(&dir.path().join(name)) {
            assert!(
                !analysis::streams_steps(&ep, &Params::DEFAULT),
                "{name}: small steps"
            );
            // The reader on a thread of its own, and (inside a worker) on this one.
            let want = per_file(ep.token_mask.is_some());
            assert_eq!(check_streamed(&ep), want, "{name}");
            if name == "f16_big_layer_chunks.h5" {
                let inside = attnscope::par::map(&[0, 1], 2, |_| check_streamed(&ep));
                assert_eq!(inside, vec![want; 2], "{name}");
            }
        }
    }
    // A value that is not finite: the streamed path gives up, and the whole step's check
    // names it (the first in order) as before.
    let p = dir.path().join("f16_big_layer_chunks_gzip.h5");
    let script = r#"
import sys, h5py, numpy as np
with h5py.File(sys.argv[1], "r+") as f:
    f["steps/grad/action/self"][1, 3, 2, 7, 9] = np.nan
    f["steps/attn/self"][1, 4, 0, 0, 0] = np.inf
"#;
    let st = std::process::Command::new(python::python())
        .args(["-c", script])
        .arg(&p)
        .status()
        .unwrap();
    assert!(st.success());
    let ep = episode::open_one(&p.to_string_lossy()).unwrap();
    let ro = analysis::readout(&ep).unwrap();
    assert!(analysis::streamed_row(&ep, 1, "action", &Params::DEFAULT, &ro).is_none());
    assert!(
        analysis::streamed_row(&ep, 0, "action", &Params::DEFAULT, &ro).is_some_and(|r| r.is_ok())
    );
    let e = analysis::step_row(&ep, 1, "action", &Params::DEFAULT).unwrap_err();
    assert!(
        e.to_string().contains("attn") && e.to_string().contains("layer 4"),
        "{e}"
    );
}

/// Through the binary: `relevancy` over every step, `summary` and the inspector's screen
/// (`print`, its timelines computed) give the same output with every step read a run of layers
/// at a time (`ATTNSCOPE_STREAM_STEP_VALUES=1`) as with each step read whole.
#[test]
fn the_commands_give_the_same_output_with_steps_read_a_layer_at_a_time() {
    let dir = make_layouts(&["--big"]);
    for name in ["f16_big_layer_chunks.h5", "f32_big_step_chunks_raw.h5"] {
        let f = dir.path().join(name);
        let f = f.to_str().unwrap();
        let commands: [&[&str]; 4] = [
            &["relevancy", f, "--json"],
            &[
                "relevancy",
                f,
                "--json",
                "--method",
                "rollout",
                "--start-layer",
                "1",
            ],
            &["summary", f, "--format", "json"],
            &[
                "print", f, "--width", "120", "--height", "40", "--color", "always",
            ],
        ];
        for args in commands {
            let run = |stream: bool| {
                let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_attnscope"));
                c.args(args).env("ATTNSCOPE_COLOR_DEPTH", "truecolor");
                if stream {
                    c.env("ATTNSCOPE_STREAM_STEP_VALUES", "1");
                }
                let o = c.output().unwrap();
                assert!(
                    o.status.success(),
                    "{args:?}: {}",
                    String::from_utf8_lossy(&o.stderr)
                );
                o.stdout
            };
            let (whole, streamed) = (run(false), run(true));
            assert!(!whole.is_empty());
            assert!(whole == streamed, "{name} {args:?}: the outputs differ");
        }
    }
}

fn open(p: &Path) -> Vec<Episode> {
    episode::open(&p.to_string_lossy()).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn every_dtype_filter_and_layout_reads_the_same_in_blocks() {
    let (_dir, files) = layouts();
    assert!(files.len() >= 30, "{} variants", files.len());
    for f in &files {
        for ep in open(f) {
            assert_eq!(check_blocks(&ep), 7 + 1 + 4 + 5 + 1, "{}", f.display());
            check_timelines(&ep);
            // Closed and read again: the same.
            ep.release();
            check_blocks(&ep);
        }
    }
}

#[test]
fn every_committed_fixture_reads_the_same_in_blocks() {
    let mut files: Vec<PathBuf> = std::fs::read_dir(fixtures::path("episodes"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| !p.to_string_lossy().ends_with(".json"))
        .collect();
    files.push(fixtures::path("export/patches.h5"));
    files.extend(
        std::fs::read_dir(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("samples"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "h5")),
    );
    files.sort();
    let mut with_attention = 0;
    for f in &files {
        for ep in open(f) {
            if ep.kept.as_ref().is_some_and(|k| k.is_empty()) {
                // A reduced recording without full tensors (samples/untrained-pi0_shaped-*):
                // no block to read (tests/reduced.rs reads its rows).
                assert!(ep.read_steps(0..1, &[]).is_err());
                continue;
            }
            if ep.layout.is_none() {
                // A LIBERO demonstration: no attention, and the block read says so.
                assert!(ep.read_steps(0..1, &[]).is_err());
                continue;
            }
            with_attention += 1;
            assert!(check_blocks(&ep) > 0);
            check_timelines(&ep);
        }
    }
    assert!(
        with_attention >= 8,
        "{with_attention} episodes with attention"
    );
}

#[test]
fn a_corrupt_chunk_is_an_error_naming_the_file_the_dataset_and_the_steps() {
    let (dir, _) = layouts();
    let p = dir.path().join("f32_shuffle_gzip.h5");
    // Find the stored bytes of step 3's attention chunk and break them.
    let script = r#"
import sys, h5py
f = h5py.File(sys.argv[1], "r")
info = f["steps/attn/self"].id.get_chunk_info_by_coord((3, 0, 0, 0, 0))
print(info.byte_offset, info.size)
"#;
    let out = std::process::Command::new(python::python())
        .args(["-c", script])
        .arg(&p)
        .output()
        .unwrap();
    let s = String::from_utf8(out.stdout).unwrap();
    let v: Vec<u64> = s.split_whitespace().map(|x| x.parse().unwrap()).collect();
    let mut bytes = std::fs::read(&p).unwrap();
    for b in &mut bytes[(v[0] + v[1] / 2) as usize..(v[0] + v[1] / 2 + 16) as usize] {
        *b ^= 0xa5;
    }
    std::fs::write(&p, &bytes).unwrap();
    let ep = episode::open_one(&p.to_string_lossy()).unwrap();
    let e = ep.read_steps(0..7, &["action"]).unwrap_err().to_string();
    assert!(e.contains("f32_shuffle_gzip.h5"), "{e}");
    assert!(e.contains("steps/attn/self"), "{e}");
    assert!(e.contains("steps 3..4"), "{e}");
    assert!(e.contains("gzip"), "{e}");
    // The steps before it still read; a timeline fails with the same message.
    assert!(ep.read_steps(0..3, &["action"]).is_ok());
    let err = analysis::timeline(&ep, "action", &Params::DEFAULT, |_, _| true).unwrap_err();
    assert!(err.to_string().contains("steps 3..4"), "{err}");
}

#[test]
fn a_file_cut_short_after_opening_is_an_error_not_a_panic() {
    let (dir, _) = layouts();
    let p = dir.path().join("f32_shuffle_gzip.h5");
    let ep = episode::open_one(&p.to_string_lossy()).unwrap();
    // The chunk table is looked up (and the file read) once ...
    assert!(ep.read_steps(0..1, &["action"]).is_ok());
    // ... then the file loses its second half, behind the reader's back.
    let bytes = std::fs::read(&p).unwrap();
    let f = std::fs::OpenOptions::new().write(true).open(&p).unwrap();
    f.set_len(bytes.len() as u64 / 2).unwrap();
    drop(f);
    let e = ep.read_steps(0..7, &["action"]).unwrap_err().to_string();
    assert!(e.contains("f32_shuffle_gzip.h5"), "{e}");
}
