"""How far LIBERO's fixed init states are from the starts of the scripted demonstrations.

    python -m attnscope_recorder.libero.heldout --demos /work/data/train/demos_clean ... \\
        --tasks 7 20 30 --inits 0-49 [--json]

`libero.demos` starts every demonstration from a fresh placement (`env.seed(s); env.reset()`:
LIBERO samples the BDDL's init regions), never from one of LIBERO's 50 fixed init states
(`set_init_state`), which the evaluation uses. A fresh placement is a continuous sample, so no
demonstration starts *from* an init state; but the regions are small (the movable objects of
tasks 7, 20, 30 vary within 5 x 5 cm), so a placement can come close to one. This measures how
close: per init state, the nearest demonstration start (the demo's first state, `states[0]`,
after the 5 settle steps; the init state as LIBERO stores it, before them) by the largest
horizontal displacement of any movable object (its free joint's x, y), and the arm's joint
distance to it (radians, the largest over the 7 joints). The fixtures (cabinet, stove) are not
in MuJoCo's state: LIBERO places them in the model at `reset()`, within 1 cm regions.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Dict, List

import numpy as np

from ..errors import UsageError, command


def movable_objects(sim) -> Dict[str, int]:
    """{free joint name: its qpos address} for the movable objects (not the robot's)."""
    m = sim.model
    out = {}
    for j in range(m.njnt):
        if int(m.jnt_type[j]) == 0:  # mjJNT_FREE
            out[m.joint_id2name(j)] = int(m.jnt_qposadr[j])
    return out


def robot_joints(sim) -> List[int]:
    m = sim.model
    return [int(m.jnt_qposadr[m.joint_name2id(f"robot0_joint{i}")]) for i in range(1, 8)]


def starts(states: np.ndarray, nq: int, objs: Dict[str, int], arm: List[int]):
    """[n, objects, 2] object x, y and [n, 7] arm joints of flattened MuJoCo states [n, 1 + nq + nv]."""
    q = np.asarray(states)[:, 1:1 + nq]
    return np.stack([q[:, a:a + 2] for a in objs.values()], 1), q[:, arm]


def nearest(demo_paths: List[str], task_id: int, inits: List[int]) -> Dict:
    import h5py

    from .expert import make_env

    env, task, init_states, _ = make_env(task_id)
    try:
        sim = env.env.sim
        nq = sim.model.nq
        objs = movable_objects(sim)
        arm = robot_joints(sim)
    finally:
        env.close()
    first = []
    for p in demo_paths:
        with h5py.File(p, "r") as f:
            info = json.loads(f["data"].attrs["problem_info"])
            if info["language_instruction"] != task.language:
                continue
            for k in sorted((k for k in f["data"] if k.startswith("demo_")), key=lambda k: int(k[5:])):
                first.append(np.asarray(f[f"data/{k}/states"][0]))
    if not first:
        raise UsageError(f"no demonstrations of task {task_id} ({task.language!r}) in {demo_paths}")
    d_xy, d_arm = starts(np.stack(first), nq, objs, arm)
    i_xy, i_arm = starts(np.stack([init_states[i] for i in inits]), nq, objs, arm)
    rows = []
    for n, i in enumerate(inits):
        obj = np.linalg.norm(d_xy - i_xy[n][None], axis=-1).max(1)  # [demos]: the farthest-moved object
        j = int(np.argmin(obj))
        rows.append({"init": i, "nearest_demo": j, "object_cm": round(100 * float(obj[j]), 2),
                     "arm_rad": round(float(np.abs(d_arm[j] - i_arm[n]).max()), 4)})
    # For scale: the same distance between LIBERO's own init states, each to its nearest other.
    if len(inits) > 1:
        own = np.linalg.norm(i_xy[:, None] - i_xy[None], axis=-1).max(-1)
        np.fill_diagonal(own, np.inf)
        own_nn = own.min(1)
    else:
        own_nn = np.array([np.nan])
    obj_cm = np.array([r["object_cm"] for r in rows])
    return {"task": task.name, "task_id": task_id, "demos": len(first), "objects": list(objs),
            "inits": rows, "object_cm": {"min": float(obj_cm.min()), "median": float(np.median(obj_cm)),
                                         "max": float(obj_cm.max())},
            "init_to_init_cm_median": round(100 * float(np.median(own_nn)), 2)}


@command("python -m attnscope_recorder.libero.heldout")
def main(argv=None) -> int:
    from .expert import parse_range
    from .train import demo_files

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", nargs="+", required=True, help="demo files or directories of *_demo.hdf5")
    ap.add_argument("--tasks", nargs="+", type=int, default=[7, 20, 30])
    ap.add_argument("--inits", default="0-49")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    paths = demo_files(args.demos)
    res = [nearest(paths, t, parse_range(args.inits)) for t in args.tasks]
    if args.json:
        json.dump(res, sys.stdout, indent=1)
        print()
        return 0
    for r in res:
        o = r["object_cm"]
        close = [x["init"] for x in r["inits"] if x["object_cm"] < 0.5]
        print(f"task {r['task_id']} {r['task']}: {r['demos']} demo starts; per init state the nearest one moves an "
              f"object by {o['min']:.2f}-{o['max']:.2f} cm (median {o['median']:.2f}); LIBERO's init states are "
              f"{r['init_to_init_cm_median']:.2f} cm from each other (median nearest); under 0.5 cm: "
              f"{close if close else 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
