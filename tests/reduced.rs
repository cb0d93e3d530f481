//! Reduced recordings (FORMAT.md `steps/reduced`): a π0-shaped episode with its full tensors
//! (tests/fixtures/make_reduced_episode.py), its reduced rows written beside them by the core
//! (`relevancy::reduce::step`, as `attnscope_core.reduce_step` computes them for a recorder),
//! read back. Every row a view shows equals the full path's to float32 rounding (relative
//! 2^-24 of each entry), for every family, index, target and readout the file holds; the same
//! file without its full tensors, or keeping some steps' only (`steps/kept`), serves every map
//! it holds and says what it cannot.

use std::path::{Path, PathBuf};

use attnscope::analysis::{self, AnalysisError, Readout};
use attnscope::episode::{self, Episode, EpisodeError};
use attnscope::relevancy::reduce::{self, RowKey, StepValues};
use attnscope::relevancy::{Exec, Method, Params};
use hdf5::types::VarLenUnicode;
use ndarray::Array5;

#[path = "common/fixtures.rs"]
mod fixtures;
#[path = "common/python.rs"]
mod python;

const TARGETS: [&str; 2] = ["action", "aux"];

/// The fixture with its full tensors, in `dir`.
fn make(dir: &Path) -> PathBuf {
    // This process writes the file (hdf5, add_reduced) and reads it (attnscope's reader, which
    // opens files through its own driver): HDF5 would see two opens of one file in one process
    // and refuse the second's lock.
    std::env::set_var("HDF5_USE_FILE_LOCKING", "FALSE");
    let path = dir.join("pi0.h5");
    let st = std::process::Command::new(python::python())
        .arg(fixtures::path("make_reduced_episode.py"))
        .arg(&path)
        .status()
        .expect("run make_reduced_episode.py");
    assert!(st.success(), "make_reduced_episode.py failed");
    path
}

fn read5(f: &hdf5::File, p: &str) -> Array5<half::f16> {
    f.dataset(p)
        .unwrap()
        .read_dyn::<half::f16>()
        .unwrap()
        .into_dimensionality()
        .unwrap()
}

fn attr_str(loc: &hdf5::Location, name: &str, v: &str) {
    let s: VarLenUnicode = v.parse().unwrap();
    loc.new_attr::<VarLenUnicode>()
        .create(name)
        .unwrap()
        .write_scalar(&s)
        .unwrap();
}

fn attr_ints(loc: &hdf5::Location, name: &str, v: &[i64]) {
    loc.new_attr::<i64>()
        .shape([v.len()])
        .create(name)
        .unwrap()
        .write(v)
        .unwrap();
}

fn attr_int(loc: &hdf5::Location, name: &str, v: i64) {
    loc.new_attr::<i64>()
        .create(name)
        .unwrap()
        .write_scalar(&v)
        .unwrap();
}

/// Writes `steps/reduced` into the file from its own full tensors, step by step, as a recorder
/// writes it (every dataset of `reduce::layout`, its attrs and the group's).
fn add_reduced(path: &Path, readout: usize, extra: &[usize]) {
    let f = hdf5::File::open_rw(path).unwrap();
    let attn = read5(&f, "steps/attn/self");
    let grads: Vec<Array5<half::f16>> = TARGETS
        .iter()
        .map(|t| read5(&f, &format!("steps/grad/{t}/self")))
        .collect();
    let mask: ndarray::Array2<u8> = f.dataset("steps/token_mask").unwrap().read_2d().unwrap();
    let (t, l, h, n, _) = attn.dim();
    let specs = reduce::layout(
        l,
        h,
        n,
        readout,
        extra,
        &TARGETS,
        &reduce::EXTRA_KEYS,
        "float16",
    );
    for s in &specs {
        let mut shape = vec![t];
        shape.extend(&s.shape);
        let mut chunk = vec![1];
        chunk.extend(&s.shape);
        let p = format!("steps/reduced/{}", s.path);
        let ds = if s.dtype == "float16" {
            f.new_dataset::<half::f16>()
                .shape(shape)
                .chunk(chunk)
                .create(p.as_str())
        } else {
            f.new_dataset::<f32>()
                .shape(shape)
                .chunk(chunk)
                .deflate(4)
                .create(p.as_str())
        }
        .unwrap();
        if let Some(index) = &s.index {
            let v: Vec<i64> = index.iter().map(|&i| i as i64).collect();
            attr_ints(&ds, "index", &v);
        }
        if let Some(by) = s.by {
            attr_str(&ds, "by", by);
        }
    }
    for step in 0..t {
        let a = attn.index_axis(ndarray::Axis(0), step);
        let gs: Vec<(&str, ndarray::ArrayView4<half::f16>)> = TARGETS
            .iter()
            .zip(&grads)
            .map(|(n, g)| (*n, g.index_axis(ndarray::Axis(0), step)))
            .collect();
        let present: Vec<usize> = (0..n).filter(|&i| mask[[step, i]] != 0).collect();
        let values = reduce::step(
            a,
            &gs,
            readout,
            extra,
            &reduce::EXTRA_KEYS,
            Some(&present),
            Exec::default(),
        )
        .unwrap();
        assert_eq!(values.len(), specs.len());
        for (path, v) in values {
            let ds = f.dataset(&format!("steps/reduced/{path}")).unwrap();
            let at = |ndim: usize| {
                let mut sel = vec![hdf5::SliceOrIndex::from(step)];
                sel.extend((0..ndim).map(|_| hdf5::SliceOrIndex::from(..)));
                hdf5::Selection::from(hdf5::Hyperslab::from(sel))
            };
            match v {
                StepValues::F32(x) => ds.write_slice(&x, at(x.ndim())).unwrap(),
                StepValues::Own(x) => ds.write_slice(&x, at(x.ndim())).unwrap(),
            }
        }
    }
    let g = f.group("steps/reduced").unwrap();
    attr_int(&g, "format_version", reduce::FORMAT_VERSION);
    attr_int(&g, "readout", readout as i64);
    let mut rs = vec![readout as i64];
    rs.extend(extra.iter().map(|&r| r as i64));
    attr_ints(&g, "readouts", &rs);
    attr_int(&g, "layers", l as i64);
    attr_int(&g, "heads", h as i64);
    attr_int(&g, "tokens", n as i64);
    let ts: Vec<VarLenUnicode> = TARGETS.iter().map(|t| t.parse().unwrap()).collect();
    g.new_attr::<VarLenUnicode>()
        .shape([ts.len()])
        .create("targets")
        .unwrap()
        .write(&ts)
        .unwrap();
    attr_str(&g, "dtype", "float16");
}

