"""The recorded attention is what each module computed and used; the recorded gradients are
torch.autograd.grad of each target with respect to those very tensors."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from attnscope_recorder import Recorder, RecorderError, select_modules

from models import TARGETS, Keep, MHAPolicy, NanoPolicy, mha_reference, target_action, target_features

torch.set_num_threads(1)


def _close(a, b, atol=1e-6, rtol=1e-5, what=""):
    a = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
    b = b.detach().cpu().numpy() if isinstance(b, torch.Tensor) else np.asarray(b)
    assert a.shape == b.shape, f"{what}: shape {a.shape} != {b.shape}"
    err = np.max(np.abs(a - b)) if a.size else 0.0
    assert np.allclose(a, b, atol=atol, rtol=rtol), f"{what}: max abs diff {err}"


def _keep_reference(policy, x, attn_attr="attn"):
    """The kept attention tensors (via a `Keep` module in place of attn_dropout, no hooks) and
    autograd.grad of each target with respect to them."""
    ref = copy.deepcopy(policy)
    keeps = []
    for b in ref.blocks:
        k = Keep()
        getattr(b, attn_attr).attn_dropout = k
        keeps.append(k)
    with torch.enable_grad():
        out = ref(x)
        atts = [k.kept[0] for k in keeps]
        assert all(a.requires_grad for a in atts)
        ga = torch.autograd.grad(target_action(out), atts, retain_graph=True)
        gf = torch.autograd.grad(target_features(out), atts)
    return out, atts, {"action": ga, "action_features": gf}


def _check_against(rec, atts, grads, atol=1e-6, rtol=1e-5):
    last = rec.last
    L = len(atts)
    assert last["attn"]["self"].shape[0] == L
    for l in range(L):
        _close(last["attn"]["self"][l], atts[l][0], atol, rtol, f"attn layer {l}")
        for t in ("action", "action_features"):
            g = last["grad"][t]["self"][l]
            assert np.abs(g).max() > 0, f"grad {t} layer {l} is all zero"
            _close(g, grads[t][l][0], atol, rtol, f"grad {t} layer {l}")


@pytest.mark.parametrize("grad_mode", ["no_grad", "enable_grad"])
def test_nanogpt_attn_dropout(grad_mode):
    torch.manual_seed(0)
    policy = NanoPolicy().eval()
    x = torch.randn(1, 5, 6)
    out_ref, atts, grads = _keep_reference(policy, x)
    rec = Recorder(policy, "blocks.*.attn", TARGETS)
    assert [l.hooked for l in rec.layers] == [b.attn.attn_dropout for b in policy.blocks]
    with rec:
        ctx = torch.no_grad() if grad_mode == "no_grad" else torch.enable_grad()
        with ctx:
            out = policy(x)
    assert torch.equal(out["action"], out_ref["action"].detach())
    assert out["action"].requires_grad == (grad_mode == "enable_grad")
    _check_against(rec, atts, grads)
    # The two targets differ: each has its own gradient.
    assert not np.allclose(rec.last["grad"]["action"]["self"], rec.last["grad"]["action_features"]["self"])


def test_nanogpt_naming_the_dropout_itself():
    torch.manual_seed(1)
    policy = NanoPolicy().eval()
    x = torch.randn(1, 5, 6)
    _, atts, grads = _keep_reference(policy, x)
    names = [f"blocks.{i}.attn.attn_dropout" for i in range(len(policy.blocks))]
    with Recorder(policy, names, TARGETS) as rec, torch.no_grad():
        policy(x)
    _check_against(rec, atts, grads)
    # A predicate picks the same modules.
    pred = select_modules(policy, lambda n, m: n.endswith("attn_dropout"))
    assert [n for n, _ in pred] == names


def test_frozen_weights_still_give_gradients():
    """Nothing requires grad: the first layer's probabilities have no history; the recorder
    makes them a leaf with the same values, and the gradients are the same as with live weights."""
    torch.manual_seed(2)
    policy = NanoPolicy().eval()
    x = torch.randn(1, 5, 6)
    _, atts, grads = _keep_reference(policy, x)
    for p in policy.parameters():
        p.requires_grad_(False)
    with Recorder(policy, "blocks.*.attn", TARGETS) as rec, torch.no_grad():
        policy(x)
    _check_against(rec, atts, grads)


@pytest.mark.parametrize("batch_first", [True, False])
def test_multihead_attention(batch_first):
    torch.manual_seed(3)
    policy = MHAPolicy(batch_first=batch_first).eval()
    x = torch.randn(1, 5, 6)
    with torch.no_grad():
        plain = policy(x)["action"]
    with torch.enable_grad():
        out_ref, atts = mha_reference(policy, x)
        ga = torch.autograd.grad(target_action(out_ref), atts, retain_graph=True)
        gf = torch.autograd.grad(target_features(out_ref), atts)
    # The reference computes what nn.MultiheadAttention computes.
    _close(out_ref["action"], plain, 1e-5, 1e-5, "reference vs module")
    rec = Recorder(policy, "blocks.*.attn", TARGETS)
    assert all(l.mode == "mha" for l in rec.layers)
    with rec, torch.no_grad():
        out = policy(x)
    _close(out["action"], plain, 1e-6, 1e-5, "recorded action vs unrecorded")
    _check_against(rec, atts, {"action": ga, "action_features": gf}, atol=1e-5, rtol=1e-4)
    # Detached again: the module's own forward is back.
    assert "forward" not in policy.blocks[0].attn.__dict__
    assert "forward" not in policy.__dict__


def test_mha_returned_weights_have_no_gradient_path():
    """Why the recorder does not use what nn.MultiheadAttention returns: the gradient of the
    output with respect to the returned weights is zero (or not defined)."""
    torch.manual_seed(4)
    m = nn.MultiheadAttention(16, 2, batch_first=True)
    x = torch.randn(1, 4, 16)
    out, w = m(x, x, x, need_weights=True, average_attn_weights=False)
    (g,) = torch.autograd.grad(out.pow(2).sum(), [w], allow_unused=True)
    assert g is None or float(g.abs().max()) == 0.0


def test_mha_forward_matches_module_with_masks_and_options():
    from attnscope_recorder.capture.mha import mha_forward

    torch.manual_seed(5)
    for kw in [dict(), dict(add_bias_kv=True), dict(add_zero_attn=True), dict(kdim=8, vdim=12)]:
        m = nn.MultiheadAttention(16, 4, batch_first=True, **kw).eval()
        q = torch.randn(2, 3, 16)
        k = torch.randn(2, 5, kw.get("kdim", 16))
        v = torch.randn(2, 5, kw.get("vdim", 16))
        kpm = torch.tensor([[False] * 5, [False, False, False, True, True]])
        am = torch.zeros(3, 5, dtype=torch.bool)
        am[0, 4] = True
        ref_o, ref_w = m(q, k, v, key_padding_mask=kpm, attn_mask=am, average_attn_weights=False)
        got = []
        o, w = mha_forward(m, lambda p: got.append(p), q, k, v, key_padding_mask=kpm, attn_mask=am,
                           average_attn_weights=False)
        _close(o, ref_o, 1e-6, 1e-5, f"output {kw}")
        _close(w, ref_w, 1e-6, 1e-5, f"weights {kw}")
        assert got[0] is not None and got[0].shape[:2] == (2, 4)


def test_targets_from_one_forward_pass():
    torch.manual_seed(6)
    policy = NanoPolicy().eval()
    calls = []
    policy.head.register_forward_hook(lambda *a: calls.append(1))
    targets = dict(TARGETS)
    targets["first_dim"] = (lambda out: out["action"][0, 0], "a_t[0]")
    with Recorder(policy, "blocks.*.attn", targets) as rec, torch.no_grad():
        for _ in range(3):
            policy(torch.randn(1, 5, 6))
    assert len(calls) == 3, "one forward per step, whatever the number of targets"
    assert set(rec.last["grad"]) == {"action", "action_features", "first_dim"}


def test_errors_are_clear():
    policy = NanoPolicy().eval()
    with pytest.raises(RecorderError, match="matches"):
        Recorder(policy, "nothing.*", TARGETS)
    with Recorder(policy, "blocks.*.attn", TARGETS):
        with torch.inference_mode():
            with pytest.raises(RecorderError, match="inference_mode"):
                policy(torch.randn(1, 5, 6))
    bad = {"vector": (lambda out: out["action"][0], "not a scalar")}
    with Recorder(policy, "blocks.*.attn", bad):
        with pytest.raises(RecorderError, match="scalar"):
            policy(torch.randn(1, 5, 6))
    # Detached after an error: plain forward again.
    assert "forward" not in policy.__dict__
    policy(torch.randn(1, 5, 6))


def test_layer_not_run_is_reported():
    policy = NanoPolicy().eval()
    extra = NanoPolicy().blocks[0].attn
    policy.unused = extra
    with Recorder(policy, ["blocks.0.attn", "unused"], TARGETS):
        with pytest.raises(RecorderError, match="unused"):
            policy(torch.randn(1, 5, 6))


class EncoderPolicy(nn.Module):
    """torch's own nn.TransformerEncoder, whose layers call self_attn with need_weights=False."""

    def __init__(self, d=32, h=4, layers=2, n=5):
        super().__init__()
        self.inp = nn.Linear(6, d)
        layer = nn.TransformerEncoderLayer(d, h, dim_feedforward=64, dropout=0.1, batch_first=True)
        self.enc = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.head = nn.Linear(d, 7)

    def forward(self, x):
        f = self.enc(self.inp(x))[:, -1]
        return {"action": self.head(f), "features": f}


