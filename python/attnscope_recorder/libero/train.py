"""Behaviour cloning of the BAKU-architecture policy on LIBERO demonstration files.

    python -m attnscope_recorder.libero.train --demos /work/data/libero_scripted \\
        --out /work/data/train/run0 --steps 3000 --batch 32 --threads 2

Multi-task and language-conditioned as BAKU: one policy for every task in the files, each
sample conditioned on the all-MiniLM-L6-v2 embedding of its file's `language_instruction`
(`problem_info`), both cameras (`obs/agentview_rgb`, `obs/eye_in_hand_rgb`, flipped upright as
the rollouts feed them), proprio = `obs/joint_states` + `obs/gripper_states` (9 values, raw, as
the rollouts feed them). The target at step t is the chunk of the demo's next 10 actions
(`actions[t:t+10]`, the last action repeated past the end); the loss is the mean squared error
over the chunk. Images get a random shift (pad 4, random crop: DrQ's augmentation, as BAKU);
`--proprio-noise STD` adds Gaussian noise to the training batches' (standardised) proprio.
AdamW, lr `--lr` with a linear warm-up over 100 steps and a cosine decay to a tenth over
`--steps`; gradients clipped to norm 1.

Seeded (`--seed`: the init, the sampling, the augmentation) and resumable: every
`--save-every` steps `<out>/state.pt` holds the model, the optimiser, the step, the RNG states
and the loss log; a rerun with the same `--out` continues from it (the data and the arguments
must match: they are checked). Progress every `--log-every` steps on stderr: step, loss
(mean since the last line), samples per second, time left. At the end `<out>/policy.pt` is the
policy in float16 in `policies.baku_arch.save`'s format (`config`, `model`) plus `meta`: how it
was trained (data, steps, final loss, seed, wall time); `libero.evaluate` adds the success.
"""

from __future__ import annotations

import argparse
import glob
import hashlib
import json
import math
import os
import sys
import time
from typing import Dict, List, Optional

import numpy as np

from ..errors import UsageError, command

CHUNK = 10


class DemoError(UsageError, ValueError):
    """A demonstration file that cannot be trained on (the message names the file and what is wrong)."""


def describe(meta: Dict, path: str) -> str:
    """One line for an episode file's `checkpoint` attr: how the policy was trained and did."""
    parts = [f"{os.path.basename(path)}: BAKU-architecture policy trained here by behaviour cloning "
             f"(attnscope_recorder.libero.train) on {meta.get('demos')} scripted demos "
             f"({', '.join(meta.get('tasks', []))}; {meta.get('samples')} samples, "
             f"{meta.get('image_size')}x{meta.get('image_size')} frames)",
             f"{meta.get('steps')} steps of batch {meta.get('batch')}, final loss {meta.get('final_loss')}, "
             f"{meta.get('wall_minutes')} min on CPU, seed {meta.get('seed')}"]
    avg = meta.get("averaged")
    if avg:
        parts.append(f"weights averaged over {len(avg)} checkpoints of its lineage (libero.average; steps "
                     + ", ".join(str(x.get("steps")) for x in avg) + ", weights "
                     + ", ".join(f"{x.get('weight'):g}" for x in avg) + ")")
    succ = meta.get("success")
    if succ:
        parts.append("closed-loop success " + ", ".join(
            f"task {t}: {v['successes']}/{v['episodes']}" for t, v in sorted(succ.items(), key=lambda kv: int(kv[0]))))
    return "; ".join(parts)


def demo_files(spec: List[str]) -> List[str]:
    out: List[str] = []
    for s in spec:
        if os.path.isdir(s):
            out.extend(sorted(glob.glob(os.path.join(s, "*_demo.hdf5"))))
        elif os.path.isfile(s):
            out.append(s)
        else:
            raise DemoError(f"{s}: no such file or directory")
    if not out:
        raise DemoError(f"no *_demo.hdf5 files in {spec}")
    return out


