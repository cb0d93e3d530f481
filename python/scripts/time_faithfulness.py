#!/usr/bin/env python3
"""What the faithfulness evaluation costs per step on BAKU's own BCAgent (LIBERO config, initial
weights, 128 x 128 cameras, CPU, 1 torch thread): a short episode recorded with replay inputs,
then `faithfulness.evaluate` on it; prints the seconds and forwards per step by token count.

    .venv-torch/bin/python python/scripts/time_faithfulness.py [--steps 6] [suite.history=true ...]
"""
import argparse
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import h5py  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from attnscope_recorder import baku_repo  # noqa: E402
from attnscope_recorder.faithfulness import evaluate  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--shapley-permutations", type=int, default=64)
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    root = baku_repo.locate()
    if root is None:
        sys.exit("no BAKU checkout (ATTNSCOPE_BAKU_ROOT)")
    cfg = baku_repo.compose(root, ["device=cpu", *args.overrides])
    torch.manual_seed(0)
    agent = baku_repo.make_agent(cfg, baku_repo.LIBERO_OBS_SHAPES, (7,), 200, 100)
    import utils  # BAKU's

    stats = {"actions": {"min": 0, "max": 1}, "proprioceptive": {"min": 0, "max": 1}}
    rng = np.random.default_rng(0)
    prompt = {"task_emb": rng.normal(size=384).astype(np.float32)}
    path = os.path.join(tempfile.mkdtemp(prefix="attnscope-time-faith-"), "ep.h5")
    with baku_repo.recorder(agent, replay=True) as rec:
        rec.begin_episode(path)
        agent.buffer_reset()
        for s in range(args.steps):
            obs = {"pixels": rng.integers(0, 255, (3, 128, 128), dtype=np.uint8),
                   "pixels_egocentric": rng.integers(0, 255, (3, 128, 128), dtype=np.uint8),
                   "proprioceptive": rng.normal(size=9)}
            with torch.no_grad(), utils.eval_mode(agent):
                a = agent.act(obs, prompt, stats, s, 0, eval_mode=True)
            rec.log(obs=obs, action=a)
        rec.end_episode()
    evaluate(path, baku_repo.recorder(agent, replay=True), shapley_permutations=args.shapley_permutations)
    with h5py.File(path, "r") as f:
        g = f["faithfulness"]
        n = g["n_removable"][()] + 1
        sec, fw = g["seconds"][()], g["forwards"][()]
        exact = g["action/shapley/exact"][()]
        n_keys = len(g.attrs["methods"])
    print(f"{' '.join(args.overrides) or 'BAKU eval config'}, 128 x 128, 1 thread, load average {os.getloadavg()[0]:.1f}; "
          f"{n_keys} orderings x 2 targets, 16 random orders, Shapley "
          f"{'exact' if exact.all() else f'exact up to 10 tokens, else {args.shapley_permutations} permutations'}:")
    for t in range(len(n)):
        print(f"  step {t}: {n[t]:2d} tokens, {fw[t]:5d} forwards, {sec[t]:6.2f} s ({1000 * sec[t] / fw[t]:.1f} ms per forward)")


if __name__ == "__main__":
    main()
