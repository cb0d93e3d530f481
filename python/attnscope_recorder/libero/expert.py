"""Scripted experts for LIBERO-90 kitchen tasks, from the simulator's privileged state.

Each expert reads object, site and joint poses straight from MuJoCo (`env.sim`) and drives the
Panda through LIBERO's own controller (OSC_POSE, delta actions in [-1, 1]: 1 = 5 cm of
position, 0.5 rad of orientation per step, gripper -1 open / +1 closed) along waypoints: a
phase is a target for the gripper site (the point between the fingertips), a target
orientation, a gripper command and a condition that ends it. Positions are servoed with a
proportional law clipped to the action box, the orientation is held (or turned) with the
axis-angle error.

Tasks (LIBERO-90 ids):

- 7 KITCHEN_SCENE1_open_the_top_drawer_of_the_cabinet: grasp the top drawer's handle from above
  (fingers closing along the bar, on its standoffs), pull it out along the drawer's slide axis past LIBERO's open
  threshold (qpos < -0.14), release.
- 20 KITCHEN_SCENE3_turn_on_the_stove: the closed gripper comes down beside the knob's pointer
  and sweeps it round the knob's axis (counter-clockwise seen from above) past LIBERO's turn-on
  threshold (0.5 rad).
- 30 KITCHEN_SCENE5_put_the_black_bowl_on_the_plate: grasp the bowl's rim on the side nearest
  a free approach, lift, carry over the plate, lower, release, retreat.

`run_episode(env, task_id, init_state, ...)` plays one episode without rendering and returns
the flattened MuJoCo states (before each action), the actions, the rewards and whether LIBERO's
own success check (`env.check_success()`) held. `python -m attnscope_recorder.libero.expert
--tasks 7 20 30 --inits 0-19` measures the success rate over LIBERO's init states.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional

import numpy as np

from ..errors import UsageError, command
from .env import make_env  # the experts' env (no renderer): make_env(task_id)

POS_SCALE = 0.05  # m per unit of action (robosuite's OSC_POSE output_max)
ROT_SCALE = 0.5  # rad per unit of action
OPEN, CLOSE = -1.0, 1.0


# ---------------------------------------------------------------------------------------------
# rotations (quaternions are robosuite's x, y, z, w)


def quat2mat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Axis-angle (world frame) of the rotation taking `current` to `target` (3x3 matrices)."""
    r = target @ current.T
    cos = np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)
    ang = np.arccos(cos)
    if ang < 1e-6:
        return np.zeros(3)
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    n = np.linalg.norm(v)
    if n < 1e-9:  # 180 degrees: any axis from the symmetric part
        w, vecs = np.linalg.eigh((r + np.eye(3)) / 2)
        return vecs[:, -1] * ang
    return v / n * ang


# The gripper pointing straight down, fingers closing along world y (robosuite's Panda at rest).
DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def down_yaw(yaw: float) -> np.ndarray:
    """Pointing down, turned by `yaw` about world z (fingers closing along rotz(yaw) @ y)."""
    return rotz(yaw) @ DOWN


# ---------------------------------------------------------------------------------------------
# the waypoint machine


@dataclass
class Phase:
    name: str
    target: Callable[["Expert"], np.ndarray]  # gripper-site position goal, world frame
    gripper: float = OPEN
    ori: Optional[Callable[["Expert"], np.ndarray]] = None  # None: keep the expert's `ori`
    tol: float = 0.01  # m: the phase ends when the site is this close to its target...
    min_steps: int = 0  # ...and at least this many steps have passed
    max_steps: int = 60  # ...or after this many steps in any case
    speed: float = 1.0  # cap on the position action's norm
    gain: float = 1.0
    done: Optional[Callable[["Expert"], bool]] = None  # an extra way to end it
    stall: bool = False  # also end it when the site has stopped (moved < 2 mm in 4 steps)


