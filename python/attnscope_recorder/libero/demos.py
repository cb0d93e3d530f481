"""Scripted demonstrations in LIBERO's own file layout.

    python -m attnscope_recorder.libero.demos --tasks 7 20 30 --demos 50 --size 64 \\
        --out /work/data/libero_scripted

For each task, `--demos` successful episodes of the scripted expert (`libero.expert`), each
from a fresh placement of the task's objects (`env.seed(s); env.reset()`: LIBERO samples the
BDDL's init regions, as its own demonstrations were collected; LIBERO's 50 fixed init states
stay for evaluation), written as `<out>/<TASK_NAME>_demo.hdf5` in the layout LIBERO's
`scripts/create_dataset.py` writes:

    data                      attrs env_name, problem_info (JSON), macros_image_convention,
                              bddl_file_name, bddl_file_content, env_args (JSON), num_demos, total
    data/demo_<i>             attrs num_samples, model_file, init_state (+ ours, below)
        obs/agentview_rgb     uint8 [T, H, W, 3], as rendered (OpenGL order: row 0 at the bottom)
        obs/eye_in_hand_rgb   uint8 [T, H, W, 3], the same
        obs/joint_states      [T, 7]     obs/gripper_states  [T, 2]
        obs/ee_states [T, 6] (position, axis-angle)   obs/ee_pos [T, 3]   obs/ee_ori [T, 3]
        actions [T, 7]   states [T, S] (MuJoCo's flattened state before each action)
        robot_states [T, 9]   rewards uint8 [T]   dones uint8 [T] (LIBERO's: 1 at the last step)

Each observation is the one the action at the same index was taken from. Per-demo attrs added
beside LIBERO's: `placement_seed`, `expert_seed`, `first_success_step` (the index of the first
step after which LIBERO's success check holds; the expert goes on for a few steps),
`expert_phases`, `attempt`. The camera size is in `env_args` (`camera_heights`,
`camera_widths`), as LIBERO notes it.

Seeded and resumable: attempt a of task t uses placement seed `seed * 100000 + t * 1000 + a`;
each finished episode is first saved as `<out>/.parts/<TASK_NAME>/attempt_<a>.npz` (written
whole, then renamed; a failure leaves `attempt_<a>.failed`), and the HDF5 file is assembled from
the first `--demos` successful attempts in attempt order, so a killed run picks up where it
stopped and `--workers K --worker k` (one process per k, same --out) gives the same file.
Failed attempts are counted and skipped, never written.

Noise injection (`--noise POS[,ROT]`, DART: Laskey et al. 2017): the arm part of each executed
action is the expert's plus temporally correlated Gaussian noise (AR(1), coefficient
`NOISE_RHO`, stationary std POS on the three position dims and ROT, default POS, on the three
rotation dims; the gripper never), while `actions` keeps the expert's own, clean, action at the
state it was in. The demonstrations then visit states a little off the expert's path, each
labelled with the expert's correction: what a cloned policy needs once its own errors take it
there. The executed actions are kept as `executed_actions` [T, 7] beside `actions`, and the
demo's attr `action_noise` says what was added (a replay of `actions` does not reproduce
`states` then; of `executed_actions` it does). The noise is seeded by the expert seed and is
part of the parts folder's configuration.

`--noise-phases NAME[,NAME]` injects the noise only while the expert is in the named phases
(e.g. `above_handle` for task 7: the approach is perturbed, the touch-down and the grasp are the
expert's own, so the expert still succeeds where noise on every phase makes it fail, and the
demonstrations show the descent correcting a lateral error); the other steps execute the clean
action (`executed_actions` equals `actions` there).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Dict, List, Optional

import numpy as np

from ..errors import RecorderError, UsageError, command
from .render import RENDER_NOTE

CAMERAS = (("agentview_image", "agentview_rgb"), ("robot0_eye_in_hand_image", "eye_in_hand_rgb"))
NOISE_RHO = 0.7  # AR(1) coefficient of the injected action noise (its correlation over one step)


def parse_noise(spec: Optional[str]) -> Optional[tuple]:
    """'POS' or 'POS,ROT' -> (pos, rot) stds in action units, None for no noise."""
    if spec in (None, "", "0"):
        return None
    try:
        parts = [float(x) for x in str(spec).split(",")]
    except ValueError:
        raise UsageError(f"--noise {spec!r}: expected POS or POS,ROT (stds in action units, e.g. 0.15,0.1)") from None
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or any(not (0 <= x <= 1) for x in parts):
        raise UsageError(f"--noise {spec!r}: expected one or two stds in [0, 1]")
    return None if parts == [0.0, 0.0] else (parts[0], parts[1])


class ActionNoise:
    """AR(1) Gaussian noise on the arm dims of an action: n_t = rho n_{t-1} + sqrt(1 - rho^2) s e_t,
    so each dim's stationary std is s (POS on dims 0-2, ROT on 3-5; the gripper, dim 6, none)."""

    def __init__(self, pos: float, rot: float, rng: np.random.Generator, rho: float = NOISE_RHO):
        self.std = np.array([pos] * 3 + [rot] * 3)
        self.rho, self.rng = rho, rng
        self.n = self.std * rng.standard_normal(6)

    def __call__(self, a: np.ndarray) -> np.ndarray:
        out = np.array(a, dtype=np.float64)
        out[:6] = np.clip(out[:6] + self.n, -1.0, 1.0)
        self.n = self.rho * self.n + np.sqrt(1 - self.rho ** 2) * self.std * self.rng.standard_normal(6)
        return out