def test_transformer_encoder_layers():
    torch.manual_seed(7)
    policy = EncoderPolicy().eval()
    x = torch.randn(1, 5, 6)
    with torch.no_grad():
        plain = policy(x)["action"]        # may take torch's fused encoder kernel
    # The reference: the same stack with every self_attn's softmax exposed by mha_forward, its
    # gradient taken by hand.
    from attnscope_recorder.capture.mha import mha_forward
    import types
    ref = copy.deepcopy(policy)
    kept = []
    for layer in ref.enc.layers:
        def fwd(mod, *a, **kw):
            return mha_forward(mod, lambda p: kept.append(p), *a, **kw)
        layer.self_attn.forward = types.MethodType(fwd, layer.self_attn)
    with torch.enable_grad():
        out_ref = ref(x)
        g_ref = torch.autograd.grad(target_action(out_ref), kept)
    rec = Recorder(policy, "enc.layers.*.self_attn", TARGETS)
    with rec, torch.no_grad():
        out = policy(x)
    _close(out["action"], plain, 1e-6, 1e-5, "action")
    a = rec.last["attn"]["self"]
    assert a.shape == (2, 4, 5, 5)
    np.testing.assert_allclose(a.sum(-1), 1.0, atol=1e-6)
    for l in range(2):
        _close(a[l], kept[l][0], 1e-7, 1e-6, f"attn {l}")
        _close(rec.last["grad"]["action"]["self"][l], g_ref[l][0], 1e-7, 1e-5, f"grad {l}")
    assert np.abs(rec.last["grad"]["action"]["self"]).max() > 0


def test_last_step_is_a_typed_record():
    from attnscope_recorder import StepRecord

    torch.manual_seed(8)
    policy = NanoPolicy().eval()
    x = torch.randn(1, 5, 6)
    with Recorder(policy, "blocks.*.attn", TARGETS) as rec, torch.no_grad():
        out = policy(x)
    last = rec.last
    assert isinstance(last, StepRecord)
    assert last["attn"] is last.attn and last["grad"] is last.grad and last.n_tokens == 5
    # The target values are the targets' own values on this output.
    assert last.targets["action"] == pytest.approx(float(target_action(out)), rel=1e-6)
    assert last.targets["action_features"] == pytest.approx(float(target_features(out)), rel=1e-6)
    with pytest.raises(KeyError, match="no field"):
        last["nothing"]
