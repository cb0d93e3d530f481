"""Issue 21: a recording survives its process dying. A real recording (the Recorder on a small
policy, a few ms a step) killed with SIGKILL at random moments leaves a file with every step but
those of the last flush interval, equal bit for bit to a clean recording of the same inputs; an
exception keeps the steps, marked incomplete with the reason; a full disk gives an error naming
the file, and the steps before it stay readable."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
import torch

from attnscope_recorder import EpisodeWriter, Recorder
from attnscope_recorder.writer import WriteError, mark_stopped, per_step_datasets, readable_steps

from models import TARGETS, NanoPolicy

torch.set_num_threads(1)

LABELS = ["lang", "agentview", "eye_in_hand", "proprio", "action"]
HERE = os.path.dirname(os.path.abspath(__file__))


def rollout(path, steps, interval=1.0, raise_at=None, after_log=False, progress=None, durable=True, kind=None):
    """A recorded rollout of NanoPolicy on seeded inputs (replay inputs, frames, series): the same
    inputs give the same file. `raise_at`: the loop raises at that step (before its log, or after
    it with `after_log`). `progress(i)`: called after each step's log."""
    torch.manual_seed(0)
    policy = NanoPolicy().eval()
    rng = np.random.default_rng(0)
    rec = Recorder(policy, "blocks.*.attn", TARGETS, replay=True,
                   series={"action_features": lambda out: out["features"][0]})
    with rec:
        rec.begin_episode(str(path), tokens=LABELS, meta={"task_name": "durable", "seed": 0},
                          names={"action": [f"a{i}" for i in range(7)]}, frames_origin="lower",
                          flush_interval=interval, durable=durable, kind=kind)
        for i in range(steps):
            x = torch.from_numpy(rng.normal(size=(1, 5, 6)).astype(np.float32))
            if raise_at == i and not after_log:
                raise RuntimeError(f"the simulation diverged at step {i}")
            with torch.no_grad():
                out = policy(x)
            rec.log(frames={"agentview": rng.integers(0, 255, (16, 16, 3), dtype=np.uint8)},
                    action=out["action"][0].numpy(), proprio=rng.normal(size=9), reward=float(i),
                    success=False)
            if progress is not None:
                progress(i)
            if raise_at == i and after_log:
                raise RuntimeError(f"the simulation diverged after step {i}")
        rec.end_episode()


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    p = tmp_path_factory.mktemp("ref") / "ref.h5"
    t0 = time.monotonic()
    with pytest.warns(Warning):
        rollout(p, 120, interval=0.1)
    return p, time.monotonic() - t0


def _open(path):
    """An episode file in h5py: a plain open, or SWMR read mode for one whose writer did not
    close it (FORMAT.md, "Recordings that stopped")."""
    try:
        return h5py.File(path, "r")
    except OSError:
        return h5py.File(path, "r", swmr=True)


def _same_steps(path, ref_path, t):
    """Every per-step dataset's first t steps equal the reference's, bit for bit; the attrs the
    writer writes up front are there."""
    with _open(path) as f, h5py.File(ref_path, "r") as r:
        got = {ds.name: ds for ds in per_step_datasets(f)}
        want = {ds.name: ds for ds in per_step_datasets(r)}
        assert set(got) == set(want)
        for name, ds in want.items():
            a, b = got[name][:t], ds[:t]
            assert a.dtype == b.dtype and a.shape == b.shape, name
            assert a.tobytes() == b.tobytes(), f"{path}: {name} differs within the first {t} steps"
        for node in ("steps/inputs", "steps/action", "frames", "frames/agentview", "steps/grad", "tokens",
                     "steps/grad/action", "steps/grad/action_features"):
            # (the targets' warnings are written at the end, over the steps there are)
            a = {k: v for k, v in f[node].attrs.items() if k != "warning"}
            b = {k: v for k, v in r[node].attrs.items() if k != "warning"}
            assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a), node