def _axisangle(quat: np.ndarray) -> np.ndarray:
    """robosuite's quat2axisangle (x, y, z, w)."""
    q = np.array(quat, dtype=np.float64)
    w = np.clip(q[3], -1.0, 1.0)
    den = np.sqrt(1.0 - w * w)
    if np.isclose(den, 0.0):
        return np.zeros(3)
    return q[:3] * 2.0 * np.arccos(w) / den


def env_kwargs(bddl: str, size: int) -> Dict:
    """The keyword arguments of the env the demonstrations are rendered in (LIBERO's env_args
    records them so a replay can rebuild the same env)."""
    return {
        "bddl_file_name": bddl,
        "robots": ["Panda"],
        "controller": "OSC_POSE",
        "has_renderer": False,
        "has_offscreen_renderer": True,
        "ignore_done": True,
        "use_camera_obs": True,
        "camera_depths": False,
        "camera_names": ["robot0_eye_in_hand", "agentview"],
        "reward_shaping": True,
        "control_freq": 20,
        "camera_heights": size,
        "camera_widths": size,
        "camera_segmentations": None,
        "render": RENDER_NOTE if os.environ.get("ATTNSCOPE_FULL_RENDER") != "1" else "MuJoCo offscreen, LIBERO's defaults",
    }