/// The file as a recorder wrote it before the family `key` existed (Grad-SAM's `gradsam`): its
/// datasets of every readout and target unlinked.
fn drop_family(path: &Path, key: &str) {
    let f = hdf5::File::open_rw(path).unwrap();
    let g = f.group("steps/reduced/readout").unwrap();
    let mut gone = 0;
    for r in g.member_names().unwrap() {
        let rg = g.group(&r).unwrap();
        for t in rg.member_names().unwrap() {
            if let Ok(tg) = rg.group(&t) {
                if tg.link_exists(key) {
                    tg.unlink(key).unwrap();
                    gone += 1;
                }
            } else if t == key {
                rg.unlink(key).unwrap();
                gone += 1;
            }
        }
    }
    assert!(gone > 0, "no {key} in {}", path.display());
}

/// The file keeping the full tensors of `keep` only (`steps/kept`; none: no `steps/attn`).
fn keep_only(path: &Path, keep: &[usize]) {
    let f = hdf5::File::open_rw(path).unwrap();
    for p in std::iter::once("steps/attn/self".to_string())
        .chain(TARGETS.iter().map(|t| format!("steps/grad/{t}/self")))
    {
        let a = read5(&f, &p);
        f.unlink(&p).unwrap();
        if keep.is_empty() {
            continue;
        }
        let sub = a.select(ndarray::Axis(0), keep);
        let d = sub.dim();
        f.new_dataset::<half::f16>()
            .shape([d.0, d.1, d.2, d.3, d.4])
            .chunk([1, 1, d.2, d.3, d.4])
            .create(p.as_str())
            .unwrap()
            .write(&sub)
            .unwrap();
    }
    if keep.is_empty() {
        f.unlink("steps/attn").unwrap();
    } else {
        let v: Vec<i64> = keep.iter().map(|&s| s as i64).collect();
        f.new_dataset::<i64>()
            .shape([v.len()])
            .create("steps/kept")
            .unwrap()
            .write(&v)
            .unwrap();
    }
}

