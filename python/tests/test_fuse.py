"""Head fusion on the policy's device (attnscope_recorder/fuse.py, `Reduce(fuse="device")`)
against attnscope's core reducing the full tensors (`attnscope_core.reduce_step`): bit for bit
for chefer_max, grad-rollout, gradsam (at any head count), raw and the three rollouts, and
chefer_mean where the head count
is a power of two (π0's 8; else within 1e-12 of the row's largest magnitude); chefer_gradnorm and
gradcam within 1e-9 of the row's largest magnitude (their head weights are sums the core adds in
eight lanes); the received attention within 1e-12, relative. On the CPU here, and on CUDA where
there is one (skipped elsewhere, as the report says)."""

from __future__ import annotations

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

from attnscope_recorder import Recorder
from attnscope_recorder.fuse import fuse_step, reduce_fused
from attnscope_recorder.reduce import Reduce

from models import TARGETS, NanoPolicy

pytestmark = [pytest.mark.skipif(core is None, reason="attnscope_core is not installed (scripts/test builds it)"),
              pytest.mark.filterwarnings("ignore::attnscope_recorder.checks.TargetWarning")]

EXACT = {"chefer_mean", "chefer_max", "grad-rollout", "gradsam", "raw", "rollout_mean", "rollout_max", "rollout_min"}
WEIGHTED = {"chefer_gradnorm", "gradcam"}
CLOSE = {"chefer_mean": 1e-12, "chefer_gradnorm": 1e-9, "gradcam": 1e-9}


def exact_for(heads):
    """The families fused bit for bit at this head count."""
    return EXACT if heads & (heads - 1) == 0 else EXACT - {"chefer_mean"}
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(),
                                                                 reason="no CUDA device here"))]


def step(L, H, N, seed):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(L, H, N, N, generator=g) ** 4
    a = a / a.sum(-1, keepdim=True)
    d = torch.randn(L, H, N, N, generator=g) * 1e-2
    return a, d


def compare(fused, want, what, heads):
    assert sorted(fused) == sorted(want), what
    exact = exact_for(heads)
    for path, w in want.items():
        got = fused[path]
        assert got.shape == w.shape and got.dtype == w.dtype, (what, path)
        key = path.rsplit("/", 1)[-1]
        if key in exact or key == "attention":
            assert np.array_equal(got, w), (what, path, np.abs(got.astype(np.float64) - w).max())
        elif key in CLOSE:
            # The float32 rounding of the row may differ where the float64 rows differ.
            scale = max(float(np.abs(w).max(initial=0.0)), 1e-300)
            assert np.abs(got.astype(np.float64) - w).max() <= max(CLOSE[key], 2.0 ** -24) * scale, (what, path)
        elif key == "received":
            np.testing.assert_allclose(got, w, rtol=1e-12, atol=0, err_msg=what)
        else:
            raise AssertionError(f"{what}: unexpected dataset {path}")


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", ["float16", "float32"])
@pytest.mark.parametrize("H", [8, 5])
def test_fused_on_the_device_is_the_cores_reduction(device, dtype, H):
    L, N = 3, 11
    readout, extra = N - 1, [7, 8]
    opts = Reduce(extra_readouts=extra, dtype=dtype)
    for seed, present in ((0, None), (1, np.array([1, 1, 0, 1, 1, 1, 0, 1, 1, 1, 1], dtype=np.uint8))):
        a, d = step(L, H, N, seed)
        d2 = d * 3.0
        attn = [x.to(device) for x in a]
        grads = {"action": [x.to(device) for x in d], "other": [x.to(device) for x in d2]}
        fs = fuse_step(attn, grads, readout, dtype, present)
        got = reduce_fused(fs, readout, opts)
        np_dt = np.dtype(dtype)
        A = a.numpy().astype(np_dt)
        G = {"action": d.numpy().astype(np_dt), "other": d2.numpy().astype(np_dt)}
        want = core.reduce_step(A, G, readout, extra, present=present)
        compare(got, want, f"{device} {dtype} seed {seed}", H)
        for t in G:
            g64 = G[t].astype(np.float64)
            assert fs.rms[t] == pytest.approx(float(np.sqrt((g64 ** 2).mean())), rel=1e-12)


def test_a_nan_gives_nan_rows_as_the_core_does():
    L, H, N = 2, 2, 6
    a, d = step(L, H, N, 3)
    d[1, 0, 2, 2] = float("nan")
    fs = fuse_step(list(a), {"action": list(d)}, N - 1, "float16")
    got = reduce_fused(fs, N - 1, Reduce())
    want = core.reduce_step(a.numpy().astype(np.float16), {"action": d.numpy().astype(np.float16)}, N - 1)
    for path, w in want.items():
        assert np.isnan(got[path]).all() == np.isnan(w).all(), path
    assert np.isnan(got[f"readout/{N - 1}/action/chefer_mean"]).all()
    assert np.isfinite(got[f"readout/{N - 1}/raw"]).all()