def record_episode(env, task_id: int, placement_seed: int, expert_seed: int, max_steps: int = 300,
                   settle: int = 5, after_success: int = 10,
                   noise: Optional[tuple] = None,
                   noise_phases: Optional[tuple] = None) -> Optional[Dict[str, np.ndarray]]:
    """One expert episode in a rendering env from a fresh placement; the arrays of a demo, or
    None when the expert did not succeed. `noise` (pos, rot): the executed arm actions get
    `ActionNoise` (seeded from the expert seed), `actions` stays the expert's; with
    `noise_phases`, only while the expert is in one of those phases."""
    from .expert import EXPERTS, OPEN

    from .render import fast_render

    env.seed(placement_seed)
    env.reset()
    fast_render(env)
    obs = None
    for _ in range(settle):
        obs, _, _, _ = env.step(np.array([0, 0, 0, 0, 0, 0, OPEN]))
    ex = EXPERTS[task_id](env, np.random.default_rng(expert_seed))
    perturb = ActionNoise(noise[0], noise[1], np.random.default_rng([expert_seed, 7919])) if noise else None
    rec: Dict[str, List] = {k: [] for k in ("agentview_rgb", "eye_in_hand_rgb", "joint_states",
                                            "gripper_states", "ee_states", "actions", "states",
                                            "robot_states", "reward", "executed_actions")}
    first = None
    for t in range(max_steps):
        rec["states"].append(env.get_sim_state().copy())
        for k, name in CAMERAS:
            rec[name].append(np.array(obs[k], dtype=np.uint8))
        rec["joint_states"].append(np.array(obs["robot0_joint_pos"]))
        rec["gripper_states"].append(np.array(obs["robot0_gripper_qpos"]))
        rec["ee_states"].append(np.r_[obs["robot0_eef_pos"], _axisangle(obs["robot0_eef_quat"])])
        rec["robot_states"].append(np.r_[obs["robot0_gripper_qpos"], obs["robot0_eef_pos"],
                                         obs["robot0_eef_quat"]])
        noisy = perturb is not None and (not noise_phases or ex.phase in noise_phases)
        a = np.array(ex.act(), dtype=np.float64)
        executed = perturb(a) if noisy else a
        obs, r, _, _ = env.step(executed)
        rec["actions"].append(a)
        rec["executed_actions"].append(executed)
        rec["reward"].append(r)
        if first is None and env.check_success():
            first = t
        if first is not None and t - first >= after_success:
            break
        if ex.finished and first is None:
            break
    if first is None:
        return None
    out = {k: np.stack(v) for k, v in rec.items() if k not in ("reward", "executed_actions")}
    if perturb is not None:
        out["executed_actions"] = np.stack(rec["executed_actions"])
        out["action_noise"] = np.array(f"AR(1) Gaussian on the executed arm actions: std {noise[0]} "
                                       f"(position), {noise[1]} (rotation), rho {NOISE_RHO}"
                                       + (f", only in the phases {', '.join(noise_phases)}" if noise_phases else "")
                                       + "; actions = the expert's clean actions")
    out["first_success_step"] = np.array(first)
    out["expert_phases"] = np.array(" ".join(ex.log))
    return out


def _save_part(path: str, arrays: Dict[str, np.ndarray]) -> None:
    tmp = path + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def assemble(path: str, parts: List[str], task, bddl: str, env_name: str, size: int,
             compression: Optional[str] = None, problem_name: str = "libero_kitchen_tabletop_manipulation",
             domain_name: str = "robosuite") -> int:
    """Writes the demo file from the parts (in order); returns the total number of steps."""
    import h5py

    problem_info = json.dumps({"problem_name": problem_name, "domain_name": domain_name,
                               "language_instruction": task.language})
    kwargs = env_kwargs(bddl, size)
    tmp = path + f".{os.getpid()}.part"
    total = 0
    with h5py.File(tmp, "w") as f:
        grp = f.create_group("data")
        grp.attrs["env_name"] = env_name
        grp.attrs["problem_info"] = problem_info
        grp.attrs["macros_image_convention"] = "opengl"
        grp.attrs["bddl_file_name"] = bddl
        with open(bddl) as b:
            grp.attrs["bddl_file_content"] = b.read()
        grp.attrs["env_args"] = json.dumps({"type": 1, "env_name": env_name,
                                            "problem_name": problem_name,
                                            "bddl_file": bddl, "env_kwargs": kwargs})
        for i, p in enumerate(parts):
            with np.load(p) as z:
                d = {k: z[k] for k in z.files}
            T = len(d["actions"])
            g = grp.create_group(f"demo_{i}")
            obs = g.create_group("obs")
            opts = dict(compression=compression) if compression else {}
            for name in ("agentview_rgb", "eye_in_hand_rgb"):
                obs.create_dataset(name, data=d[name], **opts)
            obs.create_dataset("gripper_states", data=d["gripper_states"])
            obs.create_dataset("joint_states", data=d["joint_states"])
            obs.create_dataset("ee_states", data=d["ee_states"])
            obs.create_dataset("ee_pos", data=d["ee_states"][:, :3])
            obs.create_dataset("ee_ori", data=d["ee_states"][:, 3:])
            g.create_dataset("actions", data=d["actions"])
            if "executed_actions" in d:
                g.create_dataset("executed_actions", data=d["executed_actions"])
                g.attrs["action_noise"] = str(d["action_noise"])
            g.create_dataset("states", data=d["states"])
            g.create_dataset("robot_states", data=d["robot_states"])
            done = np.zeros(T, dtype=np.uint8)
            done[-1] = 1
            g.create_dataset("rewards", data=done.copy())
            g.create_dataset("dones", data=done)
            g.attrs["num_samples"] = T
            g.attrs["model_file"] = str(d["model_file"]) if "model_file" in d else ""
            g.attrs["init_state"] = d["states"][0]
            for k in ("placement_seed", "expert_seed", "first_success_step", "attempt"):
                g.attrs[k] = int(d[k])
            g.attrs["expert_phases"] = str(d["expert_phases"])
            total += T
        grp.attrs["num_demos"] = len(parts)
        grp.attrs["total"] = total
    os.replace(tmp, path)
    return total


