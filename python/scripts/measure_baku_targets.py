#!/usr/bin/env python3
"""Which action-features target carries signal on BAKU at its initial weights: one LIBERO
rollout of BAKU's BCAgent (random init, BAKU's eval loop, as baku_eval runs it) recorded with
`action` and every candidate of baku_repo's `feature_target` as extra targets, then per target
its value over the steps, its relative spread, its gradient RMS, the correlation of its
gradient with `action`'s, and the warning the file got.

    .venv-baku/bin/python python/scripts/measure_baku_targets.py [--task 20] [--steps 40] [overrides...]

Needs what baku_eval needs (docs/BAKU.md)."""

import argparse
import os
import sys
import tempfile
import warnings

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import h5py  # noqa: E402
import numpy as np  # noqa: E402

from attnscope_recorder import TargetWarning, baku_eval, baku_repo  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="20")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    root = baku_repo.locate()
    out = tempfile.mkdtemp(prefix="baku-targets-")
    spec = dict(baku_root=root, overrides=args.overrides, snapshot=None, data=None, seed=args.seed, device="cpu",
                max_steps=args.steps, max_state_dim=128, out=out, format="hdf5", threads=1, progress=True)
    ns = argparse.Namespace(baku_root=root, overrides=args.overrides, tasks=[args.task], episodes=1)
    (r,) = baku_eval.plan(ns)
    extra = {f"features_{k}": (lambda out, taps, _k=k: 0.5 * taps[_k][0, -1].pow(2).sum(), k)
             for k in baku_repo.FEATURE_TARGETS}
    real = baku_repo.recorder
    baku_repo.recorder = lambda agent, **kw: real(agent, extra_targets=extra, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TargetWarning)
        res = baku_eval.run_rollout(spec, r)
    baku_repo.recorder = real
    if not res["ok"]:
        sys.exit(res.get("traceback") or res.get("error"))
    with h5py.File(res["path"], "r") as f:
        names = [x.decode() if isinstance(x, bytes) else x for x in f["steps/grad"].attrs["targets"]]
        ga = f["steps/grad/action/self"][()].astype(np.float64).ravel()
        print(f"{r['task_name']}, {res['steps']} steps, random init (seed {args.seed}), overrides {args.overrides}")
        print(f"{'target':24s} {'mean value':>12s} {'rel. spread':>12s} {'grad RMS':>10s} {'corr(grad, action)':>19s}  warning")
        for t in names:
            v = f[f"steps/target/{t}"][()].astype(np.float64)
            g = f[f"steps/grad/{t}/self"][()].astype(np.float64).ravel()
            spread = (v.max() - v.min()) / np.abs(v).max()
            w = f[f"steps/grad/{t}"].attrs.get("warning", "")
            print(f"{t:24s} {v.mean():12.6g} {spread:12.3g} {np.sqrt(np.mean(g ** 2)):10.3g} "
                  f"{np.corrcoef(g, ga)[0, 1]:19.3f}  {w[:60] + ('...' if len(w) > 60 else '')}")


if __name__ == "__main__":
    main()