class Expert:
    """Runs its phases in order; `act(obs)` gives the next action, `finished` when all ran."""

    task_id: int = -1

    def __init__(self, env, rng: np.random.Generator):
        self.env = env
        self.sim = env.sim
        self.rng = rng
        self.ori = DOWN.copy()
        self.phases: List[Phase] = []
        self.i = 0
        self.k = 0
        self.log: List[str] = []
        self.memo: Dict[str, np.ndarray] = {}
        self.trail: List[np.ndarray] = []

    # privileged state --------------------------------------------------------------------
    def body_pos(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.body_xpos[self.sim.model.body_name2id(name)])

    def body_mat(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.body_xmat[self.sim.model.body_name2id(name)]).reshape(3, 3)

    def geom_pos(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.geom_xpos[self.sim.model.geom_name2id(name)])

    def geom_mat(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.geom_xmat[self.sim.model.geom_name2id(name)]).reshape(3, 3)

    def site_pos(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self.sim.model.site_name2id(name)])

    def qpos(self, joint: str) -> float:
        m = self.sim.model
        return float(self.sim.data.qpos[m.jnt_qposadr[m.joint_name2id(joint)]])

    def eef(self) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self.sim.model.site_name2id("gripper0_grip_site")])

    def eef_mat(self) -> np.ndarray:
        """The hand's orientation (the grip site's frame is the hand's turned 90 degrees about
        z; the hand's y axis is the one the fingers close along, world y at rest)."""
        return self.body_mat("robot0_right_hand")

    def obstacles(self, exclude=(), above: float = -np.inf) -> List[np.ndarray]:
        """World AABBs ([2, 3]: min, max) of the collision geoms of every body whose name starts
        with none of `exclude` and whose top is above `above` (the table and the floor are
        left out)."""
        m, d = self.sim.model, self.sim.data
        out = []
        for g in range(m.ngeom):
            if not m.geom_contype[g] and not m.geom_conaffinity[g]:
                continue
            body = m.body_id2name(m.geom_bodyid[g]) or ""
            if body in ("world", "table") or any(body.startswith(x) for x in exclude):
                continue
            R = np.array(d.geom_xmat[g]).reshape(3, 3)
            size = np.array(m.geom_size[g])
            ext = np.abs(R) @ size if m.geom_type[g] == 6 else np.full(3, m.geom_rbound[g])
            c = np.array(d.geom_xpos[g])
            if c[2] + ext[2] > above:
                out.append(np.stack([c - ext, c + ext]))
        return out

    @staticmethod
    def clearance(xy: np.ndarray, boxes: List[np.ndarray]) -> float:
        """Horizontal distance from a point to the nearest box."""
        best = np.inf
        for b in boxes:
            dx = np.maximum(np.maximum(b[0, :2] - xy, xy - b[1, :2]), 0.0)
            best = min(best, float(np.linalg.norm(dx)))
        return best

    def _nearest(self, ori: np.ndarray) -> np.ndarray:
        """Of the two grasps 180 degrees apart about z, the one nearer the current wrist."""
        alt = rotz(np.pi) @ ori
        cur = self.eef_mat()
        return ori if np.linalg.norm(rot_error(ori, cur)) <= np.linalg.norm(rot_error(alt, cur)) else alt

    # the loop ----------------------------------------------------------------------------
    @property
    def finished(self) -> bool:
        return self.i >= len(self.phases)

    @property
    def phase(self) -> str:
        return self.phases[self.i].name if not self.finished else "done"

    def act(self) -> np.ndarray:
        if self.finished:
            return np.array([0, 0, 0, 0, 0, 0, self.phases[-1].gripper if self.phases else OPEN])
        ph = self.phases[self.i]
        key = f"{self.i}:{ph.name}"
        if key not in self.memo:  # targets are fixed when a phase begins
            self.memo[key] = np.asarray(ph.target(self), dtype=np.float64)
        goal = self.memo[key]
        err = goal - self.eef()
        a = np.zeros(7)
        dp = ph.gain * err / POS_SCALE
        n = np.linalg.norm(dp)
        if n > ph.speed:
            dp *= ph.speed / n
        a[:3] = dp
        ori = ph.ori(self) if ph.ori is not None else self.ori
        a[3:6] = np.clip(rot_error(ori, self.eef_mat()) / ROT_SCALE, -1, 1)
        a[6] = ph.gripper
        self.k += 1
        self.trail.append(self.eef())
        reached = np.linalg.norm(err) < ph.tol and self.k >= ph.min_steps
        stalled = (ph.stall and self.k >= 8
                   and np.linalg.norm(self.trail[-1] - self.trail[-5]) < 0.002)
        if reached or stalled or self.k >= ph.max_steps or (ph.done is not None and ph.done(self)):
            self.log.append(f"{ph.name}:{self.k}{'' if reached else '~' if stalled else '!'}")
            self.i += 1
            self.k = 0
            self.trail = []
        return np.clip(a, -1, 1)