def test_sigkill_at_random_moments_keeps_every_flushed_step(tmp_path, reference):
    """20 recordings of the same inputs, each killed at a random moment (a fork of this process:
    torch imported once): each file opens (h5py in SWMR read mode, attnscope as it is) with at
    least the steps logged one interval (plus a margin for a loaded machine) before the kill, but
    the step in progress, each equal to the reference's."""
    ref_path, ref_seconds = reference
    interval, margin = 0.1, 0.5
    rnd = random.Random(21)
    results = []
    marked = 0
    for trial in range(20):
        path = tmp_path / f"kill{trial}.h5"
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # the recording process
            try:
                os.close(r)
                out = os.fdopen(w, "w", buffering=1)
                out.write(f"start {time.monotonic()}\n")
                rollout(path, 120, interval=interval, progress=lambda i: out.write(f"{i} {time.monotonic()}\n"))
                out.write("done\n")
            finally:
                os._exit(0)
        os.close(w)
        reader = os.fdopen(r)
        first = reader.readline()
        assert first.startswith("start"), first
        delay = rnd.uniform(0.0, ref_seconds * 1.1)
        time.sleep(delay)
        os.kill(pid, signal.SIGKILL)
        killed_at = time.monotonic()
        os.waitpid(pid, 0)
        logged = [line.split() for line in reader.read().splitlines()]
        reader.close()
        done = bool(logged) and logged[-1] == ["done"]
        times = [float(x[1]) for x in logged if len(x) == 2]
        # Steps logged well before the kill; the last of them may still be the recorder's step in
        # progress (handed to the writer when the next one starts).
        sure = sum(1 for t in times if t <= killed_at - interval - margin) - 1
        if not path.exists():
            assert sure <= 0, f"trial {trial}: no file, {sure} steps were logged well before the kill"
            results.append((trial, len(times), None))
            continue
        with _open(path) as f:
            t = readable_steps(f)
            complete = bool(f["meta"].attrs["complete"])
            assert "stopped" not in f["meta"].attrs
            assert f.attrs["writer_pid"] == pid
        # (killed between the file's close and the "done" line: complete, every step logged)
        assert complete == done or (complete and len(times) == 120), \
            f"trial {trial}: complete={complete}, done={done}, {len(times)} steps logged"
        assert t >= sure, f"trial {trial}: {t} steps in the file, {sure} were logged more than {interval + margin} s before the kill"
        assert t <= len(times)
        if t:
            _same_steps(path, ref_path, t)
        results.append((trial, len(times), t))
        if t:
            check_with_attnscope(path, ref_path, t, complete)
        if t and not complete:
            # Marked stopped afterwards (as baku_eval marks a dead worker's file): the same steps,
            # opened plainly, the reason said.
            assert mark_stopped(path, "killed by the test") == t
            with h5py.File(path, "r") as f:
                assert f["meta"].attrs["stopped"] == "killed by the test"
                assert int(f["meta"].attrs["last_step"]) == t - 1 and not f["meta"].attrs["complete"]
            _same_steps(path, ref_path, t)
            assert not os.path.exists(str(path) + ".marking")
            marked += 1
    # The kills were spread over the recording: some early, some late, some after the end.
    seen = [t for _, _, t in results if t]
    assert len(seen) >= 10 and max(seen) > 60, results
    assert marked >= 5, results


def find_bin():
    from test_rust_cli import find_bin as find

    return find()


