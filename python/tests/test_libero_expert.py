"""The scripted LIBERO demonstrations and experts (attnscope_recorder.libero.expert / demos /
train).

- The committed fixture (tests/fixtures/libero_scripted/, written by `libero.demos`) holds
  LIBERO demonstrations in the layout LIBERO's create_dataset writes and attnscope's reader
  (src/episode/libero.rs) expects; the trainer's loader reads it into chunks.
- With the LIBERO stack installed (docs/LIBERO.md), each scripted expert
  succeeds on LIBERO's init state 0 of its task, without rendering; without the stack these
  skip with a message.
- With an attnscope binary, `attnscope info --json` opens the fixture as LIBERO demos.
"""

from __future__ import annotations

import glob
import importlib.util
import json
import os
import subprocess

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FIXTURE_DIR = os.path.join(REPO, "tests", "fixtures", "libero_scripted")
FIXTURES = sorted(glob.glob(os.path.join(FIXTURE_DIR, "*_demo.hdf5")))


def _fixture():
    if not FIXTURES:
        pytest.fail(f"no *_demo.hdf5 in {FIXTURE_DIR}: the fixture is committed with the tests")
    return FIXTURES[0]


def test_fixture_has_libero_layout():
    path = _fixture()
    with h5py.File(path, "r") as f:
        data = f["data"]
        assert "format" not in f.attrs  # not an attnscope episode: the reader's demo-file test
        info = json.loads(data.attrs["problem_info"])
        assert info["language_instruction"].strip()
        env_args = json.loads(data.attrs["env_args"])
        kw = env_args["env_kwargs"]
        assert data.attrs["macros_image_convention"] == "opengl"
        assert data.attrs["env_name"]
        assert os.path.basename(data.attrs["bddl_file_name"]).endswith(".bddl")
        assert "(:goal" in data.attrs["bddl_file_content"]
        demos = sorted((k for k in data if k.startswith("demo_")), key=lambda k: int(k[5:]))
        assert demos == [f"demo_{i}" for i in range(len(demos))] and len(demos) >= 2
        assert data.attrs["num_demos"] == len(demos)
        total = 0
        for k in demos:
            g = data[k]
            T = g["actions"].shape[0]
            total += T
            assert g.attrs["num_samples"] == T
            for cam in ("agentview_rgb", "eye_in_hand_rgb"):
                x = g["obs"][cam]
                assert x.dtype == np.uint8 and x.shape == (T, kw["camera_heights"], kw["camera_widths"], 3)
                assert np.asarray(x).std() > 5  # a rendered scene, not a blank
            assert g["obs/joint_states"].shape == (T, 7)
            assert g["obs/gripper_states"].shape == (T, 2)
            assert g["obs/ee_states"].shape == (T, 6)
            a = np.asarray(g["actions"])
            assert a.shape == (T, 7) and np.all(np.abs(a) <= 1.0)
            assert set(np.unique(a[:, 6])) <= {-1.0, 1.0}  # the gripper: open or closed
            assert g["states"].shape[0] == T and g["states"].ndim == 2
            np.testing.assert_array_equal(g.attrs["init_state"], g["states"][0])
            for name in ("rewards", "dones"):
                d = np.asarray(g[name])
                assert d.shape == (T,) and d[-1] == 1 and d[:-1].sum() == 0  # LIBERO's convention
            assert 0 <= g.attrs["first_success_step"] < T
            assert g.attrs["model_file"].startswith("<mujoco")
        assert data.attrs["total"] == total


