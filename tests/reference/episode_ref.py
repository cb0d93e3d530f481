#!/usr/bin/env python3
"""The readout rows of an episode file, read with h5py and computed with the NumPy reference
(python/attnscope_recorder/relevancy.py, loaded by relevancy_ref.py): what
`attnscope relevancy FILE --json` must print, found independently.

    episode_ref.py FILE METHOD HEADS FUSION START_LAYER LAYER TARGET  -> JSON on stdout

Each step is computed over the tokens it has (FORMAT.md): the first `n_tokens[t]`, or those
`steps/token_mask` marks; with a mask, the row is put back at the tokens' places with 0 at the
absent ones, which the step's entry lists as `absent`.
"""
import json
import os
import sys

import h5py
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from relevancy_ref import ref  # noqa: E402


def main(path, method, heads, fusion, start, layer, target):
    start, layer = int(start), int(layer)
    out = []
    with h5py.File(path, "r") as f:
        n = f["tokens/label"].shape[0]
        readout = int(f["tokens"].attrs.get("readout", n - 1))
        attn = f["steps/attn/self"]
        grad = f[f"steps/grad/{target}/self"] if target in f.get("steps/grad", {}) else None
        n_tokens = f["steps/n_tokens"][()] if "steps/n_tokens" in f else None
        mask = f["steps/token_mask"][()] if "steps/token_mask" in f else None
        for s in range(attn.shape[0]):
            A = attn[s].astype(np.float64)
            G = grad[s].astype(np.float64) if grad is not None else np.zeros_like(A)
            k = int(n_tokens[s]) if n_tokens is not None else n
            # The tokens this step has: the first k (n_tokens), those of the mask (token_mask).
            if mask is None:
                present = np.arange(k)
                A, G = A[:, :, :k, :k], G[:, :, :k, :k]
            else:
                present = np.flatnonzero(mask[s][:k])
                A, G = A[:, :, present[:, None], present[None, :]], G[:, :, present[:, None], present[None, :]]
            if not np.isfinite(A).all():
                out.append({"step": s, "invalid": True})
                continue
            R = ref.self_attn(method, A, G, heads, fusion, start, layer)
            r = int(np.flatnonzero(present == readout)[0]) if readout in present else len(present) - 1
            own = R[r].copy()
            own[r] = 0.0
            if mask is None:
                out.append({"step": s, "row": own.tolist()})
                continue
            row = np.zeros(n)
            row[present] = own             # absent tokens: 0
            entry = {"step": s, "row": row.tolist()}
            absent = sorted(set(range(n)) - set(present.tolist()))
            if absent:
                entry["absent"] = absent
            out.append(entry)
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main(*sys.argv[1:8])
