"""The model-parameter randomisation test (Adebayo et al., "Sanity Checks for Saliency Maps",
NeurIPS 2018), cascading from the top: the replayed module's layers are re-initialised one after
another from the output down, and after each, every method's map of a few recorded steps is
computed again (the attention and its gradients recorded anew from the step's stored inputs,
the reductions and the replay's attributions too) and compared with the trained policy's map by
Spearman's rank correlation over the step's removable tokens.

A method whose map stays correlated with the trained one once every layer is random explains the
architecture and the input, not what the policy learned: it is flagged (mean correlation
>= FLAG = 0.8 at the last level: its ranking of the tokens barely changed; with BAKU's 4 removable
tokens a Spearman correlation moves in steps of 0.2, and two unrelated rankings average near 0
with a spread of about 0.6 / sqrt(steps)). The first levels test the head alone: a method that does not use the
gradient (raw attention, rollout) cannot change there, and says so by staying at 1.

Re-initialisation: each parameter tensor of a layer replaced by draws from a normal with the
tensor's own mean and standard deviation (a constant tensor, such as a LayerNorm's initial
scale, by the same constant plus the normal of the layer's weights' spread), seeded; the trained
weights are put back afterwards.

Layers, from the top: the leaf modules with parameters in the reverse of the order they run in a
replay, with each attention layer's block (the module holding it) taken as one layer.
"""

from __future__ import annotations

import contextlib
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

FLAG = 0.8


def layers_from_the_top(module: nn.Module, blocks: Sequence[nn.Module], run: Callable[[], Any]) -> List[Tuple[str, nn.Module]]:
    """The replayed module's layers in the reverse of their running order (a block whose forward
    holds an attention layer counts as one)."""
    names = {m: n for n, m in module.named_modules()}
    block_set = set(id(b) for b in blocks)
    inside = set()
    for b in blocks:
        for m in b.modules():
            if m is not b:
                inside.add(id(m))
    order: List[nn.Module] = []
    hooks = []
    for m in module.modules():
        own = any(True for _ in m.parameters(recurse=False))
        if id(m) in block_set or (own and id(m) not in inside):
            hooks.append(m.register_forward_pre_hook(lambda mod, args: order.append(mod) if mod not in order else None))
    try:
        with torch.no_grad():
            run()
    finally:
        for h in hooks:
            h.remove()
    return [(names.get(m, type(m).__name__) or "(the module)", m) for m in reversed(order)]


@contextlib.contextmanager
def randomised(layers: Sequence[nn.Module], seed: int):
    """The layers' parameters re-initialised while inside; restored after."""
    saved = []
    g = torch.Generator().manual_seed(seed)
    try:
        for m in layers:
            ps = list(m.parameters())
            spread = max([float(p.detach().std()) for p in ps if p.numel() > 1] + [0.0])
            for p in ps:
                saved.append((p, p.detach().clone()))
                with torch.no_grad():
                    d = p.detach()
                    sd = float(d.std()) if d.numel() > 1 else 0.0
                    sd = sd if sd > 0 else (spread or 1.0)
                    p.copy_(float(d.mean()) + sd * torch.randn(p.shape, generator=g, dtype=p.dtype))
        yield
    finally:
        with torch.no_grad():
            for p, v in saved:
                p.copy_(v)


def method_rows(R, inputs, targets: List[str], keys: List[str], readout_pos: int, lrp_ok: bool,
                ig_steps: int, batch: int) -> Dict[str, Dict[str, np.ndarray]]:
    """Every method's readout row of one step (over the step's tokens, the readout's entry 0;
    |value| for the signed ones) from the module as it is now."""
    from .. import relevancy as ref
    from . import attribution as attr

    KEYS = {"chefer_mean": ("chefer", "mean"), "chefer_gradnorm": ("chefer", "gradnorm"),
            "chefer_max": ("chefer", "max"), "raw": ("raw", "mean"), "rollout": ("rollout", "mean"),
            "grad-rollout": ("grad-rollout", "mean"), "gradcam": ("gradcam", "mean"),
            "gradsam": ("gradsam", "mean")}
    A, G, lt = R.record(inputs, targets)
    out: Dict[str, Dict[str, np.ndarray]] = {t: {} for t in targets}
    x = None
    for t in targets:
        for key in keys:
            if key in KEYS:
                m, h = KEYS[key]
                row = ref.readout_row(A, G[t], readout_pos, m, h)
            elif key == "attcat":
                row = np.abs(ref.attcat(A, lt[f"gxi/{t}"]))
            elif key == "value-norm":
                row = ref.value_norm(lt["value_norm"], readout_pos)
            else:
                continue
            row = np.asarray(row, dtype=np.float64).copy()
            row[readout_pos] = 0.0
            out[t][key] = row
    want_attr = [k for k in keys if k in attr.METHODS and (lrp_ok or k == "ig")]
    if want_attr:
        x = R.token_vectors(inputs)
        if "ig" in want_attr:
            ig, _ = attr.integrated_gradients(R, inputs, x, targets, steps=ig_steps, batch=batch)
            for t in targets:
                out[t]["ig"] = np.abs(ig[t])
        for rule in ("attnlrp", "cp-lrp"):
            if rule in want_attr:
                r = attr.lrp_relevance(R, inputs, x, targets, rule)
                for t in targets:
                    out[t][rule] = np.abs(r[t])
        for t in targets:
            for k in want_attr:
                out[t][k][readout_pos] = 0.0
    return out
