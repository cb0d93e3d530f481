//! Peak memory of `attnscope summary` does not grow with the number of episodes, nor with an
//! episode's length beyond the reading window: each worker holds a bounded block of steps and
//! closes each episode when done. Measured as the peak RSS of the real binary (getrusage of a
//! child, through Python), on BAKU-size episodes written by benches/make_bench_episodes.py.
//! No timing is asserted.

use std::path::Path;
use std::process::Command;

#[path = "common/python.rs"]
mod python;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn make(dir: &Path, episodes: usize, steps: usize) {
    let st = Command::new(python::python())
        .arg(root().join("benches/make_bench_episodes.py"))
        .arg(dir)
        .args(["--episodes", &episodes.to_string()])
        .args(["--steps", &steps.to_string()])
        .status()
        .expect("run make_bench_episodes.py");
    assert!(st.success());
}

/// Peak RSS (KiB) of `attnscope summary DIR --format csv`, and its output.
fn peak_kib(dir: &Path) -> (u64, String) {
    let measure = r#"
import resource, subprocess, sys
p = subprocess.run(sys.argv[1:], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
sys.stderr.buffer.write(p.stderr)
print(p.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
sys.stdout.flush()
sys.stdout.buffer.write(p.stdout)
"#;
    let out = Command::new(python::python())
        .args(["-c", measure, env!("CARGO_BIN_EXE_attnscope"), "summary"])
        .arg(dir)
        .args(["--format", "csv"])
        .output()
        .unwrap();
    let text = String::from_utf8(out.stdout).unwrap();
    let (first, rest) = text.split_once('\n').unwrap();
    let v: Vec<u64> = first
        .split_whitespace()
        .map(|x| x.parse().unwrap())
        .collect();
    assert_eq!(
        v[0],
        0,
        "summary failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    (v[1], rest.to_string())
}

/// `n` copies of the episode `src` in `dir`.
fn copies(src: &Path, dir: &Path, n: usize) {
    std::fs::create_dir_all(dir).unwrap();
    for i in 0..n {
        std::fs::copy(src, dir.join(format!("ep_{i:04}.h5"))).unwrap();
    }
}

#[test]
fn summary_memory_does_not_grow_with_the_number_of_episodes() {
    let tmp = tempfile::tempdir().unwrap();
    let one = tmp.path().join("one");
    make(&one, 1, 60);
    let src = one.join("ep_0000.h5");
    let (d100, d400) = (tmp.path().join("100"), tmp.path().join("400"));
    copies(&src, &d100, 100);
    copies(&src, &d400, 400);
    let (m100, out100) = peak_kib(&d100);
    let (m400, out400) = peak_kib(&d400);
    assert_eq!(out100.lines().count(), 101);
    assert_eq!(out400.lines().count(), 401);
    // Every row the same numbers (the same episode 400 times).
    let row = |out: &str| {
        out.lines()
            .nth(1)
            .unwrap()
            .split_once(',')
            .unwrap()
            .1
            .to_string()
    };
    assert!(out400
        .lines()
        .skip(1)
        .all(|l| l.split_once(',').unwrap().1 == row(&out100)));
    let ratio = m400 as f64 / m100 as f64;
    eprintln!("peak RSS: 100 episodes {m100} KiB, 400 episodes {m400} KiB ({ratio:.2}x)");
    assert!(
        (0.8..=1.2).contains(&ratio),
        "peak RSS 100 episodes {m100} KiB, 400 episodes {m400} KiB"
    );
}

#[test]
fn summary_memory_does_not_grow_with_the_episode_length_beyond_the_window() {
    let tmp = tempfile::tempdir().unwrap();
    let (short, long) = (tmp.path().join("short"), tmp.path().join("long"));
    // 1,200 steps and 4,800: both well past one window of N = 5 steps per worker
    // (analysis::stream::WINDOW_BYTES).
    make(&short, 1, 1200);
    make(&long, 1, 4800);
    let (ms, _) = peak_kib(&short);
    let (ml, out) = peak_kib(&long);
    assert!(out.contains(",4800,"), "{out}");
    let ratio = ml as f64 / ms as f64;
    eprintln!("peak RSS: 1200 steps {ms} KiB, 4800 steps {ml} KiB ({ratio:.2}x)");
    assert!(
        ratio <= 1.2,
        "peak RSS 1200 steps {ms} KiB, 4800 steps {ml} KiB"
    );
}
