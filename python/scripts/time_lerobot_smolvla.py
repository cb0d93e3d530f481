#!/usr/bin/env python3
"""What recording costs LeRobot's SmolVLA: `policy.select_action(batch)` of lerobot 0.4.4's
SmolVLAPolicy at random initialisation (its VLM a local SmolVLM config: tests/smolvla_tiny.py),
two 64 x 64 cameras, n_action_steps=1 so every call runs the model (a prefix pass and 10 flow
steps), CPU, 1 torch thread, under torch.inference_mode() as lerobot-eval calls it: plain,
recorded with full tensors (float32, the file written), and recorded reduced
(`Reduce(background=False)`, the action tokens as extra readouts, no tensors kept: the core's
rows written), the three interleaved call by call in one run on the same batches.

    .venv-lerobot-policy/bin/python python/scripts/time_lerobot_smolvla.py [--steps 30] [--size tiny|mid]

--size tiny: the tests' sizes (text 64 wide, 4 layers, 4 heads; 49 tokens); mid: text 256 wide,
8 layers, 8 heads (4 kv), head_dim 32, vision 128 wide, 4 layers, chunk 50 (90 tokens). Prints
the medians over the calls after the first 3, their ratios to plain, and the file sizes a call.
"""
import argparse
import copy
import os
import statistics
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "tests"))

import torch  # noqa: E402

from attnscope_recorder import lerobot as lr  # noqa: E402
from attnscope_recorder.reduce import Reduce  # noqa: E402

SIZES = {
    "tiny": ({}, {}, {}),
    "mid": (dict(hidden_size=128, intermediate_size=256, num_hidden_layers=4, num_attention_heads=4),
            dict(hidden_size=256, intermediate_size=1024, num_hidden_layers=8, num_attention_heads=8,
                 num_key_value_heads=4, head_dim=32),
            dict(num_vlm_layers=8, chunk_size=50)),
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--size", choices=sorted(SIZES), default="tiny")
    args = ap.parse_args()
    torch.set_num_threads(1)
    import smolvla_tiny as T
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.factory import make_pre_post_processors

    vision, text, over = SIZES[args.size]
    cams = ("observation.images.image", "observation.images.image2")
    with tempfile.TemporaryDirectory() as d:
        vdir = T.write_vlm(os.path.join(d, "vlm"), vision=vision, text=text)
        inp = {"observation.state": PolicyFeature(FeatureType.STATE, (8,))}
        inp.update({k: PolicyFeature(FeatureType.VISUAL, (3, T.IMAGE, T.IMAGE)) for k in cams})
        kw = dict(num_vlm_layers=4, chunk_size=10)
        kw.update(over)
        cfg = T.config(vdir, inp, {"action": PolicyFeature(FeatureType.ACTION, (7,))}, n_action_steps=1, **kw)
        plain = T.policy(cfg)
        full, red = copy.deepcopy(plain), copy.deepcopy(plain)
        pre, _ = make_pre_post_processors(cfg, dataset_stats=T.stats(8, 7))
        g = torch.Generator().manual_seed(0)
        batches = []
        for _ in range(args.steps):
            obs = {"observation.state": torch.randn(8, generator=g), "task": "put the black bowl on the plate"}
            obs.update({k: torch.rand(3, T.IMAGE, T.IMAGE, generator=g) for k in cams})
            batches.append(pre(obs))
        print(f"size {args.size}: {sum(p.numel() for p in plain.parameters()):,} parameters", flush=True)
        rf = lr.recorder(full)
        rr = lr.recorder(red, reduce=Reduce(background=False), reduce_actions=True)
        times = {"plain": [], "full": [], "reduced": []}
        pf, pr = os.path.join(d, "full.h5"), os.path.join(d, "reduced.h5")
        with rf, rr:
            rf.begin_episode(pf)
            rr.begin_episode(pr)
            for b in batches:
                obs = {k: v for k, v in b.items() if k.startswith("observation.")}
                for name, pol, rec in (("plain", plain, None), ("full", full, rf), ("reduced", red, rr)):
                    torch.manual_seed(0)
                    t0 = time.perf_counter()
                    with torch.inference_mode():
                        pol.select_action(dict(b))
                    if rec is not None:
                        rec.log(observation={k: v for k, v in obs.items() if "images" in k} |
                                {"observation.state": obs["observation.state"]})
                    times[name].append(time.perf_counter() - t0)
            n_tok = rf.layout.n
            rf.end_episode()
            rr.end_episode()
        med = {k: statistics.median(v[3:]) for k, v in times.items()}
        print(f"tokens {n_tok}; medians over {args.steps - 3} calls: plain {med['plain'] * 1e3:.1f} ms, "
              f"full {med['full'] * 1e3:.1f} ms (x{med['full'] / med['plain']:.2f}), "
              f"reduced {med['reduced'] * 1e3:.1f} ms (x{med['reduced'] / med['plain']:.2f})")
        print(f"file a call: full {os.path.getsize(pf) / args.steps / 1e6:.3f} MB, "
              f"reduced {os.path.getsize(pr) / args.steps / 1e6:.3f} MB")


if __name__ == "__main__":
    main()
