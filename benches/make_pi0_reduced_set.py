#!/usr/bin/env python3
"""Writes a set of reduced π0-size episodes for the issue-22 reading benchmarks (`pi0.py summary`,
`benches/pi0_step.rs`): each a copy of a recorded reduced episode (FORMAT.md "Reduced steps"; the
π0-shaped LIBERO episode of docs/LIBERO.md) with its steps drawn in a seeded order of its own,
so that the files differ and each is as large as a recorder writes it (the same datasets, chunks
and compression). For timing only: a file's rows are the recorded steps' rows, reordered (each
row still the core's row of the step it came from), its frames and series reordered alike; the
full tensors (`steps/attn`, `steps/grad/*/self`, `steps/kept`) are left out, as a default
reduced recording has none.

    make_pi0_reduced_set.py SOURCE.h5 OUT_DIR [--episodes 20] [--steps T] [--seed 0]
        [--in-order --name NAME.h5]

--in-order: the source's first T steps in their order (one episode, named NAME: how
samples/untrained-pi0_shaped-*.h5 is made, `--episodes 1 --steps 10 --in-order`).

--steps: the steps of each episode (default: the source's; more repeat its steps). Resumable: an
episode already in OUT_DIR with the same arguments is left as it is (written as NAME.part, then
renamed). Data goes outside git (/work/data/...).
"""
import argparse
import json
import os
import sys

import h5py
import numpy as np

FULL = ("steps/attn", "steps/kept")


def per_step(name, obj, t_src):
    return isinstance(obj, h5py.Dataset) and obj.ndim >= 1 and obj.shape[0] == t_src and (
        name.startswith("steps/") or name.startswith("frames/"))


def is_full(name):
    return name.startswith(FULL) or (name.startswith("steps/grad/") and name.endswith("/self"))


def write(src, out, order, params):
    t_src = src["steps/t"].shape[0]
    with h5py.File(out, "w") as dst:
        for k, v in src.attrs.items():
            dst.attrs[k] = v

        def copy(name, obj):
            if is_full(name):
                return
            if isinstance(obj, h5py.Group):
                g = dst.require_group(name)
                for k, v in obj.attrs.items():
                    g.attrs[k] = v
                return
            if per_step(name, obj, t_src):
                data = obj[()][order]
                chunks = (1,) + obj.shape[1:] if obj.chunks else None
                d = dst.create_dataset(name, data=data, chunks=chunks, compression=obj.compression,
                                       compression_opts=obj.compression_opts, shuffle=obj.shuffle)
            else:
                d = dst.create_dataset(name, data=obj[()], compression=obj.compression,
                                       compression_opts=obj.compression_opts, shuffle=obj.shuffle)
            for k, v in obj.attrs.items():
                d.attrs[k] = v

        src.visititems(copy)
        m = dst.require_group("meta")
        m.attrs["bench_params"] = params
        m.attrs["bench_note"] = (f"benches/make_pi0_reduced_set.py: {len(order)} steps of "
                                 f"{os.path.basename(src.filename)}, "
                                 + ("its first, in order" if params.endswith("true]")
                                    else "in a seeded order, for timing"))
        m.attrs["complete"] = True
        if "reduction" in m.attrs:
            m.attrs["reduction"] = (str(m.attrs["reduction"]) + "; this copy keeps no step's full "
                                    "tensors (benches/make_pi0_reduced_set.py)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("source")
    ap.add_argument("out")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--steps", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--in-order", action="store_true")
    ap.add_argument("--name", default="")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    with h5py.File(a.source, "r") as src:
        if "steps/reduced" not in src:
            sys.exit(f"{a.source}: no steps/reduced (a reduced recording is needed)")
        t_src = src["steps/t"].shape[0]
        T = a.steps or t_src
        for e in range(a.episodes):
            name = os.path.join(a.out, a.name or f"pi0_reduced_{T}steps_ep{e:02d}.h5")
            params = json.dumps([1, os.path.basename(a.source), T, a.seed, e, a.in_order])
            if os.path.exists(name):
                with h5py.File(name, "r") as f:
                    if f["meta"].attrs.get("bench_params") == params:
                        continue
            rng = np.random.default_rng([a.seed, e])
            if a.in_order:
                order = np.arange(min(T, t_src))
            else:
                order = np.concatenate([rng.permutation(t_src) for _ in range(-(-T // t_src))])[:T]
            write(src, name + ".part", order, params)
            os.replace(name + ".part", name)
            print(f"{name}: {T} steps, {os.path.getsize(name) / 1e6:.1f} MB", file=sys.stderr)


if __name__ == "__main__":
    main()