fn open(p: &Path) -> Episode {
    episode::open_one(&p.to_string_lossy()).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The readout row of `step` by the full path: the step's tensors, read and computed.
fn full_row(
    ep: &Episode,
    step: usize,
    target: &str,
    p: &Params,
    ro: &Readout,
) -> ndarray::Array1<f64> {
    let grads: Vec<&str> = if p.method.needs_grad() {
        vec![target]
    } else {
        vec![]
    };
    let block = ep.read_steps(step..step + 1, &grads).unwrap();
    analysis::block_row(&block, 0, p.method.needs_grad().then_some(0), p, ro).unwrap()
}

fn assert_close(got: &[f64], want: &[f64], at: &str) {
    assert_eq!(got.len(), want.len(), "{at}");
    for (j, (&a, &b)) in got.iter().zip(want).enumerate() {
        // float32 rounding of the core's f64 row.
        assert!(
            (a - b).abs() <= b.abs() * f64::powi(2.0, -24),
            "{at} token {j}: {a} vs {b}"
        );
        assert_eq!(a == 0.0, b == 0.0, "{at} token {j}: {a} vs {b}");
    }
}

fn readout_at(ep: &Episode, i: usize) -> Readout {
    Readout {
        index: i,
        label: ep.tokens.as_ref().unwrap().label[i].clone(),
        in_row: true,
    }
}

#[test]
fn every_held_row_is_the_full_paths_to_float32_rounding() {
    let dir = tempfile::tempdir().unwrap();
    let path = make(dir.path());
    let n = 44;
    let actions: Vec<usize> = (n - 5..n - 1).collect();
    add_reduced(&path, n - 1, &actions);
    let ep = open(&path);
    let r = ep.reduced.as_ref().expect("the reduced rows are read");
    assert_eq!((r.layers, r.heads, r.readout), (3, 2, n - 1));
    assert_eq!(r.readouts.len(), 5);
    assert_eq!(ep.kept, None);
    let ro = analysis::readout(&ep).unwrap();
    let mut compared = 0;
    for key in RowKey::all() {
        for index in 0..3 {
            let mut p = key.params(index);
            if key == RowKey::GradSam {
                // Grad-SAM takes none of these: its one row serves each.
                p.layer = index as i64 - 1;
                p.heads = attnscope::relevancy::Heads::ALL[index];
            }
            let targets: &[&str] = if key.needs_grad() { &TARGETS } else { &[""] };
            for &target in targets {
                // The timeline is the reduced rows (the file holds them).
                assert!(analysis::reduced::reduced_family(&ep, target, &p, &ro).is_some());
                let tl = analysis::timeline(&ep, target, &p, |_, _| true)
                    .unwrap()
                    .unwrap();
                assert!(tl.invalid.is_empty(), "{:?}", tl.invalid);
                for s in 0..ep.steps {
                    let want = full_row(&ep, s, target, &p, &ro);
                    let at = format!("{} index {index} {target} step {s}", key.name());
                    assert_close(
                        tl.rows.row(s).as_slice().unwrap(),
                        want.as_slice().unwrap(),
                        &at,
                    );
                    // The single-step path too.
                    let one = analysis::step_row(&ep, s, target, &p).unwrap();
                    assert_close(one.as_slice().unwrap(), want.as_slice().unwrap(), &at);
                    compared += 1;
                }
            }
        }
    }
    // The action tokens as readouts: the extra families at their default index.
    for &a in &actions {
        let ro = readout_at(&ep, a);
        for key in reduce::EXTRA_KEYS {
            let index = reduce::default_index(key, 3);
            let p = key.params(index);
            let target = if key.needs_grad() { "action" } else { "" };
            let (rows, invalid) = analysis::reduced::reduced_rows(&ep, target, &p, &ro)
                .unwrap()
                .unwrap();
            assert!(invalid.is_empty());
            for s in 0..ep.steps {
                let want = full_row(&ep, s, target, &p, &ro);
                let at = format!("readout {a} {} step {s}", key.name());
                assert_close(
                    rows.row(s).as_slice().unwrap(),
                    want.as_slice().unwrap(),
                    &at,
                );
                compared += 1;
            }
            // Another index of the family is not held for an extra readout.
            let other = key.params(if key.by_layer() { 0 } else { 1 });
            assert!(analysis::reduced::reduced_family(&ep, target, &other, &ro).is_none());
        }
    }
    // 6 gradient families (Grad-SAM's one row asked with each start layer) of 2 targets, 4 of
    // the attention; 3 indices; 5 steps. The extra readouts: 4 families, 4 readouts, 5 steps.
    assert_eq!(compared, (6 * 2 + 4) * 3 * 5 + 4 * 4 * 5);
    // The padded tokens are 0 in every row, as the full path gives them.
    let tl = analysis::timeline(&ep, "action", &Params::DEFAULT, |_, _| true)
        .unwrap()
        .unwrap();
    for j in 16..32 {
        assert!(tl.rows.column(j).iter().all(|&x| x == 0.0));
    }
}

#[test]
fn without_its_full_tensors_a_file_serves_what_it_holds_and_says_what_it_does_not() {
    let dir = tempfile::tempdir().unwrap();
    let path = make(dir.path());
    let n = 44;
    let with_full = open(&path);
    let ro = analysis::readout(&with_full).unwrap();
    let want: Vec<ndarray::Array1<f64>> = (0..5)
        .map(|s| full_row(&with_full, s, "action", &Params::DEFAULT, &ro))
        .collect();
    let gs = Params {
        method: Method::GradSam,
        ..Params::DEFAULT
    };
    let want_gs: Vec<ndarray::Array1<f64>> = (0..5)
        .map(|s| full_row(&with_full, s, "aux", &gs, &ro))
        .collect();
    drop(with_full);
    add_reduced(&path, n - 1, &[n - 5]);
    keep_only(&path, &[]);
    let ep = open(&path);
    assert_eq!(ep.kept.as_deref(), Some(&[][..]));
    assert_eq!(ep.steps, 5);
    assert_eq!(
        ep.layout,
        Some(episode::Layout::SelfAttn {
            layers: 3,
            heads: 2,
            n
        })
    );
    let names: Vec<&str> = ep.targets.iter().map(|t| t.name.as_str()).collect();
    assert_eq!(names, TARGETS);
    let tl = analysis::timeline(&ep, "action", &Params::DEFAULT, |_, _| true)
        .unwrap()
        .unwrap();
    for (s, w) in want.iter().enumerate() {
        assert_close(
            tl.rows.row(s).as_slice().unwrap(),
            w.as_slice().unwrap(),
            &format!("step {s}"),
        );
    }
    // The step's tensors: not kept, said so.
    let e = ep.read_step(2, None).unwrap_err();
    assert!(matches!(e, EpisodeError::NotKept { step: 2, .. }), "{e}");
    assert!(e.to_string().contains("keeps no full tensors"), "{e}");
    // A map the reduced rows do not hold (Chefer with head max for an action token): the whole
    // timeline cannot be made, and the message names what the file holds.
    let ro = readout_at(&ep, n - 5);
    let p = Params {
        heads: attnscope::relevancy::Heads::Max,
        ..Params::DEFAULT
    };
    assert!(analysis::reduced::reduced_family(&ep, "action", &p, &ro).is_none());
    let raw0 = Params {
        method: Method::Raw,
        layer: 0,
        ..Params::DEFAULT
    };
    assert!(
        analysis::step_row(&ep, 0, "action", &raw0).is_ok(),
        "raw at layer 0 of the main readout is held"
    );
    // Grad-SAM from its own family, whole and a step at a time.
    let tl = analysis::timeline(&ep, "aux", &gs, |_, _| true)
        .unwrap()
        .unwrap();
    assert!(tl.invalid.is_empty(), "{:?}", tl.invalid);
    for (s, w) in want_gs.iter().enumerate() {
        let at = format!("gradsam step {s}");
        assert_close(
            tl.rows.row(s).as_slice().unwrap(),
            w.as_slice().unwrap(),
            &at,
        );
        let one = analysis::step_row(&ep, s, "aux", &gs).unwrap();
        assert_close(one.as_slice().unwrap(), w.as_slice().unwrap(), &at);
    }
    // Not for an extra readout (the default extra_keys leave it out), said so.
    assert!(analysis::reduced::reduced_family(&ep, "aux", &gs, &readout_at(&ep, n - 5)).is_none());

    // A file written before the Grad-SAM family existed: it opens, serves every other family,
    // and of Grad-SAM says it is not among the families it holds, naming those.
    drop(ep);
    drop_family(&path, "gradsam");
    let ep = open(&path);
    let r = ep.reduced.as_ref().unwrap();
    assert!(r.rows.iter().all(|f| f.key != "gradsam"));
    assert!(analysis::step_row(&ep, 1, "action", &Params::DEFAULT).is_ok());
    let e = analysis::timeline(&ep, "action", &gs, |_, _| true);
    match e {
        Err(AnalysisError::NotHeld { held, .. }) => {
            assert!(
                held.contains("action/chefer_mean (start layers 0..2)"),
                "{held}"
            );
            assert!(!held.contains("gradsam"), "{held}");
        }
        other => panic!("{other:?}"),
    }
    let e = analysis::step_row(&ep, 2, "action", &gs).unwrap_err();
    assert!(e.to_string().contains("keeps no full tensors"), "{e}");
}

#[test]
fn a_file_that_keeps_some_steps_computes_the_rest_from_them() {
    let dir = tempfile::tempdir().unwrap();
    let path = make(dir.path());
    let n = 44;
    add_reduced(&path, n - 1, &[]);
    let full = open(&path);
    let gs = Params {
        method: Method::GradSam,
        ..Params::DEFAULT
    };
    let ro = analysis::readout(&full).unwrap();
    let want: Vec<ndarray::Array1<f64>> = (0..5)
        .map(|s| full_row(&full, s, "action", &gs, &ro))
        .collect();
    drop(full);
    keep_only(&path, &[1, 3]);
    // Grad-SAM from its family at every step, kept or not.
    let ep = open(&path);
    let tl = analysis::timeline(&ep, "action", &gs, |_, _| true)
        .unwrap()
        .unwrap();
    assert!(tl.invalid.is_empty(), "{:?}", tl.invalid);
    for (s, w) in want.iter().enumerate() {
        let at = format!("gradsam step {s}");
        assert_close(
            tl.rows.row(s).as_slice().unwrap(),
            w.as_slice().unwrap(),
            &at,
        );
    }
    drop(ep);
    // A file without the family (written before it existed).
    drop_family(&path, "gradsam");
    let ep = open(&path);
    assert_eq!(ep.kept.as_deref(), Some(&[1, 3][..]));
    assert!(ep.has_full(3) && !ep.has_full(2));
    // A map the reduced rows do not hold: the kept steps computed, the others say why.
    let tl = analysis::timeline(&ep, "action", &gs, |_, _| true)
        .unwrap()
        .unwrap();
    for s in [1, 3] {
        let got = tl.rows.row(s).to_vec();
        assert_eq!(got, want[s].to_vec(), "step {s}");
    }
    let invalid: Vec<usize> = tl.invalid.iter().map(|(s, _)| *s).collect();
    assert_eq!(invalid, [0, 2, 4]);
    assert!(
        tl.invalid[0].1.contains("no full tensors at this step"),
        "{}",
        tl.invalid[0].1
    );
    // The kept steps read their own entries.
    let t3 = ep.read_step(3, Some("action")).unwrap();
    assert_eq!(t3.step, 3);
    let block = ep.read_steps(3..4, &["action"]).unwrap();
    let r = analysis::block_row(&block, 0, Some(0), &gs, &ro).unwrap();
    assert_eq!(r.to_vec(), want[3].to_vec());
    assert!(matches!(
        ep.read_steps(1..3, &[]),
        Err(EpisodeError::NotKept { step: 2, .. })
    ));
}

/// The text of a rendered screen, row by row.
fn screen_text(buf: &ratatui::buffer::Buffer) -> String {
    let a = buf.area;
    let mut s = String::new();
    for y in 0..a.height {
        for x in 0..a.width {
            s.push_str(buf[(x, y)].symbol());
        }
        s.push('\n');
    }
    s
}

#[test]
fn the_sink_report_is_the_same_from_the_reduced_rows_and_from_the_full_tensors() {
    use attnscope::analysis::sinks::{drop_tokens, sink_report};
    let dir = tempfile::tempdir().unwrap();
    let path = make(dir.path());
    let n = 44;
    let steps: Vec<usize> = (0..5).collect();
    let full = open(&path);
    // The fixture's token 0 takes most of the attention at the last two of its three layers.
    let share = attnscope::analysis::sinks::DEFAULT_SHARE;
    let want = sink_report(&full, &steps, share).unwrap();
    assert_eq!(want.source, "full tensors");
    assert_eq!(want.steps, steps);
    assert_eq!(want.indices(), vec![0], "{}", want.text());
    assert_eq!(want.sinks[0].layers, vec![1, 2], "{}", want.text());
    // Each layer's received attention sums to 1 over the tokens (every row of the fixture sums
    // to 1 over its present tokens).
    for l in 0..3 {
        let total: f64 = want.top.iter().map(|t| t.per_layer[l]).sum();
        assert!(total <= 1.0 + 1e-6, "layer {l}: {total}");
    }
    // Leaving the sinks out of the timeline: the rest renormalised, the mass said.
    let tl = analysis::timeline(&full, "action", &Params::DEFAULT, |_, _| true)
        .unwrap()
        .unwrap();
    let mut rows = tl.rows.clone();
    let sinks = want.indices();
    let mass = drop_tokens(&mut rows, &sinks);
    for s in 0..5 {
        let before: f64 = tl.rows.row(s).sum();
        let after: f64 = rows.row(s).sum();
        let out: f64 = sinks.iter().map(|&j| tl.rows[[s, j]]).sum();
        assert!(
            (after - before).abs() <= 1e-9 * before.abs().max(1.0),
            "step {s}"
        );
        assert!((mass[s] - out / before).abs() < 1e-12, "step {s}");
        assert!(sinks.iter().all(|&j| rows[[s, j]] == 0.0));
    }
    // The inspector with the sinks left out (`x`) says so, and the mass, in its titles.
    let buf = attnscope::tui::render_once(
        full.clone(),
        1,
        200,
        60,
        attnscope::tui::theme::Theme::builtin("dark", attnscope::tui::ColorDepth::None).unwrap(),
        &[attnscope::tui::Action::SinksToggle],
        std::time::Duration::from_secs(120),
    )
    .unwrap();
    let text = screen_text(&buf);
    drop(full);
    // The same from the reduced rows alone (steps/reduced/received, to float32 rounding).
    add_reduced(&path, n - 1, &[n - 5]);
    keep_only(&path, &[]);
    let ep = open(&path);
    let got = sink_report(&ep, &steps, share).unwrap();
    assert_eq!(got.source, "steps/reduced/received");
    assert_eq!(got.indices(), want.indices());
    for (g, w) in got.top.iter().zip(&want.top) {
        assert_eq!(g.index, w.index);
        assert_close(&g.per_layer, &w.per_layer, &format!("token {}", g.index));
    }
    assert!(text.contains("sinks out ("), "{text}");
    assert!(text.contains("sinks out: "), "{text}");
}

#[test]
fn an_action_token_chosen_as_the_readout_is_served_from_its_reduced_rows() {
    let dir = tempfile::tempdir().unwrap();
    let path = make(dir.path());
    let n = 44;
    let a = n - 5;
    let full = open(&path);
    let ro = readout_at(&full, a);
    let want: Vec<ndarray::Array1<f64>> = (0..5)
        .map(|s| full_row(&full, s, "action", &Params::DEFAULT, &ro))
        .collect();
    let label = analysis::token_labels(&full)[a].clone();
    drop(full);
    add_reduced(&path, n - 1, &[a]);
    keep_only(&path, &[]);
    let mut ep = open(&path);
    assert_eq!(analysis::set_readout(&mut ep, &label), Ok(a), "{label}");
    assert_eq!(analysis::readout_of(&ep), Some(a));
    let tl = analysis::timeline(&ep, "action", &Params::DEFAULT, |_, _| true)
        .unwrap()
        .unwrap();
    for (s, w) in want.iter().enumerate() {
        assert_close(
            tl.rows.row(s).as_slice().unwrap(),
            w.as_slice().unwrap(),
            &format!("readout {label} step {s}"),
        );
    }
    // By index too; a map its reduced rows do not hold is said not held.
    assert_eq!(analysis::set_readout(&mut ep, &a.to_string()), Ok(a));
    let p = Params {
        heads: attnscope::relevancy::Heads::Max,
        ..Params::DEFAULT
    };
    assert!(matches!(
        analysis::timeline(&ep, "action", &p, |_, _| true),
        Err(AnalysisError::NotHeld { .. })
    ));
    // Wrong choices name what would do.
    let e = analysis::set_readout(&mut ep, "44").unwrap_err();
    assert!(e.contains("below 44"), "{e}");
    let e = analysis::set_readout(&mut ep, "no such token").unwrap_err();
    assert!(e.contains("no token has that label"), "{e}");
    assert_eq!(analysis::readout_of(&ep), Some(a));
}

/// The readout rows of a step's JSON export, by (target, method): the row, or why not.
fn exported_rows(dir: &Path, step: &str) -> Vec<(String, String, Result<Vec<f64>, String>)> {
    let text = std::fs::read_to_string(dir.join(format!("{step}.json"))).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            let target = r["target"].as_str().unwrap_or("").to_string();
            let method = r["method"].as_str().unwrap().to_string();
            let row = match r.get("row") {
                Some(row) => Ok(row
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect()),
                None => Err(r["invalid"].as_str().unwrap().to_string()),
            };
            (target, method, row)
        })
        .collect()
}