def load_demos(paths: List[str], max_demos: int = 0) -> Dict:
    """Every demo of the files, concatenated: frames upright, proprio, action chunks, the task
    index of each sample and the instruction of each task."""
    import h5py

    av, eh, prop, chunks, task_of, instr, names, demo_lens = [], [], [], [], [], [], [], []
    demo_of, demo_file = [], []
    for fi, path in enumerate(paths):
        with h5py.File(path, "r") as f:
            if "data" not in f:
                raise DemoError(f"{path}: no 'data' group (not a LIBERO demonstration file)")
            data = f["data"]
            try:
                info = json.loads(data.attrs["problem_info"])
                lang = info["language_instruction"]
            except (KeyError, ValueError) as e:
                raise DemoError(f"{path}: attr 'problem_info' of 'data' is not JSON with "
                                f"'language_instruction' ({e})") from None
            # Files of the same instruction (e.g. clean and noise-injected demos of one task) are
            # one task: one embedding, one task index.
            if lang not in instr:
                instr.append(lang)
                names.append(os.path.basename(path).replace("_demo.hdf5", ""))
            ti = instr.index(lang)
            demos = sorted((k for k in data if k.startswith("demo_")), key=lambda k: int(k[5:]))
            if max_demos:
                demos = demos[:max_demos]
            if not demos:
                raise DemoError(f"{path}: no data/demo_<i> groups")
            for k in demos:
                g = data[k]
                for need in ("obs/agentview_rgb", "obs/eye_in_hand_rgb", "obs/joint_states",
                             "obs/gripper_states", "actions"):
                    if need not in g:
                        raise DemoError(f"{path}: dataset 'data/{k}/{need}' is missing")
                a = np.asarray(g["actions"], dtype=np.float32)
                T = len(a)
                if a.ndim != 2 or a.shape[1] != 7:
                    raise DemoError(f"{path}: 'data/{k}/actions' is {a.shape}, expected [T, 7]")
                conv = data.attrs.get("macros_image_convention", "opengl")
                flip = (lambda x: x[:, ::-1]) if conv != "opencv" else (lambda x: x)
                x1 = flip(np.asarray(g["obs/agentview_rgb"]))
                x2 = flip(np.asarray(g["obs/eye_in_hand_rgb"]))
                p = np.concatenate([g["obs/joint_states"], g["obs/gripper_states"]], 1).astype(np.float32)
                for nm, arr in (("agentview_rgb", x1), ("eye_in_hand_rgb", x2), ("proprio", p)):
                    if len(arr) != T:
                        raise DemoError(f"{path}: data/{k}: {nm} has {len(arr)} steps, actions {T}")
                idx = np.minimum(np.arange(T)[:, None] + np.arange(CHUNK)[None], T - 1)
                av.append(np.ascontiguousarray(x1))
                eh.append(np.ascontiguousarray(x2))
                prop.append(p)
                chunks.append(a[idx])
                task_of.append(np.full(T, ti, dtype=np.int64))
                demo_of.append(np.full(T, len(demo_lens), dtype=np.int64))
                demo_file.append(fi)
                demo_lens.append(T)
    sizes = {x.shape[1:] for x in av + eh}
    if len(sizes) != 1:
        raise DemoError(f"frames of different sizes in {paths}: {sorted(sizes)}")
    return dict(agentview=np.concatenate(av), eye_in_hand=np.concatenate(eh),
                proprio=np.concatenate(prop), chunks=np.concatenate(chunks),
                task=np.concatenate(task_of), instructions=instr, task_names=names,
                demo=np.concatenate(demo_of), demo_file=np.asarray(demo_file, dtype=np.int64),
                demo_lens=demo_lens, image_size=int(av[0].shape[1]))


