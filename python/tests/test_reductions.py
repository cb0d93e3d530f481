"""The recorder's per-layer, per-token reductions (`steps/layer_tokens/`) against routes that do
not use them: the value norms against the attention module's own forward with every other
token's values zeroed, the block gradient x input against autograd through the blocks run by
hand from a leaf; placement in a growing window; and the NumPy reference of AttCAT on them."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from attnscope_recorder import Recorder, relevancy as ref
from attnscope_recorder.policies import baku_arch as baku
from attnscope_recorder.errors import RecorderError

from models import TARGETS, NanoPolicy

torch.set_num_threads(1)


def _record(tmp_path, steps=2):
    torch.manual_seed(0)
    policy = baku.build(seed=0, image_size=32)
    rec = baku.recorder(policy, reductions=True)
    p = tmp_path / "r.h5"
    rng = np.random.default_rng(0)
    inputs = []
    with rec:
        rec.begin_episode(str(p), tokens=baku.tokens())
        for _ in range(steps):
            x = (torch.randn(1, 384), torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 32), torch.randn(1, 9))
            inputs.append(x)
            with torch.no_grad():
                policy(*x)
            rec.log(frames={"agentview": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)})
        rec.end_episode()
    return policy, p, inputs


def test_value_norms_equal_the_modules_own_forward_with_one_tokens_values(tmp_path):
    policy, p, inputs = _record(tmp_path)
    with h5py.File(p, "r") as f:
        vn = f["steps/layer_tokens/value_norm"][()]
        assert vn.shape == (2, 8, 5, 5) and vn.dtype == np.float32
        assert f["steps/layer_tokens"].attrs["value_norm"] == "yes"
    for t, x in enumerate(inputs):
        obs = policy.encode(*x)
        tokens = torch.cat([obs, policy.action_token], dim=1)
        h = policy.trunk.drop(policy.trunk.wte(tokens) + policy.trunk.wpe(torch.arange(5))[None])
        for l, b in enumerate(policy.trunk.blocks):
            a = b.attn
            y_in = b.ln_1(h)
            for j in range(5):
                def keep_j(module, args, out, _j=j):
                    C = out.shape[-1] // 3
                    out = out.clone()
                    keep = torch.zeros(out.shape[1], dtype=torch.bool)
                    keep[_j] = True
                    out[:, ~keep, 2 * C:] = 0.0            # every other token's values: 0
                    return out
                hd = a.c_attn.register_forward_hook(keep_j)
                try:
                    with torch.no_grad():
                        y = a(y_in) - a.c_proj.bias        # the contribution of token j alone
                finally:
                    hd.remove()
                want = y[0].norm(dim=-1).numpy()          # per query i
                np.testing.assert_allclose(vn[t, l, :, j], want, rtol=2e-4, atol=1e-6)
            h = b(h)


def test_block_gradient_x_input_equals_autograd_from_a_leaf(tmp_path):
    policy, p, inputs = _record(tmp_path)
    with h5py.File(p, "r") as f:
        g = f["steps/layer_tokens/gxi/action"][()]
        assert g.shape == (2, 8, 5)
        assert list(f["steps/layer_tokens"].attrs["blocks"]) == [f"trunk.blocks.{i}" for i in range(8)]
    for t, x in enumerate(inputs):
        with torch.no_grad():
            obs = policy.encode(*x)
            tokens = torch.cat([obs, policy.action_token], dim=1)
            h = policy.trunk.drop(policy.trunk.wte(tokens) + policy.trunk.wpe(torch.arange(5))[None])
        for l in range(8):
            leaf = h.detach().clone().requires_grad_(True)
            z = leaf
            for b in policy.trunk.blocks[l:]:
                z = b(z)
            f_ = policy.trunk.head(policy.trunk.ln_f(z))[:, -1]
            a = torch.tanh(policy.action_head(f_)).view(1, 10, 7)[:, 0]
            y = 0.5 * a[0].pow(2).sum()
            (gl,) = torch.autograd.grad(y, leaf)
            want = (leaf * gl)[0].sum(-1).detach().numpy()
            np.testing.assert_allclose(g[t, l], want, rtol=1e-4, atol=1e-9)
            with torch.no_grad():
                h = policy.trunk.blocks[l](h)


def test_attcat_reference_on_the_recorded_reductions(tmp_path):
    """AttCAT from the file (relevancy.attcat) equals the definition written out per layer."""
    policy, p, _ = _record(tmp_path)
    with h5py.File(p, "r") as f:
        A = f["steps/attn/self"][0].astype(np.float64)
        c = f["steps/layer_tokens/gxi/action"][0].astype(np.float64)
    got = ref.attcat(A, c)
    want = np.zeros(5)
    for l in range(A.shape[0]):
        for j in range(5):
            want[j] += np.mean([A[l, h, i, j] for h in range(A.shape[1]) for i in range(5)]) * c[l, j]
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_placement_in_a_growing_window_and_refusals(tmp_path):
    torch.manual_seed(0)
    policy = NanoPolicy().eval()
    rec = Recorder(policy, "blocks.*.attn", TARGETS, reductions=True, token_positions=lambda n: list(range(5 - n, 5)))
    p = tmp_path / "g.h5"
    with rec:
        rec.begin_episode(str(p), tokens=["l", "o1", "a1", "o", "a"])
        for n in (3, 5):
            with torch.no_grad():
                policy(torch.randn(1, n, 6))
        rec.end_episode()
    with h5py.File(p, "r") as f:
        vn = f["steps/layer_tokens/value_norm"][()]
        g = f["steps/layer_tokens/gxi/action"][()]
    assert (vn[0, :, :2, :] == 0).all() and (vn[0, :, :, :2] == 0).all() and (vn[0, :, 2:, 2:] > 0).any()
    assert (g[0, :, :2] == 0).all() and (g[1] != 0).any()
    # Causal: a token adds nothing to an earlier query.
    assert np.allclose(np.triu(vn[1, 0], 1), 0)
    from faith_models import FixedPolicy

    with pytest.raises(RecorderError, match="value norms need minGPT-style attention"):
        Recorder(FixedPolicy(torch.zeros(1, 3, 3), 4), "attn", TARGETS, reductions=True)
    with pytest.raises(RecorderError, match="reductions must be"):
        Recorder(policy, "blocks.*.attn", TARGETS, reductions="bogus")
