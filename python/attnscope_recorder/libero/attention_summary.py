"""What a recorded BAKU episode's attention shows, by phase: the readout (action token) row of
the Chefer relevancy map (NumPy reference, `attnscope_recorder.relevancy`), normalised to shares
over the input tokens, averaged over the steps of each phase, for each target; and the plain
attention of the last layer (head mean) likewise.

    python -m attnscope_recorder.libero.attention_summary FILE.h5|DIR ... [--json] [--aggregate]

`--aggregate`: over the episodes, per task and outcome (success, failure), per map and phase,
each share's mean over episodes of the episode's phase mean, with its standard deviation over
episodes, min and max. Files with FiLM attribution (`steps/film`) add `film/<target>`: the
mean "lang via FiLM" share of the phase.

Phases come from the executed gripper command (`steps/action[:, 6]`, > 0 = closing) and the
arm's motion: `reach` = before the gripper first closes, `grasp` = the first 10 steps after it
closes, `carry` = closed after that (pull, twist, lift and move), `place` = open again after
having closed (release and after). An episode that never closes the gripper is all `reach`.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Dict, List

import numpy as np

from ..relevancy import readout_row


def phases(grip: np.ndarray) -> List[str]:
    out, closed_at, released = [], None, False
    for t, g in enumerate(grip):
        if g > 0 and closed_at is None:
            closed_at = t
        if closed_at is not None and g <= 0 and t > closed_at:
            released = True
        if closed_at is None:
            out.append("reach")
        elif released:
            out.append("place")
        elif t - closed_at < 10:
            out.append("grasp")
        else:
            out.append("carry")
    return out


def summarise(path: str) -> Dict:
    import h5py

    with h5py.File(path, "r") as f:
        labels = [x.decode() if isinstance(x, bytes) else str(x) for x in f["tokens/label"][()]]
        readout = int(f["tokens"].attrs.get("readout", len(labels) - 1))
        A = f["steps/attn/self"]
        targets = sorted(f["steps/grad"].keys())
        grip = np.asarray(f["steps/action"][:, 6])
        success = bool(np.asarray(f["steps/success"]).any()) if "steps/success" in f else None
        meta = dict(f["meta"].attrs)
        T = A.shape[0]
        ph = phases(grip)
        rows: Dict[str, np.ndarray] = {}
        for tg in targets:
            G = f[f"steps/grad/{tg}/self"]
            r = np.stack([readout_row(A[t], G[t], readout) for t in range(T)])
            rows[f"chefer/{tg}"] = r
        raw = np.stack([np.asarray(A[t][-1], dtype=np.float64).mean(0)[readout] for t in range(T)])
        raw[:, readout] = 0.0
        rows["raw_last_layer"] = raw
        film = {tg: np.asarray(f[f"steps/film/{tg}/share"], dtype=np.float64)
                for tg in targets if f"steps/film/{tg}/share" in f}
    inputs = [i for i in range(len(labels)) if i != readout]
    out = {"path": path, "task": str(meta.get("task_name", "")), "steps": T, "success": success,
           "checkpoint": str(meta.get("checkpoint", ""))[:80], "phases": {}}
    for name, r in rows.items():
        s = r[:, inputs]
        tot = s.sum(1, keepdims=True)
        share = np.divide(s, tot, out=np.zeros_like(s), where=tot > 0)
        per = {}
        for p in ("reach", "grasp", "carry", "place"):
            idx = [t for t in range(T) if ph[t] == p]
            if idx:
                m = share[idx].mean(0)
                per[p] = {"steps": len(idx), **{labels[i]: round(float(v), 3) for i, v in zip(inputs, m)},
                          "top": labels[inputs[int(np.argmax(m))]]}
        m = share.mean(0)
        per["all"] = {"steps": T, **{labels[i]: round(float(v), 3) for i, v in zip(inputs, m)},
                      "top": labels[inputs[int(np.argmax(m))]],
                      "step_to_step_std": round(float(np.abs(np.diff(share, axis=0)).mean()), 4) if T > 1 else 0.0}
        out["phases"][name] = per
    # "lang via FiLM": the share of the instruction's first-order effect that goes through the
    # image encoder's FiLM conditioning, where no attention map sees it (FORMAT.md, /steps/film).
    for tg, share in film.items():
        per = {}
        for p in ("reach", "grasp", "carry", "place", "all"):
            idx = [t for t in range(T) if ph[t] == p or p == "all"]
            if idx:
                per[p] = {"steps": len(idx), "film_share": round(float(share[idx].mean()), 3)}
        out["phases"][f"film/{tg}"] = per
    return out


def aggregate(summaries: List[Dict]) -> Dict:
    """Over episodes: per task, outcome (and policy, the checkpoint note's first part, where the
    files have several), map and phase, the mean of the episodes' phase means
    of each share, their standard deviation over episodes (ddof 0), min and max, and how many
    episodes have the phase. An episode counts once per phase, however many steps it has."""
    groups: Dict = {}
    for r in summaries:
        key = (r["task"], "success" if r["success"] else "failure", r["checkpoint"].split(":")[0])
        g = groups.setdefault(key, {"episodes": 0, "steps": [], "maps": {}})
        g["episodes"] += 1
        g["steps"].append(r["steps"])
        for name, per in r["phases"].items():
            for p, v in per.items():
                for k, x in v.items():
                    if k in ("steps", "top", "step_to_step_std"):
                        continue
                    g["maps"].setdefault(name, {}).setdefault(p, {}).setdefault(k, []).append(float(x))
    out = {}
    policies = {k[2] for k in groups}
    for (task, outcome, policy), g in sorted(groups.items()):
        maps = {}
        for name, per in g["maps"].items():
            maps[name] = {}
            for p in ("reach", "grasp", "carry", "place", "all"):
                if p not in per:
                    continue
                maps[name][p] = {k: {"mean": round(float(np.mean(xs)), 3), "std": round(float(np.std(xs)), 3),
                                     "min": round(float(np.min(xs)), 3), "max": round(float(np.max(xs)), 3),
                                     "episodes": len(xs)} for k, xs in per[p].items()}
        name = f"{task}/{outcome}" + (f" ({policy})" if len(policies) > 1 else "")
        out[name] = {"task": task, "outcome": outcome, "policy": policy, "episodes": g["episodes"],
                                    "steps": {"mean": round(float(np.mean(g["steps"])), 1),
                                              "min": int(min(g["steps"])), "max": int(max(g["steps"]))},
                                    "maps": maps}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+", help="episode files, or directories of them (*.h5)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--aggregate", action="store_true",
                    help="over the episodes: per task and outcome, each phase's shares as mean +- std over episodes")
    args = ap.parse_args(argv)
    import glob
    import os

    files = []
    for p in args.files:
        files += sorted(glob.glob(os.path.join(p, "*.h5"))) if os.path.isdir(p) else [p]
    res = [summarise(p) for p in files]
    if args.aggregate:
        agg = aggregate(res)
        if args.json:
            json.dump(agg, sys.stdout, indent=1)
            print()
            return 0
        for key, g in agg.items():
            st = g["steps"]
            print(f"{key}: {g['episodes']} episodes, {st['mean']} steps (min {st['min']}, max {st['max']})")
            for name, per in g["maps"].items():
                for p, v in per.items():
                    n = max(x["episodes"] for x in v.values())
                    toks = "  ".join(f"{k} {x['mean']:.2f}+-{x['std']:.2f}" for k, x in v.items())
                    print(f"  {name:28s} {p:6s} ({n:2d} ep): {toks}")
        return 0
    if args.json:
        json.dump(res, sys.stdout, indent=1)
        print()
        return 0
    for r in res:
        print(f"{r['path']}: {r['task']}, {r['steps']} steps, success {r['success']}")
        for name, per in r["phases"].items():
            for p, v in per.items():
                toks = "  ".join(f"{k} {v[k]:.2f}" for k in v if k not in ("steps", "top", "step_to_step_std"))
                extra = f"  mean |d share| per step {v['step_to_step_std']}" if "step_to_step_std" in v else ""
                top = f"  -> {v['top']}" if "top" in v else ""
                print(f"  {name:28s} {p:6s} ({v['steps']:3d} steps): {toks}{top}{extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