def check_with_attnscope(path, ref_path, t, complete):
    """attnscope opens the file as it is, says how many steps it holds and whether it is complete,
    and its last step's relevancy is the reference's at that step."""
    exe = find_bin()
    p = subprocess.run([exe, "info", "--json", str(path)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    info = json.loads(p.stdout)
    info = info[0] if isinstance(info, list) else info
    assert info["steps"] == t, info
    assert info["complete"] == complete, info
    if not complete:
        assert info["incomplete"]["reason"].startswith("the writer did not close the file"), info
    args = ["--step", str(t - 1), "--target", "action", "--json"]
    got = subprocess.run([exe, "relevancy", str(path), *args], capture_output=True, text=True, timeout=120)
    want = subprocess.run([exe, "relevancy", str(ref_path), *args], capture_output=True, text=True, timeout=120)
    assert got.returncode == 0 and want.returncode == 0, (got.stderr, want.stderr)
    g, w = json.loads(got.stdout), json.loads(want.stdout)
    for d in (g, w):
        d.pop("file", None)
        d.pop("path", None)
        d.pop("address", None)
    assert g == w


@pytest.mark.parametrize("after_log", [False, True])
def test_an_exception_keeps_the_steps_marked_incomplete(tmp_path, reference, after_log):
    ref_path, _ = reference
    p = tmp_path / "ep.h5"
    k = 37
    with pytest.raises(RuntimeError, match="diverged"):
        rollout(p, 120, interval=1.0, raise_at=k, after_log=after_log)
    kept = k + 1 if after_log else k  # a step whose log ran is kept
    with h5py.File(p, "r") as f:  # closed normally: a plain open
        m = f["meta"].attrs
        assert not m["complete"]
        assert m["stopped"].startswith("RuntimeError: the simulation diverged")
        assert "test_durable.py" in m["stopped"] and "in rollout" in m["stopped"], m["stopped"]
        assert m["last_step"] == kept - 1
        assert readable_steps(f) == kept == f["steps/attn/self"].shape[0]
        # The targets' checks were made on the steps there are.
        assert "warning" in f["steps/grad/action_features"].attrs
    _same_steps(p, ref_path, kept)


def test_a_normal_end_marks_the_file_complete(reference):
    ref_path, _ = reference
    with h5py.File(ref_path, "r") as f:
        assert f["meta"].attrs["complete"] and "stopped" not in f["meta"].attrs
        assert readable_steps(f) == 120
        # The per-step RMS averages to the whole episode's (the faint check's number).
        for t in ("action", "action_features"):
            rms = f[f"steps/grad/{t}/rms"][()]
            g = f[f"steps/grad/{t}/self"][()].astype(np.float64)
            np.testing.assert_allclose(rms, np.sqrt((g ** 2).reshape(len(g), -1).mean(1)), rtol=1e-12)


def test_an_exception_before_the_first_step_leaves_no_file(tmp_path):
    p = tmp_path / "ep.h5"
    with pytest.raises(RuntimeError):
        rollout(p, 10, raise_at=0)
    assert not p.exists() and not (tmp_path / "ep.h5.part").exists()


def test_not_durable_writes_at_the_end_and_still_keeps_an_exception(tmp_path):
    p = tmp_path / "ep.h5"
    seen = []
    with pytest.raises(RuntimeError):
        rollout(p, 10, raise_at=6, durable=False, progress=lambda i: seen.append((p.exists(), (tmp_path / "ep.h5.part").exists())))
    assert seen and all(s == (False, True) for s in seen), seen
    with h5py.File(p, "r") as f:
        assert not f["meta"].attrs["complete"] and f["steps/attn/self"].shape[0] == 6
        assert "writer_pid" not in f.attrs
    assert not (tmp_path / "ep.h5.part").exists()


def test_a_pickle_keeps_an_exception_too(tmp_path):
    import pickle

    p = tmp_path / "ep.pkl"
    with pytest.raises(RuntimeError):
        rollout(p, 10, raise_at=4)
    with open(p, "rb") as fh:
        tree = pickle.load(fh)
    assert tree["meta"]["complete"] is False and tree["meta"]["last_step"] == 3
    assert tree["meta"]["stopped"].startswith("RuntimeError")
    assert tree["steps"]["attn"]["self"].shape[0] == 4
    assert tree["steps"]["grad"]["action"]["rms"].shape == (4,)


WATCH = r"""
import sys, time, h5py
sys.path.insert(0, sys.argv[2])
from attnscope_recorder.writer import readable_steps
with h5py.File(sys.argv[1], "r", swmr=True) as f:
    print(readable_steps(f))
"""


def test_a_step_waiting_longer_than_the_interval_is_flushed_by_the_timer(tmp_path):
    """Two steps in quick succession, then a slow third: the second is on disk within the
    interval anyway (another process reads it while the writer waits)."""
    p = tmp_path / "ep.h5"
    a = np.full((1, 1, 2, 2), 0.5, np.float32)
    w = EpisodeWriter(p, tokens=["a", "b"], targets=["t"], flush_interval=0.3)
    w.append({"self": a}, {"t": {"self": a}})
    w.append({"self": a}, {"t": {"self": a}})  # within the interval: not flushed by the append

    def steps_on_disk():
        out = subprocess.run([sys.executable, "-c", WATCH, str(p), os.path.dirname(HERE)],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        return int(out.stdout)

    deadline = time.monotonic() + 10
    while steps_on_disk() < 2:
        assert time.monotonic() < deadline, "the second step never reached the disk"
        time.sleep(0.1)
    assert w.flushed == 2
    w.close()
    with h5py.File(p, "r") as f:
        assert f["meta"].attrs["complete"]


FULL = r"""
import sys
sys.path.insert(0, sys.argv[3]); sys.path.insert(0, sys.argv[4])
from attnscope_recorder.writer import WriteError
import test_durable
try:
    test_durable.rollout(sys.argv[1], 100000, interval=float(sys.argv[2]))
except WriteError as e:
    print("WRITEERROR", e.errno, e.steps, str(e), flush=True)
    # The process goes on: the next rollout, on another disk, is written whole.
    test_durable.rollout(sys.argv[5], 5)
    print("NEXT OK", flush=True)
    sys.exit(0)
print("NO ERROR", flush=True)
sys.exit(3)
"""


@pytest.mark.parametrize("interval", [0.0, 0.2])
def test_a_full_disk_names_the_file_and_keeps_the_steps(tmp_path, reference, interval):
    """A small tmpfs filled during a recording (mount needs root: CI runs as root; elsewhere the
    test says why it skips). The recording process ends normally (no crash at exit, which HDF5
    does when it cannot let go of a file)."""
    ref_path, _ = reference
    mnt = tmp_path / "small"
    mnt.mkdir()
    m = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=600k", "tmpfs", str(mnt)], capture_output=True, text=True)
    if m.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here (needs root): {m.stderr.strip()}")
    try:
        p = mnt / "ep.h5"
        nxt = tmp_path / "next.h5"
        out = subprocess.run([sys.executable, "-c", FULL, str(p), str(interval), os.path.dirname(HERE), HERE, str(nxt)],
                             capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, (out.returncode, out.stdout, out.stderr[-3000:])
        assert "NEXT OK" in out.stdout
        with h5py.File(nxt, "r") as f:
            assert f["meta"].attrs["complete"] and readable_steps(f) == 5
        line = [x for x in out.stdout.splitlines() if x.startswith("WRITEERROR")][0]
        _, errno, kept, msg = line.split(" ", 3)
        assert int(errno) == 28, line
        assert str(p) in msg and "No space left on device" in msg and f"keeps the {kept} steps" in msg, msg
        with _open(p) as f:
            t = readable_steps(f)
            assert not f["meta"].attrs["complete"]
        assert t >= int(kept) > 5, (t, kept)
        _same_steps(p, ref_path, min(t, 120))
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


_LATE_ATTRS = r'''
import os, sys
import numpy as np
sys.path.insert(0, sys.argv[3])
from attnscope_recorder.writer import EpisodeWriter
path, how = sys.argv[1], sys.argv[2]
w = EpisodeWriter(path, [f"t{i}" for i in range(12)], targets=["x", "y"], flush_interval=1.0)
for k in range(3):
    w.set_attrs(f"steps/spatial/m{k}", description="a map")
rng = np.random.default_rng(0)
attn = rng.random((2, 4, 12, 12)).astype(np.float32)
for i in range(60):
    extra = {f"steps/spatial/m{k}/x/cam": rng.random((16, 16)).astype(np.float32) for k in range(3)}
    w.append({"self": attn}, {"x": {"self": attn}, "y": {"self": attn}}, targets={"x": 1.0 + i, "y": 2.0 * i},
             extra=extra, frames={"cam": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)})
w.meta["outcome"] = "failure (not solved in 60 steps)"
why = "the map is 0 at every step: " + "its module's output is 0 " * 10
if how == "raw":
    # What the writer no longer does: the attribute added to the chunked dataset during SWMR.
    try:
        w._f["steps/spatial/m0/x/cam"].attrs["zero_steps"] = 60
        w._f["steps/spatial/m0/x/cam"].attrs["degenerate"] = why
        print("raw: written", flush=True)
    except Exception as e:
        print("raw: failed:", e, flush=True)
    os._exit(0)   # (HDF5 would hang or crash closing the file now)
for k in range(3):
    w.set_attrs(f"steps/spatial/m{k}/x/cam", zero_steps=60, degenerate=why)
if how == "stop":
    w.stop(reason="RuntimeError: stopped after the maps")
else:
    w.close()
print("done", flush=True)
'''


@pytest.mark.parametrize("how", ["close", "stop"])
def test_attrs_given_to_a_dataset_after_the_first_step_neither_fail_nor_hang(tmp_path, how):
    """HDF5's SWMR writer refuses some attributes added to a chunked dataset ("Parent entry isn't
    pinned or protected": a long one, the object header has to grow), and after that failure
    closing the file hangs in its metadata cache's retries (HDF5 1.10) or crashes (2.0): in this
    HDF5 the raw write fails, so the case is the one seen. Through the writer such attrs are
    written after the SWMR session: the process ends at once, the file has them and the /meta
    attrs set during the episode, complete or stopped."""
    script = tmp_path / "late.py"
    script.write_text(_LATE_ATTRS)
    pkg = os.path.dirname(HERE)
    raw = subprocess.run([sys.executable, str(script), str(tmp_path / "raw.h5"), "raw", pkg],
                         capture_output=True, text=True, timeout=120)
    assert "raw: failed:" in raw.stdout and "pinned" in raw.stdout, raw.stdout + raw.stderr[-2000:]
    path = tmp_path / "late.h5"
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, str(script), str(path), how, pkg], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0 and "done" in p.stdout, p.stderr[-3000:]
    with h5py.File(path, "r") as f:
        for k in range(3):
            a = f[f"steps/spatial/m{k}/x/cam"].attrs
            assert int(a["zero_steps"]) == 60 and a["degenerate"].startswith("the map is 0 at every step")
        assert f[f"steps/spatial/m0"].attrs["description"] == "a map"
        m = f["meta"].attrs
        assert m["outcome"] == "failure (not solved in 60 steps)"
        assert bool(m["complete"]) == (how == "close")
        if how == "stop":
            assert m["stopped"] == "RuntimeError: stopped after the maps" and int(m["last_step"]) == 59
        assert readable_steps(f) == 60
    print(f"late attrs ({how}): {time.monotonic() - t0:.2f} s")


def test_meta_set_during_the_episode_is_in_a_durable_file(tmp_path):
    """`writer.meta[k] = v` after the first step (the rollouts' outcome and timings) is written
    at the end, as the pickle and durable=False writers do."""
    path = tmp_path / "m.h5"
    w = EpisodeWriter(str(path), ["a", "b"], meta={"seed": 3})
    a = np.full((1, 1, 2, 2), 0.5, np.float32)
    w.append({"self": a}, {})
    w.meta["outcome"] = "success"
    w.meta["mean_policy_ms_per_step"] = 12.5
    w.meta["seed"] = 4
    w.close()
    with h5py.File(path, "r") as f:
        m = dict(f["meta"].attrs)
    assert m["outcome"] == "success" and m["mean_policy_ms_per_step"] == 12.5 and int(m["seed"]) == 4
    assert bool(m["complete"])


def test_marking_leaves_a_complete_or_stopped_file_alone_and_a_failure_changes_nothing(tmp_path, reference):
    ref_path, _ = reference
    before = open(ref_path, "rb").read()
    assert mark_stopped(ref_path, "x") == 120      # complete: nothing written
    assert open(ref_path, "rb").read() == before
    path = tmp_path / "stopped.h5"
    with pytest.raises(RuntimeError):
        rollout(path, 10, raise_at=4)
    before = open(path, "rb").read()
    assert mark_stopped(path, "x") == 4            # stopped by its exception already: kept
    assert open(path, "rb").read() == before
    with pytest.raises(OSError):
        mark_stopped(tmp_path / "none.h5", "x")
