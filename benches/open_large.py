#!/usr/bin/env python3
"""Opens a 2 GB episode file and reads step 0 and the last step (attention + the first
target's gradient, and its Chefer readout row), with attnscope and with h5py + NumPy, each in
a fresh process, in one run: wall time and peak memory (max RSS), and the ratios.

    .venv/bin/python benches/open_large.py [--bin target/release/attnscope] [--gb 2]

The file is written once to $TMPDIR/attnscope-bench/ (uncompressed chunks, one step each:
random attention barely compresses, and writing 2 GB through gzip takes minutes).
"""
import argparse
import os
import subprocess
import sys
import tempfile
import time

import h5py
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

H5PY_SIDE = r"""
import sys, h5py, numpy as np
path = sys.argv[1]
with h5py.File(path, "r") as f:
    T = f["steps/attn/self"].shape[0]
    readout = int(f["tokens"].attrs.get("readout", f["tokens/label"].shape[0] - 1))
    for s in (0, T - 1):
        a = f["steps/attn/self"][s].astype(np.float64)
        g = f["steps/grad/action/self"][s].astype(np.float64)
        n = a.shape[-1]
        r = np.eye(n)
        for l in range(a.shape[0]):
            cam = np.maximum(g[l] * a[l], 0).mean(axis=0)
            r = r + cam @ r
        row = r[readout].copy()
        row[readout] = 0
        print(s, float(row.sum()))
"""

MEASURE = r"""
import resource, subprocess, sys, time
t0 = time.perf_counter()
p = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL)
dt = time.perf_counter() - t0
if p.returncode != 0:
    sys.exit(p.returncode)
print(dt, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
"""


def make(path, gb):
    n, layers, heads = 64, 8, 8
    per_step = layers * heads * n * n * 4 * 2  # attention + one gradient, float32
    t = max(2, int(gb * (1 << 30) / per_step))
    if os.path.exists(path) and os.path.getsize(path) > 0.95 * t * per_step:
        return t
    print(f"writing {path}: T={t}, L={layers}, H={heads}, N={n} ...", file=sys.stderr)
    rng = np.random.default_rng(0)
    tmp = path + ".part"
    with h5py.File(tmp, "w") as f:
        f.attrs["format"] = "attnscope.episode"
        f.attrs["format_version"] = 1
        f.create_group("meta").attrs["task_name"] = "benchmark"
        f.create_dataset("tokens/label", data=[f"tok{i}" for i in range(n)],
                         dtype=h5py.string_dtype())
        f["tokens"].attrs["readout"] = n - 1
        shape = (t, layers, heads, n, n)
        a = f.create_dataset("steps/attn/self", shape=shape, dtype=np.float32,
                             chunks=(1,) + shape[1:])
        g = f.create_dataset("steps/grad/action/self", shape=shape, dtype=np.float32,
                             chunks=(1,) + shape[1:])
        for s in range(t):
            x = rng.random((layers, heads, n, n), dtype=np.float32)
            a[s] = x / x.sum(-1, keepdims=True)
            g[s] = rng.standard_normal((layers, heads, n, n), dtype=np.float32)
    os.replace(tmp, path)
    return t


def measure(cmd):
    out = subprocess.run([sys.executable, "-c", MEASURE] + cmd, check=True,
                         capture_output=True, text=True).stdout.split()
    return float(out[0]), int(out[1]) / 1024.0  # seconds, MiB


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default=os.path.join(ROOT, "target", "release", "attnscope"))
    ap.add_argument("--gb", type=float, default=2.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    d = os.path.join(tempfile.gettempdir(), "attnscope-bench")
    os.makedirs(d, exist_ok=True)
    path = os.path.join(d, f"large-{args.gb:g}gb.h5")
    t = make(path, args.gb)
    size = os.path.getsize(path) / (1 << 30)
    rust_cmd = [args.bin, "relevancy", path, "--step", "0", "--step", str(t - 1), "--json"]
    py_cmd = [sys.executable, "-c", H5PY_SIDE, path]
    # Warm the page cache for both alike, then alternate.
    rust, py = [], []
    for _ in range(args.repeat):
        rust.append(measure(rust_cmd))
        py.append(measure(py_cmd))
    rt = min(x[0] for x in rust)
    pt = min(x[0] for x in py)
    rm = max(x[1] for x in rust)
    pm = max(x[1] for x in py)
    print(f"file: {size:.2f} GiB, {t} steps; read step 0 and step {t - 1} (attention + gradient)"
          f" and compute the Chefer readout row; best of {args.repeat}")
    print(f"{'':10} {'wall s':>8} {'peak MiB':>9}")
    print(f"{'attnscope':10} {rt:8.3f} {rm:9.1f}")
    print(f"{'h5py':10} {pt:8.3f} {pm:9.1f}")
    print(f"ratio h5py/attnscope: wall {pt / rt:.1f}x, peak memory {pm / rm:.1f}x")


if __name__ == "__main__":
    main()