def _scan(parts_dir: str):
    """{attempt: path} of the successful parts and the set of failed attempts. Parts of an
    earlier version of this module (`demo_<i>.npz`, in attempt order) are renamed to
    `attempt_<a>.npz` from the attempt they record."""
    ok, failed = {}, set()
    for name in os.listdir(parts_dir):
        full = os.path.join(parts_dir, name)
        if ".tmp" in name:
            continue
        if name.startswith("demo_") and name.endswith(".npz"):
            with np.load(full) as z:
                a = int(z["attempt"])
            new = os.path.join(parts_dir, f"attempt_{a}.npz")
            os.replace(full, new)
            ok[a] = new
        elif name.startswith("attempt_") and name.endswith(".npz"):
            ok[int(name[8:-4])] = full
        elif name.startswith("attempt_") and name.endswith(".failed"):
            failed.add(int(name[8:-7]))
    return ok, failed


def _chosen(ok: Dict[int, str], failed: set, n: int) -> Optional[List[int]]:
    """The first n successful attempts in attempt order, once every attempt before the n-th
    success has been made (by any worker); None until then."""
    got = []
    a = 0
    while len(got) < n:
        if a in ok:
            got.append(a)
        elif a not in failed:
            return None
        a += 1
    return got


def collect_task(task_id: int, n_demos: int, out: str, size: int, seed: int, max_steps: int,
                 max_attempts: int, compression: Optional[str] = None, workers: int = 1,
                 worker: int = 0, log=sys.stderr, noise: Optional[tuple] = None,
                 noise_phases: Optional[tuple] = None) -> Optional[str]:
    """Collects demos for a task; with `workers` > 1 this process makes only the attempts a
    with a % workers == worker (run one process per worker on the same --out). The demo file
    is the first `n_demos` successful attempts in attempt order, whoever made them, so it is
    the same for any number of workers; the worker that completes the set writes it."""
    from .env import make_env
    from .expert import EXPERTS, expert_seed

    if task_id not in EXPERTS:
        raise UsageError(f"no scripted expert for task {task_id}: have {sorted(EXPERTS)}")
    env, task, _, bddl = make_env(task_id, render=True, size=size)
    env_name = type(env.env).__name__
    parts_dir = os.path.join(out, ".parts", task.name)
    os.makedirs(parts_dir, exist_ok=True)
    cfg_path = os.path.join(parts_dir, "config.json")
    cfg = {"size": size, "seed": seed, "max_steps": max_steps}
    if os.environ.get("ATTNSCOPE_FULL_RENDER") != "1":  # how the frames are rendered (absent: LIBERO's)
        cfg["render"] = RENDER_NOTE
    if noise:  # absent for clean demos: parts folders of before the option stay valid
        cfg["noise"] = list(noise)
        if noise_phases:
            cfg["noise_phases"] = list(noise_phases)
    if os.path.exists(cfg_path):
        with open(cfg_path) as fh:
            old = json.load(fh)
        if {k: old.get(k) for k in set(cfg) | set(old)} != {k: cfg.get(k) for k in set(cfg) | set(old)}:
            raise UsageError(f"{parts_dir} holds parts made with {old}, not {cfg}: use another --out")
    else:
        with open(cfg_path + f".{os.getpid()}.tmp", "w") as fh:
            json.dump(cfg, fh)
        os.replace(cfg_path + f".{os.getpid()}.tmp", cfg_path)
    t0 = time.time()
    made = 0
    attempt = worker
    while True:
        ok, failed = _scan(parts_dir)
        chosen = _chosen(ok, failed, n_demos)
        if chosen is not None:
            break
        # Enough successes below my next attempt: the rest is other workers' to finish.
        if sum(1 for a in ok if a < attempt) >= n_demos:
            chosen = None
            break
        while attempt in ok or attempt in failed:
            attempt += workers
        if attempt >= max_attempts:
            raise RecorderError(f"task {task_id}: {len(failed)} failures in {len(ok) + len(failed)} attempts; "
                             f"only {len(ok)} demos (raise --max-attempts)")
        ps = seed * 100000 + task_id * 1000 + attempt
        es = expert_seed(task_id, 1000 + attempt, seed)
        a0 = time.time()
        d = record_episode(env, task_id, ps, es, max_steps=max_steps, noise=noise, noise_phases=noise_phases)
        if d is None:
            with open(os.path.join(parts_dir, f"attempt_{attempt}.failed"), "w") as fh:
                fh.write(f"placement seed {ps}, expert seed {es}\n")
            print(f"[task {task_id}] attempt {attempt} (placement seed {ps}): expert FAILED, skipped",
                  file=log, flush=True)
        else:
            d.update(placement_seed=np.array(ps), expert_seed=np.array(es), attempt=np.array(attempt),
                     model_file=np.array(env.sim.model.get_xml()))
            _save_part(os.path.join(parts_dir, f"attempt_{attempt}.npz"), d)
            made += 1
            el = time.time() - t0
            have = len(ok) + 1
            left = max(0, n_demos - have) * el / made / max(1, workers)
            print(f"[task {task_id}] attempt {attempt}: {len(d['actions'])} steps, "
                  f"{time.time() - a0:.0f} s, first success at {int(d['first_success_step'])}; "
                  f"{have}/{n_demos} demos; {el / 60:.1f} min so far, ~{left / 60:.1f} min left",
                  file=log, flush=True)
        attempt += workers
    if chosen is None:
        env.close()
        print(f"[task {task_id}] worker {worker}: done; another worker completes the set", file=log, flush=True)
        return None
    path = os.path.join(out, f"{task.name}_demo.hdf5")
    ps = [ok[a] for a in chosen]
    total = assemble(path, ps, task, bddl, env_name, size, compression, env.problem_name, env.domain_name)
    env.close()
    n_failed = sum(1 for a in failed if a < chosen[-1])
    print(f"wrote {path}: {len(ps)} demos, {total} steps, {os.path.getsize(path) / 1e6:.1f} MB; "
          f"expert failures {n_failed} of {chosen[-1] + 1} attempts", file=log, flush=True)
    return path


