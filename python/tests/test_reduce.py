"""Reduced recordings (`Recorder(reduce=Reduce(...))`, FORMAT.md `steps/reduced`): what the
recorder writes is what attnscope's core computes from the tensors a file of full tensors
stores; those numbers match the NumPy reference written separately from the papers; the full
tensors of the steps asked for (`keep`) are stored along `steps/kept`; the worker thread's
errors reach the caller and lose none of the steps before; padding (a token mask) is left out.

Needs attnscope_core (python/core, built by scripts/test); skips without it, unless
ATTNSCOPE_REQUIRE_CORE=1.
"""

from __future__ import annotations

import json
import os

import h5py
import numpy as np
import pytest
import torch

try:
    import attnscope_core as core
except ImportError:  # pragma: no cover - depends on the environment
    core = None
    if os.environ.get("ATTNSCOPE_REQUIRE_CORE") == "1":
        raise

from attnscope_recorder import Recorder, RecorderError
from attnscope_recorder import relevancy as ref
from attnscope_recorder.reduce import Reduce, Worker
from attnscope_recorder.writer import EpisodeWriter, FormatError, readable_kept, readable_steps

from models import TARGETS, NanoPolicy

pytestmark = [pytest.mark.skipif(core is None, reason="attnscope_core is not installed (scripts/test builds it)"),
              pytest.mark.filterwarnings("ignore::attnscope_recorder.checks.TargetWarning")]

N = 6
LABELS = [f"t{i}" for i in range(N)]
# Token 2 is padding at every step: its row holds values, its column none (as π0's padding).
MASK = np.array([1, 1, 0, 1, 1, 1], dtype=np.uint8)

# key -> (method, heads, fusion, by layer)
KEYS = {
    "chefer_mean": ("chefer", "mean", "mean", False),
    "chefer_gradnorm": ("chefer", "gradnorm", "mean", False),
    "chefer_max": ("chefer", "max", "mean", False),
    "grad-rollout": ("grad-rollout", "mean", "mean", False),
    "gradcam": ("gradcam", "mean", "mean", True),
    "gradsam": ("gradsam", "mean", "mean", False),
    "raw": ("raw", "mean", "mean", True),
    "rollout_mean": ("rollout", "mean", "mean", False),
    "rollout_max": ("rollout", "mean", "max", False),
    "rollout_min": ("rollout", "mean", "min", False),
}


def inputs(steps=5, seed=1):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(1, N, 6, generator=g) for _ in range(steps)]


def record(path, reduce, xs, mask=True, **kw):
    torch.manual_seed(0)
    pol = NanoPolicy(n=N)
    rec = Recorder(pol, layers="blocks.*.attn", targets=TARGETS, reduce=reduce,
                   token_mask=(lambda out: MASK) if mask else None)
    with rec:
        rec.begin_episode(str(path), tokens=LABELS, **kw)
        for x in xs:
            with torch.no_grad():
                pol(x)
            rec.log(action=np.zeros(7, dtype=np.float32))
        rec.end_episode()
    return str(path)


def test_reduced_rows_are_the_cores_rows_of_the_stored_tensors(tmp_path):
    xs = inputs()
    p = record(tmp_path / "r.h5", Reduce(extra_readouts=[3, 4], keep="all"), xs)
    with h5py.File(p, "r") as f:
        red = f["steps/reduced"]
        assert red.attrs["format_version"] == 1 and red.attrs["dtype"] == "float16"
        assert (red.attrs["layers"], red.attrs["heads"], red.attrs["tokens"]) == (3, 4, N)
        assert list(red.attrs["readouts"]) == [N - 1, 3, 4]
        assert list(f["steps/kept"][()]) == list(range(len(xs)))
        A, G = f["steps/attn/self"], {t: f[f"steps/grad/{t}/self"] for t in TARGETS}
        assert A.dtype == np.float16 and A.shape == (len(xs), 3, 4, N, N)
        assert (f["steps/token_mask"][()] == MASK).all()
        for s in range(len(xs)):
            want = core.reduce_step(A[s], {t: G[t][s] for t in TARGETS}, N - 1, [3, 4], present=MASK)
            for path, v in want.items():
                got = red[path][s]
                assert got.dtype == v.dtype and np.array_equal(got, v, equal_nan=True), (s, path)
        assert sorted(k for k in red["readout"]) == ["3", "4", str(N - 1)]
        # Every dataset the core lays out is there, with its index attrs.
        for spec in core.reduced_layout(3, 4, N, N - 1, [3, 4], list(TARGETS), "float16"):
            ds = red[spec["path"]]
            assert ds.shape == (len(xs),) + tuple(spec["shape"]), spec["path"]
            for k, v in spec["attrs"].items():
                assert np.array_equal(ds.attrs[k], v), (spec["path"], k)


