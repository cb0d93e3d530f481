//! Times the relevancy core (chefer, mean heads): the row path (`self_attn_row`, the readout
//! row) and the full path (`self_attn_full`), per step.
//!
//!     cargo bench --bench relevancy -- [INPUT.h5 ...] [--only row|full|read:cold|hot]
//!
//! `ATTNSCOPE_THREADS` and `ATTNSCOPE_SIMD` (`baseline`, `avx2`, `avx512`) set the core's
//! [`relevancy::Exec`]; each line says which vector extension ran.
//!
//! Each input file (written by benches/relevancy_vs_numpy.py) holds `attn` and `grad`
//! `[D, L, H, N, N]` float64 (D distinct steps), attrs `name`, `steps` (how many steps to time;
//! step t uses inputs t % D) and `readout`. Prints one JSON line per (input, path, regime)
//! with the best seconds per step over several repetitions and a checksum (the sum of every
//! readout row) that the Python side compares with NumPy's. Without files it times synthetic
//! inputs at the three sizes of issue 2.
//!
//! Two regimes: `cold` times the steps one after the other as they come from memory (D
//! distinct steps cycled: the row path must still read, and check, nearly all of each step);
//! `hot` computes each step once untimed and times the second call, the step's tensors in
//! cache, as they are right after a reader decoded them from the file.

use std::hint::black_box;
use std::time::Instant;

use attnscope::relevancy::{self, Params};
use ndarray::{s, Array5};

struct Input {
    name: String,
    steps: usize,
    readout: usize,
    attn: Array5<f64>,
    grad: Array5<f64>,
}

fn load(path: &str) -> Input {
    let f = hdf5::File::open(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let read = |name: &str| {
        let ds = f
            .dataset(name)
            .unwrap_or_else(|e| panic!("{path}/{name}: {e}"));
        let sh = ds.shape();
        assert_eq!(
            sh.len(),
            5,
            "{path}/{name}: expected [D, L, H, N, N], got {sh:?}"
        );
        Array5::from_shape_vec(
            (sh[0], sh[1], sh[2], sh[3], sh[4]),
            ds.read_raw::<f64>().unwrap(),
        )
        .unwrap()
    };
    let attr = |name: &str| f.attr(name).unwrap().read_scalar::<i64>().unwrap();
    let name: hdf5::types::VarLenUnicode = f.attr("name").unwrap().read_scalar().unwrap();
    Input {
        name: name.as_str().to_string(),
        steps: attr("steps") as usize,
        readout: attr("readout") as usize,
        attn: read("attn"),
        grad: read("grad"),
    }
}

/// Softmax rows of a xorshift stream; gradients in [-1, 1).
fn synthetic(name: &str, n: usize, l: usize, h: usize, steps: usize, distinct: usize) -> Input {
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 53) as f64
    };
    let shape = (distinct, l, h, n, n);
    let mut attn = Array5::from_shape_simple_fn(shape, || (3.0 * next()).exp());
    for mut row in attn.rows_mut() {
        let s = row.sum();
        row /= s;
    }
    let grad = Array5::from_shape_simple_fn(shape, || 2.0 * next() - 1.0);
    Input {
        name: name.to_string(),
        steps,
        readout: n - 1,
        attn,
        grad,
    }
}

/// What is timed: the row path, the full path, or a plain read of the step (the sum of every
/// attention and gradient value: the memory floor of any method that must look at them all).
#[derive(Clone, Copy, PartialEq)]
enum What {
    Row,
    Full,
    Read,
}

/// The core's threads and vector extension: `ATTNSCOPE_THREADS` (default: every core, at most
/// 8) and `ATTNSCOPE_SIMD` (`baseline`, `avx2`, `avx512`; default: the best this CPU has).
fn exec() -> relevancy::Exec {
    static EXEC: std::sync::OnceLock<relevancy::Exec> = std::sync::OnceLock::new();
    *EXEC.get_or_init(|| {
        let simd = std::env::var("ATTNSCOPE_SIMD")
            .ok()
            .and_then(|s| relevancy::SimdLevel::parse(s.trim()))
            .filter(|l| l.supported())
            .unwrap_or_else(relevancy::SimdLevel::best);
        relevancy::Exec {
            threads: attnscope::par::threads(),
            simd,
        }
    })
}

