"""AttnLRP and CP-LRP (Achtibat et al., ICML 2024; the LXT library's efficient rules) for a
minGPT-style trunk, as a patched backward in the replay: the forward is unchanged, and the
gradient of the target with respect to the tokens' vectors at the trunk's input, times those
vectors, is the relevance of each token (`R_j = sum_d x_jd * dy/dx_jd`).

The rules, as LXT implements them in the gradient x input framework (lxt/efficient/rules.py,
patches.py; written here from their description, not copied):
- LayerNorm: the identity rule, by stopping the gradient through the standard deviation
  (y = (x - mean) / stop_gradient(std) * weight + bias);
- element-wise activations (GELU): the identity rule, backward = (f(x) / x) * grad;
- attention: AttnLRP divides the gradient reaching q and k by 4 and v by 2 (the uniform rule of
  the two matrix products); CP-LRP stops the gradient at q and k (relevance flows through the
  values only);
- dropout: off (the replay runs in eval mode).

What is patched: every `nn.LayerNorm`, `nn.GELU` and minGPT attention module (one with `c_attn`,
`c_proj`, `n_head`, `attn_dropout` and a causal `bias` buffer: BAKU's and the bundled policy's)
inside the trunk, and MLP modules with `c_fc` and `c_proj` that call GELU as a function (BAKU's
`MLP`). The head above the trunk keeps its plain gradient (LXT explains its logit heads the same
way). A target 0.5 ||a||^2 is explained by its plain gradient at the top, so the relevances sum to
about 2y for a conservative trunk (the ranking does not depend on that factor).
"""

from __future__ import annotations

import contextlib
import math
import types
from typing import Iterator, List

import torch
import torch.nn.functional as F
from torch import nn

RULES = ("attnlrp", "cp-lrp")


class _DivideGradient(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, factor):
        ctx.factor = factor
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g):
        return g / ctx.factor, None


class _IdentityRule(torch.autograd.Function):
    """y = fn(x); backward: (y / (x + eps)) * grad."""

    @staticmethod
    def forward(ctx, x, fn):
        y = fn(x)
        ctx.save_for_backward(y / (x + 1e-10))
        return y

    @staticmethod
    def backward(ctx, g):
        (ratio,) = ctx.saved_tensors
        return ratio * g, None


def divide_gradient(x: torch.Tensor, factor: float) -> torch.Tensor:
    return _DivideGradient.apply(x, factor)


def identity_rule(fn, x: torch.Tensor) -> torch.Tensor:
    return _IdentityRule.apply(x, fn)


def _ln_forward(self, x):
    mean = x.mean(dim=-1, keepdim=True)
    var = ((x - mean) ** 2).mean(dim=-1, keepdim=True)
    y = (x - mean) / (var + self.eps).sqrt().detach()
    if self.weight is not None:
        y = y * self.weight
    if self.bias is not None:
        y = y + self.bias
    return y


def _gelu_forward(self, x):
    approx = getattr(self, "approximate", "none")
    return identity_rule(lambda t: F.gelu(t, approximate=approx), x)


def _new_gelu(x):
    return 0.5 * x * (1.0 + torch.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * torch.pow(x, 3.0))))


def _mlp_forward(self, x):
    x = self.c_fc(x)
    x = identity_rule(_new_gelu, x)
    x = self.c_proj(x)
    drop = getattr(self, "dropout", None)
    return drop(x) if drop is not None else x


def _attn_forward(rule):
    def forward(self, x):
        B, T, C = x.shape
        q, k, v = self.c_attn(x).split(C, dim=2)
        if rule == "attnlrp":
            q, k, v = divide_gradient(q, 4.0), divide_gradient(k, 4.0), divide_gradient(v, 2.0)
        else:
            q, k = q.detach(), k.detach()
        h = self.n_head
        q = q.view(B, T, h, C // h).transpose(1, 2)
        k = k.view(B, T, h, C // h).transpose(1, 2)
        v = v.view(B, T, h, C // h).transpose(1, 2)
        att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(k.size(-1)))
        att = att.masked_fill(self.bias[:, :, :T, :T] == 0, float("-inf"))
        att = F.softmax(att, dim=-1)
        att = self.attn_dropout(att)
        y = (att @ v).transpose(1, 2).contiguous().view(B, T, C)
        out = self.c_proj(y)
        drop = getattr(self, "resid_dropout", None)
        return drop(out) if drop is not None else out

    return forward


def is_mingpt_attention(m: nn.Module) -> bool:
    return all(hasattr(m, a) for a in ("c_attn", "c_proj", "n_head", "attn_dropout", "bias")) and \
        isinstance(getattr(m, "c_attn"), nn.Linear)


def _is_functional_gelu_mlp(m: nn.Module) -> bool:
    return hasattr(m, "c_fc") and hasattr(m, "c_proj") and not any(isinstance(c, nn.GELU) for c in m.children())


class LRPError(Exception):
    pass


@contextlib.contextmanager
def patched(trunk: nn.Module, rule: str) -> Iterator[List[str]]:
    """Patches the trunk's modules for `rule` ("attnlrp" or "cp-lrp") while inside; yields the
    patched modules' names. A trunk with attention modules of another kind is refused."""
    if rule not in RULES:
        raise LRPError(f"rule {rule!r}: expected one of {', '.join(RULES)}")
    done: List[nn.Module] = []
    names: List[str] = []
    attn = 0
    try:
        for name, m in trunk.named_modules():
            if isinstance(m, nn.LayerNorm):
                fwd = _ln_forward
            elif isinstance(m, nn.GELU):
                fwd = _gelu_forward
            elif is_mingpt_attention(m):
                fwd = _attn_forward(rule)
                attn += 1
            elif _is_functional_gelu_mlp(m):
                fwd = _mlp_forward
            elif isinstance(m, nn.MultiheadAttention):
                raise LRPError(f"{name}: nn.MultiheadAttention has no LRP patch here (minGPT-style attention only)")
            else:
                continue
            if "forward" in m.__dict__:
                raise LRPError(f"{name}: its forward is already replaced (a recorder attached?)")
            m.forward = types.MethodType(fwd, m)
            done.append(m)
            names.append(name)
        if attn == 0:
            raise LRPError("no minGPT-style attention module in the trunk: AttnLRP's patches do not apply")
        yield names
    finally:
        for m in done:
            m.__dict__.pop("forward", None)
