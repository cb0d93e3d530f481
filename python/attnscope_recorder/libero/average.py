"""Weight averaging of policies saved by `libero.train` (stochastic weight averaging, Izmailov et
al. 2018; the "uniform soup" of Wortsman et al. 2022), for checkpoints of one run's lineage:

    python -m attnscope_recorder.libero.average /work/data/train/runs/r7/policy.pt \\
        /work/data/train/runs/r8/policy.pt --out /work/data/train/avg/r7r8.pt   # --weights 0.5 0.5

Each floating-point tensor of the output is the weighted mean of the inputs' tensors, computed in
float64 and stored in the last input's dtype (float16, the folded first proprio layer float32);
integer buffers are the last input's. The proprio standardisation is folded into the first proprio
layer of each input (`train.export_state`), so the mean of those layers is the mean of the raw-proprio
layers the rollouts run; the inputs need not share a standardisation, but averaging only makes sense
for weights that lie in one basin: checkpoints of one lineage (one continued from the other), which
is checked from their metas unless `--any-lineage` is given.

The output's meta is the last input's (its data, steps, loss and validation logs, wall time and
lineage cover the run up to it) with `averaged`: each input's path, sha256, weight and steps; the
success is dropped (an averaged policy is a new policy: `libero.evaluate --write-meta` measures it).
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import math
import os
import sys
from typing import Dict, List, Optional

from ..errors import UsageError, command


class AverageError(UsageError, ValueError):
    """Checkpoints that cannot be averaged (the message names the file and what differs)."""


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _load(path: str) -> Dict:
    import torch

    try:
        blob = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise AverageError(f"{path}: no such file") from None
    except Exception as e:  # a truncated or foreign file: torch's own reason, named
        raise AverageError(f"{path}: not a checkpoint torch can read ({type(e).__name__}: {e})") from None
    if not isinstance(blob, dict) or not {"config", "model"} <= set(blob):
        raise AverageError(f"{path}: not a libero.train policy (no 'config' and 'model')")
    return blob


def _run_dirs(path: str, meta: Optional[Dict]) -> set:
    """Where a checkpoint's training run wrote: the `--out` of its meta's command (when absolute), and
    the run folder it lies in when it lies where `train` writes (<out>/policy.pt, <out>/snapshots/*)."""
    dirs = set()
    here = os.path.dirname(os.path.abspath(path))
    if os.path.basename(path) == "policy.pt":
        dirs.add(os.path.normpath(here))
    elif os.path.basename(here) == "snapshots":
        dirs.add(os.path.normpath(os.path.dirname(here)))
    words = str((meta or {}).get("command", "")).split()
    for a, b in zip(words, words[1:] + [""]):
        out = b if a == "--out" else (a[len("--out="):] if a.startswith("--out=") else None)
        if out and os.path.isabs(out):
            dirs.add(os.path.normpath(out))
    return dirs


def _ancestors(meta: Optional[Dict]) -> List[str]:
    """The run directories a checkpoint's run continued from (its lineage's state.pt files)."""
    return [os.path.normpath(os.path.dirname(str(x.get("from")))) for x in (meta or {}).get("lineage", [])
            if isinstance(x, dict) and x.get("from")]


def average(paths: List[str], weights: Optional[List[float]] = None, any_lineage: bool = False) -> Dict:
    """The averaged checkpoint of `paths` (a dict as `train` saves it); `weights` default to equal."""
    import torch

    if len(paths) < 2:
        raise AverageError("average needs at least two checkpoints")
    if weights is None:
        weights = [1.0 / len(paths)] * len(paths)
    if len(weights) != len(paths):
        raise AverageError(f"{len(weights)} weights for {len(paths)} checkpoints")
    if not all(math.isfinite(w) and w >= 0 for w in weights) or sum(weights) <= 0:
        raise AverageError(f"weights must be finite, >= 0 and not all 0, got {weights}")
    total = sum(weights)
    weights = [w / total for w in weights]
    blobs = [_load(p) for p in paths]
    last = blobs[-1]
    for p, b in zip(paths, blobs):
        if b["config"] != last["config"]:
            diff = sorted(k for k in set(b["config"]) | set(last["config"])
                          if b["config"].get(k) != last["config"].get(k))
            raise AverageError(f"{p}: another architecture than {paths[-1]} (config differs in {diff})")
        if set(b["model"]) != set(last["model"]):
            raise AverageError(f"{p}: other tensors than {paths[-1]} "
                               f"({sorted(set(b['model']) ^ set(last['model']))[:5]})")
        for k, v in b["model"].items():
            if tuple(v.shape) != tuple(last["model"][k].shape):
                raise AverageError(f"{p}: {k} has shape {tuple(v.shape)}, {paths[-1]} {tuple(last['model'][k].shape)}")
            if v.is_floating_point() and not bool(torch.isfinite(v).all()):
                raise AverageError(f"{p}: {k} holds NaN or Inf")
    if not any_lineage:
        # one lineage: each earlier input comes from the last one's run or from a run it continued from
        last_meta = last.get("meta") or {}
        related = set(_ancestors(last_meta)) | _run_dirs(paths[-1], last_meta)
        for p, b in zip(paths[:-1], blobs[:-1]):
            mine = _run_dirs(p, b.get("meta"))
            if not b.get("meta") or not mine & related:
                raise AverageError(
                    f"{p}: not of {paths[-1]}'s lineage (its run {sorted(mine)}; the last one's run and those it "
                    f"continued from: {sorted(related)}); weights of unrelated runs are not averaged "
                    "(--any-lineage to do it anyway)")
    model = {}
    for k, v in last["model"].items():
        if v.is_floating_point():
            acc = sum(w * b["model"][k].double() for w, b in zip(weights, blobs))
            model[k] = acc.to(v.dtype).contiguous()
        else:
            model[k] = v.clone()
    meta = copy.deepcopy(last.get("meta") or {})
    meta.pop("success", None)
    meta.pop("heldout", None)
    meta["averaged"] = [{"checkpoint": os.path.abspath(p), "sha256": _sha256(p), "weight": round(w, 6),
                         "steps": (b.get("meta") or {}).get("steps")}
                        for p, b, w in zip(paths, blobs, weights)]
    return {"config": copy.deepcopy(last["config"]), "model": model, "meta": meta}


@command("python -m attnscope_recorder.libero.average")
def main(argv=None) -> int:
    import torch

    ap = argparse.ArgumentParser(prog="python -m attnscope_recorder.libero.average", description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoints", nargs="+", help="policy.pt files of libero.train, the latest last")
    ap.add_argument("--weights", nargs="+", type=float, default=None, help="one per checkpoint (default: equal)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--any-lineage", action="store_true", help="average checkpoints of unrelated runs too")
    args = ap.parse_args(argv)
    blob = average(args.checkpoints, args.weights, args.any_lineage)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    torch.save(blob, args.out + ".tmp")
    os.replace(args.out + ".tmp", args.out)
    print(f"{args.out}: the average of {len(args.checkpoints)} checkpoints, weights "
          + ", ".join(f"{x['weight']:g}" for x in blob["meta"]["averaged"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