def test_reduced_rows_match_the_numpy_reference_over_the_steps_tokens(tmp_path):
    """An independent check: the NumPy reference (relevancy.py) on the stored float16 tensors,
    cut to the step's tokens, gives every family's row at every index."""
    xs = inputs(steps=3, seed=2)
    p = record(tmp_path / "r.h5", Reduce(keep="all"), xs)
    idx = np.flatnonzero(MASK)
    with h5py.File(p, "r") as f:
        red = f["steps/reduced"]
        for s in range(len(xs)):
            A = f["steps/attn/self"][s].astype(np.float64)
            G = f["steps/grad/action/self"][s].astype(np.float64)
            cut = np.ix_(range(3), range(4), idx, idx)
            Ac, Gc = A[cut], G[cut]
            for key, (method, heads, fusion, by_layer) in KEYS.items():
                path = f"readout/{N - 1}/action/{key}" if key in core.GRADIENT_KEYS else f"readout/{N - 1}/{key}"
                rows = red[path][s]
                ks = [0] if key == "gradsam" else list(range(3))  # Grad-SAM: one row
                assert rows.shape == (len(ks), N)
                for k in ks:
                    start, layer = (0, k) if by_layer else (k, -1)
                    want = np.zeros(N)
                    want[idx] = ref.method_map(method, Ac, Gc, heads, fusion, start, layer)[len(idx) - 1]
                    scale = max(np.abs(want).max(), 1e-30)
                    assert np.abs(rows[k] - want).max() <= 1e-6 * scale, (s, key, k)
                    assert rows[k][2] == 0.0, "the padding token takes no relevancy"


def test_a_reduced_file_without_kept_steps_holds_no_tensor_and_the_same_rows(tmp_path):
    xs = inputs()
    full = record(tmp_path / "all.h5", Reduce(extra_readouts=[3], keep="all"), xs)
    none = record(tmp_path / "none.h5", Reduce(extra_readouts=[3]), xs)
    every2 = record(tmp_path / "k2.h5", Reduce(extra_readouts=[3], keep=2), xs)
    with h5py.File(full, "r") as a, h5py.File(none, "r") as b, h5py.File(every2, "r") as c:
        assert "attn" not in b["steps"] and "kept" not in b["steps"]
        assert "self" not in b["steps/grad/action"] and b["steps/grad/action/rms"].shape == (len(xs),)
        np.testing.assert_array_equal(a["steps/grad/action/rms"][()], b["steps/grad/action/rms"][()])

        def walk(g, out, pre=""):
            for k, v in g.items():
                if isinstance(v, h5py.Dataset):
                    out[pre + k] = v[()]
                else:
                    walk(v, out, pre + k + "/")
            return out

        ra, rb = walk(a["steps/reduced"], {}), walk(b["steps/reduced"], {})
        assert ra.keys() == rb.keys()
        for k in ra:
            assert np.array_equal(ra[k], rb[k], equal_nan=True), k
        assert list(c["steps/kept"][()]) == [0, 2, 4]
        np.testing.assert_array_equal(c["steps/attn/self"][()], a["steps/attn/self"][()][[0, 2, 4]])
        np.testing.assert_array_equal(c["steps/grad/action_features/self"][()],
                                      a["steps/grad/action_features/self"][()][[0, 2, 4]])
        assert readable_steps(c) == len(xs) and readable_kept(c) == 3
        assert readable_steps(b) == len(xs) and readable_kept(b) == 0
        assert "reduced steps" in b["meta"].attrs["reduction"]


def test_a_full_file_in_float16_holds_the_tensors_the_reduced_rows_come_from(tmp_path):
    """The comparison's other side: a file of full tensors (no reduction, float16) stores the
    same tensors a reduced recording reduced (rounded once, the same way)."""
    xs = inputs(steps=3)
    full = record(tmp_path / "f.h5", None, xs, attn_dtype=np.float16)
    red = record(tmp_path / "r.h5", Reduce(keep="all"), xs)
    with h5py.File(full, "r") as a, h5py.File(red, "r") as b:
        assert a["steps/attn/self"].dtype == np.float16
        np.testing.assert_array_equal(a["steps/attn/self"][()], b["steps/attn/self"][()])
        np.testing.assert_array_equal(a["steps/grad/action/self"][()], b["steps/grad/action/self"][()])
        np.testing.assert_array_equal(a["steps/token_mask"][()], b["steps/token_mask"][()])


def test_the_worker_runs_beside_the_policy_and_in_order(tmp_path):
    xs = inputs(steps=6)
    fg = record(tmp_path / "fg.h5", Reduce(background=False), xs)
    bg = record(tmp_path / "bg.h5", Reduce(background=True, queue=1), xs)
    with h5py.File(fg, "r") as a, h5py.File(bg, "r") as b:
        for k in ("readout/5/action/chefer_mean", "readout/5/raw", "received"):
            np.testing.assert_array_equal(a["steps/reduced/" + k][()], b["steps/reduced/" + k][()])
        np.testing.assert_array_equal(a["steps/t"][()], np.arange(6))
        np.testing.assert_array_equal(b["steps/t"][()], np.arange(6))


