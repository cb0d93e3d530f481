"""Closed-loop success of a trained policy on LIBERO-90 tasks, and episode files recorded from it.

    python -m attnscope_recorder.libero.evaluate --checkpoint P --tasks 7 20 30 --episodes 10 \\
        --out /work/data/eval/run0 [--write-meta] [--record DIR]

Evaluation: for task t and episode e, LIBERO's init state e of the task (the 50 fixed init
states LIBERO evaluates on; the scripted demonstrations came from fresh placements, not from
these), env seed `--seed`, `--settle` no-op steps, then up to `--steps` policy steps with the
10-step chunks executed by BAKU's temporal aggregation (k = 0.01), stopping at LIBERO's
success check: the same protocol as `libero.rollout`, without recording. Frames are rendered
as the demonstrations were (`libero.render.fast_render`). Results go to `<out>/results.json`
and stdout; `--write-meta` also stores them in the checkpoint's `meta["success"]` (per task the
successes, the episodes, the init states and each init state's outcome and steps), and with
`--heldout-demos DIR...` how near each evaluated init state is to the nearest demonstration start
(`libero.heldout`). Resumable: with `--out`, each finished episode is appended to
`<out>/episodes.jsonl` (with the weights' fingerprint, the seed, the step limit and the settle
steps), and a rerun skips the episodes already there for the same weights and protocol.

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
from typing import Dict, List, Optional

import numpy as np

from ..errors import UsageError, command
from .env import env_factory, make_env, suite as libero_suite
from .render import RENDER_NOTE, fast_render
from .train import describe


def weights_id(checkpoint: str) -> str:
    """A fingerprint of a checkpoint's weights (not its meta, which `--write-meta` changes)."""
    import hashlib

    import torch

    st = torch.load(checkpoint, map_location="cpu")
    h = hashlib.sha1()
    for k in sorted(st["model"]):
        v = st["model"][k]
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def _journal(path: Optional[str], key: Dict) -> Dict:
    """{(task, init): episode} already in the journal for `key` (weights, seed, steps, settle)."""
    done: Dict = {}
    if path and os.path.exists(path):
        with open(path) as fh:
            for line in fh:
                try:
                    x = json.loads(line)
                except ValueError:  # a line cut by a kill: the episode is run again
                    continue
                if all(x.get(k) == v for k, v in key.items()):
                    done[(int(x["task"]), int(x["init"]))] = x["episode"]
    return done


def evaluate(checkpoint: str, tasks: List[int], episodes: int, seed: int, steps: int, settle: int,
             threads: int, first_init: int = 0, log=sys.stderr, journal: Optional[str] = None) -> Dict:
    """Closed-loop success per task over init states first_init .. first_init + episodes - 1.
    `journal`: a JSON-lines file that gets each finished episode and, read first, gives the
    episodes already done with these weights and this protocol (they are not run again)."""
    import torch

    torch.set_num_threads(threads)
    from ..encoders.minilm import MiniLM
    from ..policies import baku_arch as baku

    key = {"weights": weights_id(checkpoint), "seed": seed, "steps": steps, "settle": settle}
    done = _journal(journal, key)
    policy = baku.build(checkpoint=checkpoint)
    size = policy.config["image_size"]
    lm = None
    results: Dict = {}
    for tid in tasks:
        want = list(range(first_init, first_init + episodes))
        env = task = None
        eps = []
        for e in want:
            if (tid, e) in done:
                eps.append(done[(tid, e)])
                continue
            if env is None:
                env, task, init_states, _ = make_env(tid, render=True, size=size)
                lm = lm or MiniLM()
                lang = torch.from_numpy(np.asarray(lm(task.language), dtype=np.float32).reshape(1, -1))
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
            ep = {"init": e, "success": success, "steps": n, "first_actions": first_actions,
                  "seconds": round(time.time() - t0, 1)}
            eps.append(ep)
            if journal:
                with open(journal, "a") as fh:
                    fh.write(json.dumps(dict(key, task=tid, init=e, task_name=task.name, episode=ep)) + "\n")
                    fh.flush()
                    os.fsync(fh.fileno())
            wins = sum(x["success"] for x in eps)
            print(f"[task {tid} init {e}] {'success' if success else 'failure'} in {n} steps, "
                  f"{time.time() - t0:.0f} s ({wins}/{len(eps)})", file=log, flush=True)
        if env is not None:
            env.close()
            name = task.name
        else:  # every episode from the journal
            name = libero_suite("libero_90").get_task(tid).name
        results[str(tid)] = {"task": name, "episodes": len(eps),
                             "successes": sum(x["success"] for x in eps), "rollouts": eps}
    return {"checkpoint": os.path.abspath(checkpoint), "weights": key["weights"], "seed": seed, "steps": steps,
            "settle": settle,
            "protocol": "LIBERO init state e (episode index), env.seed(seed), settle no-op steps, "
                        "temporal aggregation k=0.01, stop at success",
            "render": RENDER_NOTE, "results": results}


