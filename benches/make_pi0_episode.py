#!/usr/bin/env python3
"""Writes a synthetic π0-size episode (FORMAT.md) for the issue-22 benchmarks (benches/pi0.py)
and tests: the token layout of π0 on LIBERO, float16 attention and gradients of its size, the
way a recorder writes them.

Tokens (N = 868): 3 cameras x 256 SigLIP patches (16 x 16 patch grid; the third camera is empty,
as LIBERO has two: padded), 48 language tokens (the instruction's word pieces, then <pad>), a
state token, a 50-token action chunk (`tokens/chunk_index`), the readout last. L = 18 layers,
H = 8 heads: one step's attention is 217 MB in float16, as much again per target's gradient.
Attention: the prefix (images, language) attends bidirectionally to its valid tokens, the suffix
(state, actions, readout) to the prefix and itself; padded tokens are masked out as keys (their
columns 0) and marked 0 in `steps/token_mask`; the first token is an attention sink at most
layers (about 60% of each row at 14 of the 18 layers), as in the LLMs and VLMs users
report it in.

    make_pi0_episode.py OUT.h5 [--steps T] [--full all|none|EVERY] [--reduced/--no-reduced]
        [--chunk layer|step] [--compress none|gzip] [--extra-readouts actions|none] [--seed 0]

--full all: every step's full tensors (`steps/attn/self`, `steps/grad/action/self`, chunked one
layer of one step per chunk by default: 12 MB chunks); --full EVERY (an integer k): every k-th
step's, listed in `steps/kept`; --full none: none. --reduced (the default) writes
`steps/reduced` for every step with attnscope_core.reduce_step (the module scripts/test builds:
`pip install target/wheels/attnscope_core-*.whl` into the venv that runs this). Resumable: the
file is written as OUT.h5.part, step by step (attr `steps_done` on /meta), and a run with the
same arguments goes on from where one stopped; OUT.h5 appears when every step is written.
Deterministic: each step's tensors are drawn from a generator seeded by (seed, step).
"""
import argparse
import json
import os
import sys
import time

import h5py
import numpy as np

L, H = 18, 8
CAMS = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]
EMPTY = {"right_wrist_0_rgb"}
GRID = 16
PATCHES = GRID * GRID
LANG = 48
CHUNK = 50
INSTRUCTION = "put both the alphabet soup and the tomato sauce in the basket"
# Word pieces as PaliGemma's SentencePiece tokenizer cuts the instruction (a leading space is a
# word's first piece), then the end of the prompt.
PIECES = ["<bos>", "put", " both", " the", " alphabet", " soup", " and", " the", " tomato",
          " sauce", " in", " the", " basket", "\n"]
SINK = 0
SINK_LAYERS = 14
FRAME = 224


def layout():
    label, modality, camera, patch, chunk = [], [], [], [], []
    for cam in CAMS:
        for r in range(GRID):
            for c in range(GRID):
                label.append(f"{cam}[{r},{c}]")
                modality.append("image")
                camera.append(cam)
                patch.append((r, c))
                chunk.append(-1)
    for i in range(LANG):
        label.append(PIECES[i] if i < len(PIECES) else "<pad>")
        modality.append("lang")
        camera.append("")
        patch.append((-1, -1))
        chunk.append(-1)
    label.append("state")
    modality.append("proprio")
    camera.append("")
    patch.append((-1, -1))
    chunk.append(-1)
    for k in range(CHUNK):
        label.append(f"action[{k}]")
        modality.append("action")
        camera.append("")
        patch.append((-1, -1))
        chunk.append(k)
    label.append("readout")
    modality.append("other")
    camera.append("")
    patch.append((-1, -1))
    chunk.append(-1)
    present = np.ones(len(label), dtype=bool)
    for i, cam in enumerate(CAMS):
        if cam in EMPTY:
            present[i * PATCHES:(i + 1) * PATCHES] = False
    lang0 = len(CAMS) * PATCHES
    present[lang0 + len(PIECES):lang0 + LANG] = False
    return label, modality, camera, np.array(patch, dtype=np.int64), np.array(chunk, dtype=np.int64), present


_BASE = {}


def base(seed, present):
    """Per layer, random logits and gradients drawn once (seeded by the layer): a step's
    tensors are these moved by the step's object (below), which keeps making a step cheap."""
    if seed not in _BASE:
        n = len(present)
        prefix = len(CAMS) * PATCHES + LANG
        allowed = np.zeros((n, n), dtype=bool)
        allowed[:, :prefix] = True
        allowed[prefix:, prefix:] = True
        allowed[:, ~present] = False
        layers = []
        for layer in range(L):
            rng = np.random.default_rng([seed, 1 << 20, layer])
            logits = (rng.standard_normal((H, n, n), dtype=np.float32) * 1.2).astype(np.float16)
            g = (rng.standard_normal((H, n, n), dtype=np.float32) * 1e-2).astype(np.float16)
            g[:, ~allowed] = 0
            layers.append((logits, g))
        _BASE[seed] = (allowed, layers)
    return _BASE[seed]


