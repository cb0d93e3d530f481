"""A rollout that raises does not end the run (attnscope_recorder.libero.rollout.record, issue
21): its file keeps the steps recorded before, marked incomplete with the exception; the other
rollouts run; the table says each one's outcome (crashed: why) and the command's exit code says
whether any crashed. A fake environment (no LIBERO needed): the bundled BAKU-architecture policy
at 32 x 32, a few steps."""

from __future__ import annotations

import types

import h5py
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from attnscope_recorder.libero import rollout  # noqa: E402
from attnscope_recorder.policies import baku_arch as baku  # noqa: E402

SIZE = 16
STEPS = 4


class FakeEnv:
    """Enough of env.TaskEnv for rollout.record: raises at step `raise_at` of episode `bad_ep`."""

    def __init__(self, bad_ep, raise_at):
        self.env = types.SimpleNamespace()
        self.bad_ep, self.raise_at = bad_ep, raise_at
        self.ep, self.t = -1, 0
        self.rng = np.random.default_rng(0)

    def _obs(self):
        img = lambda: self.rng.integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8)  # noqa: E731
        return {"agentview_image": img(), "robot0_eye_in_hand_image": img(),
                "robot0_joint_pos": np.zeros(7), "robot0_gripper_qpos": np.zeros(2)}

    def seed(self, s):
        pass

    def reset(self):
        self.ep += 1
        self.t = 0
        return self._obs()

    def set_init_state(self, s):
        return self._obs()

    def step(self, action):
        self.t += 1
        if self.ep == self.bad_ep and self.t == self.raise_at:
            raise RuntimeError("the simulation diverged\nmore detail")
        return self._obs(), 0.0, False, {}

    def check_success(self):
        return False

    def close(self):
        pass


def _factory(bad_ep, raise_at, broken_task=None):
    def make(tid):
        if tid == broken_task:
            raise OSError("no EGL display")
        task = types.SimpleNamespace(name=f"TASK_{tid}", language="do it", bddl_file="x.bddl")
        return FakeEnv(bad_ep, raise_at), task, [0, 1, 2], None
    return make


def test_a_rollout_that_raises_keeps_its_steps_and_the_run_goes_on(tmp_path, capsys):
    torch.manual_seed(0)
    policy = baku.build(seed=0, image_size=SIZE)
    settle = 0
    done = rollout.record(policy, [3, 5], str(tmp_path), env_factory=_factory(1, 3, broken_task=5),
                          episodes=3, steps=STEPS, settle=settle, log=None)
    assert [(r.task_id, r.episode) for r in done] == [(3, 0), (3, 1), (3, 2), (5, 0), (5, 1), (5, 2)]
    ok, bad, after = done[0], done[1], done[2]
    assert ok.crashed is None and ok.steps == STEPS and ok.outcome == "failure"
    assert after.crashed is None and after.steps == STEPS
    # the one that raised at its third env step: two steps logged, kept, marked incomplete
    assert bad.crashed == "RuntimeError: the simulation diverged" and bad.steps == 2
    assert bad.outcome == "crashed: RuntimeError: the simulation diverged"
    assert bad.actions.shape == (2, 7)
    with h5py.File(bad.path, "r") as f:
        m = f["meta"].attrs
        assert not m["complete"]
        assert m["stopped"].startswith("RuntimeError: the simulation diverged")
        assert f["steps/t"].shape[0] == 2
    with h5py.File(ok.path, "r") as f:
        assert f["meta"].attrs["complete"]
    # a task whose env did not build: each of its rollouts crashed, no file
    assert all(r.crashed == "OSError: no EGL display" and r.path == "" and r.steps == 0 for r in done[3:])
    t = rollout.table(done).splitlines()
    assert t[0].split() == ["rollout", "steps", "outcome", "file"]
    assert "crashed: RuntimeError: the simulation diverged" in t[2] and bad.path in t[2]
    assert t[-1] == "6 rollouts: 0 succeeded, 2 failed, 4 crashed"