def test_fixture_frames_upside_down_as_libero_stores_them():
    """LIBERO stores OpenGL order (row 0 at the bottom): the agentview camera sees the table in
    the lower part of an upright image, so the stored frame's top rows are the table."""
    with h5py.File(_fixture(), "r") as f:
        x = np.asarray(f["data/demo_0/obs/agentview_rgb"][0], dtype=np.float64)
    h = x.shape[0]
    # The upright image's top is the dark kitchen wall behind the table; stored, it is at the bottom.
    assert x[: h // 4].mean() > x[-h // 8:].mean()


def test_trainer_reads_fixture():
    from attnscope_recorder.libero import train

    path = _fixture()
    D = train.load_demos([path])
    with h5py.File(path, "r") as f:
        g = f["data/demo_0"]
        T = g["actions"].shape[0]
        a = np.asarray(g["actions"], dtype=np.float32)
        av = np.asarray(g["obs/agentview_rgb"])
    assert D["chunks"].shape[1:] == (train.CHUNK, 7)
    np.testing.assert_array_equal(D["chunks"][0], a[: train.CHUNK])
    np.testing.assert_array_equal(D["chunks"][T - 1], np.repeat(a[-1:], train.CHUNK, 0))  # padded
    np.testing.assert_array_equal(D["agentview"][0], av[0][::-1])  # flipped upright
    assert D["proprio"].shape[1] == 9
    assert len(D["instructions"]) == 1 and D["task"].max() == 0


def test_trainer_refuses_bad_input(tmp_path):
    from attnscope_recorder.libero import train

    with pytest.raises(train.DemoError, match="no such file"):
        train.demo_files([str(tmp_path / "missing")])
    bad = tmp_path / "x_demo.hdf5"
    with h5py.File(bad, "w") as f:
        f.create_group("other")
    with pytest.raises(train.DemoError, match="no 'data' group"):
        train.load_demos([str(bad)])
    with h5py.File(bad, "w") as f:
        g = f.create_group("data")
        g.attrs["problem_info"] = json.dumps({"language_instruction": "x"})
        d = g.create_group("demo_0")
        d.create_dataset("actions", data=np.zeros((3, 7)))
    with pytest.raises(train.DemoError, match="obs/agentview_rgb' is missing"):
        train.load_demos([str(bad)])


# ---------------------------------------------------------------------------------------------
# with the LIBERO stack

def _need_libero():
    missing = [m for m in ("libero", "robosuite", "mujoco", "torch") if importlib.util.find_spec(m) is None]
    if missing:
        pytest.skip(f"the LIBERO stack is not installed here ({', '.join(missing)} missing): "
                    "see docs/LIBERO.md")


@pytest.mark.parametrize("task_id", [7, 20, 30])
def test_expert_succeeds_on_init_state_0(task_id):
    _need_libero()
    from attnscope_recorder.libero import expert

    env, task, init_states, _ = expert.make_env(task_id)
    try:
        r = expert.run_episode(env, task_id, init_states[0], init_index=0, seed=0)
    finally:
        env.close()
    assert r.success, f"task {task_id} ({task.name}): the expert failed on init state 0: {r.phases}"
    assert r.first_success is not None and r.first_success < r.steps <= 300
    assert r.actions.shape == (r.steps, 7) and r.states.shape[0] == r.steps
    assert np.all(np.abs(r.actions) <= 1.0)


def test_noise_only_in_the_named_phases():
    """`libero.demos --noise-phases above_handle`: the executed actions carry the DART noise while
    the expert approaches the handle and are the expert's own from its touch-down on; the labels
    (`actions`) are the clean ones throughout, and the expert still opens the drawer."""
    _need_libero()
    from attnscope_recorder.libero import demos
    from attnscope_recorder.libero.env import make_env
    from attnscope_recorder.libero.expert import expert_seed

    env, _, _, _ = make_env(7, render=True, size=32)
    try:
        d = demos.record_episode(env, 7, 2 * 100000 + 7 * 1000, expert_seed(7, 1000, 2), noise=(0.15, 0.1),
                                 noise_phases=("above_handle",))
    finally:
        env.close()
    assert d is not None, "the expert failed with noise in its approach only"
    phases = str(d["expert_phases"]).split()
    assert phases[0].startswith("above_handle:"), phases
    n = int(phases[0].split(":")[1].rstrip("~!"))  # the approach's steps
    diff = np.abs(d["executed_actions"] - d["actions"])
    assert 0 < n < len(diff)
    assert (diff[:n, :6].max(1) > 0).mean() > 0.9 and diff[:n, 6].max() == 0
    assert diff[n:].max() == 0, "noise after the approach"
    assert "only in the phases above_handle" in str(d["action_noise"])


def test_expert_refuses_unknown_task():
    from attnscope_recorder.libero import expert

    with pytest.raises(ValueError, match="no scripted expert for task 3"):
        expert.run_episode(None, 3, np.zeros(3))


# ---------------------------------------------------------------------------------------------
# through attnscope

def _binary():
    env = os.environ.get("ATTNSCOPE_BIN")
    if env:
        return env
    for kind in ("debug", "release"):
        p = os.path.join(REPO, "target", kind, "attnscope")
        if os.access(p, os.X_OK):
            return p
    pytest.skip("no attnscope binary (set ATTNSCOPE_BIN or cargo build)")


def test_attnscope_opens_fixture():
    path = _fixture()
    out = subprocess.run([_binary(), "info", path, "--json"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    rows = json.loads(out.stdout)
    with h5py.File(path, "r") as f:
        data = f["data"]
        demos = sorted((k for k in data if k.startswith("demo_")), key=lambda k: int(k[5:]))
        steps = [data[k]["actions"].shape[0] for k in demos]
        lang = json.loads(data.attrs["problem_info"])["language_instruction"]
    assert [r["kind"] for r in rows] == ["libero-demo"] * len(demos)
    assert [r["steps"] for r in rows] == steps
    assert all(r["language_instruction"] == lang for r in rows)
    assert all(r["success"] for r in rows)  # dones: 1 at the last step