def random_shift(x, pad: int, gen):
    """DrQ's random shift: replicate-pad by `pad`, crop back at a random offset (per sample)."""
    import torch
    import torch.nn.functional as F

    n, c, h, w = x.shape
    xp = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    ox = torch.randint(0, 2 * pad + 1, (n,), generator=gen)
    oy = torch.randint(0, 2 * pad + 1, (n,), generator=gen)
    rows = (oy[:, None] + torch.arange(h)[None])  # [n, h]
    cols = (ox[:, None] + torch.arange(w)[None])  # [n, w]
    idx_r = rows[:, None, :, None].expand(n, c, h, w + 2 * pad)
    xp = torch.gather(xp, 2, idx_r)
    idx_c = cols[:, None, None, :].expand(n, c, h, w)
    return torch.gather(xp, 3, idx_c)


def fingerprint(paths: List[str]) -> str:
    h = hashlib.sha1()
    for p in paths:
        st = os.stat(p)
        h.update(f"{os.path.basename(p)}:{st.st_size}".encode())
    return h.hexdigest()[:12]


def proprio_stats(proprio: np.ndarray) -> Dict[str, np.ndarray]:
    """Per-dimension mean and std of the training proprio (std floored at 1e-3: the gripper
    fingers move a few centimetres, the joints a radian)."""
    return {"mean": proprio.mean(0).astype(np.float32),
            "std": np.maximum(proprio.std(0), 1e-3).astype(np.float32)}


def export_state(policy, norm: Optional[Dict[str, np.ndarray]]) -> Dict:
    """The policy's state dict as `policies.baku_arch.build` loads it: float16, with the proprio
    normalisation the training used folded into the first proprio layer (kept in float32), so
    the policy takes raw proprio as the rollouts feed it: W' = W / std, b' = b - W (mean / std)."""
    import torch

    sd = {k: v.detach().clone() for k, v in policy.state_dict().items()}
    first = "proprio_proj.0"
    if norm is not None:
        w, b = sd[first + ".weight"].double(), sd[first + ".bias"].double()
        mean = torch.from_numpy(norm["mean"]).double()
        std = torch.from_numpy(norm["std"]).double()
        sd[first + ".weight"] = (w / std[None]).float()
        sd[first + ".bias"] = (b - w @ (mean / std)).float()
    return {k: (v.contiguous().half() if v.is_floating_point() and not k.startswith(first) else v.contiguous())
            for k, v in sd.items()}


def lr_at(s: int, lr: float, steps: int, warmup: int, schedule: str, decay_start: int) -> float:
    """Linear warm-up over `warmup` steps, then `cosine`: a cosine from lr to lr/10 over the rest
    of `steps`; or `wsd` (warm-up, stable, decay): lr until `decay_start`, then a cosine to lr/10
    at `steps`. WSD lets a run of unknown length go on at a constant rate and be branched into a
    decay from any saved state."""
    if s < warmup:
        return lr * (s + 1) / warmup
    a = warmup if schedule == "cosine" else max(warmup, decay_start)
    if s < a:
        return lr
    p = (s - a) / max(1, steps - a)
    return lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


# Arguments that may change when a run resumes: how it is run and logged, and the schedule's
# future (the schedule of every segment is kept in the state's `segments`).
RESUMABLE_ARGS = ("threads", "log_every", "save_every", "out", "until_step", "steps", "decay_start",
                  "snapshot_every", "val_every", "pause_file")