def test_the_command_exits_1_when_a_rollout_crashed(tmp_path, monkeypatch, capsys):
    policy = baku.build(seed=0, image_size=SIZE)
    monkeypatch.setattr(rollout.libero_env, "prepare_libero", lambda: None)
    monkeypatch.setattr(rollout.libero_env, "task_ids", lambda suite, tasks, allow_non_kitchen=False: [int(t) for t in tasks])
    monkeypatch.setattr(rollout.libero_env, "env_factory", lambda *a, **k: _factory(0, 2))
    monkeypatch.setattr(baku, "build", lambda **k: policy)
    code = rollout.main(["--tasks", "3", "--episodes", "2", "--steps", str(STEPS), "--settle", "0",
                         "--out", str(tmp_path)])
    out, err = capsys.readouterr()
    assert code == 1
    assert len(out.split()) == 2  # both files: the crashed one keeps its step
    assert "crashed: RuntimeError: the simulation diverged" in err
    assert err.strip().splitlines()[-1] == "2 rollouts: 0 succeeded, 1 failed, 1 crashed"
    monkeypatch.setattr(rollout.libero_env, "env_factory", lambda *a, **k: _factory(None, 0))
    assert rollout.main(["--tasks", "3", "--steps", "2", "--settle", "0", "--out", str(tmp_path / "b")]) == 0


class FakePi0Env(FakeEnv):
    """The observations libero.pi0 reads."""

    def _obs(self):
        o = super()._obs()
        o.update(robot0_eef_pos=np.zeros(3), robot0_eef_quat=np.array([0.0, 0.0, 0.0, 1.0]))
        return {k: (np.zeros((28, 28, 3), np.uint8) if k.endswith("_image") else v) for k, v in o.items()}


def test_libero_pi0_a_rollout_that_raises_keeps_its_calls_and_the_run_goes_on(tmp_path, monkeypatch, capsys):
    """The same for the π0-shaped policy's rollouts (libero.pi0; its env usually in another
    interpreter, which may die): the file keeps the calls before, marked, the others run, the
    command's table and exit code."""
    from attnscope_recorder.libero import pi0
    from attnscope_recorder.policies import pi0_arch as P

    cfg = P.Pi0Config(image_size=28, patch=14, vision_width=16, vision_layers=1, vision_heads=2, vision_mlp=32,
                      width=32, mlp=64, layers=2, heads=4, head_dim=8, expert_width=16, expert_mlp=32, max_lang=16,
                      chunk=8, flow_steps=2)
    policy = P.build(0, cfg)

    def make(tid):
        if tid == 5:
            raise OSError("the remote interpreter exited")
        task = types.SimpleNamespace(name=f"TASK_{tid}", language="do it", bddl_file="x.bddl")
        return FakePi0Env(1, 5), task, [0, 1], None   # episode 1 raises at its 5th env step: call 3

    done = pi0.record(policy, [3, 5], str(tmp_path), env_factory=make, episodes=3, steps=3, replan=2, settle=0,
                      reduce=False, log=None)
    assert [(r.task_id, r.episode) for r in done] == [(3, 0), (3, 1), (3, 2), (5, 0), (5, 1), (5, 2)]
    ok, bad, after = done[:3]
    assert ok.crashed is None and ok.steps == 3 and after.crashed is None and after.steps == 3
    assert bad.crashed == "RuntimeError: the simulation diverged" and bad.steps == 2
    with h5py.File(bad.path, "r") as f:
        assert not f["meta"].attrs["complete"] and f["steps/t"].shape[0] == 2
        assert f["meta"].attrs["stopped"].startswith("RuntimeError: the simulation diverged")
    assert all(r.crashed == "OSError: the remote interpreter exited" and r.path == "" for r in done[3:])
    monkeypatch.setattr(P, "build", lambda *a, **k: policy)
    monkeypatch.setattr(pi0.libero_env, "prepare_libero", lambda: None)
    monkeypatch.setattr(pi0.libero_env, "task_ids", lambda suite, tasks: [int(t) for t in tasks])
    monkeypatch.setattr(pi0.libero_env, "env_factory", lambda *a, **k: make)
    capsys.readouterr()
    code = pi0.main(["--tasks", "3", "--episodes", "2", "--steps", "3", "--replan", "2", "--settle", "0", "--full",
                     "--out", str(tmp_path / "cli")])
    out, err = capsys.readouterr()
    assert code == 1 and len(out.split()) == 2
    assert err.strip().splitlines()[-1] == "2 rollouts: 0 succeeded, 1 failed, 1 crashed"
    assert "crashed: RuntimeError: the simulation diverged" in err