/// Files of an export, and what it said it could not export (step, what, why).
fn export_all(ep: &Episode, out: &Path) -> (Vec<String>, Vec<(usize, String, String)>) {
    let mut not = Vec::new();
    let steps: Vec<usize> = (0..ep.steps).collect();
    let files = attnscope::export::export_steps(
        ep,
        &analysis::Cache::new(),
        &attnscope::export::ExportOptions::default(),
        &steps,
        out,
        &mut |p| {
            if let attnscope::export::Progress::NotExported { step, what, why } = p {
                not.push((step, what.to_string(), why.to_string()));
            }
        },
    )
    .unwrap_or_else(|e| panic!("export: {e}"));
    let names = files
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    (names, not)
}

#[test]
fn export_writes_what_the_reduced_rows_serve_and_names_what_they_cannot() {
    let dir = tempfile::tempdir().unwrap();
    let path = make(dir.path());
    let n = 44;
    let full_out = dir.path().join("full");
    let (full_files, full_not) = export_all(&open(&path), &full_out);
    assert!(full_not.is_empty(), "{full_not:?}");
    let attention = |s: usize| format!("attention_layer2_headmean_step{s:04}.png");
    assert!(full_files.contains(&attention(2)), "{full_files:?}");

    // No full tensors at all: every file but the attention figures, and those named.
    add_reduced(&path, n - 1, &[n - 5]);
    keep_only(&path, &[]);
    let ep = open(&path);
    let out = dir.path().join("reduced");
    let (files, not) = export_all(&ep, &out);
    let want: Vec<&String> = full_files
        .iter()
        .filter(|f| !f.starts_with("attention_"))
        .collect();
    let got: Vec<&String> = files.iter().collect();
    assert_eq!(got, want);
    let steps: Vec<usize> = not.iter().map(|(s, ..)| *s).collect();
    assert_eq!(steps, [0, 1, 2, 3, 4]);
    for (_, what, why) in &not {
        assert_eq!(
            what,
            "the attention figure (attention · layer 2 · head mean)"
        );
        assert_eq!(
            why,
            "the file keeps no full tensors (it holds reduced rows only)"
        );
    }
    // The step's rows, Grad-SAM's among them: each equals the full export's (to float32
    // rounding, printed as JSON numbers).
    let mut sam = 0;
    for s in 0..5 {
        let step = format!("step{s:04}");
        let want = exported_rows(&full_out, &step);
        let got = exported_rows(&out, &step);
        assert_eq!(got.len(), want.len());
        for ((t, m, g), (wt, wm, w)) in got.iter().zip(&want) {
            assert_eq!((t, m), (wt, wm));
            let w = w.as_ref().unwrap();
            match g {
                Ok(g) => assert_close(g, w, &format!("{step} {t} {m}")),
                Err(e) => panic!("{step} {t} {m}: {e}"),
            }
            sam += usize::from(m == "gradsam");
        }
    }
    assert!(sam >= 5, "Grad-SAM's rows are among those exported");
    // A file without the Grad-SAM family (written before it existed): its rows are marked
    // invalid with the reason; the others are as before.
    drop(ep);
    drop_family(&path, "gradsam");
    let ep = open(&path);
    let (_, not_old) = export_all(&ep, &dir.path().join("old"));
    assert_eq!(not_old.len(), not.len());
    for s in 0..5 {
        let step = format!("step{s:04}");
        let got = exported_rows(&dir.path().join("old"), &step);
        for (t, m, g) in &got {
            match (m.as_str(), g) {
                ("gradsam", Err(e)) => assert!(
                    e.contains(&format!("step {s} keeps no full tensors")),
                    "{e}"
                ),
                ("gradsam", Ok(_)) => panic!("{step} {t}: Grad-SAM from a file without it"),
                (_, Ok(_)) => {}
                (_, Err(e)) => panic!("{step} {t} {m}: {e}"),
            }
        }
    }
    // The command says so on stderr, after the files, and exits 0.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_attnscope"))
        .args(["export", &path.to_string_lossy(), "--all-steps", "--out"])
        .arg(dir.path().join("cli"))
        .env("HDF5_USE_FILE_LOCKING", "FALSE")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains(
            "not exported: the attention figure (attention · layer 2 · head mean) at 5 steps \
             (0 to 4): the file keeps no full tensors (it holds reduced rows only)"
        ),
        "{err}"
    );
    let out_text = String::from_utf8_lossy(&o.stdout);
    assert!(out_text.contains("step0004.json"), "{out_text}");

    // Keeping steps 1 and 3: their attention figures are written, the others' named.
    drop(ep);
    std::fs::remove_file(&path).unwrap();
    let path = make(dir.path());
    add_reduced(&path, n - 1, &[n - 5]);
    keep_only(&path, &[1, 3]);
    let ep = open(&path);
    let (files, not) = export_all(&ep, &dir.path().join("kept"));
    for s in 0..5 {
        assert_eq!(files.contains(&attention(s)), s == 1 || s == 3, "step {s}");
    }
    let steps: Vec<usize> = not.iter().map(|(s, ..)| *s).collect();
    assert_eq!(steps, [0, 2, 4]);
    assert_eq!(
        not[1].2,
        "step 2 keeps no full tensors (the file keeps them at steps 1, 3 (2 of 5))"
    );
    // A map the reduced rows do not hold (Grad-SAM in a file without its family), asked at a
    // step that keeps no full tensors: the message says which steps the file keeps, without
    // contradicting itself.
    drop(ep);
    drop_family(&path, "gradsam");
    let ep = open(&path);
    let gs = Params {
        method: Method::GradSam,
        ..Params::DEFAULT
    };
    let Err(e) = analysis::step_maps(&ep, "action", &gs, &[2, 4], false, |_, _| {}) else {
        panic!("Grad-SAM at steps 2 and 4 is not held");
    };
    let msg = e.to_string();
    assert!(
        msg.contains(
            "the 2 steps asked for (2 to 4) keep no full tensors (the file keeps them at \
             steps 1, 3 (2 of 5)), and its reduced rows do not hold"
        ),
        "{msg}"
    );
    assert!(!msg.contains("the file keeps no full tensors"), "{msg}");
}

