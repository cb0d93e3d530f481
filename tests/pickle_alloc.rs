//! The pickle machine never allocates past its bound: a counting global allocator measures the
//! peak heap of each load. One test function, so nothing else runs in this process meanwhile.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};

use attnscope::episode::pickle::{self, Limits, PickleError};
use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};

struct Counting;

static CURRENT: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

fn grew(by: usize) {
    let now = CURRENT.fetch_add(by, Relaxed) + by;
    PEAK.fetch_max(now, Relaxed);
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(l) };
        if !p.is_null() {
            grew(l.size());
        }
        p
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        let p = unsafe { System.alloc_zeroed(l) };
        if !p.is_null() {
            grew(l.size());
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) };
        CURRENT.fetch_sub(l.size(), Relaxed);
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        let q = unsafe { System.realloc(p, l, new) };
        if !q.is_null() {
            // While moving, both blocks exist.
            grew(new);
            CURRENT.fetch_sub(l.size(), Relaxed);
        }
        q
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// The peak heap above what was in use before, while `f` runs.
fn peak_during<T>(f: impl FnOnce() -> T) -> (T, usize) {
    let base = CURRENT.load(Relaxed);
    PEAK.store(base, Relaxed);
    let r = f();
    (r, PEAK.load(Relaxed).saturating_sub(base))
}

/// What the machine may allocate without counting it: error messages, small fixed tables.
const SLACK: usize = 16 << 10;

fn fixtures() -> Vec<Vec<u8>> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pickles");
    let mut names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "pkl"))
        .collect();
    names.sort();
    names.iter().map(|p| std::fs::read(p).unwrap()).collect()
}

#[test]
fn memory_stays_within_the_bound() {
    // A pickle that declares a terabyte costs nothing.
    for p in [
        &b"\x80\x05\x8e\x00\x00\x00\x00\x00\x01\x00\x00abc."[..],
        b"\x80\x05\x96\x00\x00\x00\x00\x00\x01\x00\x00abc.",
        b"\x80\x05\x8d\x00\x00\x00\x00\x00\x01\x00\x00abc.",
        b"\x80\x05\x95\x00\x00\x00\x00\x00\x01\x00\x00N.",
        b"B\xff\xff\xff\xffabc.",
        b"\x8b\xff\xff\xff\x7fabc.",
    ] {
        let (r, peak) = peak_during(|| pickle::load(p));
        assert!(matches!(r, Err(PickleError::Truncated { .. })), "{r:?}");
        assert!(peak < 4096, "{peak} bytes for {p:?}");
    }

    // A real episode of 3 MB decodes in about its own size.
    let fixtures = fixtures();
    let big = fixtures.iter().find(|f| f.len() > 3_000_000).unwrap();
    let (r, peak) = peak_during(|| pickle::load(big));
    assert!(r.is_ok());
    eprintln!(
        "peak heap loading the {} byte episode: {} bytes ({:.2}x)",
        big.len(),
        peak,
        peak as f64 / big.len() as f64
    );
    assert!(peak < big.len() * 2 + SLACK, "{peak}");

    // Every fixture, and mutations of them, within a tight bound.
    let limit = 256 << 10;
    for f in &fixtures {
        let limits = Limits {
            max_bytes: limit,
            ..Limits::for_input(f.len())
        };
        let (_, peak) = peak_during(|| pickle::load_with(f, limits));
        assert!(
            peak <= limit + SLACK,
            "{peak} bytes past a limit of {limit}"
        );
    }
    // Pickles made to use memory: many tiny objects, a memo per object, deep marks, a billion
    // laughs.
    let mut laughs = b"\x80\x02]q\x00".to_vec();
    for _ in 0..30 {
        laughs.push(b'(');
        laughs.extend(b"h\x00".repeat(10));
        laughs.extend(b"lq\x00");
    }
    laughs.push(b'.');
    let adversarial = [
        [&b"("[..], &b"N".repeat(200_000), b"l."].concat(),
        [&b"("[..], &b"N\x94".repeat(100_000), b"l."].concat(),
        [&b"("[..], &b"X\x00\x00\x00\x00".repeat(50_000), b"t."].concat(),
        [b"(".repeat(999), b"N.".to_vec()].concat(),
        laughs,
    ];
    for p in &adversarial {
        for limit in [16 << 10, 1 << 20, 16 << 20] {
            let limits = Limits {
                max_bytes: limit,
                ..Limits::for_input(p.len())
            };
            let (_, peak) = peak_during(|| pickle::load_with(p, limits));
            assert!(
                peak <= limit + SLACK,
                "{peak} bytes past a limit of {limit}"
            );
        }
    }
    let small: Vec<Vec<u8>> = fixtures.into_iter().filter(|f| f.len() < 100_000).collect();
    let mut runner = TestRunner::new(Config {
        cases: 3000,
        ..Config::default()
    });
    let strategy = (
        prop::sample::select(small),
        prop::collection::vec((any::<usize>(), any::<u8>(), 0..3u8), 1..8),
        // Around what these loads need, so that many of them hit the limit.
        256usize..(96 << 10),
    );
    runner
        .run(&strategy, |(mut bytes, edits, limit)| {
            for (i, b, kind) in edits {
                let n = bytes.len().max(1);
                match kind {
                    0 => {
                        if let Some(x) = bytes.get_mut(i % n) {
                            *x = b;
                        }
                    }
                    1 => bytes.insert(i % (bytes.len() + 1), b),
                    _ => bytes.truncate(i % n),
                }
            }
            let limits = Limits {
                max_bytes: limit,
                ..Limits::for_input(bytes.len())
            };
            let (_, peak) = peak_during(|| pickle::load_with(&bytes, limits));
            prop_assert!(
                peak <= limit + SLACK,
                "{peak} bytes past a limit of {limit}"
            );
            Ok(())
        })
        .unwrap();
}
