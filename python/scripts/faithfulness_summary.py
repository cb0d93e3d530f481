#!/usr/bin/env python3
"""A table of the /faithfulness groups of episode files (FORMAT.md): per target and method x
heads, the means over every evaluated step of every file of the deletion and insertion areas,
their gap, Spearman's correlation with |Shapley| and the top-1 agreement, and the random baseline.

    python python/scripts/faithfulness_summary.py FILE_OR_DIR... [--action]
"""
import argparse
import glob
import os
import sys

import h5py
import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("paths", nargs="+")
    ap.add_argument("--action", action="store_true", help="the action's deviation, not the target value's")
    args = ap.parse_args(argv)
    files = []
    for p in args.paths:
        files += sorted(glob.glob(os.path.join(p, "*.h5"))) if os.path.isdir(p) else [p]
    acc = {}
    randoms = {}
    n_steps = 0
    a = "_action" if args.action else ""
    for p in files:
        with h5py.File(p, "r") as f:
            if "faithfulness" not in f:
                print(f"{p}: no /faithfulness", file=sys.stderr)
                continue
            g = f["faithfulness"]
            ev = g["k"][()][:, 0] >= 0
            n_steps += int(ev.sum())
            for t in [x.decode() if isinstance(x, bytes) else x for x in g.attrs["targets"]]:
                for key in [x.decode() if isinstance(x, bytes) else x for x in g.attrs["methods"]]:
                    d = acc.setdefault(t, {}).setdefault(key, {})
                    for s in ("deletion_area", "insertion_area", "gap"):
                        d.setdefault(s, []).extend(g[f"{t}/{key}/{s}{a}"][()][ev].tolist())
                    for s in ("spearman", "top1"):
                        d.setdefault(s, []).extend(g[f"{t}/{key}/{s}"][()][ev].tolist())
                r = randoms.setdefault(t, {"area_mean": [], "area_std": []})
                r["area_mean"].extend(g[f"{t}/random/area_mean{a}"][()][ev].tolist())
                r["area_std"].extend(g[f"{t}/random/area_std{a}"][()][ev].tolist())
    print(f"{len(files)} files, {n_steps} steps; deviation of the {'action' if args.action else 'target value'}")
    for t, keys in acc.items():
        print(f"\n{t}:  {'method':16s} {'deletion':>9s} {'insertion':>9s} {'gap':>8s} {'spearman':>9s} {'top1':>6s}")
        rows = sorted(keys.items(), key=lambda kv: -np.mean(kv[1]["gap"]) if kv[0] != "shapley" else 1e9)
        for key, d in rows:
            print(f"{'':{len(t) + 3}s}{key:16s} {np.mean(d['deletion_area']):9.4f} {np.mean(d['insertion_area']):9.4f} "
                  f"{np.mean(d['gap']):+8.4f} {np.mean(d['spearman']):+9.3f} {np.mean(d['top1']):6.3f}")
        r = randoms[t]
        print(f"{'':{len(t) + 3}s}{'random (16)':16s} {np.mean(r['area_mean']):9.4f} (std over orders {np.mean(r['area_std']):.4f})")


if __name__ == "__main__":
    main()
