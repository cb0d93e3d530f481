"""Targets beyond a dict of tensors: taps on inner modules, distributions as outputs, the
per-step target values on file, and the warning on a degenerate target."""

from __future__ import annotations

import copy
import warnings

import h5py
import numpy as np
import pytest
import torch
from torch import distributions as D
from torch import nn

from attnscope_recorder import Recorder, RecorderError, TargetWarning

from models import TARGETS, Keep, NanoPolicy

torch.set_num_threads(1)


class DistPolicy(nn.Module):
    """NanoPolicy whose output is a distribution: a Normal, or a mixture of them."""

    def __init__(self, mixture=False):
        super().__init__()
        self.net = NanoPolicy()
        self.mixture = mixture
        self.logits = nn.Linear(32, 3)

    def forward(self, x):
        out = self.net(x)
        if not self.mixture:
            return D.Normal(out["action"], torch.ones_like(out["action"]) * 0.1)
        f = out["features"]
        comp = D.Independent(D.Normal(out["action"][:, None].repeat(1, 3, 1), torch.ones(1, 3, 7) * 0.1), 1)
        return D.MixtureSameFamily(D.Categorical(logits=self.logits(f)), comp)


def test_taps_give_the_inner_tensor_on_the_graph():
    """A target on the input of ln_f (via taps) has the gradient a hand-made hook gives."""
    torch.manual_seed(0)
    policy = NanoPolicy().eval()
    x = torch.randn(1, 5, 6)
    ref = copy.deepcopy(policy)
    keeps = []
    for b in ref.blocks:
        b.attn.attn_dropout = Keep()
        keeps.append(b.attn.attn_dropout)
    seen = []
    ref.ln_f.register_forward_pre_hook(lambda m, a: seen.append(a[0]))
    ref(x)
    want = torch.autograd.grad(0.5 * seen[0][0, -1].pow(2).sum(), [k.kept[0] for k in keeps])
    targets = {"pre_ln_f": (lambda out, taps: 0.5 * taps["h"][0, -1].pow(2).sum(), "0.5||h||^2")}
    with Recorder(policy, "blocks.*.attn", targets, taps={"h": ("ln_f", "input")},
                  series={"h": lambda out, taps: taps["h"][0, -1]}) as rec, torch.no_grad():
        policy(x)
    for l in range(3):
        np.testing.assert_allclose(rec.last.grad["pre_ln_f"]["self"][l], want[l][0].numpy(), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(rec.last.series["h"], seen[0][0, -1].detach().numpy(), rtol=1e-6)
    assert rec.last.targets["pre_ln_f"] == pytest.approx(0.5 * float(seen[0][0, -1].pow(2).sum()), rel=1e-6)


def test_taps_refuse_what_they_cannot_read():
    policy = NanoPolicy().eval()
    with pytest.raises(RecorderError, match="no module 'ln_g'"):
        Recorder(policy, "blocks.*.attn", TARGETS, taps={"h": "ln_g"})
    with pytest.raises(RecorderError, match="'input' or 'output'"):
        Recorder(policy, "blocks.*.attn", TARGETS, taps={"h": ("ln_f", "middle")})
    policy.unused = nn.Identity()
    t = {"u": (lambda out, taps: taps["u"].sum(), "")}
    with Recorder(policy, "blocks.*.attn", t, taps={"u": "unused"}):
        with pytest.raises(RecorderError, match="did not run during the step: u"):
            policy(torch.randn(1, 5, 6))


@pytest.mark.parametrize("mixture", [False, True])
def test_distribution_outputs(mixture):
    """A target on a distribution's mean; under no_grad the distribution goes back detached,
    inner distributions too, with the same values."""
    torch.manual_seed(1)
    policy = DistPolicy(mixture).eval()
    x = torch.randn(1, 5, 6)
    with torch.no_grad():
        plain = policy(x)
    t = {"mean": (lambda d: 0.5 * d.mean[0].pow(2).sum(), "0.5||mean||^2")}
    with Recorder(policy, "net.blocks.*.attn", t) as rec, torch.no_grad():
        out = policy(x)
    assert isinstance(out, type(plain))
    assert not out.mean.requires_grad
    if mixture:
        assert not out.component_distribution.base_dist.loc.requires_grad
        assert not out.mixture_distribution.logits.requires_grad
    assert torch.equal(out.mean, plain.mean)
    assert np.abs(rec.last.grad["mean"]["self"]).max() > 0
    # With gradients on, the caller gets the graph.
    with Recorder(policy, "net.blocks.*.attn", t), torch.enable_grad():
        assert policy(x).mean.requires_grad


def test_not_a_module_and_unmatched_layers_say_what_would_do():
    class Agent:                     # a plain class holding modules, as BAKU's BCAgent
        def __init__(self):
            self.actor = NanoPolicy()
            self.encoder = {"cam": nn.Conv2d(3, 4, 3)}
            self.lr = 1e-4

    with pytest.raises(RecorderError) as e:
        Recorder(Agent(), "blocks.*.attn", TARGETS)
    msg = str(e.value)
    assert "Agent is not a torch.nn.Module" in msg and "actor (NanoPolicy)" in msg
    assert "encoder['cam'] (Conv2d)" in msg and "lr" not in msg
    with pytest.raises(RecorderError) as e:
        Recorder(NanoPolicy(), "transformer.h.*.attn", TARGETS)
    msg = str(e.value)
    assert "blocks.0.attn, blocks.1.attn, blocks.2.attn" in msg and "'blocks.*.attn'" in msg


def _record(path, targets, steps=4, seed=0, **kw):
    torch.manual_seed(seed)
    policy = NanoPolicy().eval()
    g = torch.Generator().manual_seed(seed)
    values = []
    with Recorder(policy, "blocks.*.attn", targets) as rec:
        rec.begin_episode(str(path), tokens=[f"t{i}" for i in range(5)], **kw)
        for _ in range(steps):
            with torch.no_grad():
                out = policy(torch.randn(1, 5, 6, generator=g))
            values.append({k: float(v[0](out)) for k, v in targets.items()})
            rec.log(reward=0.0)
        rec.end_episode()
    return rec, values


def test_target_values_on_file(tmp_path):
    p = tmp_path / "ep.h5"
    targets = {"action": TARGETS["action"], "first": (lambda out: out["action"][0, 0], "a_t[0]")}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TargetWarning)
        _, values = _record(p, targets)
    with h5py.File(p, "r") as f:
        for k in targets:
            ds = f[f"steps/target/{k}"]
            assert ds.dtype == np.float32 and ds.shape == (4,)
            np.testing.assert_allclose(ds[()], [v[k] for v in values], rtol=1e-6)


