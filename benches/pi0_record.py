#!/usr/bin/env python3
"""What recording a π0-size policy costs, in one run: bytes per step of the default (reduced)
recording against the full tensors' bytes, and the recorder's time per step beyond the
policy's own forward and backward (issue 22's targets: 300 steps <= 1 GB; <= 30% of the
policy's forward + backward on the CPU).

The policy: `attnscope_recorder.policies.pi0_arch` at random init, π0's token counts, layers and
heads (N = 867, 18 x 8) at a reduced width (`--width`, default 512; π0's is 2048), inputs from a
fixed generator (two camera images, the third camera empty, a LIBERO instruction). Per step,
interleaved so that the machine's noise falls on every side alike:

- policy: its own forward (9 flow steps with the prefix cached, the last as one pass over all
  tokens) and backward (torch.autograd.grad of the target with respect to the 18 attention
  tensors, captured by bare hooks): what a user who wants the gradients must run anyway;
- recorder: the same call through `Recorder(reduce=Reduce(...))` with its defaults (the worker
  thread reduces and writes the previous step while the policy runs), writing an HDF5 episode;
  its time per step is the wall time of the steps plus the end of the episode (the worker's last
  step), over the steps;
- recorder, no worker (`background=False`): the same with everything in the policy's call, and
  the part of it the core takes (`attnscope_core.reduce_step` on the step, timed alone);
- full (`--full`): every step's tensors stored in float16, no reduction (the floor of bytes is
  the reduced layout's own bytes before compression; the full file is what the reduction saves).

    python benches/pi0_record.py [--width 512] [--steps 3] [--out /work/data/pi0/bench] [--full]

Needs torch (PyPI's, with MKL: Debian's torch 1.13 does its matrix products with the reference
BLAS), h5py, attnscope_core and the all-MiniLM-L6-v2 files. Prints a table and the ratios.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "python"))

import torch  # noqa: E402

from attnscope_recorder.policies import pi0_arch as P  # noqa: E402
from attnscope_recorder.reduce import Reduce  # noqa: E402


def make_inputs(policy, step):
    rng = np.random.default_rng(step)
    cfg = policy.cfg
    imgs = [rng.integers(0, 255, (cfg.image_size, cfg.image_size, 3), dtype=np.uint8) for _ in range(2)] + [None]
    prompt = P.Prompt("put the black bowl on the plate", cfg.max_lang)
    args = P.inputs(policy, imgs, prompt, rng.standard_normal(8))
    noise = torch.randn(1, cfg.chunk, cfg.action_dim, generator=torch.Generator().manual_seed(step))
    return args, noise, prompt, imgs


def policy_step(policy, args, noise):
    """The policy's own forward and backward: bare hooks keep the attention tensors, the target's
    gradient with respect to them is taken."""
    kept = []
    hooks = [l.attn.attn_dropout.register_forward_pre_hook(lambda m, a: kept.append(a[0])) for l in policy.layers]
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        out = policy(*args, noise=noise)
        t1 = time.perf_counter()
        g = torch.autograd.grad(P.target_action(out), kept)
        t2, c2 = time.perf_counter(), time.process_time()
    finally:
        for h in hooks:
            h.remove()
    del g, kept, out
    return t2 - t0, t1 - t0, t2 - t1, c2 - c0


def record(policy, steps, path, red, step0=0):
    """`steps` calls through the recorder; (wall per step, CPU per step, file bytes)."""
    cfg = policy.cfg
    rec = P.recorder(policy, reduce=red if red is not None else False)
    frames = None
    t0, c0 = time.perf_counter(), time.process_time()
    with rec:
        for s in range(steps):
            args, noise, prompt, imgs = make_inputs(policy, step0 + s)
            if s == 0:
                rec.begin_episode(path, tokens=P.tokens(cfg, prompt), attn_dtype=None if red else np.float16)
                frames = {c: (im if im is not None else np.zeros_like(imgs[0])) for c, im in zip(cfg.cameras, imgs)}
            with torch.no_grad():
                out = policy(*args, noise=noise)
            rec.log(frames=frames, action=out["action"][0].numpy())
        rec.end_episode()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return wall / steps, cpu / steps, os.path.getsize(path)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--steps", type=int, default=3, help="recorded steps per episode (and policy steps) per round")
    ap.add_argument("--rounds", type=int, default=2, help="rounds of (policy, recorder, recorder without worker)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    ap.add_argument("--out", default="/work/data/pi0/bench")
    ap.add_argument("--full", action="store_true", help="also record the full float16 tensors (434 MB a step)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    import attnscope_core as core

    w = args.width
    cfg = P.Pi0Config(width=w, mlp=4 * w, head_dim=w // 8, expert_width=w // 2, expert_mlp=2 * w)
    policy = P.build(0, cfg)
    os.makedirs(args.out, exist_ok=True)
    extra = [i for i in cfg.action_tokens if i != cfg.readout]
    print(f"# {P.describe(policy)}", flush=True)
    print(f"# torch {torch.__version__}, {args.threads} threads; attnscope_core {core.__version__}; "
          f"load average {os.getloadavg()[0]:.1f}", flush=True)
    # Warm up (first-call allocations, the MiniLM vocabulary).
    a, n, _, _ = make_inputs(policy, 0)
    policy_step(policy, a, n)

    pol, rec_bg, rec_fg, core_s, sizes = [], [], [], [], []
    for r in range(args.rounds):
        for s in range(args.steps):
            a, n, _, _ = make_inputs(policy, 100 * r + s)
            pol.append(policy_step(policy, a, n))
        p = os.path.join(args.out, f"bench-reduced-r{r}.h5")
        rec_bg.append(record(policy, args.steps, p, Reduce(extra_readouts=extra), step0=100 * r))
        sizes.append(os.path.getsize(p) / args.steps)
        p2 = os.path.join(args.out, f"bench-reduced-fg-r{r}.h5")
        rec_fg.append(record(policy, args.steps, p2, Reduce(extra_readouts=extra, background=False), step0=100 * r))
        os.remove(p2)
        print(f"# round {r}: policy {np.mean([x[0] for x in pol[-args.steps:]]):.1f} s/step, recorder "
              f"{rec_bg[-1][0]:.1f}, without worker {rec_fg[-1][0]:.1f}; load {os.getloadavg()[0]:.1f}", flush=True)
    # The core alone on a step's float16 tensors (what the worker runs per step).
    import h5py

    kept = []
    hooks = [l.attn.attn_dropout.register_forward_pre_hook(lambda m, a_: kept.append(a_[0])) for l in policy.layers]
    a, n, _, _ = make_inputs(policy, 7)
    out = policy(*a, noise=n)
    g = torch.autograd.grad(P.target_action(out), kept)
    for h in hooks:
        h.remove()
    from attnscope_recorder.reduce import tensors_to_numpy

    t0 = time.perf_counter()
    A = tensors_to_numpy([k[0] for k in kept], "float16")
    G = tensors_to_numpy([x[0] for x in g], "float16")
    t_conv = time.perf_counter() - t0
    mask = out["token_mask"][0].numpy().astype(np.uint8)
    for _ in range(2):
        t0 = time.perf_counter()
        d = core.reduce_step(A, {"action": G}, cfg.readout, extra, present=mask)
        core_s.append(time.perf_counter() - t0)
    raw = sum(v.nbytes for v in d.values())
    full_step = A.nbytes + G.nbytes
    del A, G, kept, g, out

    full_size = None
    if args.full:
        pf = os.path.join(args.out, "bench-full.h5")
        wall_full, _, full_bytes = record(policy, args.steps, pf, None, step0=0)
        full_size = full_bytes / args.steps
        os.remove(pf)

    pw = np.array([x[0] for x in pol])
    pf_ = np.array([x[1] for x in pol])
    pb = np.array([x[2] for x in pol])
    bg = np.array([x[0] for x in rec_bg])
    fg = np.array([x[0] for x in rec_fg])
    with h5py.File(os.path.join(args.out, "bench-reduced-r0.h5"), "r") as f:
        frames_bytes = sum(f["frames"][c].id.get_storage_size() for c in f["frames"]) / args.steps
        red_bytes = 0

        def add(name, obj):
            nonlocal red_bytes
            if isinstance(obj, h5py.Dataset):
                red_bytes += obj.id.get_storage_size()

        f["steps/reduced"].visititems(add)
        red_bytes /= args.steps
    per_step = float(np.mean(sizes))
    print()
    print("| what | per step | ratio |")
    print("|---|---|---|")
    print(f"| policy forward + backward | {pw.mean():.2f} s (forward {pf_.mean():.2f}, backward {pb.mean():.2f}) | 1 |")
    print(f"| recorder (reduced, worker thread) | {bg.mean():.2f} s | **{bg.mean() / pw.mean():.2f}x** "
          f"(+{100 * (bg.mean() - pw.mean()) / pw.mean():.0f}%) |")
    print(f"| recorder (reduced, no worker) | {fg.mean():.2f} s | {fg.mean() / pw.mean():.2f}x "
          f"(+{100 * (fg.mean() - pw.mean()) / pw.mean():.0f}%) |")
    print(f"| attnscope_core.reduce_step alone | {np.min(core_s):.2f} s | {np.min(core_s) / pw.mean():.2f} of the policy |")
    print(f"| tensors to float16 NumPy (attention + gradient) | {t_conv:.2f} s | {t_conv / pw.mean():.2f} of the policy |")
    print()
    print("| bytes per step | MB | 300 steps |")
    print("|---|---|---|")
    print(f"| default recording (reduced, one target, 50 extra readouts, 3 frames) | {per_step / 1e6:.2f} | "
          f"**{300 * per_step / 1e9:.2f} GB** |")
    print(f"| of which steps/reduced on disk | {red_bytes / 1e6:.2f} | {300 * red_bytes / 1e9:.2f} GB |")
    print(f"| of which frames on disk | {frames_bytes / 1e6:.2f} | {300 * frames_bytes / 1e9:.2f} GB |")
    print(f"| reduced layout before compression (the floor's input) | {raw / 1e6:.2f} | {300 * raw / 1e9:.2f} GB |")
    print(f"| full float16 tensors (attention + gradient), before compression | {full_step / 1e6:.0f} | "
          f"{300 * full_step / 1e9:.0f} GB |")
    if full_size is not None:
        print(f"| full float16 recording on disk (gzip) | {full_size / 1e6:.0f} | {300 * full_size / 1e9:.0f} GB |")
    for r in range(args.rounds):
        os.remove(os.path.join(args.out, f"bench-reduced-r{r}.h5"))


if __name__ == "__main__":
    main()