class OpenTopDrawer(Expert):
    """Task 7. The handle bar (geom g18 of the cabinet's top drawer) runs across the drawer;
    its slide joint `top_level` opens towards negative qpos, the handle moving along the
    joint's world axis times -1."""

    task_id = 7
    HANDLE = "wooden_cabinet_1_g18"
    JOINT = "wooden_cabinet_1_top_level"

    def __init__(self, env, rng):
        super().__init__(env, rng)
        m, d = self.sim.model, self.sim.data
        j = m.joint_name2id(self.JOINT)
        self.pull = -np.array(d.xaxis[j])  # direction the handle moves as the drawer opens
        # The bar's long axis: the handle geom's local axis of largest half-size.
        g = m.geom_name2id(self.HANDLE)
        hmat = self.geom_mat(self.HANDLE)
        bar = hmat[:, int(np.argmax(m.geom_size[g]))]
        # Fingers close along the bar: open, they come down outside the bar's two standoffs
        # and close on them (the gap behind the bar is too narrow for a finger).
        yaw = np.arctan2(bar[1], bar[0]) + np.pi / 2
        self.ori = self._nearest(down_yaw(yaw))
        jitter = rng.uniform(-0.01, 0.01)
        above = 0.10 + rng.uniform(-0.02, 0.02)
        h = lambda e: e.geom_pos(self.HANDLE)  # noqa: E731
        lateral = np.cross([0, 0, 1.0], self.pull)
        self.phases = [
            Phase("above_handle", lambda e: h(e) + [0, 0, above] + jitter * lateral + 0.005 * self.pull,
                  OPEN, tol=0.015, max_steps=60),
            Phase("down_to_handle", lambda e: h(e) + [0, 0, -0.005] + 0.005 * self.pull,
                  OPEN, tol=0.008, max_steps=40, speed=0.6),  # pressing on settles the fingers
            Phase("grasp", lambda e: h(e) + [0, 0, -0.005] + 0.005 * self.pull, CLOSE, min_steps=10,
                  tol=1.0, max_steps=10),
            Phase("pull", lambda e: h(e) + 0.20 * self.pull + [0, 0, -0.005], CLOSE, tol=0.01,
                  max_steps=70, speed=0.5,
                  done=lambda e: e.qpos(self.JOINT) < -0.152),
            Phase("release", lambda e: e.eef(), OPEN, tol=1.0, min_steps=6, max_steps=6),
            Phase("retreat", lambda e: e.eef() + [0, 0, 0.08] + 0.03 * self.pull, OPEN, tol=0.02,
                  max_steps=30),
        ]


class TurnOnStove(Expert):
    """Task 20. The knob turns about the `button` hinge (world z up); LIBERO calls the stove on
    at qpos >= 0.5 rad. The knob's ridge (geom g19, its longest local axis horizontal) is
    grasped from above at the hinge axis, fingers closing across it, and the wrist turns
    counter-clockwise seen from above until the knob is past the threshold."""

    task_id = 20
    JOINT = "flat_stove_1_button"
    RIDGE = "flat_stove_1_g19"
    RIDGE_PARTS = ("flat_stove_1_g19", "flat_stove_1_g20", "flat_stove_1_g21", "flat_stove_1_g22")

    def __init__(self, env, rng):
        super().__init__(env, rng)
        m, d = self.sim.model, self.sim.data
        j = m.joint_name2id(self.JOINT)
        self.axis_pt = np.array(d.xanchor[j])
        g = m.geom_name2id(self.RIDGE)
        R = self.geom_mat(self.RIDGE)
        ext = np.abs(R) * m.geom_size[g]  # [world axis, local axis]
        horiz = [k for k in range(3) if ext[2, k] < max(ext[0, k], ext[1, k])]
        long_ax = R[:, max(horiz, key=lambda k: m.geom_size[g][k])]
        phi = np.arctan2(long_ax[1], long_ax[0])
        self.ori = self._nearest(down_yaw(phi + np.pi))
        top = max(self.geom_pos(n)[2] + float(np.abs(self.geom_mat(n)[2]) @ m.geom_size[m.geom_name2id(n)])
                  for n in self.RIDGE_PARTS)
        grip_z = top - 0.022 + rng.uniform(-0.003, 0.003)
        self.turn = 1.0 + rng.uniform(0.0, 0.2)
        xy = self.axis_pt[:2] + rng.uniform(-0.004, 0.004, 2)
        at = lambda dz: (lambda e: np.r_[xy, grip_z + dz])  # noqa: E731
        twisted = rotz(self.turn) @ self.ori
        self.phases = [
            Phase("above_knob", at(0.10), OPEN, tol=0.015, max_steps=60),
            Phase("down_to_knob", at(0.0), OPEN, tol=0.006, max_steps=40, speed=0.6, stall=True),
            Phase("grasp", at(0.0), CLOSE, tol=1.0, min_steps=10, max_steps=10),
            Phase("twist", at(0.0), CLOSE, ori=lambda e: twisted, tol=1.0, min_steps=60, max_steps=60,
                  done=lambda e: e.qpos(self.JOINT) > 0.7),
            Phase("release", at(0.0), OPEN, ori=lambda e: e.eef_mat(), tol=1.0, min_steps=6, max_steps=6),
            Phase("lift", at(0.10), OPEN, ori=lambda e: e.eef_mat(), tol=0.02, max_steps=30),
        ]



