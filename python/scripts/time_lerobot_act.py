#!/usr/bin/env python3
"""What recording costs LeRobot's ACT: `policy.select_action(batch)` of lerobot 0.4.4's
ACTPolicy (its ACTConfig defaults, ResNet-18 at random init, PushT's 96 x 96 camera,
n_action_steps=1 so every call runs the network, CPU, 1 torch thread), under
torch.inference_mode() as lerobot-eval calls it, timed plain and under
`attnscope_recorder.lerobot.recorder` (writing the episode file, `log()` each step), the two
interleaved call by call in one run on the same batches (PushT observations through LeRobot's
preprocess_observation and the policy's preprocessor).

    .venv-lerobot-policy/bin/python python/scripts/time_lerobot_act.py [--steps 40] [--chunk 100]

Prints the medians over the steps after the first 3, their ratio, and the median of the
per-step ratios.
"""
import argparse
import copy
import os
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from attnscope_recorder import lerobot as lr  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--chunk", type=int, default=100, help="chunk_size (ACTConfig's default: 100)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from lerobot.configs.types import FeatureType
    from lerobot.envs.configs import PushtEnv
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    size = 96        # PushT renders its observation at 96 x 96 (lerobot's PushtEnv does not pass its size on)
    ecfg = PushtEnv(observation_height=size, observation_width=size, episode_length=args.steps + 1)
    feats = env_to_policy_features(ecfg)
    cfg = ACTConfig(input_features={k: v for k, v in feats.items() if v.type != FeatureType.ACTION},
                    output_features={k: v for k, v in feats.items() if v.type == FeatureType.ACTION},
                    pretrained_backbone_weights=None, device="cpu", n_action_steps=1,
                    chunk_size=args.chunk)
    torch.manual_seed(0)
    plain = ACTPolicy(cfg).eval()
    recorded = copy.deepcopy(plain)
    stats = {"observation.state": {"mean": torch.full((2,), 256.0), "std": torch.full((2,), 100.0)},
             "observation.image": {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25)},
             "action": {"mean": torch.full((2,), 256.0), "std": torch.full((2,), 100.0)}}
    pre, _ = make_pre_post_processors(cfg, dataset_stats=stats)
    env = make_env(ecfg, n_envs=1)["pusht"][0]
    obs, _ = env.reset(seed=[0])
    rng = np.random.default_rng(0)
    steps = []
    for _ in range(args.steps):
        o = preprocess_observation(obs)
        o["task"] = [""]
        steps.append((o, pre(dict(o))))
        obs, *_ = env.step(rng.uniform(100, 400, size=(1, 2)))
    env.close()
    rec = lr.recorder(recorded)
    tp, tr = [], []
    with tempfile.TemporaryDirectory() as d, rec:
        rec.begin_episode(os.path.join(d, "ep.h5"))
        for o, batch in steps:
            t0 = time.perf_counter()
            with torch.inference_mode():
                a = plain.select_action(batch)
            t1 = time.perf_counter()
            with torch.inference_mode():
                b = recorded.select_action(batch)
            rec.log(observation=o, action=b.numpy())
            t2 = time.perf_counter()
            assert torch.equal(a, b), "recorded and plain actions differ"
            tp.append(t1 - t0)
            tr.append(t2 - t1)
        rec.end_episode()
        nbytes = os.path.getsize(os.path.join(d, "ep.h5"))
    skip = min(3, len(tp) - 1)
    mp, mr = statistics.median(tp[skip:]), statistics.median(tr[skip:])
    per = statistics.median(r / p for p, r in zip(tp[skip:], tr[skip:]))
    load = os.getloadavg()[0]
    print(f"ACT (dim_model {cfg.dim_model}, {cfg.n_encoder_layers}+{cfg.n_decoder_layers} layers, chunk "
          f"{cfg.chunk_size}), {rec.layout.n} encoder tokens, {size}x{size}, {args.steps} calls, "
          f"load {load:.1f}")
    print(f"select_action plain {mp * 1e3:.1f} ms, recorded (+ log, file) {mr * 1e3:.1f} ms: x{mr / mp:.2f} "
          f"(median of per-call ratios x{per:.2f}); actions bit-equal; file {nbytes / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
