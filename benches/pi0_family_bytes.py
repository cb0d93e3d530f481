#!/usr/bin/env python3
"""What each reduced family costs a step on disk: a recorded episode's kept step (its full
tensors) reduced by attnscope_core, every dataset of the core's layout written as the episode
stores its reduced rows (its chunking, filter and shuffle), and the bytes of each family, of all
of them, and the episode's own `steps/reduced` per step, printed.

    python benches/pi0_family_bytes.py EPISODE.h5 [--kept 0] [--extra-keys chefer_mean,...]

EPISODE.h5: a reduced recording with at least one kept step and one target (docs/LIBERO.md's π0
episode keeps steps 0 and 10). Needs h5py and attnscope_core.
"""

from __future__ import annotations

import argparse
import collections
import os
import tempfile

import h5py
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("episode")
    ap.add_argument("--kept", type=int, default=0, help="the entry of steps/kept to reduce (default 0)")
    ap.add_argument("--extra-keys", default=None, help="the families of the extra readouts (default the core's)")
    a = ap.parse_args()
    import attnscope_core as core

    with h5py.File(a.episode, "r") as f:
        red = f["steps/reduced"]
        ro = int(red.attrs["readout"])
        extra = [int(r) for r in red.attrs["readouts"][1:]]
        targets = [str(t) for t in red.attrs["targets"]]
        like = red[f"readout/{ro}/{targets[0]}/chefer_mean"]
        filt = dict(compression=like.compression, compression_opts=like.compression_opts, shuffle=like.shuffle)
        step = int(f["steps/kept"][a.kept])
        A = f["steps/attn/self"][a.kept]
        G = {t: f[f"steps/grad/{t}/self"][a.kept] for t in targets}
        mask = f["steps/token_mask"][step] if "steps/token_mask" in f else None
        stored = []
        red.visititems(lambda n, o: stored.append(o.id.get_storage_size()) if isinstance(o, h5py.Dataset) else None)
        steps = red["received"].shape[0]
    keys = None if a.extra_keys is None else a.extra_keys.split(",")
    d = core.reduce_step(A, G, ro, extra, present=mask, extra_keys=keys)
    disk, raw = collections.Counter(), collections.Counter()
    fd, tmp = tempfile.mkstemp(suffix=".h5")
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            for p, v in d.items():
                f.create_dataset(p, data=v[None], chunks=(1,) + v.shape, **filt)
            f.flush()
            for p, v in d.items():
                k = p.rsplit("/", 1)[-1]
                disk[k] += f[p].id.get_storage_size()
                raw[k] += v.nbytes
    finally:
        os.remove(tmp)
    print(f"{a.episode}: step {step} (kept entry {a.kept}), {A.shape[0]} layers x {A.shape[1]} heads x "
          f"{A.shape[2]} tokens, {len(targets)} target(s), {len(extra)} extra readouts; filter {filt}")
    print(f"{'family':<16} {'on disk B':>10} {'raw B':>10}")
    for k in sorted(disk, key=lambda k: -disk[k]):
        print(f"{k:<16} {disk[k]:>10} {raw[k]:>10}")
    total = sum(disk.values())
    print(f"{'all':<16} {total:>10} {sum(raw.values()):>10}")
    print(f"the episode's steps/reduced on disk: {sum(stored) / steps:.0f} B a step (as recorded)")
    if "gradsam" in disk:
        print(f"gradsam: {disk['gradsam']} B a step on disk = {disk['gradsam'] / total:.2%} of the step's reduced "
              f"rows; 300 steps: {300 * disk['gradsam'] / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
