"""What a recorded BAKU episode's attention shows, by phase: the readout (action token) row of
the Chefer relevancy map (NumPy reference, `attnscope_recorder.relevancy`), normalised to shares
over the input tokens, averaged over the steps of each phase, for each target; and the plain
attention of the last layer (head mean) likewise.

    python -m attnscope_recorder.libero.attention_summary FILE.h5 [FILE.h5 ...] [--json]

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
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    res = [summarise(p) for p in args.files]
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
                print(f"  {name:28s} {p:6s} ({v['steps']:3d} steps): {toks}  -> {v['top']}{extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
