"""AttnLRP and CP-LRP (faith/lrp.py: LXT's rules as a patched backward, the gradient x input form)
against the rules written out explicitly with LXT's own explicit implementation
(lxt.explicit.functional, the ICML paper's: every operation's relevance propagated by its rule:
epsilon for linear maps and additions, uniform for the matrix products, the deep-Taylor softmax
rule, the identity rule for LayerNorm's 1/std and for GELU) on a small minGPT trunk."""

from __future__ import annotations

import importlib.util
import math
import os

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from attnscope_recorder.faith import lrp

from models import NanoPolicy

torch.set_num_threads(1)


def _lxt_explicit():
    """lxt.explicit.functional loaded by path (importing the package would import its
    `efficient` models, which want transformers)."""
    spec = importlib.util.find_spec("lxt")
    if spec is None or not spec.submodule_search_locations:
        pytest.fail("the LXT package (pip install --no-deps lxt==2.1) is needed for the LRP reference; python/ci.sh "
                    "installs it")
    path = os.path.join(list(spec.submodule_search_locations)[0], "explicit", "functional.py")
    s = importlib.util.spec_from_file_location("lxt_explicit_functional", path)
    mod = importlib.util.module_from_spec(s)
    s.loader.exec_module(mod)
    return mod


class _ConstMatmulEpsilon(torch.autograd.Function):
    """CP-LRP's attention (LXT explicit: rules.epsilon_lrp(torch.matmul, eps, attention.detach(), v)):
    the epsilon rule of y = A v with A constant: R_v = v * (A^T (R_y / y))."""

    @staticmethod
    def forward(ctx, a, v, eps):
        y = a @ v
        ctx.save_for_backward(a, v, y)
        ctx.eps = eps
        return y

    @staticmethod
    def backward(ctx, r):
        a, v, y = ctx.saved_tensors
        stab = y + ctx.eps * torch.where(y >= 0, torch.ones_like(y), -torch.ones_like(y))
        return None, v * (a.transpose(-2, -1) @ (r / stab)), None


class _Identity(torch.autograd.Function):
    """The identity rule (relevance passes unchanged: AttnLRP eq. 9) for GELU."""

    @staticmethod
    def forward(ctx, x):
        return F.gelu(x)

    @staticmethod
    def backward(ctx, r):
        return r


def explicit_relevance(lf, policy: NanoPolicy, x: torch.Tensor, rule: str) -> np.ndarray:
    """NanoPolicy's forward written with LXT's explicit rules; the relevance at x for the target
    0.5 ||a||^2, whose relevance at the action is a * a (its gradient x input)."""
    # The epsilon rules' stabilisers made negligible (double precision): the rules themselves
    # are compared, not their epsilons.
    e = 1e-14
    lin = lambda m, h: lf.linear_epsilon(h, m.weight, m.bias, e)  # noqa: E731
    ln = lambda m, h: lf.layer_norm_grad_fn.apply(h, m.weight, m.bias, m.eps, e)  # noqa: E731
    add = lambda a, b: lf.add2(a, b, False, e)  # noqa: E731
    mm = lambda a, b: lf.matmul(a, b, False, e)  # noqa: E731
    x = x.clone().requires_grad_(True)
    z = add(lin(policy.inp, x), policy.pos[:, : x.shape[1]].expand(x.shape[0], -1, -1))
    for b in policy.blocks:
        m = b.attn
        y = ln(b.ln_1, z)
        B, T, C = y.shape
        q, k, v = lin(m.c_attn, y).split(C, dim=2)
        h = m.n_head
        q = q.reshape(B, T, h, C // h).transpose(1, 2)
        k = k.reshape(B, T, h, C // h).transpose(1, 2)
        v = v.reshape(B, T, h, C // h).transpose(1, 2)
        if rule == "cp-lrp":
            with torch.no_grad():
                s = (q @ k.transpose(-2, -1)) / math.sqrt(C // h)
                att = torch.softmax(s.masked_fill(m.bias[:, :, :T, :T] == 0, float("-inf")), -1)
            o = _ConstMatmulEpsilon.apply(att, v, e).transpose(1, 2).reshape(B, T, C)
        else:
            s = mm(q, k.transpose(-2, -1))
            s = s.masked_fill(m.bias[:, :, :T, :T] == 0, float("-inf"))
            att = lf.softmax(s, -1, temperature=math.sqrt(C // h))
            o = mm(att, v).transpose(1, 2).reshape(B, T, C)
        z = add(z, lin(m.c_proj, o))
        u = ln(b.ln_2, z)
        u = lin(b.mlp[0], u)
        u = _Identity.apply(u)
        u = lin(b.mlp[2], u)
        z = add(z, u)
    f = ln(policy.ln_f, z)[:, -1]
    a = lin(policy.head, f)
    a.backward(a.detach() * a.detach())
    return x.grad[0].sum(-1).double().numpy()


def efficient_relevance(policy: NanoPolicy, x: torch.Tensor, rule: str) -> np.ndarray:
    x = x.clone().requires_grad_(True)
    with lrp.patched(policy, rule):
        out = policy(x)
        y = 0.5 * out["action"][0].pow(2).sum()
        (g,) = torch.autograd.grad(y, x)
    return (x * g)[0].sum(-1).detach().double().numpy()


@pytest.mark.parametrize("rule", ["attnlrp", "cp-lrp"])
def test_patched_backward_equals_lxts_explicit_rules(rule):
    lf = _lxt_explicit()
    torch.manual_seed(0)
    policy = NanoPolicy(d=16, h=4, layers=2).double().eval()
    for seed in range(3):
        g = torch.Generator().manual_seed(seed)
        x = torch.randn(1, 5, 6, generator=g, dtype=torch.float64)
        want = explicit_relevance(lf, policy, x, rule)
        got = efficient_relevance(policy, x, rule)
        np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-10 * np.abs(want).max())
    # The two rules differ (the softmax's share goes to q and k only under AttnLRP).
    assert not np.allclose(efficient_relevance(policy, x, "attnlrp"), efficient_relevance(policy, x, "cp-lrp"))


def test_patches_are_undone_and_unknown_attention_is_refused():
    torch.manual_seed(0)
    policy = NanoPolicy().eval()
    before = {n: type(m).forward for n, m in policy.named_modules()}
    with lrp.patched(policy, "attnlrp") as names:
        assert "blocks.0.attn" in names and "blocks.0.ln_1" in names and "blocks.0.mlp.1" in names
        assert "forward" in policy.blocks[0].attn.__dict__
    assert all("forward" not in m.__dict__ for m in policy.modules())
    assert {n: type(m).forward for n, m in policy.named_modules()} == before
    from faith_models import FixedPolicy

    with pytest.raises(lrp.LRPError, match="no minGPT-style attention"):
        with lrp.patched(FixedPolicy(torch.zeros(1, 3, 3), 4), "attnlrp"):
            pass
    with pytest.raises(lrp.LRPError, match="rule 'lrp'"):
        with lrp.patched(policy, "lrp"):
            pass
