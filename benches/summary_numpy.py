#!/usr/bin/env python3
"""The other side of the summary benchmark (benches/reading.py): what a researcher writes with
h5py and NumPy to get attnscope summary's numbers. Per episode file: each dataset read whole
(one bulk read), every step's Chefer readout row at once (einsum over all steps, head mean),
then per target the mean and final share of each input group (the readout excluded).

    summary_numpy.py FILE_OR_DIR... > shares.csv
"""
import os
import sys

import h5py
import numpy as np


def files(paths):
    for p in paths:
        if os.path.isdir(p):
            for root, _, names in os.walk(p):
                for n in sorted(names):
                    if n.endswith((".h5", ".hdf5")):
                        yield os.path.join(root, n)
        else:
            yield p


def groups(f):
    lab = [x.decode() if isinstance(x, bytes) else x for x in f["tokens/label"][:]]
    mod = [x.decode() if isinstance(x, bytes) else x for x in f["tokens/modality"][:]]
    cam = [x.decode() if isinstance(x, bytes) else x for x in f["tokens/camera"][:]]
    names, of = [], []
    for i in range(len(lab)):
        key = cam[i] if mod[i] == "image" and cam[i] else (mod[i] if mod[i] != "other" else lab[i])
        if key not in names:
            names.append(key)
        of.append(names.index(key))
    return names, np.array(of)


def summarise(path):
    out = []
    with h5py.File(path, "r") as f:
        readout = int(f["tokens"].attrs.get("readout", f["tokens/label"].shape[0] - 1))
        names, of = groups(f)
        a = f["steps/attn/self"][()].astype(np.float64)  # [T, L, H, N, N]
        targets = [t.decode() if isinstance(t, bytes) else t
                   for t in f["steps/grad"].attrs.get("targets", sorted(f["steps/grad"]))]
        T, L, H, N, _ = a.shape
        for t in targets:
            g = f[f"steps/grad/{t}/self"][()].astype(np.float64)
            cam = np.maximum(g * a, 0).mean(axis=2)  # [T, L, N, N]
            r = np.zeros((T, N))
            r[:, readout] = 1.0
            for l in reversed(range(L)):
                r = r + np.einsum("ti,tij->tj", r, cam[:, l])
            r[:, readout] = 0.0
            keep = [k for k in range(len(names)) if not np.all(np.where(of == k)[0] == readout)]
            sums = np.stack([r[:, of == k].sum(axis=1) for k in keep], axis=1)
            shares = sums / sums.sum(axis=1, keepdims=True)
            out.append((t, [names[k] for k in keep], shares.mean(axis=0), shares[-1]))
    return out


def main():
    for p in files(sys.argv[1:]):
        for t, names, mean, final in summarise(p):
            print(p, t, " ".join(f"{n}={m:.9f}/{x:.9f}" for n, m, x in zip(names, mean, final)))


if __name__ == "__main__":
    main()