def test_a_failing_step_reaches_the_caller_and_keeps_the_steps_before(tmp_path, monkeypatch):
    from attnscope_recorder import reduce as red_mod

    real = red_mod.reduce_step
    calls = []

    def flaky(attn, grads, readout, opts, present=None):
        calls.append(1)
        if len(calls) == 3:
            raise RecorderError("the core ran out of something (a test)")
        return real(attn, grads, readout, opts, present)

    monkeypatch.setattr("attnscope_recorder.recorder.reduce_step", flaky)
    torch.manual_seed(0)
    pol = NanoPolicy(n=N)
    rec = Recorder(pol, layers="blocks.*.attn", targets=TARGETS, reduce=Reduce())
    path = str(tmp_path / "x.h5")
    with pytest.raises(RecorderError, match="worker failed on step 2 of .*x.h5: RecorderError: the core ran out"):
        with rec:
            rec.begin_episode(path, tokens=LABELS)
            for x in inputs(steps=8):
                with torch.no_grad():
                    pol(x)
                rec.log(action=np.zeros(7))
            rec.end_episode()
    with h5py.File(path, "r") as f:
        assert not f["meta"].attrs["complete"]
        assert readable_steps(f) == 2
        assert "RecorderError" in f["meta"].attrs["stopped"]


def test_worker_order_backpressure_and_errors():
    import threading
    import time

    w = Worker(depth=1)
    seen = []
    gate = threading.Event()
    w.submit(lambda: (gate.wait(5), seen.append(0)))
    w.submit(lambda: seen.append(1))
    t0 = time.monotonic()
    threading.Timer(0.3, gate.set).start()
    w.submit(lambda: seen.append(2))  # blocks: one job runs, one waits
    assert time.monotonic() - t0 >= 0.2
    w.drain()
    assert seen == [0, 1, 2]
    w.submit(lambda: 1 / 0, what=" on step 3")
    with pytest.raises(RecorderError, match="worker failed on step 3: ZeroDivisionError"):
        w.drain()
    with pytest.raises(RecorderError, match="ZeroDivisionError"):
        w.submit(lambda: None)
    w.close()


def test_bad_requests_are_refused_by_name(tmp_path):
    with pytest.raises(RecorderError, match="dtype 'bfloat16'"):
        Reduce(dtype="bfloat16")
    with pytest.raises(RecorderError, match="keep=-2"):
        Reduce(keep=-2)
    with pytest.raises(RecorderError, match="repeat a token"):
        Reduce(extra_readouts=[1, 1])
    pol = NanoPolicy(n=N)
    rec = Recorder(pol, layers="blocks.*.attn", targets=TARGETS, reduce=Reduce(extra_readouts=[9]))
    with rec:
        with pytest.raises(RecorderError, match=r"extra readouts \[9\] outside the episode's 6 tokens"):
            rec.begin_episode(str(tmp_path / "x.h5"), tokens=LABELS)
        assert not os.path.exists(tmp_path / "x.h5")
        with pytest.raises(RecorderError, match="attn_dtype float32, but the recorder reduces float16"):
            rec.begin_episode(str(tmp_path / "y.h5"), tokens=LABELS, attn_dtype=np.float32)
    with pytest.raises(FormatError, match="HDF5 files only"):
        EpisodeWriter(str(tmp_path / "z.pkl"), LABELS, reduced=True)
    # The readout padding at a step: said, not computed.
    rec = Recorder(pol, layers="blocks.*.attn", targets=TARGETS, reduce=Reduce(),
                   token_mask=lambda out: np.array([1, 1, 1, 1, 1, 0]))
    with rec:
        rec.begin_episode(str(tmp_path / "w.h5"), tokens=LABELS)
        with pytest.raises(RecorderError, match="readout token 5 is padding"):
            with torch.no_grad():
                pol(torch.randn(1, N, 6))
        rec.stop_episode()


def _attnscope():
    """The attnscope binary ($ATTNSCOPE_BIN, else the repository's target/debug or release), or
    None."""
    env = os.environ.get("ATTNSCOPE_BIN")
    if env:
        return env
    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    for kind in ("debug", "release"):
        p = os.path.join(repo, "target", kind, "attnscope")
        if os.access(p, os.X_OK):
            return p
    return None


def _run(args):
    """Exit code, stdout as JSON (None where it is not) and stdout + stderr."""
    import subprocess
    p = subprocess.run(args, capture_output=True, text=True, timeout=120)
    try:
        out = json.loads(p.stdout)
    except ValueError:
        out = None
    return p.returncode, out, p.stdout + p.stderr