#[test]
fn info_summarises_the_tokens_by_group_and_says_what_a_reduced_file_holds() {
    let dir = tempfile::tempdir().unwrap();
    let path = make(dir.path());
    let n = 44;
    add_reduced(&path, n - 1, &[n - 5, n - 4]);
    keep_only(&path, &[]);
    let info = |json: bool| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_attnscope"));
        c.arg("info")
            .arg(&path)
            .env("HDF5_USE_FILE_LOCKING", "FALSE");
        if json {
            c.arg("--json");
        }
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8(o.stdout).unwrap()
    };
    let text = info(false);
    let line = |key: &str| -> String {
        text.lines()
            .find(|l| l.starts_with(&format!("  {key}")))
            .unwrap_or_else(|| panic!("no {key} line in\n{text}"))
            .to_string()
    };
    assert_eq!(
        line("tokens"),
        "  tokens        44 in 6 groups: base_0_rgb 16 (0-15), right_wrist_0_rgb 16 (16-31), \
         lang 6 (32-37: <bos> pick up <pad> <pad> <pad>), state (38), action 4 (39-42), \
         readout (43)"
    );
    assert_eq!(
        line("full tensors"),
        "  full tensors  none: the file holds reduced rows only"
    );
    let reduced = line("reduced");
    assert!(
        reduced.contains("readout readout (43): 10 families at every index (")
            && reduced.contains(", gradcam, gradsam, raw, ")
            && reduced.contains("2 extra readouts action[0] to action[1] (39-40): ")
            && reduced.contains("the attention each token receives"),
        "{reduced}"
    );
    let v: serde_json::Value = serde_json::from_str(&info(true)).unwrap();
    let e = if v.is_array() { &v[0] } else { &v };
    assert_eq!(
        e["tokens"].as_array().unwrap().len(),
        44,
        "every label in the JSON"
    );
    assert_eq!(e["token_groups"][2]["name"], "lang");
    assert_eq!(e["token_groups"][2]["count"], 6);
    assert_eq!(e["token_groups"][4]["first"], 39);
    assert_eq!(e["token_groups"][4]["last"], 42);
    assert_eq!(e["kept"], serde_json::json!([]));

    // Keeping steps 1 and 3: said so.
    drop(text);
    std::fs::remove_file(&path).unwrap();
    let path = make(dir.path());
    add_reduced(&path, n - 1, &[]);
    keep_only(&path, &[1, 3]);
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_attnscope"))
        .arg("info")
        .arg(&path)
        .env("HDF5_USE_FILE_LOCKING", "FALSE")
        .output()
        .unwrap();
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(
        text.contains("  full tensors  steps 1, 3 (2 of 5)\n"),
        "{text}"
    );
}

