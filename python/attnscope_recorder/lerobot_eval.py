"""`lerobot-eval`, recorded: LeRobot's own evaluation command line (lerobot.scripts.lerobot_eval,
from the installed lerobot), run unchanged, with each of its rollouts recorded by
`attnscope_recorder.lerobot` into an episode file.

    python -m attnscope_recorder.lerobot_eval --record-dir rec/ \\
        --policy.path=outputs/train/act_pusht/checkpoints/last/pretrained_model \\
        --env.type=pusht --eval.n_episodes=10 --eval.batch_size=1 --policy.device=cpu

SmolVLA's steps are recorded reduced (FORMAT.md `steps/reduced`: every readout row attnscope
offers, the other action tokens as extra readouts, by attnscope_core; about 0.6 MB a call at
SmolVLA's real size with two cameras, against 74 MB of float16 tensors) where a call's full
tensors would exceed 16 MB (`lerobot.recorder`'s reduce="auto"); `--record-reduce` reduces them
whatever their size, `--record-full` never, `--record-keep K` keeps every K-th call's full
tensors beside the reduced rows.

Every argument but the `--record-*` ones goes to lerobot-eval as it is (its
draccus flags, its `--output_dir`, videos and `eval_info.json`). lerobot-eval runs its episodes
in batches of `--eval.batch_size` environments, one `rollout()` per batch: each rollout is one
file, `rec/episode_<k>.h5` (k counts the rollouts from 0, over every task), recording batch
element `--record-batch-index` (0): with `--eval.batch_size=1`, every episode. `/meta` has the
env's task (where the env says it), the episode's seed and lerobot-eval's `env.type`.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
from typing import Any, List, Optional

from . import lerobot as lr
from .errors import SetupError, UsageError, command


def _task(env: Any, b: int) -> Optional[str]:
    """The env's task string for batch element b, as lerobot's add_envs_task reads it."""
    envs = getattr(env, "envs", None)
    if not envs:
        return None
    for attr in ("task_description", "task"):
        if hasattr(envs[0], attr):
            try:
                v = list(env.call(attr))[b]
            except Exception:  # noqa: BLE001 - the task is informative only
                return None
            return v if isinstance(v, str) else None
    return None


def recorded_rollout(real: Any, out_dir: str, batch_index: int, env_type: Optional[str],
                     options: Optional[dict] = None):
    """A stand-in for lerobot_eval.rollout (same signature) that records each call into
    `out_dir/episode_<k>.h5` through `lerobot.record_rollout`, running `real` inside."""
    counter = itertools.count()

    def rollout(env, policy, env_preprocessor, env_postprocessor, preprocessor, postprocessor, seeds=None,
                return_observations=False, render_callback=None):
        k = next(counter)
        n = int(getattr(env, "num_envs", 1))
        if not 0 <= batch_index < n:
            raise UsageError(f"--record-batch-index {batch_index}: the rollout's batch has {n} env(s)")
        meta = {"episode_index": k}
        if seeds:
            meta["seed"] = int(seeds[batch_index])
        task = _task(env, batch_index)
        if task:
            meta["task_name"] = task
            meta["language_instruction"] = task
        if env_type:
            meta["env_name"] = env_type
        path = os.path.join(out_dir, f"episode_{k:04d}.h5")
        return lr.record_rollout(env, policy, path, preprocessor, postprocessor, env_preprocessor,
                                 env_postprocessor, seeds=seeds, meta=meta, rollout=real,
                                 return_observations=return_observations, render_callback=render_callback,
                                 batch_index=batch_index, **_options(options))

    return rollout


def _options(options: Optional[dict]) -> dict:
    """The recorder's options for one rollout (a reduced recording's Reduce is per episode: its
    extra readouts are set from the episode's layout)."""
    out = dict(options or {})
    if out.get("reduce") is not None and not isinstance(out["reduce"], str):
        from .reduce import Reduce

        out["reduce"] = Reduce(**out["reduce"])
        out["reduce_actions"] = True
    return out


def _env_type(args: List[str]) -> Optional[str]:
    for a in args:
        if a.startswith("--env.type="):
            return a.split("=", 1)[1]
    return None


@command("attnscope_recorder.lerobot_eval")
def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(
        prog="python -m attnscope_recorder.lerobot_eval",
        description="lerobot-eval with each rollout recorded into an attnscope episode file; every other "
                    "argument goes to lerobot-eval", add_help=False)
    ap.add_argument("--record-dir", required=True, help="where the episode files go (episode_<k>.h5)")
    ap.add_argument("--record-batch-index", type=int, default=0,
                    help="which env of each batch is recorded (default 0)")
    ap.add_argument("--record-reduce", action="store_true",
                    help="SmolVLA: reduced steps (every readout row, the action tokens as extra readouts)")
    ap.add_argument("--record-full", action="store_true",
                    help="SmolVLA: the full tensors of every call, whatever their size (no reduction)")
    ap.add_argument("--record-keep", type=int, default=0,
                    help="with --record-reduce: keep every K-th call's full tensors too (default none)")
    ap.add_argument("--record-help", action="help", help="this help (lerobot-eval's: --help)")
    ours, rest = ap.parse_known_args(argv)
    if ours.record_keep and not ours.record_reduce:
        raise UsageError("--record-keep is for --record-reduce")
    if ours.record_full and ours.record_reduce:
        raise UsageError("--record-full and --record-reduce: one or the other")
    options = ({"reduce": {"keep": ours.record_keep or None}} if ours.record_reduce
               else {"reduce": None} if ours.record_full else None)
    try:
        from lerobot.scripts import lerobot_eval
    except ImportError as e:
        raise SetupError(f"lerobot's evaluation does not import here ({e}); python/lerobot_policy_venv.sh "
                         "makes a venv where it does") from e
    os.makedirs(ours.record_dir, exist_ok=True)
    real = lerobot_eval.rollout
    lerobot_eval.rollout = recorded_rollout(real, ours.record_dir, ours.record_batch_index, _env_type(rest), options)
    saved = sys.argv
    sys.argv = ["lerobot-eval", *rest]   # draccus (and its --policy.path) read sys.argv
    try:
        lerobot_eval.main()
    finally:
        sys.argv = saved
        lerobot_eval.rollout = real
    files = sorted(f for f in os.listdir(ours.record_dir) if f.startswith("episode_") and f.endswith(".h5"))
    print(f"attnscope_recorder.lerobot_eval: {len(files)} episode file(s) in {ours.record_dir}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