class BowlOnPlate(Expert):
    """Task 30. The bowl's rim is grasped on the side of the bowl nearest the robot's approach,
    the fingers closing across the rim wall; the bowl is lifted, carried so that its centre is
    over the plate's, lowered until it nearly touches, and released."""

    task_id = 30
    BOWL = "akita_black_bowl_1_main"
    PLATE = "plate_1_main"
    RIM_R = 0.046  # m: rim radius of the akita bowl (its upper rim geoms)
    RIM_Z = 0.045  # m: rim top above the bowl's body origin, roughly

    def __init__(self, env, rng):
        super().__init__(env, rng)
        bowl = self.body_pos(self.BOWL)
        plate = self.body_pos(self.PLATE)
        # The rim point to grasp: of 24 around the rim, the one whose fingers (open, 4 cm either
        # side of the wall along the radius) and hand keep farthest from every other object's
        # tall collision geoms (the ketchup, the cabinet), the hand well away from fixtures taller
        # than the bowl by 15 cm (the arm's elbow hits them), favouring the robot's side.
        base = self.body_pos("robot0_base")
        boxes = self.obstacles(exclude=(self.BOWL, self.PLATE, "robot0", "gripper0", "mount0"),
                               above=bowl[2] + 0.03)
        tall = [b for b in boxes if b[1, 2] > bowl[2] + 0.15]
        toward = np.arctan2(*(base[:2] - bowl[:2])[::-1])
        best, best_score = toward, -np.inf
        for cand in np.linspace(-np.pi, np.pi, 24, endpoint=False):
            u = np.array([np.cos(cand), np.sin(cand)])
            pts = [bowl[:2] + r * u for r in (self.RIM_R + 0.045, self.RIM_R + 0.02, self.RIM_R)]
            clear = min([self.clearance(q, boxes) for q in pts] + [0.2])
            # The elbow swings out beside the hand: keep the hand well away from tall fixtures.
            far = min([self.clearance(pts[-1], tall)] + [0.2])
            score = min(clear, 0.06) + 0.5 * min(far, 0.16) + 0.02 * np.cos(cand - toward)
            if score > best_score:
                best, best_score = cand, score
        ang = best + rng.uniform(-0.15, 0.15)
        off = self.RIM_R * np.array([np.cos(ang), np.sin(ang), 0.0])
        # Fingers close along the radius (across the wall): gripper y along `off`.
        self.ori = down_yaw(ang - np.pi / 2)
        self.ori = self._nearest(self.ori)
        self.off = off
        grasp_dz = 0.012 + rng.uniform(-0.004, 0.004)
        lift = 0.12 + rng.uniform(-0.02, 0.02)
        b = lambda e: e.body_pos(self.BOWL)  # noqa: E731
        rim = lambda e, dz: b(e) + off + [0, 0, self.RIM_Z + dz]  # noqa: E731
        self.place_z = plate[2] + 0.035 + self.RIM_Z
        self.phases = [
            Phase("above_rim", lambda e: rim(e, 0.10), OPEN, tol=0.015, max_steps=60),
            Phase("down_to_rim", lambda e: rim(e, -grasp_dz - 0.01), OPEN, tol=0.008, max_steps=40,
                  speed=0.6, stall=True),
            Phase("grasp", lambda e: e.eef(), CLOSE, tol=1.0, min_steps=10, max_steps=10),
            Phase("lift", lambda e: e.eef() + [0, 0, lift], CLOSE, tol=0.015, max_steps=40, speed=0.8),
            Phase("over_plate", lambda e: np.r_[e.body_pos(self.PLATE)[:2] + (e.eef() - b(e))[:2],
                                                 e.eef()[2]], CLOSE, tol=0.01, max_steps=60, speed=0.8),
            Phase("lower", lambda e: np.r_[e.body_pos(self.PLATE)[:2] + (e.eef() - b(e))[:2],
                                           self.place_z], CLOSE, tol=0.01, max_steps=40, speed=0.5, stall=True),
            Phase("release", lambda e: e.eef(), OPEN, tol=1.0, min_steps=8, max_steps=8),
            Phase("retreat", lambda e: e.eef() + [0, 0, 0.10], OPEN, tol=0.02, max_steps=30),
        ]


