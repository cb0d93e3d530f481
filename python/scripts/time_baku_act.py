#!/usr/bin/env python3
"""What recording costs BAKU: `agent.act()` of BAKU's own BCAgent (LIBERO config, initial
weights, 128 x 128 cameras, CPU, 1 torch thread) timed plain and under `baku_repo.recorder`,
steps 6-12 of a run (the history window full), twice.

    .venv-torch/bin/python python/scripts/time_baku_act.py [suite.history=true ...]
"""
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from attnscope_recorder import baku_repo  # noqa: E402


def main(overrides):
    torch.set_num_threads(1)
    root = baku_repo.locate()
    if root is None:
        sys.exit("no BAKU checkout (ATTNSCOPE_BAKU_ROOT)")
    cfg = baku_repo.compose(root, ["device=cpu", *overrides])
    torch.manual_seed(0)
    agent = baku_repo.make_agent(cfg, baku_repo.LIBERO_OBS_SHAPES, (7,), 100, 100)
    import utils  # BAKU's

    stats = {"actions": {"min": 0, "max": 1}, "proprioceptive": {"min": 0, "max": 1}}
    rng = np.random.default_rng(0)
    prompt = {"task_emb": rng.normal(size=384).astype(np.float32)}

    def run(n=12):
        agent.buffer_reset()
        ts = []
        for s in range(n):
            obs = {"pixels": rng.integers(0, 255, (3, 128, 128), dtype=np.uint8),
                   "pixels_egocentric": rng.integers(0, 255, (3, 128, 128), dtype=np.uint8),
                   "proprioceptive": rng.normal(size=9)}
            t0 = time.perf_counter()
            with torch.no_grad(), utils.eval_mode(agent):
                agent.act(obs, prompt, stats, s, 0, eval_mode=True)
            ts.append(time.perf_counter() - t0)
        return 1000 * np.array(ts[5:])

    for _ in range(2):
        plain = run()
        with baku_repo.recorder(agent):
            recorded = run()
        print(f"{' '.join(overrides) or 'BAKU eval config'}: act() plain median {np.median(plain):.0f} ms "
              f"(min {plain.min():.0f}), recorded median {np.median(recorded):.0f} ms (min {recorded.min():.0f})")


if __name__ == "__main__":
    main(sys.argv[1:])