def test_a_recording_fused_on_the_device_is_the_cores(tmp_path):
    def rec(path, fuse):
        torch.manual_seed(0)
        pol = NanoPolicy(n=6)
        r = Recorder(pol, layers="blocks.*.attn", targets=TARGETS,
                     reduce=Reduce(extra_readouts=[3, 4], keep=2, fuse=fuse),
                     token_mask=lambda out: np.array([1, 1, 0, 1, 1, 1]))
        g = torch.Generator().manual_seed(5)
        with r:
            r.begin_episode(str(path), tokens=[f"t{i}" for i in range(6)])
            for _ in range(4):
                with torch.no_grad():
                    pol(torch.randn(1, 6, 6, generator=g))
                r.log(action=np.zeros(7))
            r.end_episode()
        return str(path)

    a, b = rec(tmp_path / "core.h5", "core"), rec(tmp_path / "device.h5", "device")
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        assert "device" in fb["meta"].attrs["reduction"]
        assert list(fa["steps/kept"][()]) == list(fb["steps/kept"][()]) == [0, 2]
        np.testing.assert_array_equal(fa["steps/attn/self"][()], fb["steps/attn/self"][()])
        np.testing.assert_array_equal(fa["steps/grad/action/self"][()], fb["steps/grad/action/self"][()])
        np.testing.assert_allclose(fa["steps/grad/action/rms"][()], fb["steps/grad/action/rms"][()], rtol=1e-12)
        want = {}
        fa["steps/reduced"].visititems(lambda n, o: want.__setitem__(n, o[()]) if isinstance(o, h5py.Dataset) else None)
        got = {}
        fb["steps/reduced"].visititems(lambda n, o: got.__setitem__(n, o[()]) if isinstance(o, h5py.Dataset) else None)
        for s in range(4):
            compare({k: v[s] for k, v in got.items()}, {k: v[s] for k, v in want.items()}, f"step {s}", 4)
        for k, v in fa["steps/reduced"].attrs.items():
            assert np.array_equal(fb["steps/reduced"].attrs[k], v), k


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("H", [8, 5])
def test_the_fused_maps_give_the_cores_float64_rows(device, H):
    """Before the rows are rounded to float32: the core's float64 rows of the fused maps are its
    rows of the full tensors, bit for bit for the families fused in the core's own order (5
    heads: a mean taken as a sum times 1/H and one as a sum of (1/H) x each round differently)."""
    L, N = 3, 9
    a, d = step(L, H, N, 7)
    present = np.array([1, 0, 1, 1, 1, 1, 0, 1, 1], dtype=np.uint8)
    idx = np.flatnonzero(present)
    fs = fuse_step([x.to(device) for x in a], {"action": [x.to(device) for x in d]}, N - 1, "float16", present)
    A, G = a.numpy().astype(np.float16), d.numpy().astype(np.float16)
    readouts = [len(idx) - 1, 2]
    for key in sorted((EXACT | WEIGHTED) - {"gradsam"}):
        fused = fs.attention[key] if key in fs.attention else fs.gradient["action"][key]
        ones = np.ones_like(fused)
        got = core.rows(fused, ones, keys=[key], readouts=readouts)[key]
        want = core.rows(A, G, keys=[key], readouts=[N - 1, idx[2]], present=present)[key][:, :, idx]
        if key in exact_for(H):
            assert np.array_equal(got, want), (key, np.abs(got - want).max())
        else:
            assert np.abs(got - want).max() <= CLOSE[key] * np.abs(want).max(), key


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("H", [8, 5, 3])
def test_gradsam_rows_on_the_device_are_the_cores_bit_for_bit(device, H):
    """Grad-SAM's rows are computed whole on the device (no fused map): in float64, before the
    rounding to float32, each equals the core's row of the full tensors bit for bit, at any head
    count, masked or not, for the main readout and the extra ones; written for the extra
    readouts where `gradsam` is among `extra_keys`."""
    L, N = 4, 10
    a, d = step(L, H, N, 11)
    d[0, 1] = -d[0, 1].abs()  # a head whose gradient is all negative (Grad-SAM keeps nothing of it)
    A, G = a.numpy().astype(np.float16), d.numpy().astype(np.float16)
    for present in (None, np.array([1, 1, 0, 1, 1, 0, 1, 1, 1, 1], dtype=np.uint8)):
        extra = [3, 7]
        fs = fuse_step([x.to(device) for x in a], {"action": [x.to(device) for x in d]}, N - 1, "float16", present,
                       extra_readouts=extra)
        want = core.rows(A, G, keys=["gradsam"], readouts=[N - 1] + extra, present=present)["gradsam"]
        assert want.shape == (3, 1, N)
        for i, ro in enumerate([N - 1] + extra):
            got = fs.gradsam["action"][ro]
            assert np.array_equal(got, want[i, 0]), (ro, present, np.abs(got - want[i, 0]).max())
            assert got.view(np.int64).tolist() == want[i, 0].view(np.int64).tolist()
        # Every family, the extra readouts' Grad-SAM too, as the core lays the step out.
        keys = list(core.EXTRA_KEYS) + ["gradsam"]
        opts = Reduce(extra_readouts=extra, extra_keys=keys)
        got = reduce_fused(fs, N - 1, opts)
        full = core.reduce_step(A, {"action": G}, N - 1, extra, present=present, extra_keys=keys)
        assert f"readout/{extra[0]}/action/gradsam" in full
        compare(got, full, f"{device} H {H} present {present is not None}", H)
    # A readout fuse_step was not asked for: said, not guessed.
    fs = fuse_step(list(a), {"action": list(d)}, N - 1, "float16")
    with pytest.raises(Exception, match="no Grad-SAM row of readout 3"):
        reduce_fused(fs, N - 1, Reduce(extra_readouts=[3], extra_keys=["gradsam"]))
