#!/usr/bin/env python3
"""The relevancy core against NumPy, on the same inputs, in one run.

    .venv/bin/python benches/relevancy_vs_numpy.py [--out DIR] [--quick]

Writes the inputs (HDF5, float64) to DIR (default bench-out/), runs the Rust bench binary on
them (`cargo bench --bench relevancy -- FILES`; set CARGO_TARGET_DIR as usual), times the
NumPy reference (python/attnscope_recorder/relevancy.py: `chefer_row`, vector-matrix, and `chefer`,
the full matrix) itself, checks that both computed the same readout rows (checksums), and
prints a table with the ratios. Chefer, mean heads, dense (non-causal) attention: the row
path's worst case. Each size cycles over D distinct steps to keep the files small.

The Rust side runs twice: on one thread (`ATTNSCOPE_THREADS=1`, NumPy's footing: its
elementwise work is single-threaded) and on every core (the default: the row path fuses a big
step's layers in row bands on several threads; steps under 2^19 attention values stay on one).
Both use the best vector extension the CPU has (`ATTNSCOPE_SIMD` can lower it).

Two regimes, for both sides alike: `cold` times the steps one after the other as they come
from memory; `hot` computes each step once untimed and times the second call, the step's
tensors in cache (as right after a reader decoded them from the file).
"""
import argparse
import importlib.util
import json
import os
import subprocess
import sys
import time

import h5py
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# name, N, L, H, steps timed, distinct steps stored
SIZES = [
    ("baku", 5, 8, 4, 600, 600),
    ("baku-history", 41, 8, 4, 600, 60),
    ("large", 256, 12, 12, 20, 2),
]


