"""Closed-loop success of a trained policy on LIBERO-90 tasks, and episode files recorded from it.

    python -m attnscope_recorder.libero.evaluate --checkpoint P --tasks 7 20 30 --episodes 10 \\
        --out /work/data/eval/run0 [--write-meta] [--record DIR]

Evaluation: for task t and episode e, LIBERO's init state e of the task (the 50 fixed init
states LIBERO evaluates on; the scripted demonstrations came from fresh placements, not from
these), env seed `--seed`, `--settle` no-op steps, then up to `--steps` policy steps with the
10-step chunks executed by BAKU's temporal aggregation (k = 0.01), stopping at LIBERO's
success check: the same protocol as `libero.rollout`, without recording. Frames are rendered
as the demonstrations were (`libero.render.fast_render`). Results go to `<out>/results.json`
and stdout; `--write-meta` also stores them in the checkpoint's `meta["success"]`.

Recording (`--record DIR`, after the evaluation or from an earlier `results.json` with
`--from-results`): per task the first successful and the first failed episode (where both
occur) are rolled out again through `libero.rollout` (the existing recorder: attention and
gradients per step, FORMAT.md), with the same rendering, into DIR as
`libero_90-task<t>-<TASK>-init<e>-<success|failure>.h5`; each file's `/meta/checkpoint` says
how the policy was trained and how it did. Everything is deterministic (MuJoCo, the seeded
env, the policy in eval mode), so a recorded episode repeats the evaluated one; the file's
outcome is checked against it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Dict, List

import numpy as np


def describe(meta: Dict, path: str) -> str:
    """One line for an episode file's `checkpoint` attr: how the policy was trained and did."""
    parts = [f"{os.path.basename(path)}: BAKU-architecture policy trained here by behaviour cloning "
             f"(attnscope_recorder.libero.train) on {meta.get('demos')} scripted demos "
             f"({', '.join(meta.get('tasks', []))}; {meta.get('samples')} samples, "
             f"{meta.get('image_size')}x{meta.get('image_size')} frames)",
             f"{meta.get('steps')} steps of batch {meta.get('batch')}, final loss {meta.get('final_loss')}, "
             f"{meta.get('wall_minutes')} min on CPU, seed {meta.get('seed')}"]
    succ = meta.get("success")
    if succ:
        parts.append("closed-loop success " + ", ".join(
            f"task {t}: {v['successes']}/{v['episodes']}" for t, v in sorted(succ.items(), key=lambda kv: int(kv[0]))))
    return "; ".join(parts)


def evaluate(checkpoint: str, tasks: List[int], episodes: int, seed: int, steps: int, settle: int,
             threads: int, first_init: int = 0, log=sys.stderr) -> Dict:
    from .expert import make_env
    from .render import fast_render

    import torch

    torch.set_num_threads(threads)
    from ..encoders.minilm import MiniLM
    from ..policies import baku_arch as baku

    policy = baku.build(checkpoint=checkpoint)
    size = policy.config["image_size"]
    lm = MiniLM()
    results: Dict = {}
    for tid in tasks:
        env, task, init_states, _ = make_env(tid, render=True, size=size)
        lang = torch.from_numpy(np.asarray(lm(task.language), dtype=np.float32).reshape(1, -1))
        eps = []
        for e in range(first_init, first_init + episodes):
            t0 = time.time()
            env.seed(seed)
            env.reset()
            fast_render(env)
            obs = env.set_init_state(init_states[e % len(init_states)])
            for _ in range(settle):
                obs, _, _, _ = env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
            agg = baku.TemporalAggregator(policy.num_queries, k=0.01)
            success, n, first_actions = False, 0, []
            for n in range(1, steps + 1):
                proprio = np.concatenate([obs["robot0_joint_pos"], obs["robot0_gripper_qpos"]]).astype(np.float32)
                with torch.no_grad():
                    out = policy(lang, baku.image_to_tensor(obs["agentview_image"], "lower"),
                                 baku.image_to_tensor(obs["robot0_eye_in_hand_image"], "lower"),
                                 torch.from_numpy(proprio)[None])
                action = agg(out["action_chunk"][0].numpy())
                if n <= 5:
                    first_actions.append([round(float(v), 6) for v in action])
                obs, _, _, _ = env.step(action)
                if env.check_success():
                    success = True
                    break
            eps.append({"init": e, "success": success, "steps": n, "first_actions": first_actions})
            wins = sum(x["success"] for x in eps)
            print(f"[task {tid} init {e}] {'success' if success else 'failure'} in {n} steps, "
                  f"{time.time() - t0:.0f} s ({wins}/{len(eps)})", file=log, flush=True)
        env.close()
        results[str(tid)] = {"task": task.name, "episodes": len(eps),
                             "successes": sum(x["success"] for x in eps), "rollouts": eps}
    return {"checkpoint": os.path.abspath(checkpoint), "seed": seed, "steps": steps, "settle": settle,
            "protocol": "LIBERO init state e (episode index), env.seed(seed), settle no-op steps, "
                        "temporal aggregation k=0.01, stop at success",
            "render": "fast_render (no shadows, no reflections)", "results": results}