@command("python -m attnscope_recorder.libero.train")
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", nargs="+", required=True, help="demo files or directories of *_demo.hdf5")
    ap.add_argument("--out", required=True)
    ap.add_argument("--steps", type=int, default=3000, help="the schedule's length (may change on resume)")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--weight-decay", type=float, default=1e-4)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--schedule", choices=["cosine", "wsd"], default="cosine")
    ap.add_argument("--decay-start", type=int, default=0,
                    help="wsd: the step the decay to lr/10 starts (0: 80%% of --steps); may change on resume")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-demos", type=int, default=0, help="per file (0: all)")
    ap.add_argument("--val-demos", type=int, default=0,
                    help="per file, the last K demos held out for a validation loss (no augmentation)")
    ap.add_argument("--val-every", type=int, default=500)
    ap.add_argument("--pad", type=int, default=4, help="random-shift augmentation (0: none)")
    ap.add_argument("--proprio-norm", action=argparse.BooleanOptionalAction, default=True,
                    help="train on proprio standardised by the data's mean and std (folded into the saved policy)")
    ap.add_argument("--proprio-noise", type=float, default=0.0, metavar="STD",
                    help="Gaussian noise of this std added to the training batches' proprio (in standardised units "
                         "with --proprio-norm), so the policy cannot place the arm from proprio alone (0: none)")
    ap.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=False,
                    help="convolutions in channels-last memory format (measured here: no faster)")
    ap.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=False,
                    help="the forward pass under CPU autocast to bfloat16 (weights, optimiser and loss in float32)")
    ap.add_argument("--save-every", type=int, default=100)
    ap.add_argument("--snapshot-every", type=int, default=0,
                    help="also write <out>/snapshots/policy_step<N>.pt every N steps (0: never)")
    ap.add_argument("--log-every", type=int, default=20)
    ap.add_argument("--until-step", type=int, default=0,
                    help="stop at this step (0: --steps) and write policy.pt there; the schedule stays --steps'")
    ap.add_argument("--init-from", default=None, metavar="STATE",
                    help="start from another run's state.pt: its weights, optimiser, step, proprio normalisation "
                         "and loss log go on (e.g. with more demonstrations); recorded in the meta's lineage")
    ap.add_argument("--pause-file", default=None,
                    help="while this file exists the run saves its state and waits, the time not counted "
                         "(default: <out>/PAUSE)")
    args = ap.parse_args(argv)
    if not (args.proprio_noise >= 0 and math.isfinite(args.proprio_noise)):
        raise UsageError(f"--proprio-noise {args.proprio_noise}: expected a std >= 0")
    if args.schedule == "wsd" and not args.decay_start:
        args.decay_start = int(0.8 * args.steps)
    pause_file = args.pause_file or os.path.join(args.out, "PAUSE")

    import torch

    from ..encoders.minilm import MiniLM
    from ..policies import baku_arch as baku

    torch.set_num_threads(args.threads)
    if args.bf16 and int(str(torch.__version__).split(".")[0]) < 2:
        raise DemoError(f"--bf16 needs torch 2 (torch {torch.__version__}'s CPU autocast feeds group_norm "
                        "bfloat16 inputs with float32 weights and fails)")
    paths = demo_files(args.demos)
    t_load = time.time()
    D = load_demos(paths, args.max_demos)
    n_all = len(D["chunks"])
    val_demo = np.zeros(len(D["demo_lens"]), dtype=bool)
    if args.val_demos:
        for fi in range(len(paths)):
            ids = np.flatnonzero(D["demo_file"] == fi)
            if len(ids) <= args.val_demos:
                raise DemoError(f"{paths[fi]}: {len(ids)} demos, cannot hold out {args.val_demos} for validation")
            val_demo[ids[-args.val_demos:]] = True
    is_val = val_demo[D["demo"]]
    train_idx = np.flatnonzero(~is_val)
    val_idx = np.flatnonzero(is_val)
    n = len(train_idx)
    print(f"loaded {len(paths)} files, {len(D['demo_lens'])} demos, {n_all} samples "
          f"({n} for training, {len(val_idx)} of {int(val_demo.sum())} held-out demos for validation), "
          f"{D['image_size']}x{D['image_size']} frames in {time.time() - t_load:.0f} s: "
          + ", ".join(f"{nm} ({int((D['task'][train_idx] == i).sum())} samples)" for i, nm in enumerate(D["task_names"])),
          file=sys.stderr, flush=True)
    lm = MiniLM()
    lang = torch.from_numpy(np.stack([np.asarray(lm(s), dtype=np.float32).reshape(-1) for s in D["instructions"]]))
    norm = proprio_stats(D["proprio"][train_idx]) if args.proprio_norm else None

    os.makedirs(args.out, exist_ok=True)
    state_path = os.path.join(args.out, "state.pt")
    if args.init_from and not os.path.exists(state_path) and not os.path.isfile(args.init_from):
        raise DemoError(f"--init-from {args.init_from}: no such file")
    run_args = {k: v for k, v in vars(args).items() if k not in RESUMABLE_ARGS}
    if not args.proprio_noise:  # absent when off: runs of before the option resume
        run_args.pop("proprio_noise")
    run_args["demos"] = [os.path.abspath(p) for p in paths]
    run_args["data"] = fingerprint(paths)
    run_args["init_from"] = os.path.abspath(args.init_from) if args.init_from else None
    segment = {"steps": args.steps, "schedule": args.schedule, "decay_start": args.decay_start}

    torch.manual_seed(args.seed)
    policy = baku.BAKUPolicy(image_size=D["image_size"])
    fmt = torch.channels_last if args.channels_last else torch.contiguous_format
    policy = policy.to(memory_format=fmt)
    opt = torch.optim.AdamW(policy.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    gen = torch.Generator().manual_seed(args.seed + 1)
    rng = np.random.default_rng(args.seed + 2)
    step, log, val_log, wall, segments, paused, lineage = 0, [], [], 0.0, [], 0.0, []
    if not os.path.exists(state_path) and args.init_from:
        # A new run from another's state: the weights and the optimiser go on, on this run's data.
        st = torch.load(args.init_from, map_location="cpu")
        policy.load_state_dict(st["model"])
        opt.load_state_dict(st["opt"])
        step, log, wall, segments = st["step"], list(st["log"]), st["wall"], list(st.get("segments", []))
        if (st.get("norm") is None) != (norm is None):
            raise DemoError(f"--init-from {args.init_from}: its run {'did not standardise' if st.get('norm') is None else 'standardised'} "
                            f"the proprio; use the same --proprio-norm")
        if st.get("norm") is not None:
            norm = {k: np.asarray(v, dtype=np.float32) for k, v in st["norm"].items()}  # what its weights expect
        lineage = list(st.get("lineage", [])) + [{
            "from": os.path.abspath(args.init_from), "at_step": int(st["step"]),
            "data": [os.path.basename(p) for p in st["args"]["demos"]], "data_dirs": sorted({os.path.dirname(p) for p in st["args"]["demos"]}),
            "batch": st["args"].get("batch"), "lr": st["args"].get("lr")}]
        print(f"started from {args.init_from} at its step {step}", file=sys.stderr, flush=True)
    elif os.path.exists(state_path):
        st = torch.load(state_path, map_location="cpu")
        if st["args"] != run_args:
            keys = set(run_args) | set(st["args"])
            diff = {k: (st["args"].get(k), run_args.get(k)) for k in keys if st["args"].get(k) != run_args.get(k)}
            raise DemoError(f"{state_path} was made with other arguments or data {diff}: use another --out")
        policy.load_state_dict(st["model"])
        opt.load_state_dict(st["opt"])
        if st.get("norm") is not None:
            norm = {k: np.asarray(v, dtype=np.float32) for k, v in st["norm"].items()}
        lineage = list(st.get("lineage", []))
        gen.set_state(st["gen"])
        rng.bit_generator.state = st["rng"]
        torch.set_rng_state(st["torch_rng"])
        step, log, wall = st["step"], st["log"], st["wall"]
        val_log, segments, paused = st.get("val_log", []), st.get("segments", []), st.get("paused", 0.0)
        print(f"resumed from {state_path} at step {step}", file=sys.stderr, flush=True)
    if not segments or {k: segments[-1][k] for k in segment} != segment:
        segments.append(dict(segment, from_step=step))

    def lr(s):
        return lr_at(s, args.lr, args.steps, args.warmup, args.schedule, args.decay_start)

    def save_state():
        tmp = state_path + ".tmp"
        torch.save({"args": run_args, "model": policy.state_dict(), "opt": opt.state_dict(),
                    "gen": gen.get_state(), "rng": rng.bit_generator.state,
                    "torch_rng": torch.get_rng_state(), "step": step, "log": log, "val_log": val_log,
                    "wall": wall, "segments": segments, "paused": paused, "lineage": lineage,
                    "norm": ({k: v.tolist() for k, v in norm.items()} if norm is not None else None)}, tmp)
        os.replace(tmp, state_path)

    av = torch.from_numpy(D["agentview"])  # [N, H, W, 3] uint8, upright
    eh = torch.from_numpy(D["eye_in_hand"])
    prop = torch.from_numpy(D["proprio"])
    if norm is not None:
        prop = (prop - torch.from_numpy(norm["mean"])) / torch.from_numpy(norm["std"])
    chunks = torch.from_numpy(D["chunks"])
    task = torch.from_numpy(D["task"])
    train_t = torch.from_numpy(train_idx)

    def img(x, idx, augment=True):
        b = x[idx].permute(0, 3, 1, 2).float().div_(255.0)
        if augment and args.pad:
            b = random_shift(b, args.pad, gen)
        return b.contiguous(memory_format=fmt)

    def validate() -> float:
        policy.eval()
        tot, cnt = 0.0, 0
        with torch.no_grad():
            for i in range(0, len(val_idx), 64):
                idx = torch.from_numpy(val_idx[i:i + 64])
                out = policy(lang[task[idx]], img(av, idx, False), img(eh, idx, False), prop[idx])
                tot += float(torch.nn.functional.mse_loss(out["action_chunk"], chunks[idx], reduction="sum"))
                cnt += out["action_chunk"].numel()
        policy.train()
        return tot / max(1, cnt)

    def meta_now(final_loss: float) -> Dict:
        demo_task = np.zeros(len(val_demo), dtype=np.int64)
        demo_task[D["demo"]] = D["task"]
        per_task = {nm: {"instruction": D["instructions"][i], "samples": int((D["task"][train_idx] == i).sum()),
                         "demos": int(((demo_task == i) & ~val_demo).sum())}
                    for i, nm in enumerate(D["task_names"])}
        files = []
        for fi, pth in enumerate(paths):
            ids = np.flatnonzero(D["demo_file"] == fi)
            files.append({"file": os.path.basename(pth), "dir": os.path.dirname(os.path.abspath(pth)),
                          "demos": int((~val_demo[ids]).sum()), "held_out": int(val_demo[ids].sum())})
        thin = log[:: max(1, len(log) // 100)]
        if log and thin[-1] is not log[-1]:
            thin = thin + [log[-1]]
        return {
            "trained": "behaviour cloning (MSE on 10-step action chunks) with attnscope_recorder.libero.train",
            "data": [os.path.basename(p) for p in paths], "data_files": files,
            "data_dir": os.path.dirname(os.path.abspath(paths[0])),
            "demos": int((~val_demo).sum()), "held_out_demos": int(val_demo.sum()), "samples": n,
            "image_size": D["image_size"], "tasks": D["task_names"], "instructions": D["instructions"],
            "per_task": per_task,
            "steps": step, "planned_steps": args.steps, "epochs": round(step * args.batch / n, 2),
            "batch": args.batch, "lr": args.lr, "weight_decay": args.weight_decay, "warmup": args.warmup,
            "schedule": segments, "lineage": lineage, "seed": args.seed, "augment": (f"random shift {args.pad}" if args.pad else "none")
            + (f"; proprio + N(0, {args.proprio_noise}^2)" if args.proprio_noise else ""),
            "proprio_norm": ({"mean": [round(float(x), 5) for x in norm["mean"]],
                              "std": [round(float(x), 5) for x in norm["std"]],
                              "note": "folded into proprio_proj.0: the policy takes raw proprio"} if norm else None),
            "final_loss": round(final_loss, 5), "final_loss_is": "mean training loss over the last 100 steps",
            "precision": "bfloat16 autocast (forward), float32 weights" if args.bf16 else "float32",
            "loss_log": [[int(x[0]), round(float(x[1]), 5), round(float(x[2]) / 60, 1)] for x in thin],
            "loss_log_columns": ["step", "train loss (mean since the previous entry)", "wall minutes"],
            "val_log": [[int(a), round(float(b), 5)] for a, b in val_log],
            "wall_minutes": round(wall / 60, 1), "paused_minutes": round(paused / 60, 1), "threads": args.threads,
            "torch": str(torch.__version__),
            "command": "python -m attnscope_recorder.libero.train " + " ".join(sys.argv[1:] if argv is None else argv),
        }

    def write_policy(path: str, final_loss: float) -> None:
        was = policy.training
        policy.eval()
        blob = {"config": policy.config, "model": export_state(policy, norm), "meta": meta_now(final_loss)}
        policy.train(was)
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        torch.save(blob, path + ".tmp")
        os.replace(path + ".tmp", path)

    def recent_loss() -> float:
        """The mean training loss over the last 100 steps (of the log's entries)."""
        if not log:
            return float("nan")
        last = [x for x in log if x[0] > log[-1][0] - 100] or log[-1:]
        return float(np.mean([x[1] for x in last]))

    policy.train()
    t0, seen, acc, acc_n = time.time(), 0, 0.0, 0
    wall0 = wall
    stop = min(args.steps, args.until_step) if args.until_step else args.steps
    if val_idx.size and not val_log:
        val_log.append([step, validate()])
    while step < stop:
        if os.path.exists(pause_file):
            save_state()
            print(f"paused at step {step} ({pause_file} exists)", file=sys.stderr, flush=True)
            p0 = time.time()
            while os.path.exists(pause_file):
                time.sleep(5)
            paused += time.time() - p0
            t0 += time.time() - p0
            print(f"resumed at step {step} after {(time.time() - p0) / 60:.1f} min", file=sys.stderr, flush=True)
        idx = train_t[torch.from_numpy(rng.integers(0, n, args.batch))]
        for g in opt.param_groups:
            g["lr"] = lr(step)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
            pb = prop[idx]
            if args.proprio_noise:
                pb = pb + args.proprio_noise * torch.randn(pb.shape, generator=gen)
            out = policy(lang[task[idx]], img(av, idx), img(eh, idx), pb)
        loss = torch.nn.functional.mse_loss(out["action_chunk"].float(), chunks[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        step += 1
        seen += args.batch
        acc += loss.item()
        acc_n += 1
        wall = wall0 + time.time() - t0
        if step % args.log_every == 0 or step == stop:
            el = time.time() - t0
            sps = seen / max(el, 1e-9)
            left = (stop - step) * args.batch / sps
            log.append([step, acc / acc_n, round(wall, 1)])
            print(f"step {step}/{args.steps}  loss {acc / acc_n:.4f}  lr {lr(step - 1):.2e}  "
                  f"{sps:.1f} samples/s  epoch {step * args.batch / n:.2f}  "
                  f"{wall / 60:.1f} min, ~{left / 60:.1f} min left", file=sys.stderr, flush=True)
            acc, acc_n = 0.0, 0
        if val_idx.size and (step % args.val_every == 0 or step == stop):
            val_log.append([step, validate()])
            print(f"step {step}  validation loss {val_log[-1][1]:.4f} ({len(val_idx)} held-out samples)",
                  file=sys.stderr, flush=True)
        if step % args.save_every == 0 or step == stop:
            save_state()
        if args.snapshot_every and step % args.snapshot_every == 0:
            snap = os.path.join(args.out, "snapshots", f"policy_step{step}.pt")
            write_policy(snap, recent_loss())
            print(f"snapshot {snap}", file=sys.stderr, flush=True)

    final = recent_loss()
    path = os.path.join(args.out, "policy.pt")
    write_policy(path, final)
    print(f"wrote {path} ({os.path.getsize(path) / 1e6:.1f} MB): final loss {final:.4f}, "
          f"{wall / 60:.1f} min", file=sys.stderr, flush=True)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
