"""attnscope_core, the inspector's relevancy core as a Python module (python/core), against the
NumPy reference written separately from the papers (attnscope_recorder/relevancy.py): every
family of readout rows at every index, on float64, float32 and float16 steps, masked steps, the
received attention, and what `reduce_step` hands a writer (FORMAT.md `steps/reduced`).

The module is built by scripts/test (maturin) and installed into the test venvs by python/ci.sh;
without it these tests skip, unless ATTNSCOPE_REQUIRE_CORE=1 (CI), when they fail.
"""

import importlib.util
import os

import numpy as np
import pytest

try:
    import attnscope_core as core
except ImportError:  # pragma: no cover - depends on the environment
    core = None
    if os.environ.get("ATTNSCOPE_REQUIRE_CORE") == "1":
        raise

pytestmark = pytest.mark.skipif(core is None, reason="attnscope_core is not installed (scripts/test builds it)")

HERE = os.path.dirname(os.path.abspath(__file__))
_spec = importlib.util.spec_from_file_location(
    "relevancy_ref", os.path.join(HERE, "..", "attnscope_recorder", "relevancy.py"))
ref = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ref)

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


def indices(key, L):
    """The indices of a family's rows: every start layer (or layer); Grad-SAM's one row."""
    return [0] if key == "gradsam" else list(range(L))


def step(L, H, N, seed=0):
    rng = np.random.default_rng(seed)
    A = rng.random((L, H, N, N)) ** 3
    A /= A.sum(-1, keepdims=True)
    G = rng.standard_normal((L, H, N, N))
    return A, G


def ref_row(A, G, key, k, readout):
    method, heads, fusion, by_layer = KEYS[key]
    start, layer = (0, k) if by_layer else (k, -1)
    return ref.method_map(method, A, G, heads, fusion, start, layer)[readout]


def close(a, b, what):
    scale = max(np.abs(b).max(), 1e-300)
    assert np.abs(a - b).max() <= 1e-9 * scale, f"{what}: {np.abs(a - b).max()} vs scale {scale}"


def test_constants():
    assert list(core.ROW_KEYS) == list(KEYS)
    assert set(core.GRADIENT_KEYS) | set(core.ATTENTION_KEYS) == set(KEYS)
    assert set(core.EXTRA_KEYS) <= set(KEYS)
    assert core.FORMAT_VERSION == 1


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.float16])
def test_every_row_of_every_family_matches_the_reference(dtype):
    L, H, N = 3, 2, 7
    A, G = step(L, H, N, seed=1)
    A, G = A.astype(dtype), G.astype(dtype)
    # The reference computes on the values as given, widened.
    A64, G64 = A.astype(np.float64), G.astype(np.float64)
    readouts = [N - 1, 0, 3]
    rows = core.rows(A, G, readouts=readouts)
    assert sorted(rows) == sorted(KEYS)
    for key, got in rows.items():
        assert got.shape == (len(readouts), len(indices(key, L)), N) and got.dtype == np.float64
        for r, ro in enumerate(readouts):
            for k in indices(key, L):
                close(got[r, k], ref_row(A64, G64, key, k, ro), f"{key} k={k} readout {ro}")
                # One row on its own is the same row, bit for bit.
                method, heads, fusion, by_layer = KEYS[key]
                one = core.readout_row(A, G, method=method, heads=heads, fusion=fusion,
                                       start_layer=0 if by_layer else k,
                                       layer=k if by_layer else -1, row=ro)
                assert np.array_equal(one, got[r, k]), f"{key} k={k} readout {ro}"
            if key == "gradsam":
                # Grad-SAM takes no start layer, layer or heads: its one row is each's.
                for k, heads in zip(range(L), ("mean", "gradnorm", "max")):
                    one = core.readout_row(A, G, method="gradsam", heads=heads, start_layer=k, layer=k, row=ro)
                    assert np.array_equal(one, got[r, 0]), f"gradsam start layer / layer {k} readout {ro}"


