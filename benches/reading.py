#!/usr/bin/env python3
"""Reading benchmarks of issue 11, both sides timed in the same run, alternating, R rounds:

1. summary: `attnscope summary DIR --format csv` over 100 BAKU-size episodes (600 steps,
   L=8, H=4, N=5, float32, gzip + shuffle, targets action and action_features) against
   benches/summary_numpy.py (h5py bulk reads, every step's Chefer row at once with einsum,
   the same shares): wall time of each process, attnscope's peak RSS; the numbers are
   checked to agree.
2. relevancy --all: `attnscope relevancy EP --json` (every step) on one 600-step N=41 episode
   (L=8, H=4, one target) against the h5py read floor: one h5py pass reading the attention and
   the gradient whole, timed inside its process (interpreter start and imports left out, in
   h5py's favour); attnscope is timed as a whole process.
3. whole process: `attnscope relevancy EP --json` on one 600-step N=5 episode against the
   per-step NumPy pipeline (a process that opens the file with h5py and, step by step, reads
   the attention and gradient and computes the Chefer row).

    .venv/bin/python benches/reading.py [--bin target/release/attnscope] [--rounds 3]

Inputs are written once to bench-out/ (git-ignored; ~750 MB) by benches/make_bench_episodes.py.
"""
import argparse
import os
import resource
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PY = sys.executable

MEASURE = r"""
import resource, subprocess, sys, time
t0 = time.perf_counter()
p = subprocess.run(sys.argv[2:], stdout=open(sys.argv[1], "wb"), stderr=subprocess.DEVNULL)
dt = time.perf_counter() - t0
ru = resource.getrusage(resource.RUSAGE_CHILDREN)
print(p.returncode, dt, ru.ru_maxrss, ru.ru_utime + ru.ru_stime)
"""

READ_FLOOR = r"""
import sys, time, h5py
with h5py.File(sys.argv[1], "r") as f:
    t0 = time.perf_counter()
    a = f["steps/attn/self"][()]
    g = f["steps/grad/action/self"][()]
    dt = time.perf_counter() - t0
print(dt, a.shape, g.dtype)
"""

PER_STEP = r"""
import sys, json, h5py, numpy as np
rows = []
with h5py.File(sys.argv[1], "r") as f:
    readout = int(f["tokens"].attrs.get("readout", f["tokens/label"].shape[0] - 1))
    A, G = f["steps/attn/self"], f["steps/grad/action/self"]
    for s in range(A.shape[0]):
        a = A[s].astype(np.float64)
        g = G[s].astype(np.float64)
        r = np.zeros(a.shape[-1])
        r[readout] = 1.0
        for l in reversed(range(a.shape[0])):
            cam = np.maximum(g[l] * a[l], 0).mean(axis=0)
            r = r + r @ cam
        r[readout] = 0.0
        rows.append(r.tolist())
json.dump(rows, sys.stdout)
"""


CPU = {}


def run(cmd, out="/dev/null"):
    """Wall time (s) and peak RSS (MB) of `cmd` in a fresh process; its CPU time (user +
    system, s) is kept in CPU[cmd[1]] (the binary's subcommand or the script)."""
    p = subprocess.run([PY, "-c", MEASURE, out] + cmd, capture_output=True, text=True)
    rc, dt, rss, cpu = p.stdout.split()
    if rc != "0":
        sys.exit(f"failed: {' '.join(cmd)}")
    CPU.setdefault((cmd[0], cmd[1], cmd[2]), []).append(float(cpu))
    return float(dt), int(rss) / 1024.0


def cpu(cmd3):
    return rng(CPU[cmd3], "{:.2f}")


def make(out, **kw):
    args = [PY, os.path.join(ROOT, "benches/make_bench_episodes.py"), out]
    for k, v in kw.items():
        args += [f"--{k}", str(v)]
    subprocess.run(args, check=True)


def rng(xs, fmt="{:.3f}"):
    lo, hi = min(xs), max(xs)
    return fmt.format(lo) if fmt.format(lo) == fmt.format(hi) else f"{fmt.format(lo)}-{fmt.format(hi)}"