EXPERTS = {7: OpenTopDrawer, 20: TurnOnStove, 30: BowlOnPlate}


# ---------------------------------------------------------------------------------------------
# running


@dataclass
class Result:
    task_id: int
    init_index: int
    seed: int
    success: bool
    steps: int
    first_success: Optional[int]
    phases: List[str]
    states: np.ndarray = field(repr=False)  # [T, S] flattened MuJoCo state before each action
    actions: np.ndarray = field(repr=False)  # [T, 7]
    rewards: np.ndarray = field(repr=False)  # [T]
    seconds: float = 0.0


def expert_seed(task_id: int, init_index: int, seed: int) -> int:
    return (seed * 1_000_003 + task_id * 1009 + init_index) % (2**32)


def run_episode(env, task_id: int, init_state: np.ndarray, init_index: int = 0, seed: int = 0,
                max_steps: int = 300, settle: int = 5, after_success: int = 10,
                noise: float = 0.0) -> Result:
    """One expert episode from a LIBERO init state, without rendering (the env may or may not
    render: the expert never looks). Records from the first step after `settle` no-op steps, as
    LIBERO's evaluation starts; stops `after_success` steps after LIBERO's success check first
    holds (so the demonstration shows the end of the motion), or at `max_steps`."""
    if task_id not in EXPERTS:
        raise ValueError(f"no scripted expert for task {task_id}: have {sorted(EXPERTS)}")
    t0 = time.time()
    env.seed(seed)
    env.reset()
    env.set_init_state(init_state)
    for _ in range(settle):
        env.step(np.array([0, 0, 0, 0, 0, 0, OPEN]))
    rng = np.random.default_rng(expert_seed(task_id, init_index, seed))
    ex = EXPERTS[task_id](env, rng)
    states, actions, rewards = [], [], []
    first = None
    for t in range(max_steps):
        states.append(env.get_sim_state().copy())
        a = ex.act()
        if noise > 0:
            a[:6] = np.clip(a[:6] + rng.normal(0, noise, 6), -1, 1)
        _, r, _, _ = env.step(a)
        actions.append(a)
        rewards.append(float(r))
        ok = bool(env.check_success())
        if ok and first is None:
            first = t
        if first is not None and t - first >= after_success:
            break
        if ex.finished and first is None:
            break
    return Result(task_id, init_index, seed, first is not None, len(actions), first, ex.log,
                  np.array(states), np.array(actions, dtype=np.float64), np.array(rewards),
                  time.time() - t0)


def parse_range(spec: str) -> List[int]:
    out: List[int] = []
    for part in spec.split(","):
        if "-" in part:
            a, b = part.split("-")
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


@command("python -m attnscope_recorder.libero.expert")
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Measure the scripted experts' success over LIBERO's init states (no rendering).")
    ap.add_argument("--tasks", nargs="+", type=int, default=[7, 20, 30])
    ap.add_argument("--inits", default="0-19", help="init state indices, e.g. 0-19 or 0,3,5")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=300)
    ap.add_argument("--noise", type=float, default=0.0, help="std of Gaussian noise on the arm actions")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    inits = parse_range(args.inits)
    summary = {}
    for tid in args.tasks:
        if tid not in EXPERTS:
            raise UsageError(f"no scripted expert for task {tid}: have {sorted(EXPERTS)}")
        env, task, init_states, _ = make_env(tid)
        wins = 0
        for n, i in enumerate(inits):
            r = run_episode(env, tid, init_states[i % len(init_states)], i, args.seed, args.max_steps,
                            noise=args.noise)
            wins += r.success
            print(f"[task {tid} init {i}] {'success' if r.success else 'FAILURE'} steps {r.steps} "
                  f"first_success {r.first_success} {r.seconds:.0f} s  {' '.join(r.phases)}  "
                  f"({wins}/{n + 1})", file=sys.stderr, flush=True)
        env.close()
        summary[tid] = (wins, len(inits), task.name)
    for tid, (w, n, name) in summary.items():
        print(f"task {tid} {name}: {w}/{n} = {100 * w / n:.0f}% (seed {args.seed}, init states {args.inits})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
