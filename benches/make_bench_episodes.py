#!/usr/bin/env python3
"""Writes BAKU-size episode files as the recorder writes them (FORMAT.md; one step per chunk,
gzip level 4 + shuffle, float32), for the reading benchmarks (benches/reading.py) and the
memory test (tests/memory.rs).

    make_bench_episodes.py OUT_DIR --episodes 100 [--steps 600] [--layers 8] [--heads 4]
        [--tokens 5] [--targets action,action_features] [--seed 0]

Files are OUT_DIR/ep_0000.h5, ...; a file already there with the same parameters (attr
`bench_params` on /meta) is kept. Attention is softmax over random logits, gradients
normal: what a rollout records, as far as compression goes.
"""
import argparse
import json
import os
import sys

import h5py
import numpy as np

BAKU5 = (["lang", "agentview", "eye_in_hand", "proprio", "action"],
         ["lang", "image", "image", "proprio", "action"],
         ["", "agentview", "eye_in_hand", "", ""])


def tokens(n):
    """BAKU's five tokens, or with history: lang, then (agentview, eye_in_hand, proprio) per
    past step, the action token last."""
    if n == 5:
        return BAKU5
    label, modality, camera, offset = ["lang"], ["lang"], [""], [0]
    per = [("agentview", "image", "agentview"), ("eye_in_hand", "image", "eye_in_hand"),
           ("proprio", "proprio", "")]
    k = 0
    while len(label) < n - 1:
        lb, md, cm = per[k % 3]
        label.append(lb)
        modality.append(md)
        camera.append(cm)
        k += 1
    label.append("action")
    modality.append("action")
    camera.append("")
    return label, modality, camera


def write(path, seed, steps, layers, heads, n, targets, spc=1):
    rng = np.random.default_rng(seed)
    label, modality, camera = tokens(n)
    tmp = path + ".part"
    kw = dict(compression="gzip", compression_opts=4, shuffle=True)
    shape = (steps, layers, heads, n, n)
    with h5py.File(tmp, "w") as f:
        f.attrs["format"] = "attnscope.episode"
        f.attrs["format_version"] = 1
        m = f.create_group("meta")
        m.attrs["task_name"] = f"bench_task_{seed % 30}"
        m.attrs["agent"] = "BAKU"
        m.attrs["bench_params"] = json.dumps([steps, layers, heads, n, targets] + ([spc] if spc != 1 else []))
        tok = f.create_group("tokens")
        s = h5py.string_dtype()
        tok.create_dataset("label", data=label, dtype=s)
        tok.create_dataset("modality", data=modality, dtype=s)
        tok.create_dataset("camera", data=camera, dtype=s)
        tok.attrs["readout"] = n - 1
        st = f.create_group("steps")
        logits = rng.standard_normal(shape, dtype=np.float32) * 2
        a = np.exp(logits)
        a /= a.sum(-1, keepdims=True)
        st.create_dataset("attn/self", data=a.astype(np.float32), chunks=(spc,) + shape[1:], **kw)
        g = st.create_group("grad")
        g.attrs["targets"] = targets
        for t in targets:
            x = rng.standard_normal(shape, dtype=np.float32)
            g.create_dataset(f"{t}/self", data=x, chunks=(spc,) + shape[1:], **kw)
        st.create_dataset("t", data=np.arange(steps, dtype=np.int64))
        succ = np.zeros(steps, dtype=np.uint8)
        if seed % 3 == 0:
            succ[steps * 3 // 4:] = 1
        st.create_dataset("success", data=succ, chunks=(steps,), **kw)
    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--layers", type=int, default=8)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--tokens", type=int, default=5)
    ap.add_argument("--targets", default="action,action_features")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps-per-chunk", type=int, default=1,
                    help="steps stored per chunk (the recorder writes 1)")
    a = ap.parse_args()
    targets = a.targets.split(",")
    os.makedirs(a.out, exist_ok=True)
    spc = a.steps_per_chunk
    want = json.dumps([a.steps, a.layers, a.heads, a.tokens, targets] + ([spc] if spc != 1 else []))
    for i in range(a.episodes):
        p = os.path.join(a.out, f"ep_{i:04d}.h5")
        if os.path.exists(p):
            try:
                with h5py.File(p, "r") as f:
                    if f["meta"].attrs.get("bench_params") == want:
                        continue
            except OSError:
                pass
        write(p, a.seed + i, a.steps, a.layers, a.heads, a.tokens, targets, spc)
    print(f"{a.episodes} episodes in {a.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