def check_summary(csv_path, np_path):
    """Every mean and final share of the CSV equals the NumPy side's to 1e-9."""
    import csv
    want = {}
    for line in open(np_path):
        path, target, *parts = line.split()
        for p in parts:
            name, v = p.split("=")
            m, f = v.split("/")
            want[(os.path.basename(path), target, name)] = (float(m), float(f))
    n = 0
    for row in csv.DictReader(open(csv_path)):
        base = os.path.basename(row["path"])
        for (b, t, name), (m, f) in want.items():
            if b != base:
                continue
            got_m, got_f = float(row[f"{t}.mean.{name}"]), float(row[f"{t}.final.{name}"])
            assert abs(got_m - m) < 1e-9 and abs(got_f - f) < 1e-9, (base, t, name)
            n += 1
    assert n == len(want) and n > 0, (n, len(want))
    return n


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default=os.path.join(ROOT, "target/release/attnscope"))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--only", choices=["summary", "all", "process"])
    a = ap.parse_args()
    out = os.path.join(ROOT, "bench-out")
    s100, n41 = os.path.join(out, "summary100"), os.path.join(out, "n41")
    make(s100, episodes=100)
    make(n41, episodes=1, tokens=41, targets="action")
    ep5, ep41 = os.path.join(s100, "ep_0000.h5"), os.path.join(n41, "ep_0000.h5")
    rows = []

    if a.only in (None, "summary"):
        ts, rs, tn, rn = [], [], [], []
        for _ in range(a.rounds):
            t, r = run([a.bin, "summary", s100, "--format", "csv"], os.path.join(out, "summary.csv"))
            ts.append(t)
            rs.append(r)
            t, r = run([PY, os.path.join(ROOT, "benches/summary_numpy.py"), s100],
                       os.path.join(out, "summary_numpy.txt"))
            tn.append(t)
            rn.append(r)
        n = check_summary(os.path.join(out, "summary.csv"), os.path.join(out, "summary_numpy.txt"))
        ratios = [y / x for x, y in zip(ts, tn)]
        ca = CPU[(a.bin, "summary", s100)]
        cn = CPU[(PY, os.path.join(ROOT, "benches/summary_numpy.py"), s100)]
        rows.append(("summary, 100 episodes x 600 steps, N=5",
                     f"{rng(ts)} s ({rng(ca, '{:.2f}')} s CPU), {rng(rs, '{:.0f}')} MB peak",
                     f"h5py + NumPy (bulk, einsum) {rng(tn)} s ({rng(cn, '{:.2f}')} s CPU), {rng(rn, '{:.0f}')} MB",
                     f"{rng(ratios, '{:.1f}')}x (CPU {rng([y / x for x, y in zip(ca, cn)], '{:.1f}')}x)",
                     f"{n} shares agree to 1e-9"))

        # The floor: what any reader of these files must do at least, inflate every stored
        # chunk once. libdeflate (the fastest inflater measured, benches/inflate.rs) on the
        # stored chunks of one episode's three datasets, best of 20, times 100 episodes, shared
        # over this machine's cores (perfectly parallel, no reading, no compute).
        import re
        per_ep = 0.0
        for ds in ["steps/attn/self", "steps/grad/action/self", "steps/grad/action_features/self"]:
            dump = os.path.join(out, "floor_chunks.bin")
            subprocess.run([PY, os.path.join(ROOT, "benches/dump_chunks.py"), ep5, ds, dump],
                           check=True, capture_output=True)
            p = subprocess.run(["cargo", "bench", "--quiet", "--bench", "inflate", "--", dump,
                                "3200", "20"], cwd=ROOT, check=True, capture_output=True, text=True)
            per_ep += float(re.search(r"libdeflate\s+([0-9.]+) ms", p.stdout).group(1)) / 1e3
        cores = os.cpu_count() or 1
        floor = per_ep * 100 / cores
        rows.append((f"summary's floor: inflate every stored chunk once (libdeflate, {cores} cores)",
                     f"{floor:.3f} s: attnscope at {rng([t / floor for t in ts], '{:.1f}')}x the floor",
                     f"h5py + NumPy at {rng([t / floor for t in tn], '{:.1f}')}x the floor",
                     f"at most {rng([t / floor for t in tn], '{:.1f}')}x for any reader", ""))

    if a.only in (None, "all"):
        ts, tf = [], []
        for _ in range(a.rounds):
            t, _ = run([a.bin, "relevancy", ep41, "--json"])
            ts.append(t)
            p = subprocess.run([PY, "-c", READ_FLOOR, ep41], capture_output=True, text=True, check=True)
            tf.append(float(p.stdout.split()[0]))
        ratios = [x / y for x, y in zip(ts, tf)]
        rows.append(("relevancy --all, 600 steps, N=41",
                     f"{rng(ts)} s (whole process; {cpu((a.bin, 'relevancy', ep41))} s CPU)",
                     f"h5py read floor {rng(tf)} s (reads only)", f"{rng(ratios, '{:.2f}')}x the floor", ""))

    if a.only in (None, "process"):
        ts, tn = [], []
        for _ in range(a.rounds):
            t, _ = run([a.bin, "relevancy", ep5, "--json"])
            ts.append(t)
            t, _ = run([PY, "-c", PER_STEP, ep5])
            tn.append(t)
        ratios = [y / x for x, y in zip(ts, tn)]
        ca, cn = CPU[(a.bin, "relevancy", ep5)], CPU[(PY, "-c", PER_STEP)]
        rows.append(("whole process, 600 steps, N=5",
                     f"{rng([t * 1e3 for t in ts], '{:.0f}')} ms ({rng([c * 1e3 for c in ca], '{:.0f}')} ms CPU)",
                     f"per-step NumPy {rng([t * 1e3 for t in tn], '{:.0f}')} ms ({rng([c * 1e3 for c in cn], '{:.0f}')} ms CPU)",
                     f"{rng(ratios, '{:.1f}')}x (CPU {rng([y / x for x, y in zip(ca, cn)], '{:.1f}')}x)", ""))

    load = os.getloadavg()
    print(f"| what | attnscope | the other side | ratio | check |   (load {load[0]:.1f})")
    print("|---|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")


if __name__ == "__main__":
    main()
