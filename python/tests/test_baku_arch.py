"""BAKU's own attention blocks, its temporal aggregation, and an episode of it on file."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from attnscope_recorder.policies import baku_arch as baku

from models import Keep
from test_format import check_episode
from test_recorder import _close

torch.set_num_threads(1)


def _inputs(seed=0, size=32):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(1, 384, generator=g), torch.rand(1, 3, size, size, generator=g),
            torch.rand(1, 3, size, size, generator=g), torch.randn(1, 9, generator=g))


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return baku.BAKUPolicy(image_size=32, n_layer=3).eval()


def test_token_layout(policy):
    t = baku.tokens()
    assert t.label == ["lang", "agentview", "eye_in_hand", "proprio", "action"]
    assert t.readout == 4 and t.mask == "causal"
    out = policy(*_inputs())
    assert out["action_chunk"].shape == (1, 10, 7)
    assert out["features"].shape == (1, 256)
    assert torch.equal(out["action"], out["action_chunk"][:, 0])


def test_gradients_equal_autograd_on_baku_blocks(policy):
    x = _inputs(1)
    ref = copy.deepcopy(policy)
    keeps = []
    for b in ref.trunk.blocks:
        b.attn.attn_dropout = Keep()
        keeps.append(b.attn.attn_dropout)
    out_ref = ref(*x)
    atts = [k.kept[0] for k in keeps]
    grads = {
        "action": torch.autograd.grad(baku.target_action(out_ref), atts, retain_graph=True),
        "action_features": torch.autograd.grad(baku.target_action_features(out_ref), atts),
    }
    with torch.no_grad():
        plain = policy(*x)
    rec = baku.recorder(policy)
    assert len(rec.layers) == 3 and rec.layers[0].name == "trunk.blocks.0.attn"
    with rec, torch.no_grad():
        out = policy(*x)
    # Recording under no_grad leaves the executed action as it was, to the bit.
    assert torch.equal(out["action_chunk"], plain["action_chunk"])
    assert not out["action"].requires_grad
    for l in range(3):
        _close(rec.last["attn"]["self"][l], atts[l][0], 1e-7, 1e-6, f"attn {l}")
        for t in ("action", "action_features"):
            g = rec.last["grad"][t]["self"][l]
            assert np.abs(g).max() > 0
            _close(g, grads[t][l][0], 1e-7, 1e-5, f"grad {t} {l}")
    _close(rec.last["series"]["action_chunk"], plain["action_chunk"][0], 0, 0, "series")


def test_temporal_aggregation_matches_act():
    rng = np.random.default_rng(0)
    K, A, T, k = 4, 2, 9, 0.5
    chunks = rng.normal(size=(T, K, A))
    agg = baku.TemporalAggregator(K, k)
    # ACT's table: all_time_actions[s, s:s+K] = chunk predicted at s.
    table = np.zeros((T, T + K, A))
    filled = np.zeros((T, T + K), bool)
    for t in range(T):
        table[t, t:t + K] = chunks[t]
        filled[t, t:t + K] = True
        preds = table[:, t][filled[:, t]]            # oldest first
        w = np.exp(-k * np.arange(len(preds)))
        want = (w[:, None] * preds).sum(0) / w.sum()
        np.testing.assert_allclose(agg(chunks[t]), want, rtol=1e-12)
    agg.reset()
    np.testing.assert_allclose(agg(chunks[0]), chunks[0][0])


def test_image_to_tensor_flips_lower_origin():
    img = np.zeros((4, 4, 3), np.uint8)
    img[0] = 255                                       # row 0 stored = bottom of the picture
    up = baku.image_to_tensor(img, "lower")
    assert up.shape == (1, 3, 4, 4) and float(up[0, :, 3].min()) == 1.0 and float(up[0, :, 0].max()) == 0.0


def test_baku_episode_follows_format(tmp_path, policy):
    rng = np.random.default_rng(0)
    agg = baku.TemporalAggregator()
    p = tmp_path / "baku.h5"
    with baku.recorder(policy) as rec:
        rec.begin_episode(str(p), tokens=baku.tokens(),
                          meta={"env_name": "synthetic", "task_name": "t", "suite": "none", "agent": "BAKU",
                                "language_instruction": "x", "task_id": 0, "seed": 0,
                                "checkpoint": "none: random init, seed 0"},
                          names={"proprio": baku.PROPRIO_NAMES, "action": baku.ACTION_NAMES},
                          frames_origin="lower")
        for t in range(3):
            av = rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)
            eh = rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)
            x = (torch.randn(1, 384), baku.image_to_tensor(av, "lower"), baku.image_to_tensor(eh, "lower"),
                 torch.randn(1, 9))
            with torch.no_grad():
                out = policy(*x)
            a = agg(out["action_chunk"][0].numpy())
            rec.log(frames={"agentview": av, "eye_in_hand": eh}, proprio=x[3][0], action=a,
                    reward=0.0, success=False)
    assert check_episode(p) == (3, 3, 4, 5)