def step_tensors(seed, t, present):
    """One step's attention [L, H, N, N] and gradient, float16: softmax over the valid keys of
    the layer's logits plus the step's object bump (and the sink), the layer's gradient scaled
    by the same bump."""
    n = len(present)
    allowed, layers = base(seed, present)
    rng = np.random.default_rng([seed, t])
    # An object the policy looks at, moving across the base camera's grid over the episode.
    obj = np.zeros(n, dtype=np.float32)
    r0, c0 = 4 + (t * 0.03) % 8, 3 + (t * 0.05) % 10
    rr, cc = np.meshgrid(np.arange(GRID), np.arange(GRID), indexing="ij")
    obj[:PATCHES] = 3.0 * np.exp(-((rr - r0) ** 2 + (cc - c0) ** 2) / 6.0).ravel()
    obj[PATCHES:2 * PATCHES] = 1.5 * np.exp(-((rr - 8) ** 2 + (cc - 8) ** 2) / 20.0).ravel()
    noise = rng.standard_normal(n).astype(np.float32) * 0.3
    attn = np.empty((L, H, n, n), dtype=np.float16)
    grad = np.empty((L, H, n, n), dtype=np.float16)
    for layer, (logits0, g0) in enumerate(layers):
        bump = obj * (layer / L) + noise
        if layer >= L - SINK_LAYERS:
            bump[SINK] += 7.5
        x = logits0.astype(np.float32)
        x += bump[None, None, :]
        x[:, ~allowed] = -np.inf
        x -= x.max(-1, keepdims=True)
        np.exp(x, out=x)
        x /= x.sum(-1, keepdims=True)
        attn[layer] = x
        grad[layer] = g0 * (1.0 + obj)[None, None, :].astype(np.float16)
    return attn, grad