def record(checkpoint: str, results: Dict, out_dir: str, seed: int, steps: int, settle: int,
           threads: int, log=sys.stderr) -> List[str]:
    """Re-rolls, through `libero.rollout`, the first success and the first failure per task."""
    import h5py
    import torch

    from . import rollout
    from .render import RENDER_NOTE, fast_render

    rollout.prepare_libero()
    import libero.libero.envs as envs

    base = envs.OffScreenRenderEnv

    class FastRenderEnv(base):  # the rollout builds its env from libero.libero.envs
        def reset(self):
            r = super().reset()
            fast_render(self)
            return r

    state = torch.load(checkpoint, map_location="cpu")
    meta = dict(state.get("meta", {}))
    size = state["config"]["image_size"]
    written = []
    os.makedirs(out_dir, exist_ok=True)
    envs.OffScreenRenderEnv = FastRenderEnv
    try:
        for tid, res in sorted(results["results"].items(), key=lambda kv: int(kv[0])):
            picks = []
            for want in (True, False):
                hit = next((r for r in res["rollouts"] if r["success"] == want), None)
                if hit is not None:
                    picks.append(hit)
            for r in picks:
                tmp = os.path.join(out_dir, f".rec-{tid}-{r['init']}")
                args = ["--tasks", str(tid), "--episodes", "1", "--init", str(r["init"]), "--steps", str(steps),
                        "--settle", str(settle), "--seed", str(seed), "--checkpoint", checkpoint,
                        "--size", str(size), "--out", tmp, "--threads", str(threads)]
                print(f"[record] task {tid} init {r['init']} ({'success' if r['success'] else 'failure'} "
                      f"in {r['steps']} steps): rollout {' '.join(args)}", file=log, flush=True)
                t0 = time.time()
                rollout.main(args)
                (src,) = [os.path.join(tmp, f) for f in os.listdir(tmp) if f.endswith(".h5")]
                outcome = "success" if r["success"] else "failure"
                name = f"libero_90-task{int(tid):02d}-{res['task']}-init{r['init']}-{outcome}.h5"
                dst = os.path.join(out_dir, name)
                with h5py.File(src, "a") as f:
                    got = bool(np.asarray(f["steps/success"]).any()) if "steps/success" in f else None
                    n = int(f["steps/action"].shape[0]) if "steps/action" in f else None
                    same = (n is not None and "first_actions" in r and np.allclose(
                        np.asarray(f["steps/action"][: len(r["first_actions"])], dtype=np.float64),
                        np.asarray(r["first_actions"]), atol=1e-4))
                    f["meta"].attrs["checkpoint"] = describe(meta, checkpoint)
                    f["meta"].attrs["render"] = RENDER_NOTE
                    f["meta"].attrs["evaluation"] = (f"init state {r['init']}: {outcome} in {r['steps']} steps "
                                                     f"in the unrecorded evaluation")
                if got is not None and (got != r["success"] or n != r["steps"] or not same):
                    print(f"[record] WARNING: the recorded episode ({'success' if got else 'failure'}, {n} steps) "
                          f"differs from the evaluated one ({outcome}, {r['steps']} steps; first actions equal: {same})",
                          file=log, flush=True)
                os.replace(src, dst)
                os.rmdir(tmp)
                print(f"[record] wrote {dst} ({os.path.getsize(dst) / 1e6:.1f} MB, {time.time() - t0:.0f} s)",
                      file=log, flush=True)
                written.append(dst)
    finally:
        envs.OffScreenRenderEnv = base
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="a policy.pt written by libero.train")
    ap.add_argument("--tasks", nargs="+", type=int, default=[7, 20, 30])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--first-init", type=int, default=0, help="init state of the first episode")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=200, help="policy steps at most per episode")
    ap.add_argument("--settle", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", help="directory for results.json")
    ap.add_argument("--write-meta", action="store_true", help="store the success in the checkpoint's meta")
    ap.add_argument("--record", metavar="DIR", help="record a success and a failure per task into DIR")
    ap.add_argument("--from-results", metavar="JSON", nargs="+",
                    help="skip the evaluation: use these results (merged; --tasks picks what to record)")
    args = ap.parse_args(argv)
    if not os.path.isfile(args.checkpoint):
        raise SystemExit(f"{args.checkpoint}: no such checkpoint")
    if args.from_results:
        res = None
        for p in args.from_results:
            with open(p) as fh:
                r = json.load(fh)
            if res is None:
                res = r
            else:
                for k in ("seed", "steps", "settle"):
                    if r.get(k) != res.get(k):
                        raise SystemExit(f"{p}: {k} {r.get(k)} differs from {args.from_results[0]}'s {res.get(k)}")
                for tid, v in r["results"].items():  # a task split over runs: its rollouts joined
                    if tid in res["results"]:
                        w = res["results"][tid]
                        seen = {x["init"] for x in w["rollouts"]}
                        w["rollouts"] = sorted(w["rollouts"] + [x for x in v["rollouts"] if x["init"] not in seen],
                                               key=lambda x: x["init"])
                        w["episodes"] = len(w["rollouts"])
                        w["successes"] = sum(x["success"] for x in w["rollouts"])
                    else:
                        res["results"][tid] = v
    else:
        res = evaluate(args.checkpoint, args.tasks, args.episodes, args.seed, args.steps, args.settle,
                       args.threads, args.first_init)
        if args.out:
            os.makedirs(args.out, exist_ok=True)
            with open(os.path.join(args.out, "results.json"), "w") as fh:
                json.dump(res, fh, indent=1)
        for tid, r in res["results"].items():
            print(f"task {tid} {r['task']}: {r['successes']}/{r['episodes']} "
                  f"(init states {r['rollouts'][0]['init']}-{r['rollouts'][-1]['init']}, seed {args.seed}, "
                  f"<= {args.steps} steps)")
    if args.write_meta:
        import torch

        st = torch.load(args.checkpoint, map_location="cpu")
        st.setdefault("meta", {}).setdefault("success", {}).update({
            tid: {"successes": r["successes"], "episodes": r["episodes"],
                  "init_states": [x["init"] for x in r["rollouts"]]} for tid, r in res["results"].items()})
        st["meta"]["success_protocol"] = res["protocol"] + f"; <= {res['steps']} steps; seed {res['seed']}"
        torch.save(st, args.checkpoint + ".tmp")
        os.replace(args.checkpoint + ".tmp", args.checkpoint)
    if args.record:
        if args.from_results:
            res = dict(res, results={k: v for k, v in res["results"].items() if int(k) in args.tasks})
        for p in record(args.checkpoint, res, args.record, res.get("seed", args.seed), res.get("steps", args.steps),
                        res.get("settle", args.settle), args.threads):
            print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