def test_warning_on_constant_and_faint_targets(tmp_path):
    """0.5*||LayerNorm output||^2 (NanoPolicy's features), offset by 1000, is nearly the same at
    every step and its gradients are faint: warned, with the numbers, in the file; the action
    target is not."""
    p = tmp_path / "ep.h5"
    targets = {"action": TARGETS["action"],
               "action_features": (lambda out: 0.5 * out["features"][0].pow(2).sum() + 1000.0, "")}
    with pytest.warns(TargetWarning, match="action_features"):
        rec, values = _record(p, targets, steps=5)
    with h5py.File(p, "r") as f:
        w = f["steps/grad/action_features"].attrs["warning"]
        assert "warning" not in f["steps/grad/action"].attrs
        feats = np.asarray(f["steps/target/action_features"][()], dtype=np.float64)
        lo, hi = feats.min(), feats.max()
        spread = (hi - lo) / max(abs(lo), abs(hi))
        assert spread < 1e-5                       # the premise, measured here
        assert "constant over the episode" in w and f"{lo:.9g}" in w and f"{spread:.2g}" in w
        ga = np.sqrt(np.mean(f["steps/grad/action/self"][()].astype(np.float64) ** 2))
        gf = np.sqrt(np.mean(f["steps/grad/action_features/self"][()].astype(np.float64) ** 2))
        ya = np.sqrt(np.mean(np.asarray(f["steps/target/action"][()], dtype=np.float64) ** 2))
        rel = (ga / ya) / (gf / np.sqrt(np.mean(feats ** 2)))
        assert rel >= 100 and f"{rel:.0f}x below action's" in w and "for its size" in w