/// One cell of a screen read from ANSI text: its character, foreground and background (SGR
/// parameters as written: `38;2;r;g;b`, `5;n`, a basic code, or "" for the default).
#[derive(Debug, Clone, PartialEq)]
struct Cell {
    ch: char,
    fg: String,
    bg: String,
}

/// The rows of cells of ANSI text (`tmux capture-pane -e`, `print --color always`): SGR colour
/// codes kept per cell, other escapes skipped.
fn cells(ansi: &str) -> Vec<Vec<Cell>> {
    let mut out = Vec::new();
    let (mut fg, mut bg) = (String::new(), String::new());
    for line in ansi.lines() {
        let mut row = Vec::new();
        let mut it = line.chars().peekable();
        while let Some(c) = it.next() {
            if c != '\x1b' {
                row.push(Cell {
                    ch: c,
                    fg: fg.clone(),
                    bg: bg.clone(),
                });
                continue;
            }
            if it.peek() != Some(&'[') {
                continue;
            }
            it.next();
            let mut params = String::new();
            let mut end = ' ';
            for d in it.by_ref() {
                if d.is_ascii_alphabetic() || d == '~' {
                    end = d;
                    break;
                }
                params.push(d);
            }
            if end != 'm' {
                continue;
            }
            let p: Vec<&str> = params.split(';').collect();
            let mut i = 0;
            while i < p.len() {
                match p[i] {
                    "" | "0" => {
                        fg.clear();
                        bg.clear();
                    }
                    "38" | "48" => {
                        let n = if p.get(i + 1) == Some(&"2") { 5 } else { 3 };
                        let v = p[i + 1..(i + n).min(p.len())].join(";");
                        if p[i] == "38" {
                            fg = v;
                        } else {
                            bg = v;
                        }
                        i += n - 1;
                    }
                    "39" => fg.clear(),
                    "49" => bg.clear(),
                    c if c.len() == 2 && (c.starts_with('3') || c.starts_with('9')) => {
                        fg = c.to_string()
                    }
                    c if (c.len() == 2 && c.starts_with('4')) || c.starts_with("10") => {
                        bg = c.to_string()
                    }
                    _ => {}
                }
                i += 1;
            }
        }
        out.push(row);
    }
    out
}