@command("python -m attnscope_recorder.libero.demos")
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", type=int, default=[7, 20, 30])
    ap.add_argument("--demos", type=int, default=50, help="successful demos per task")
    ap.add_argument("--size", type=int, default=64, help="camera height and width")
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=300)
    ap.add_argument("--max-attempts", type=int, default=200)
    ap.add_argument("--compression", choices=["gzip", "lzf"], default=None,
                    help="compress the frames (LIBERO's files are not compressed)")
    ap.add_argument("--workers", type=int, default=1, help="processes sharing the work (one per --worker)")
    ap.add_argument("--worker", type=int, default=0, help="this process's index, 0 .. --workers - 1")
    ap.add_argument("--noise", default=None, metavar="POS[,ROT]",
                    help="DART noise on the executed arm actions (stds in action units; actions stay the expert's)")
    ap.add_argument("--noise-phases", default=None, metavar="NAME[,NAME]",
                    help="inject --noise only while the expert is in these phases (e.g. above_handle)")
    args = ap.parse_args(argv)
    noise = parse_noise(args.noise)
    phases = tuple(x for x in (args.noise_phases or "").split(",") if x) or None
    if phases and not noise:
        raise UsageError("--noise-phases needs --noise")
    if args.demos < 1 or args.size < 16:
        raise UsageError("--demos must be >= 1 and --size >= 16")
    if not 0 <= args.worker < args.workers:
        raise UsageError(f"--worker must be in 0 .. {args.workers - 1}")
    os.makedirs(args.out, exist_ok=True)
    for t in args.tasks:
        p = collect_task(t, args.demos, args.out, args.size, args.seed, args.max_steps,
                         args.max_attempts, args.compression, args.workers, args.worker, noise=noise,
                         noise_phases=phases)
        if p:
            print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
