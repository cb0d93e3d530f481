"""baku_eval's worker processes (issue 21): a rollout that raises keeps its file, marked
incomplete with the exception; a worker process killed (SIGKILL, as the out-of-memory killer
does) costs its rollout only: its file keeps the steps flushed before, a new worker takes the
rollouts after it, and the table says each one's outcome. The real writer and Recorder (a small
policy in place of BAKU's loop: `run_local(record=...)`), a real process killed; BAKU's own loop
is killed the same way in test_baku_eval.py (.venv-baku)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time

import h5py
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from attnscope_recorder import baku_eval  # noqa: E402
from attnscope_recorder.writer import readable_steps  # noqa: E402

LABELS = ["lang", "agentview", "eye_in_hand", "proprio", "action"]


def record_nano(spec, r, progress):
    """A rollout of the small policy, recorded as baku_eval records BAKU's (a module-level
    function: the worker process imports it)."""
    from attnscope_recorder import Recorder
    from models import TARGETS, NanoPolicy

    torch.set_num_threads(1)
    torch.manual_seed(0)
    policy = NanoPolicy().eval()
    rng = np.random.default_rng(r["episode"])
    path = baku_eval.rollout_path(spec, r)
    with Recorder(policy, "blocks.*.attn", TARGETS) as rec:
        rec.begin_episode(path, tokens=LABELS, meta={"task_name": r["task_name"]}, flush_interval=0)
        for i in range(r["steps"]):
            if i == r.get("raise_at"):
                raise RuntimeError(f"the simulation diverged at step {i}\nmore detail")
            with torch.no_grad():
                out = policy(torch.from_numpy(rng.normal(size=(1, 5, 6)).astype(np.float32)))
            rec.log(action=out["action"][0].numpy(), reward=float(i), success=False)
            progress["steps"] = i + 1
            time.sleep(r.get("sleep", 0.0))
    return {"path": path, "steps": r["steps"], "success": False, "reward": 0.0}


def _rollout(ep, **kw):
    return dict(suite="nano", task_id=3, task_name="NANO_TASK", scene="none", episode=ep, **kw)


def _pid_of_writer(path):
    with h5py.File(path, "r", swmr=True) as f:
        return int(f.attrs["writer_pid"]), readable_steps(f)


def test_a_killed_worker_costs_its_rollout_only(tmp_path, capsys):
    spec = dict(out=str(tmp_path), format="hdf5")
    rollouts = [_rollout(0, steps=4), _rollout(1, steps=6, raise_at=3), _rollout(2, steps=100000, sleep=0.02),
                _rollout(3, steps=5)]
    victim = baku_eval.rollout_path(spec, rollouts[2])
    got = {}
    run = threading.Thread(target=lambda: got.update(res=baku_eval.run_local(spec, rollouts, 1, record=record_nano)))
    run.start()
    # Rollout 2 runs (its file grows): kill its worker, found by the pid the file names.
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        if os.path.exists(victim):
            try:
                pid, steps = _pid_of_writer(victim)
            except (OSError, KeyError):
                steps = 0
            if steps >= 8:
                break
        time.sleep(0.05)
    else:
        pytest.fail("rollout 2 never got to 8 steps")
    assert pid != os.getpid()
    os.kill(pid, signal.SIGKILL)
    run.join(timeout=180)
    assert not run.is_alive()
    res = got["res"]
    assert [r["episode"] for r in res] == [0, 1, 2, 3]
    ok0, raised, killed, ok3 = res
    assert ok0["ok"] and ok0["outcome"] == "failure" and ok0["steps"] == 4
    # the one that raised: its 3 steps kept, marked incomplete with the exception
    assert not raised["ok"] and raised["outcome"] == "crashed: RuntimeError: the simulation diverged at step 3"
    assert raised["steps"] == 3 and raised["path"] == baku_eval.rollout_path(spec, rollouts[1])
    with h5py.File(raised["path"], "r") as f:
        assert not f["meta"].attrs["complete"] and f["steps/t"].shape[0] == 3
        assert f["meta"].attrs["stopped"].startswith("RuntimeError: the simulation diverged at step 3")
    # the one killed: the steps flushed before the kill, in a file that opens
    assert not killed["ok"] and killed["outcome"] == "crashed: the worker process was killed by SIGKILL (out of memory?)"
    assert killed["path"] == victim and killed["pid"] == pid
    # marked stopped with why, by the parent (the worker could not): the file opens plainly
    with h5py.File(victim, "r") as f:
        n = readable_steps(f)
        assert n == killed["steps"] >= 8
        m = f["meta"].attrs
        assert not m["complete"] and int(m["last_step"]) == n - 1
        assert m["stopped"] == "the worker process was killed by SIGKILL (out of memory?)"
    assert "marking" not in killed
    # the rollout after it ran in a new worker, to its end
    assert ok3["ok"] and ok3["steps"] == 5 and ok3["pid"] not in (pid, os.getpid())
    with h5py.File(ok3["path"], "r") as f:
        assert f["meta"].attrs["complete"] and f["steps/t"].shape[0] == 5
    t = baku_eval.table(res).splitlines()
    assert t[0].split() == ["rollout", "steps", "outcome", "file"]
    assert "crashed: RuntimeError: the simulation diverged at step 3" in t[2] and raised["path"] in t[2]
    assert f"  {killed['steps']}  crashed: the worker process was killed by SIGKILL" in t[3] and victim in t[3]
    assert t[-1] == "4 rollouts: 0 succeeded, 2 failed, 2 crashed"
    err = capsys.readouterr().err
    assert f"CRASHED nano task 3 (NANO_TASK) episode 2: the worker process was killed by SIGKILL" in err
    # attnscope opens the killed one as it is: its steps, not complete
    from test_rust_cli import find_bin

    p = subprocess.run([find_bin(), "info", "--json", victim], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    info = json.loads(p.stdout)
    info = info[0] if isinstance(info, list) else info
    assert info["steps"] == killed["steps"] and not info["complete"], info
    assert info["incomplete"]["reason"] == "the worker process was killed by SIGKILL (out of memory?)", info


def test_a_worker_killed_before_its_first_flush_says_so(tmp_path):
    """No step on disk yet: no file to keep (its `.part` is named), the run goes on."""
    spec = dict(out=str(tmp_path), format="hdf5")
    r = _rollout(0, steps=3)
    res = baku_eval.died(spec, r, "the worker process was killed by SIGKILL (out of memory?)", 1234)
    assert res["path"] is None and res["steps"] == 0
    part = baku_eval.rollout_path(spec, r) + ".part"
    open(part, "wb").close()
    res = baku_eval.died(spec, r, "the worker process was killed by SIGKILL (out of memory?)", 1234)
    assert res["outcome"].endswith(f"(nothing flushed: {os.path.basename(part)})")
    assert baku_eval._exit_words(-9) == "the worker process was killed by SIGKILL (out of memory?)"
    assert baku_eval._exit_words(-11) == "the worker process was killed by SIGSEGV"
    assert baku_eval._exit_words(3) == "the worker process exited with code 3"
