"""The Python Chefer reference on cases worked by hand."""

import numpy as np
import pytest

from attnscope_recorder.relevancy import chefer, readout_row


def test_one_layer_is_identity_plus_positive_part():
    a = np.array([[[[1.0, 0.0], [0.25, 0.75]]]])          # [L=1, H=1, 2, 2]
    g = np.array([[[[2.0, 5.0], [-4.0, 2.0]]]])
    # Ā = max(0, g*a) = [[2, 0], [0, 1.5]]; R = I + Ā
    np.testing.assert_allclose(chefer(a, g), [[3.0, 0.0], [0.0, 2.5]])
    np.testing.assert_allclose(readout_row(a, g, 1), [0.0, 0.0])


def test_two_layers_two_heads_first_to_last():
    a = np.array([
        [[[1.0, 0.0], [0.5, 0.5]], [[1.0, 0.0], [1.0, 0.0]]],
        [[[1.0, 0.0], [0.0, 1.0]], [[1.0, 0.0], [0.5, 0.5]]],
    ])
    g = np.array([
        [[[1.0, 1.0], [2.0, 1.0]], [[1.0, 1.0], [1.0, 1.0]]],
        [[[1.0, 1.0], [1.0, 3.0]], [[-1.0, 1.0], [1.0, 1.0]]],
    ])
    a1 = np.array([[1.0, 0.0], [1.0, 0.25]])             # mean_h max(0, g*a), layer 0
    a2 = np.array([[0.5, 0.0], [0.25, 1.75]])            # layer 1 (the -1 is clipped)
    r = np.eye(2)
    r = r + a1 @ r
    r = r + a2 @ r
    np.testing.assert_allclose(chefer(a, g), r)
    # Order matters: last-to-first gives another matrix here.
    r2 = np.eye(2)
    r2 = r2 + a2 @ r2
    r2 = r2 + a1 @ r2
    assert not np.allclose(r, r2)
    row = readout_row(a, g, 1)
    assert row[1] == 0.0 and row[0] == r[1, 0]


# ---- the rest of the reference (attnscope_recorder.relevancy is the one NumPy reference)

from attnscope_recorder import relevancy as ref  # noqa: E402


def _step(rng, L=3, H=2, N=4):
    logits = rng.normal(size=(L, H, N, N))
    a = np.exp(logits)
    a /= a.sum(-1, keepdims=True)
    return a, rng.normal(size=(L, H, N, N))


def test_rollout_normalises_rows_after_adding_identity():
    """Rows that do not sum to one (max fusion): (A + I) / rowsum, not 0.5 I + 0.5 A."""
    a = np.array([[[[0.5, 0.5], [0.2, 0.8]], [[1.0, 0.0], [0.6, 0.4]]]])   # [L=1, H=2, 2, 2]
    fused = a[0].max(axis=0)                                              # [[1, .5], [.6, .8]]
    m = fused + np.eye(2)
    want = m / m.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(ref.rollout(a, "max"), want)
    assert not np.allclose(want, 0.5 * np.eye(2) + 0.5 * fused)
    # Mean fusion: rows sum to one, and the two agree.
    mean = a[0].mean(axis=0)
    np.testing.assert_allclose(ref.rollout(a, "mean"), 0.5 * np.eye(2) + 0.5 * mean)


def test_start_layer_and_row_form():
    rng = np.random.default_rng(0)
    a, g = _step(rng)
    full = ref.chefer(a, g, "gradnorm", start=1)
    manual = np.eye(4)
    for l in (1, 2):
        manual = manual + ref.chefer_layer(a[l], g[l], "gradnorm") @ manual
    np.testing.assert_allclose(full, manual)
    for i in range(4):
        np.testing.assert_allclose(ref.chefer_row(a, g, i, "gradnorm", 1), full[i], rtol=1e-12)


@pytest.mark.parametrize("method", ["chefer", "raw", "rollout", "grad-rollout", "gradcam", "gradsam"])
@pytest.mark.parametrize("heads,fusion", [("mean", "mean"), ("gradnorm", "max"), ("max", "min")])
def test_absent_tokens_in_the_readout_row(method, heads, fusion):
    """A step whose m = 3 tokens sit at some of N = 5 positions, zeros in the rest
    (steps/token_mask): every method's readout row is 0 at the absent tokens, and at the
    present ones the step's own row, except Grad-CAM's, whose head weights (the gradient's mean
    over the map) count the absent zeros: scaled by (m/N)^2."""
    from attnscope_recorder.recording import place

    rng = np.random.default_rng(1)
    a, g = _step(rng, N=3)
    g = np.abs(g) + 0.1                      # positive gradients: no method's row is all clamped to 0
    pos = [0, 3, 4]
    own = ref.readout_row(a, g, 2, method, heads, fusion, 0, -1)
    big = ref.readout_row(place(a, pos, 5), place(g, pos, 5), 4, method, heads, fusion, 0, -1)
    assert np.abs(own).max() > 0
    assert np.all(big[[1, 2]] == 0.0)
    scale = (3 / 5) ** 2 if method == "gradcam" else 1.0
    np.testing.assert_allclose(big[pos], own * scale, rtol=1e-12, atol=1e-15)


def test_masked_episode_rows_are_computed_over_the_present_tokens(tmp_path):
    """episode_rows on a file with steps/token_mask: Grad-CAM too equals the step's own row."""
    from attnscope_recorder import EpisodeWriter

    rng = np.random.default_rng(2)
    a, g = _step(rng, N=3)
    g = np.abs(g) + 0.1
    w = EpisodeWriter(tmp_path / "m.h5", tokens=["l", "o1", "a1", "o", "a"], targets=["t"], token_mask=True)
    w.append({"self": a}, {"t": {"self": g}}, positions=[0, 3, 4], targets={"t": 1.0})
    w.close()
    for method in ("chefer", "gradcam", "rollout"):
        rows = ref.episode_rows(str(tmp_path / "m.h5"), "t", method=method)
        own = ref.readout_row(a.astype(np.float32), g.astype(np.float32), 2, method)
        np.testing.assert_allclose(rows[0][[0, 3, 4]], own, rtol=1e-12)
        assert np.all(rows[0][[1, 2]] == 0)