def reference():
    spec = importlib.util.spec_from_file_location(
        "attnscope_relevancy", os.path.join(ROOT, "python", "attnscope_recorder", "relevancy.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def make_inputs(path, name, n, l, h, steps, distinct, rng):
    logits = rng.normal(size=(distinct, l, h, n, n)) * 1.5
    attn = np.exp(logits - logits.max(axis=-1, keepdims=True))
    attn /= attn.sum(axis=-1, keepdims=True)
    grad = rng.normal(size=(distinct, l, h, n, n))
    with h5py.File(path, "w") as f:
        f["attn"], f["grad"] = attn, grad
        f.attrs["name"], f.attrs["steps"], f.attrs["readout"] = name, steps, n - 1
    return attn, grad


def time_numpy(fn, attn, grad, steps, hot, min_seconds=1.0, max_reps=50):
    """Best seconds per step over repetitions (at least 3, and at least min_seconds)."""
    d = attn.shape[0]
    best, reps, checksum, started = float("inf"), 0, 0.0, time.perf_counter()
    clock = time.perf_counter
    while reps < 3 or (clock() - started < min_seconds and reps < max_reps):
        s, secs = 0.0, 0.0
        if hot:
            for t in range(steps):
                a, g = attn[t % d], grad[t % d]
                fn(a, g)
                t0 = clock()
                s += fn(a, g).sum()
                secs += clock() - t0
        else:
            t0 = clock()
            for t in range(steps):
                s += fn(attn[t % d], grad[t % d]).sum()
            secs = clock() - t0
        best = min(best, secs)
        checksum = s
        reps += 1
    return best / steps, checksum


def fmt(sec, width=10):
    return f"{sec * 1e6:{width}.1f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=os.path.join(ROOT, "bench-out"))
    ap.add_argument("--quick", action="store_true", help="the two BAKU sizes only")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    ref = reference()
    rng = np.random.default_rng(7)
    sizes = SIZES[:2] if args.quick else SIZES

    data, files = {}, []
    for name, n, l, h, steps, distinct in sizes:
        path = os.path.join(args.out, f"relevancy-{name}.h5")
        data[name] = make_inputs(path, name, n, l, h, steps, distinct, rng)
        files.append(path)

    cmd = ["cargo", "bench", "--quiet", "--bench", "relevancy", "--"] + files
    rust = {}
    for threads in ("1", str(os.cpu_count() or 1)):
        print(f"running (ATTNSCOPE_THREADS={threads}):", " ".join(cmd), file=sys.stderr)
        env = dict(os.environ, ATTNSCOPE_THREADS=threads)
        out = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True, check=True,
                             env=env).stdout
        for line in out.splitlines():
            line = line.strip()
            if line.startswith("{"):
                r = json.loads(line)
                rust[(r["name"], r["path"], r["regime"], threads)] = r
    one, many = "1", str(os.cpu_count() or 1)
    simd = next(iter(rust.values()))["simd"] if rust else "?"

    rows, ok = [], True
    for regime in ("cold", "hot"):
        for name, n, l, h, steps, distinct in sizes:
            attn, grad = data[name]
            readout = n - 1
            hot = regime == "hot"
            np_row, c_row = time_numpy(
                lambda a, g: ref.chefer_row(a, g, readout), attn, grad, steps, hot)
            np_full, c_full = time_numpy(
                lambda a, g: ref.chefer(a, g)[readout], attn, grad, steps, hot)
            rr1, rr = rust[(name, "row", regime, one)], rust[(name, "row", regime, many)]
            rf = rust[(name, "full", regime, many)]
            for what, c_np, c_rs in (("row", c_row, rr["checksum"]),
                                     ("row, 1 thread", c_row, rr1["checksum"]),
                                     ("full", c_full, rf["checksum"])):
                if abs(c_np - c_rs) > 1e-9 * max(abs(c_np), abs(c_rs)):
                    print(f"CHECKSUM MISMATCH {name} {what} {regime}: numpy {c_np!r} "
                          f"rust {c_rs!r}")
                    ok = False
            if rr1["checksum"] != rr["checksum"]:
                print(f"THREADS CHANGED THE BITS {name} {regime}: {rr1['checksum']!r} "
                      f"{rr['checksum']!r}")
                ok = False
            rows.append((regime, name, n, l, h, steps, distinct, rr1["seconds_per_step"],
                         rr["seconds_per_step"], np_row, rf["seconds_per_step"], np_full,
                         rust[(name, "read", regime, one)]["seconds_per_step"]))

    print()
    print(f"chefer, mean heads; microseconds per step, best of several runs; ratios NumPy / Rust; "
          f"Rust vectors: {simd}")
    print(f"row 1T = Rust row path on one thread, row {many}T = on {many} threads (the default), "
          "against NumPy's row (vector-matrix); full = full matrix, both sides;")
    print("read = Rust summing every attention and gradient value of the step once, one thread: "
          "the memory floor of one core for anything that must check them all")
    print(f"{'regime':<6} {'size':<13} {'N':>4} {'L':>3} {'H':>3} {'steps':>6} {'(D)':>6} | "
          f"{'row 1T':>9} {'row ' + many + 'T':>9} {'numpy row':>10} {'ratio 1T':>8} "
          f"{'ratio ' + many + 'T':>8} | {'rust full':>10} {'numpy full':>10} {'ratio':>7} | "
          f"{'read':>9}")
    for regime, name, n, l, h, steps, distinct, r1, rn, nrow, rfull, nfull, read in rows:
        print(f"{regime:<6} {name:<13} {n:>4} {l:>3} {h:>3} {steps:>6} "
              f"{('(' + str(distinct) + ')'):>6} | "
              f"{fmt(r1, 9)} {fmt(rn, 9)} {fmt(nrow, 10)} {nrow / r1:>7.1f}x "
              f"{nrow / rn:>7.1f}x | {fmt(rfull, 10)} {fmt(nfull, 10)} {nfull / rfull:>6.1f}x | "
              f"{fmt(read, 9)}")
    print()
    with open("/proc/loadavg") as f:
        print("load average (1, 5, 15 min):", " ".join(f.read().split()[:3]),
              f"on {os.cpu_count()} cpus")
    print("checksums (sum of all readout rows) agree: " + ("yes" if ok else "NO"))
    print(f"numpy {np.__version__}")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