def frame(cam, t):
    if cam in EMPTY:
        return np.zeros((FRAME, FRAME, 3), dtype=np.uint8)
    y, x = np.mgrid[0:FRAME, 0:FRAME]
    img = np.stack([(x * 255 // FRAME), (y * 255 // FRAME), np.full_like(x, 96)], -1).astype(np.uint8)
    s = FRAME // GRID
    r0, c0 = int(4 + (t * 0.03) % 8), int(3 + (t * 0.05) % 10)
    if cam == CAMS[0]:
        img[r0 * s:(r0 + 2) * s, c0 * s:(c0 + 2) * s] = (220, 40, 40)
    return img


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--full", default="none", help="all, none, or k (every k-th step)")
    ap.add_argument("--reduced", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--chunk", choices=["layer", "step"], default="layer")
    ap.add_argument("--compress", choices=["none", "gzip"], default="none")
    ap.add_argument("--extra-readouts", choices=["actions", "none"], default="actions")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0)
    a = ap.parse_args()
    label, modality, camera, patch, chunk, present = layout()
    n = len(label)
    readout = n - 1
    actions = [i for i in range(n) if chunk[i] >= 0]
    extra = actions if a.extra_readouts == "actions" else []
    T = a.steps
    if a.full == "all":
        kept = list(range(T))
    elif a.full == "none":
        kept = []
    else:
        kept = list(range(0, T, int(a.full)))
    params = json.dumps([2, T, a.full, a.reduced, a.chunk, a.compress, a.extra_readouts, a.seed])
    if os.path.exists(a.out):
        with h5py.File(a.out, "r") as f:
            if f["meta"].attrs.get("bench_params") == params:
                print(f"{a.out}: there already", file=sys.stderr)
                return
    part = a.out + ".part"
    fresh = True
    if os.path.exists(part):
        with h5py.File(part, "r") as f:
            fresh = f["meta"].attrs.get("bench_params") != params
    if fresh:
        create(part, params, a, label, modality, camera, patch, chunk, present, kept, extra)
    core = None
    if a.reduced:
        import attnscope_core as core
    t0 = time.time()
    with h5py.File(part, "a") as f:
        done = int(f["meta"].attrs["steps_done"])
        st = f["steps"]
        kept_at = {s: k for k, s in enumerate(kept)}
        for t in range(done, T):
            attn, grad = step_tensors(a.seed, t, present)
            if t in kept_at:
                k = kept_at[t]
                st["attn/self"][k] = attn
                st["grad/action/self"][k] = grad
            if core is not None:
                d = core.reduce_step(attn, {"action": grad}, readout, extra, present=present,
                                     threads=a.threads)
                for path, v in d.items():
                    st["reduced"][path][t] = v
            for cam in CAMS:
                f["frames"][cam][t] = frame(cam, t)
            f["meta"].attrs["steps_done"] = t + 1
            f.flush()
            el = time.time() - t0
            print(f"\rstep {t + 1}/{T} ({el / (t + 1 - done):.1f} s/step)", end="", file=sys.stderr)
    print(file=sys.stderr)
    os.replace(part, a.out)


def create(part, params, a, label, modality, camera, patch, chunk, present, kept, extra):
    n = len(label)
    T = a.steps
    rng = np.random.default_rng(a.seed)
    kw = dict(compression="gzip", compression_opts=4, shuffle=True)
    big = kw if a.compress == "gzip" else {}
    with h5py.File(part, "w") as f:
        f.attrs["format"] = "attnscope.episode"
        f.attrs["format_version"] = 1
        m = f.create_group("meta")
        m.attrs["task_name"] = "KITCHEN_SCENE_synthetic_pi0"
        m.attrs["suite"] = "libero_10"
        m.attrs["agent"] = "pi0 (synthetic: benches/make_pi0_episode.py)"
        m.attrs["language_instruction"] = INSTRUCTION
        m.attrs["bench_params"] = params
        m.attrs["steps_done"] = 0
        tok = f.create_group("tokens")
        s = h5py.string_dtype()
        tok.create_dataset("label", data=label, dtype=s)
        tok.create_dataset("modality", data=modality, dtype=s)
        tok.create_dataset("camera", data=camera, dtype=s)
        tok.create_dataset("patch", data=patch)
        tok.create_dataset("chunk_index", data=chunk)
        tok.attrs["patch_grid"] = np.array([GRID, GRID], dtype=np.int64)
        tok.attrs["readout"] = n - 1
        tok.attrs["mask"] = "none"
        st = f.create_group("steps")
        st.create_dataset("t", data=np.arange(T, dtype=np.int64))
        st.create_dataset("token_mask", data=np.repeat(present[None].astype(np.uint8), T, 0),
                          chunks=(1, n), **kw)
        g = st.create_group("grad")
        g.attrs["targets"] = ["action"]
        tg = g.create_group("action")
        tg.attrs["description"] = "0.5*||v||^2 of the action chunk's flow field at the last flow-matching step"
        if kept:
            ch = (1, 1, H, n, n) if a.chunk == "layer" else (1, L, H, n, n)
            st.create_dataset("attn/self", shape=(len(kept), L, H, n, n), dtype=np.float16, chunks=ch, **big)
            tg.create_dataset("self", shape=(len(kept), L, H, n, n), dtype=np.float16, chunks=ch, **big)
            if len(kept) < T:
                st.create_dataset("kept", data=np.array(kept, dtype=np.int64))
        st.create_dataset("target/action", data=rng.random(T).astype(np.float32))
        st.create_dataset("proprio", data=rng.standard_normal((T, 8)).astype(np.float32))
        st["proprio"].attrs["names"] = [f"q{i}" for i in range(7)] + ["gripper"]
        st.create_dataset("action", data=rng.standard_normal((T, 7)).astype(np.float32))
        st["action"].attrs["names"] = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
        st.create_dataset("action_chunk", data=rng.standard_normal((T, CHUNK, 7)).astype(np.float32),
                          chunks=(1, CHUNK, 7), **kw)
        succ = np.zeros(T, dtype=np.uint8)
        succ[T * 3 // 4:] = 1
        st.create_dataset("success", data=succ)
        if a.reduced:
            import attnscope_core as core
            actions = [i for i in range(n) if chunk[i] >= 0]
            r = st.create_group("reduced")
            for k, v in core.reduced_group_attrs(L, H, n, n - 1, extra, ["action"], "float16").items():
                r.attrs[k] = v
            for spec in core.reduced_layout(L, H, n, n - 1, extra, ["action"], "float16"):
                ds = r.create_dataset(spec["path"], shape=(T,) + tuple(spec["shape"]),
                                      dtype=spec["dtype"], chunks=(1,) + tuple(spec["shape"]), **kw)
                for k, v in spec["attrs"].items():
                    ds.attrs[k] = v
            del actions
        fr = f.create_group("frames")
        for cam in CAMS:
            fr.create_dataset(cam, shape=(T, FRAME, FRAME, 3), dtype=np.uint8,
                              chunks=(1, FRAME, FRAME, 3), **kw)
            fr[cam].attrs["origin"] = "upper"


if __name__ == "__main__":
    main()