fn one(inp: &Input, t: usize, what: What, p: &Params) -> f64 {
    let d = inp.attn.dim().0;
    let a = inp.attn.slice(s![t % d, .., .., .., ..]);
    let g = inp.grad.slice(s![t % d, .., .., .., ..]);
    if what == What::Read {
        black_box(black_box(a).sum() + black_box(g).sum())
    } else if what == What::Full {
        let m = relevancy::self_attn_full(black_box(a), Some(black_box(g)), p).unwrap();
        m.row(inp.readout).sum()
    } else {
        let r =
            relevancy::self_attn_row_with(black_box(a), Some(black_box(g)), p, inp.readout, exec())
                .unwrap();
        r.sum()
    }
}

/// One pass over every step: (seconds, checksum).
fn pass(inp: &Input, full: What, hot: bool, p: &Params) -> (f64, f64) {
    let mut sum = 0.0;
    if !hot {
        let t0 = Instant::now();
        for t in 0..inp.steps {
            sum += one(inp, t, full, p);
        }
        return (t0.elapsed().as_secs_f64(), black_box(sum));
    }
    let mut secs = 0.0;
    for t in 0..inp.steps {
        black_box(one(inp, t, full, p));
        let t0 = Instant::now();
        sum += one(inp, t, full, p);
        secs += t0.elapsed().as_secs_f64();
    }
    (secs, black_box(sum))
}

fn main() {
    // Files, then flags: `--only PATH:REGIME` (for profiling: that path and regime alone);
    // other `--` arguments (cargo bench's own) are ignored.
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut files = Vec::new();
    let mut only = None;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        if a == "--only" {
            only = it.next().cloned();
        } else if !a.starts_with("--") {
            files.push(a.clone());
        }
    }
    // `cargo test --all-targets` runs this unoptimised: a smoke run, not a measurement.
    let smoke = cfg!(debug_assertions);
    if smoke {
        println!("smoke run (unoptimised build): the figures below mean nothing; use cargo bench");
    }
    let inputs: Vec<Input> = if smoke {
        vec![
            synthetic("baku", 5, 8, 4, 20, 20),
            synthetic("baku-history", 41, 8, 4, 4, 4),
        ]
    } else if files.is_empty() {
        vec![
            synthetic("baku", 5, 8, 4, 600, 600),
            synthetic("baku-history", 41, 8, 4, 600, 60),
            synthetic("large", 256, 12, 12, 20, 2),
        ]
    } else {
        files.iter().map(|f| load(f)).collect()
    };
    let p = Params::default();
    for inp in &inputs {
        let (_, l, h, n, _) = inp.attn.dim();
        for (path, full, regime, hot) in [
            ("row", What::Row, "cold", false),
            ("full", What::Full, "cold", false),
            ("read", What::Read, "cold", false),
            ("row", What::Row, "hot", true),
            ("full", What::Full, "hot", true),
            ("read", What::Read, "hot", true),
        ] {
            if only
                .as_ref()
                .is_some_and(|o| *o != format!("{path}:{regime}"))
            {
                continue;
            }
            let mut best = f64::INFINITY;
            let mut checksum = 0.0;
            let started = Instant::now();
            let mut reps = 0;
            // At least 3 repetitions and 1 s, at most 50 repetitions.
            while (reps < 3 || (started.elapsed().as_secs_f64() < 1.0 && reps < 50))
                && !(smoke && reps >= 1)
            {
                let (secs, sum) = pass(inp, full, hot, &p);
                checksum = sum;
                best = best.min(secs);
                reps += 1;
            }
            println!(
                "{{\"name\": \"{}\", \"path\": \"{path}\", \"regime\": \"{regime}\", \"n\": {n}, \"l\": {l}, \"h\": {h}, \
                 \"steps\": {}, \"reps\": {reps}, \"seconds_per_step\": {:e}, \"checksum\": {:e}, \"simd\": \"{}\"}}",
                inp.name,
                inp.steps,
                best / inp.steps as f64,
                checksum,
                exec().simd.name()
            );
        }
    }
}