def test_a_masked_step_is_computed_over_its_own_tokens():
    L, H, N = 2, 3, 8
    A, G = step(L, H, N, seed=2)
    present = np.array([1, 1, 0, 1, 0, 1, 1, 1], dtype=bool)
    idx = np.flatnonzero(present)
    # The absent tokens' rows and columns hold anything (padding): they must not count.
    A[:, :, ~present, :] = 0.5
    rows = core.rows(A, G, readouts=[N - 1], present=present)
    rows_idx = core.rows(A, G, readouts=[N - 1], present=idx)
    rows_u8 = core.rows(A, G, readouts=[N - 1], present=present.astype(np.uint8))
    cut = np.ix_(range(L), range(H), idx, idx)
    Ac, Gc = A[cut], G[cut]
    for key in KEYS:
        assert np.array_equal(rows[key], rows_idx[key])
        assert np.array_equal(rows[key], rows_u8[key])
        for k in indices(key, L):
            want = np.zeros(N)
            want[idx] = ref_row(Ac, Gc, key, k, len(idx) - 1)
            close(rows[key][0, k], want, f"{key} k={k}")
    rec = core.received(A, present=present)
    want = Ac.mean(axis=(1, 2))
    close(rec[:, idx], want, "received")
    assert (rec[:, ~present] == 0).all()


def test_reduce_step_is_the_layout_with_this_steps_values():
    L, H, N = 3, 2, 9
    A, G = step(L, H, N, seed=3)
    A16, G16 = A.astype(np.float16), G.astype(np.float16)
    G2 = (G16 * 0.5).astype(np.float16)
    extra = [5, 6]
    layout = core.reduced_layout(L, H, N, N - 1, extra, ["action", "features"], dtype="float16")
    d = core.reduce_step(A16, {"action": G16, "features": G2}, N - 1, extra)
    assert [s["path"] for s in layout] == list(d)
    for s in layout:
        v = d[s["path"]]
        assert v.shape == tuple(s["shape"]) and v.dtype == np.dtype(s["dtype"]), s
    rows = core.rows(A16, G16, readouts=[N - 1] + extra)
    att = core.rows(A16, None, keys=list(core.ATTENTION_KEYS), readouts=[N - 1] + extra)
    for key in core.ATTENTION_KEYS:
        assert np.array_equal(d[f"readout/{N - 1}/{key}"], att[key][0].astype(np.float32))
    for key in core.GRADIENT_KEYS:
        assert np.array_equal(d[f"readout/{N - 1}/action/{key}"], rows[key][0].astype(np.float32))
    # The extra readouts keep EXTRA_KEYS at their default index: start layer 0, or the last layer.
    for r, ro in enumerate(extra, start=1):
        for key in core.EXTRA_KEYS:
            path = f"readout/{ro}/action/{key}" if key in core.GRADIENT_KEYS else f"readout/{ro}/{key}"
            spec = next(s for s in layout if s["path"] == path)
            k = int(spec["attrs"]["index"][0])
            assert k == (L - 1 if spec["attrs"]["by"] == "layer" else 0)
            assert np.array_equal(d[path][0], rows[key][r, k].astype(np.float32)), path
        assert f"readout/{ro}/attention" not in d
    assert np.array_equal(d[f"readout/{N - 1}/attention"], A16[:, :, N - 1, :])
    assert np.array_equal(d["received"], core.received(A16).astype(np.float32))
    # A NaN in one target's gradient: its rows NaN, the other target's and the attention's kept.
    bad = G16.copy()
    bad[1, 0, 2, 2] = np.nan
    d = core.reduce_step(A16, {"action": bad, "features": G2}, N - 1, extra)
    assert np.isnan(d[f"readout/{N - 1}/action/chefer_mean"]).all()
    assert np.isfinite(d[f"readout/{N - 1}/features/chefer_mean"]).all()
    assert np.isfinite(d[f"readout/{N - 1}/raw"]).all()


def test_bad_input_is_refused_with_the_cores_words():
    A, G = step(2, 2, 5)
    with pytest.raises(ValueError, match="NaN in grad at layer 0, head 1"):
        bad = G.copy()
        bad[0, 1, 0, 0] = np.nan
        core.readout_row(A, bad)
    with pytest.raises(TypeError, match="give both in one type"):
        core.rows(A, G.astype(np.float32))
    with pytest.raises(TypeError, match="4-d NumPy array"):
        core.rows(A[0])
    with pytest.raises(ValueError, match="needs the gradient"):
        core.rows(A, None, keys=["chefer_mean"])
    with pytest.raises(ValueError, match="unknown row key"):
        core.rows(A, G, keys=["chefer"])
    with pytest.raises(ValueError, match="absent at this step"):
        core.rows(A, G, readouts=[4], present=np.array([1, 1, 1, 1, 0], dtype=bool))
    with pytest.raises(ValueError, match="unknown method"):
        core.readout_row(A, G, method="lrp")