def test_a_reduced_recording_killed_at_random_moments_keeps_its_flushed_steps(tmp_path):
    """A reduced recording (worker thread, kept steps) killed by SIGKILL at random moments: the
    file opens with the steps it holds whole, each equal to a clean recording's, and the kept
    entries it holds are the clean recording's; attnscope (where the binary is built) reads it
    cut to those steps and kept entries, said incomplete, its rows and a kept step's map the
    clean recording's."""
    import random
    import signal
    import time

    # A fork of a process whose torch ran its thread pool hangs at its first parallel operation
    # (GNU OpenMP, torch 2's wheels): one thread, for the reference as for the forks (a thread
    # count of its own would change the policy's last bits).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _killed_at_random_moments(tmp_path)
    finally:
        torch.set_num_threads(threads)


def _killed_at_random_moments(tmp_path):
    import random
    import signal
    import time

    xs = inputs(steps=30, seed=4)
    ref_path = record(tmp_path / "ref.h5", Reduce(extra_readouts=[3], keep=3), xs)

    def rollout(path):
        torch.manual_seed(0)
        pol = NanoPolicy(n=N)
        rec = Recorder(pol, layers="blocks.*.attn", targets=TARGETS, reduce=Reduce(extra_readouts=[3], keep=3),
                       token_mask=lambda out: MASK)
        with rec:
            rec.begin_episode(str(path), tokens=LABELS, flush_interval=0.05)
            for x in xs:
                with torch.no_grad():
                    pol(x)
                rec.log(action=np.zeros(7, dtype=np.float32))
                time.sleep(0.02)
            rec.end_episode()

    t0 = time.monotonic()
    rollout(tmp_path / "timing.h5")
    seconds = time.monotonic() - t0
    rnd = random.Random(5)
    seen = []
    exe = _attnscope()
    rows_of = lambda p, *a: _run([exe, "relevancy", str(p), "--json", *a])  # noqa: E731
    ref_rows = {a: rows_of(ref_path, *a)[1] for a in [("--readout", "3", "--method", "raw"), ()]} if exe else {}
    ref_kept0 = rows_of(ref_path, "--readout", "3", "--heads", "max", "--step", "0")[1] if exe else None

    def check_binary(path, t, kept, finished):
        code, info, err = _run([exe, "info", "--json", str(path)])
        if t == 0:
            assert code != 0 and "whole step" in err, (path, code, err)
            return
        assert code == 0, (path, err)
        (e,) = info
        # A fork that ended its episode before the kill (the timing run can be slower than a fork,
        # on a loaded machine) left a complete file; every other file is said incomplete.
        assert e["steps"] == t and e["complete"] is finished and e["kept"] == kept, (path, t, kept, finished, e)
        for a, want in ref_rows.items():
            code, got, err = rows_of(path, *a)
            assert code == 0, (path, a, err)
            assert got["steps"] == want["steps"][:t], (path, a)
        if kept and kept[0] == 0:
            code, got, err = rows_of(path, "--readout", "3", "--heads", "max", "--step", "0")
            assert code == 0 and got == ref_kept0, (path, err)
    with h5py.File(ref_path, "r") as ref:
        for trial in range(8):
            path = tmp_path / f"kill{trial}.h5"
            pid = os.fork()
            if pid == 0:
                try:
                    rollout(path)
                finally:
                    os._exit(0)
            time.sleep(rnd.uniform(0.1, seconds))
            os.kill(pid, signal.SIGKILL)
            _, status = os.waitpid(pid, 0)
            finished = not os.WIFSIGNALED(status)  # it had exited (os._exit(0)) before the kill
            if not path.exists():
                seen.append(None)
                continue
            with h5py.File(path, "r", swmr=True) as f:
                t, k = readable_steps(f), readable_kept(f)
                seen.append((t, k))
                assert k == len([s for s in range(t) if s % 3 == 0]), (trial, t, k)
                for name in ("readout/5/action/chefer_mean", "readout/3/raw", "received", "readout/5/attention"):
                    np.testing.assert_array_equal(f["steps/reduced/" + name][:t], ref["steps/reduced/" + name][:t])
                np.testing.assert_array_equal(f["steps/kept"][:k], ref["steps/kept"][:k])
                np.testing.assert_array_equal(f["steps/attn/self"][:k], ref["steps/attn/self"][:k])
                np.testing.assert_array_equal(f["steps/grad/action/self"][:k], ref["steps/grad/action/self"][:k])
                kept = [int(x) for x in f["steps/kept"][:k]]
            if finished:
                assert t == len(xs), (trial, t)
            if exe:
                check_binary(path, t, kept, finished)
    assert sum(1 for s in seen if s and s[0] > 0) >= 4, seen
