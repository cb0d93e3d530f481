#!/usr/bin/env python3
"""What the spatial maps (and FiLM, and replay inputs) add to a recorded BAKU step: BAKU's own
BCAgent (LIBERO config, initial weights, 128 x 128 cameras, CPU, 1 torch thread), `agent.act()`
under `baku_repo.recorder`, timed in one run for each variant, the variants interleaved step by
step (same observations, one agent copy each), so that the machine's load hits them alike.

    .venv-torch/bin/python python/scripts/time_spatial.py [--steps 24] [suite.history=true ...]

Prints each variant's median over the steps after the first 3 and its ratio to the plain
recorded step's median (and each step's ratio's median, which is steadier under load).
"""
import argparse
import copy
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from attnscope_recorder import baku_repo  # noqa: E402

VARIANTS = {
    "recorded": {},
    "+ spatial": {"spatial": True},
    "+ replay": {"replay": True},
    "+ film": {"film": True},
    "+ spatial, film, replay": {"spatial": True, "film": True, "replay": True},
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=24)
    ap.add_argument("--only", nargs="+", default=None, help="variants to time beside 'recorded' (e.g. '+ spatial')")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    root = baku_repo.locate()
    if root is None:
        sys.exit("no BAKU checkout (ATTNSCOPE_BAKU_ROOT)")
    cfg = baku_repo.compose(root, ["device=cpu", *args.overrides])
    torch.manual_seed(0)
    base = baku_repo.make_agent(cfg, baku_repo.LIBERO_OBS_SHAPES, (7,), 200, 100)
    import utils  # BAKU's

    stats = {"actions": {"min": 0, "max": 1}, "proprioceptive": {"min": 0, "max": 1}}
    rng = np.random.default_rng(0)
    prompt = {"task_emb": rng.normal(size=384).astype(np.float32)}
    variants = {k: v for k, v in VARIANTS.items() if args.only is None or k == "recorded" or k in args.only}
    agents = {k: copy.deepcopy(base) for k in variants}
    recs = {k: baku_repo.recorder(agents[k], **kw) for k, kw in variants.items()}
    out = "/tmp/attnscope-time-spatial"
    os.makedirs(out, exist_ok=True)
    for i, (k, r) in enumerate(recs.items()):
        agents[k].buffer_reset()
        r.attach()
        r.begin_episode(os.path.join(out, f"v{i}.h5"))
    times = {k: [] for k in variants}
    try:
        for s in range(args.steps):
            obs0 = {"pixels": rng.integers(0, 255, (3, 128, 128), dtype=np.uint8),
                    "pixels_egocentric": rng.integers(0, 255, (3, 128, 128), dtype=np.uint8),
                    "proprioceptive": rng.normal(size=9)}
            order = list(variants) if s % 2 == 0 else list(variants)[::-1]
            for k in order:
                obs = copy.deepcopy(obs0)
                t0 = time.perf_counter()
                with torch.no_grad(), utils.eval_mode(agents[k]):
                    a = agents[k].act(obs, prompt, stats, s, 0, eval_mode=True)
                times[k].append(time.perf_counter() - t0)
                recs[k].log(obs=obs, action=a)
    finally:
        for r in recs.values():
            if r.writer is not None:
                r.writer.abort()
                r.writer = None
            r.detach()
    t = {k: 1000 * np.array(v[3:]) for k, v in times.items()}
    ref = t["recorded"]
    print(f"{' '.join(args.overrides) or 'BAKU eval config'}, 128 x 128, 1 thread, steps 4-{args.steps}, "
          f"load average {os.getloadavg()[0]:.1f}:")
    for k, v in t.items():
        print(f"  {k:28s} median {np.median(v):6.0f} ms  ratio of medians {np.median(v) / np.median(ref):.3f}  "
              f"median of per-step ratios {np.median(v / ref):.3f}")


if __name__ == "__main__":
    main()