def record(checkpoint: str, results: Dict, out_dir: str, seed: int, steps: int, settle: int,
           threads: int, log=sys.stderr) -> List[str]:
    """Rolls out again, recorded (`rollout.record`, rendering as the evaluation did), the first
    success and the first failure per task, and checks each file's outcome against the
    evaluated one."""
    import torch

    from ..policies import baku_arch as baku
    from . import rollout

    torch.set_num_threads(threads)
    state = torch.load(checkpoint, map_location="cpu")
    meta = dict(state.get("meta", {}))
    policy = baku.build(checkpoint=checkpoint)
    factory = env_factory(size=int(state["config"]["image_size"]), fast_render=True)
    note = describe(meta, checkpoint)
    written = []
    os.makedirs(out_dir, exist_ok=True)
    for tid, res in sorted(results["results"].items(), key=lambda kv: int(kv[0])):
        picks = []
        for want in (True, False):
            hit = next((r for r in res["rollouts"] if r["success"] == want), None)
            if hit is not None:
                picks.append(hit)
        for r in picks:
            outcome = "success" if r["success"] else "failure"
            print(f"[record] task {tid} init {r['init']} ({outcome} in {r['steps']} steps): recording it "
                  f"(seed {seed}, <= {steps} steps, settle {settle})", file=log, flush=True)
            t0 = time.time()
            (got,) = rollout.record(
                policy, [int(tid)], out_dir, env_factory=factory, init=r["init"], steps=steps, settle=settle,
                seed=seed, checkpoint=note, filename=lambda t, name, ep, _i=r["init"]: f".rec-{t}-{_i}.h5",
                meta={"render": RENDER_NOTE,
                      "evaluation": f"init state {r['init']}: {outcome} in {r['steps']} steps in the unrecorded evaluation"},
                log=log)
            first = r.get("first_actions")
            same = first is not None and np.allclose(got.actions[: len(first)], np.asarray(first), atol=1e-4)
            if got.success != r["success"] or got.steps != r["steps"] or not same:
                print(f"[record] WARNING: the recorded episode ({'success' if got.success else 'failure'}, {got.steps} "
                      f"steps) differs from the evaluated one ({outcome}, {r['steps']} steps; first actions equal: {same})",
                      file=log, flush=True)
            name = f"libero_90-task{int(tid):02d}-{res['task']}-init{r['init']}-{outcome}.h5"
            dst = os.path.join(out_dir, name)
            os.replace(got.path, dst)
            print(f"[record] wrote {dst} ({os.path.getsize(dst) / 1e6:.1f} MB, {time.time() - t0:.0f} s)",
                  file=log, flush=True)
            written.append(dst)
    return written


@command("python -m attnscope_recorder.libero.evaluate")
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
    ap.add_argument("--out", help="directory for results.json and episodes.jsonl (the resumable journal)")
    ap.add_argument("--write-meta", action="store_true", help="store the success in the checkpoint's meta")
    ap.add_argument("--heldout-demos", nargs="+", metavar="DIR",
                    help="with --write-meta: also how near each evaluated init state is to these demos' starts")
    ap.add_argument("--record", metavar="DIR", help="record a success and a failure per task into DIR")
    ap.add_argument("--from-results", metavar="JSON", nargs="+",
                    help="skip the evaluation: use these results (merged; --tasks picks what to record)")
    args = ap.parse_args(argv)
    if not os.path.isfile(args.checkpoint):
        raise UsageError(f"{args.checkpoint}: no such checkpoint")
    if args.from_results:
        res = None
        mine = weights_id(args.checkpoint)
        for p in args.from_results:
            with open(p) as fh:
                r = json.load(fh)
            if r.get("weights") != mine:  # results of other weights would be written as this policy's
                raise UsageError(f"{p}: results of the weights {r.get('weights')}, not of {args.checkpoint}'s "
                                 f"({mine})")
            if res is None:
                res = r
            else:
                for k in ("seed", "steps", "settle"):
                    if r.get(k) != res.get(k):
                        raise UsageError(f"{p}: {k} {r.get(k)} differs from {args.from_results[0]}'s {res.get(k)}")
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
        journal = None
        if args.out:
            os.makedirs(args.out, exist_ok=True)
            journal = os.path.join(args.out, "episodes.jsonl")
        res = evaluate(args.checkpoint, args.tasks, args.episodes, args.seed, args.steps, args.settle,
                       args.threads, args.first_init, journal=journal)
        if args.out:
            with open(os.path.join(args.out, "results.json.tmp"), "w") as fh:
                json.dump(res, fh, indent=1)
            os.replace(os.path.join(args.out, "results.json.tmp"), os.path.join(args.out, "results.json"))
        for tid, r in res["results"].items():
            print(f"task {tid} {r['task']}: {r['successes']}/{r['episodes']} "
                  f"(init states {r['rollouts'][0]['init']}-{r['rollouts'][-1]['init']}, seed {args.seed}, "
                  f"<= {args.steps} steps)")
    if args.write_meta:
        import torch

        st = torch.load(args.checkpoint, map_location="cpu")
        st.setdefault("meta", {}).setdefault("success", {}).update({
            tid: {"successes": r["successes"], "episodes": r["episodes"],
                  "init_states": [x["init"] for x in r["rollouts"]],
                  "per_init": [[x["init"], bool(x["success"]), int(x["steps"])] for x in r["rollouts"]],
                  "per_init_columns": ["init state", "success", "policy steps"]}
            for tid, r in res["results"].items()})
        st["meta"]["success_protocol"] = res["protocol"] + f"; <= {res['steps']} steps; seed {res['seed']}"
        if args.heldout_demos:
            from . import heldout
            from .train import demo_files

            paths = demo_files(args.heldout_demos)
            near = {}
            for tid, r in res["results"].items():
                h = heldout.nearest(paths, int(tid), [x["init"] for x in r["rollouts"]])
                near[tid] = {"demos": h["demos"], "object_cm": h["object_cm"],
                             "init_to_init_cm_median": h["init_to_init_cm_median"],
                             "per_init": [[x["init"], x["object_cm"], x["arm_rad"]] for x in h["inits"]]}
            st["meta"]["heldout"] = {
                "note": "no demonstration started from a LIBERO init state (fresh placements); per evaluated init "
                        "state, the nearest demo start's largest object displacement (cm) and arm joint distance (rad)",
                "tasks": near}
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