/// The heatmap panel of the inspector's screen (top left: from its top border to its bottom
/// one), cells with their colours.
fn heatmap_panel(screen: &[Vec<Cell>]) -> Vec<Vec<Cell>> {
    let top = screen
        .iter()
        .position(|r| r.first().is_some_and(|c| c.ch == '┌'))
        .expect("a panel's top border");
    let right = screen[top]
        .iter()
        .position(|c| c.ch == '┐')
        .expect("its right corner");
    let bottom = (top..screen.len())
        .find(|&y| screen[y].first().is_some_and(|c| c.ch == '└'))
        .expect("its bottom border");
    screen[top..=bottom]
        .iter()
        .map(|r| r.iter().take(right + 1).cloned().collect())
        .collect()
}

fn text_of(panel: &[Vec<Cell>]) -> String {
    panel
        .iter()
        .map(|r| r.iter().map(|c| c.ch).collect::<String>() + "\n")
        .collect()
}

/// The inspector in tmux: `.` makes the next action of the chunk the readout. The screen says
/// which (the heatmap's title, the episode panel, the status line), and the heatmap, colours
/// and all, is the one `print --readout` draws of that token from the file's reduced rows;
/// `,` goes back to the file's readout and its colours. `open --readout` starts there.
#[test]
fn the_inspector_picks_an_action_of_the_chunk_as_the_readout() {
    #[path = "common/tmux.rs"]
    mod tmux;
    if !tmux::available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = make(dir.path());
    let n = 44;
    add_reduced(&path, n - 1, &[n - 5, n - 4]);
    keep_only(&path, &[]);
    let (w, h) = (120u16, 40u16);
    let printed = |readout: Option<&str>| {
        let mut c = std::process::Command::new(tmux::bin());
        c.arg("print").arg(&path).args([
            "--width",
            &w.to_string(),
            "--height",
            &h.to_string(),
            "--color",
            "always",
        ]);
        if let Some(r) = readout {
            c.args(["--readout", r]);
        }
        let o = c
            .env("ATTNSCOPE_COLOR_DEPTH", "truecolor")
            .env("HDF5_USE_FILE_LOCKING", "FALSE")
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        heatmap_panel(&cells(&String::from_utf8_lossy(&o.stdout)))
    };
    let own = printed(None);
    let action0 = printed(Some("action[0]"));
    assert_ne!(own, action0, "another readout, other colours");
    assert!(
        action0.iter().flatten().any(|c| c.bg.starts_with("2;")),
        "the heatmap's cells have 24-bit backgrounds"
    );
    let t = tmux::Tmux::start("readout", w, h, &tmux::shell());
    let open = |extra: &str| {
        format!(
            "ATTNSCOPE_COLOR_DEPTH=truecolor HDF5_USE_FILE_LOCKING=FALSE '{}' open --graphics none \
             {extra} '{}'",
            tmux::bin(),
            path.display()
        )
    };
    t.command(&open(""));
    t.wait_for("step    0/");
    // The app's heatmap equals print's, once its timeline is drawn.
    let wait_panel = |want: &[Vec<Cell>], what: &str| {
        let deadline = std::time::Instant::now() + tmux::DEADLINE;
        loop {
            let got = heatmap_panel(&cells(&t.capture_colours()));
            if got == want {
                return;
            }
            if std::time::Instant::now() > deadline {
                panic!(
                    "{what}: the app's heatmap is not print's;\napp:\n{}\nprint:\n{}",
                    text_of(&got),
                    text_of(want)
                );
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
    };
    wait_panel(&own, "the file's readout");
    let pane = t.capture();
    assert!(pane.contains("readout (token 43, the file's)"), "{pane}");
    t.send(&["."]);
    let pane = t.wait_for("readout: action[0] (token 39, chunk action 0 of 4)");
    assert!(
        pane.contains("┌ action[0] · action → chefer·mean"),
        "{pane}"
    );
    wait_panel(&action0, "action[0]");
    t.send(&["."]);
    t.wait_for("readout: action[1] (token 40, chunk action 1 of 4)");
    t.send(&[","]);
    t.wait_for("readout: action[0] (token 39");
    t.send(&[","]);
    t.wait_for("readout: readout (token 43, the file's)");
    wait_panel(&own, "back to the file's readout");
    // A token whose rows the file does not hold: said, not drawn as zeros.
    t.send(&[".", ".", "."]);
    t.wait_for("readout: action[2]");
    // The heatmap panel's text, its lines joined (the message wraps).
    let inner = |pane: &str| -> String {
        pane.lines()
            .map(|l| {
                l.chars()
                    .skip(1)
                    .take_while(|&c| c != '│')
                    .collect::<String>()
            })
            .collect()
    };
    t.wait_until("the heatmap to say what the file holds", |p| {
        inner(p).contains(
            "its reduced rows do not hold target action · method chefer · heads mean for \
             readout action[2] (they hold: none for this readout; rows for 3 readouts: \
             readout (43), action[0] (39), action[1] (40))",
        )
    });
    t.send(&["q"]);
    t.wait_gone("step    0/");
    // open --readout starts at that token.
    t.command(&open("--readout 'action[0]'"));
    let pane = t.wait_for("step    0/");
    assert!(pane.contains("┌ action[0] · action →"), "{pane}");
    wait_panel(&action0, "open --readout action[0]");
    t.send(&["q"]);
    t.wait_gone("step    0/");
    t.assert_shell_usable();
}

#[test]
fn the_action_chunk_is_read_as_a_group_and_its_tokens_are_the_readouts_offered() {
    let dir = tempfile::tempdir().unwrap();
    let path = make(dir.path());
    let ep = open(&path);
    let t = ep.tokens.as_ref().unwrap();
    assert_eq!(t.chunk(), [39, 40, 41, 42]);
    assert_eq!(analysis::readout_choices(&ep), [43, 39, 40, 41, 42]);
    let (groups, of) = analysis::token_groups(t);
    assert_eq!(groups[of[39]], "action");
    assert!((39..43).all(|i| of[i] == of[39]));
    assert_eq!(
        analysis::readout_words(&ep).unwrap(),
        "readout (token 43, the file's)"
    );
    let mut ep2 = open(&path);
    analysis::set_readout(&mut ep2, "action[2]").unwrap();
    assert_eq!(
        analysis::readout_words(&ep2).unwrap(),
        "action[2] (token 41, chunk action 2 of 4)"
    );
    drop((ep, ep2));
    // Chunk tokens of no known modality are still one group.
    {
        let f = hdf5::File::open_rw(&path).unwrap();
        let m = f.dataset("tokens/modality").unwrap();
        let mut v: Vec<VarLenUnicode> = m.read_raw().unwrap();
        for x in &mut v[39..43] {
            *x = "other".parse().unwrap();
        }
        f.unlink("tokens/modality").unwrap();
        f.new_dataset_builder()
            .with_data(&v)
            .create("tokens/modality")
            .unwrap();
    }
    let ep = open(&path);
    let (groups, of) = analysis::token_groups(ep.tokens.as_ref().unwrap());
    assert_eq!(groups[of[40]], "action chunk");
    assert!((39..43).all(|i| of[i] == of[39]));
    drop(ep);
    // A chunk index below -1 is refused, naming the dataset.
    {
        let f = hdf5::File::open_rw(&path).unwrap();
        let mut v: Vec<i64> = f.dataset("tokens/chunk_index").unwrap().read_raw().unwrap();
        v[39] = -2;
        f.unlink("tokens/chunk_index").unwrap();
        f.new_dataset_builder()
            .with_data(&v)
            .create("tokens/chunk_index")
            .unwrap();
    }
    let e = episode::open_one(&path.to_string_lossy()).unwrap_err();
    assert!(
        e.to_string().contains("tokens/chunk_index") && e.to_string().contains("-2"),
        "{e}"
    );
}

/// The attention screen and grid at a step without full tensors: of each layer and head, the
/// readout's own row from `steps/reduced/readout/<i>/attention`, equal to that row of the full
/// map (the same tokens, float16 widened alike).
#[test]
fn the_attention_screen_of_a_reduced_step_shows_the_readouts_row() {
    let dir = tempfile::tempdir().unwrap();
    let path = make(dir.path());
    let n = 44;
    add_reduced(&path, n - 1, &[]);
    let full = attnscope::tui::worker::step_maps(&open(&path), 2).unwrap();
    keep_only(&path, &[]);
    let ep = open(&path);
    let got = attnscope::tui::worker::step_maps(&ep, 2).unwrap();
    assert_eq!(got.maps.len(), 1);
    assert_eq!(got.maps[0].len(), 3, "every layer");
    for (l, (g, w)) in got.maps[0].iter().zip(&full.maps[0]).enumerate() {
        assert_eq!(g.len(), 3, "each head and the mean");
        for (k, (gm, wm)) in g.iter().zip(w).enumerate() {
            assert_eq!(gm.rows, ["readout row only"]);
            assert_eq!(gm.cols, wm.cols, "layer {l} head {k}: the same tokens");
            let r = wm.rows.iter().position(|x| x == "readout").unwrap();
            let want = wm.values.row(r);
            let got = gm.values.row(0);
            for (j, (a, b)) in got.iter().zip(want.iter()).enumerate() {
                assert!(
                    (a - b).abs() <= 1e-12 * b.abs().max(1e-300),
                    "layer {l} head {k} token {j}: {a} vs {b}"
                );
            }
            assert_eq!((gm.layer, gm.head, gm.step), (wm.layer, wm.head, 2));
        }
    }
}
