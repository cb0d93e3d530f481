#!/usr/bin/env python3
"""Lists a directory of 1,000 episode files (copies of the fixture baku_small.h5 under
nested folders) with `attnscope info DIR --json` and with an h5py script reading the same
metadata, in one run, and prints both wall times and the ratio.

    .venv/bin/python benches/catalog.py [--bin target/release/attnscope] [--files 1000]
"""
import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

H5PY_SIDE = r"""
import json, os, sys, h5py
out = []
for d, _, files in os.walk(sys.argv[1]):
    for name in sorted(files):
        p = os.path.join(d, name)
        with h5py.File(p, "r") as f:
            a = f["steps/attn/self"]
            out.append({
                "path": p, "steps": a.shape[0], "layers": a.shape[1], "heads": a.shape[2],
                "tokens": [s.decode() for s in f["tokens/label"][()]],
                "targets": list(f["steps/grad"].keys()),
                "cameras": {k: list(v.shape[1:]) for k, v in f["frames"].items()},
                "success": bool(f["steps/success"][()].any()),
                "task_name": f["meta"].attrs.get("task_name"),
                "language_instruction": f["meta"].attrs.get("language_instruction"),
                "file_size": os.path.getsize(p),
            })
json.dump(out, sys.stdout)
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default=os.path.join(ROOT, "target", "release", "attnscope"))
    ap.add_argument("--files", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    src = os.path.join(ROOT, "tests", "fixtures", "episodes", "baku_small.h5")
    d = os.path.join(tempfile.gettempdir(), "attnscope-bench", f"catalog-{args.files}")
    if not os.path.isdir(d) or sum(len(f) for _, _, f in os.walk(d)) != args.files:
        shutil.rmtree(d, ignore_errors=True)
        for i in range(args.files):
            sub = os.path.join(d, f"task_{i % 10}", f"seed_{i // 100}")
            os.makedirs(sub, exist_ok=True)
            shutil.copy(src, os.path.join(sub, f"episode_{i:04d}.h5"))
    rust, py = [], []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        r = subprocess.run([args.bin, "info", d, "--json"], stdout=subprocess.PIPE, check=True)
        rust.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", H5PY_SIDE, d], stdout=subprocess.PIPE, check=True)
        py.append(time.perf_counter() - t0)
    n = r.stdout.count(b'"kind"')
    print(f"{n} episodes listed from {args.files} files; best of {args.repeat}")
    print(f"attnscope info --json: {min(rust):.3f} s")
    print(f"h5py script:           {min(py):.3f} s")
    print(f"ratio h5py/attnscope:  {min(py) / min(rust):.1f}x")


if __name__ == "__main__":
    main()