def test_a_small_target_is_not_a_faint_one(tmp_path):
    """A target whose gradients are small because the target is small (a trained policy's small
    actions: 0.5 ||a||^2 scaled down) is not warned: its gradient for its size is the other's."""
    p = tmp_path / "ep.h5"
    targets = {"action": TARGETS["action"],
               "small": (lambda out: 1e-4 * 0.5 * out["action"][0].pow(2).sum(), "1e-4 * 0.5*||a||^2")}
    with warnings.catch_warnings():
        warnings.simplefilter("error", TargetWarning)
        _record(p, targets, steps=5)
    with h5py.File(p, "r") as f:
        assert "warning" not in f["steps/grad/small"].attrs
        gs = np.sqrt(np.mean(f["steps/grad/small/self"][()].astype(np.float64) ** 2))
        ga = np.sqrt(np.mean(f["steps/grad/action/self"][()].astype(np.float64) ** 2))
        assert ga / gs > 1000                       # 10^4 smaller gradients, as the old check warned of


def test_no_warning_on_healthy_targets(tmp_path):
    p = tmp_path / "ep.pkl"
    targets = {"action": TARGETS["action"], "first": (lambda out: out["action"][0, 0] + 3.0, "a_t[0] + 3")}
    with warnings.catch_warnings():
        warnings.simplefilter("error", TargetWarning)
        _record(p, targets)
    import pickle

    with open(p, "rb") as fh:
        tree = pickle.load(fh)
    assert "warning" not in tree["steps"]["grad"]["action"] and "warning" not in tree["steps"]["grad"]["first"]
    assert tree["steps"]["target"]["first"].shape == (4,)


def test_the_checks_redone_on_a_file_and_a_stale_warning_rewritten(tmp_path, capsys):
    """`checks.file_warnings` makes on what a file stores the warnings its writer made (both
    ways: a faint target warned, a small one not), also from the gradient tensors where the file
    has no per-step RMS (files written before it was stored); `--rewrite` replaces a stale warning
    (a file recorded under an older rule) and leaves a current one as it is."""
    from attnscope_recorder import checks

    p = tmp_path / "ep.h5"
    targets = {"action": TARGETS["action"],
               "action_features": (lambda out: 0.5 * out["features"][0].pow(2).sum() + 1000.0, ""),
               "small": (lambda out: 1e-4 * 0.5 * out["action"][0].pow(2).sum(), "1e-4 * 0.5*||a||^2")}
    with pytest.warns(TargetWarning):
        _record(p, targets, steps=5)
    with h5py.File(p, "r") as f:
        stored = {t: f[f"steps/grad/{t}"].attrs["warning"] for t in targets if "warning" in f[f"steps/grad/{t}"].attrs}
    assert set(stored) == {"action_features"}
    assert checks.file_warnings(str(p)) == stored
    # Without steps/grad/<t>/rms: the same from the gradient tensors.
    old = tmp_path / "old.h5"
    with h5py.File(p, "r") as src, h5py.File(old, "w") as dst:
        for k in src:
            src.copy(src[k], dst, name=k)
        for k, v in src.attrs.items():
            dst.attrs[k] = v
        for t in targets:
            del dst[f"steps/grad/{t}/rms"]
        dst["steps/grad/small"].attrs["warning"] = "its gradients (RMS 1e-05) are 10000x below action's (the old rule)"
    assert checks.file_warnings(str(old)) == stored
    assert checks.main([str(old), "--rewrite"]) == 0
    out = capsys.readouterr().out
    assert "target 'small': was: its gradients (RMS 1e-05)" in out and "now: no warning" in out
    with h5py.File(old, "r") as f:
        assert "warning" not in f["steps/grad/small"].attrs
        assert f["steps/grad/action_features"].attrs["warning"] == stored["action_features"]
    assert checks.main([str(old), "--rewrite"]) == 0
    assert "the warnings are current" in capsys.readouterr().out


def test_the_committed_samples_warnings_are_current():
    """The bundled samples' stored warnings are what the checks say today (a rule changed after
    a recording: `python -m attnscope_recorder.checks FILE --rewrite`)."""
    import glob
    import os

    from attnscope_recorder import checks

    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    paths = sorted(glob.glob(os.path.join(repo, "samples", "*.h5")))
    if not paths:
        pytest.skip("no samples/*.h5 in the checkout")
    for p in paths:
        with h5py.File(p, "r") as f:
            stored = {t: f[f"steps/grad/{t}"].attrs["warning"] for t in f["steps/grad"]
                      if "warning" in f[f"steps/grad/{t}"].attrs}
        assert checks.file_warnings(p) == stored, p
