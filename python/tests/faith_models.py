"""Models for the faithfulness and spatial tests, and references independent of the recorder."""

from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn


class FixedAttention(nn.Module):
    """Attention with fixed logits per head (a parameter [H, n, n]) over value vectors: each head
    h reads features h*dh..(h+1)*dh of its input. The post-softmax probabilities pass through
    `attn_dropout` (the recorder's capture point); `c_proj` mixes the heads."""

    def __init__(self, logits: torch.Tensor, d: int):
        super().__init__()
        self.n_head = logits.shape[0]
        self.logits = nn.Parameter(logits.clone())
        self.attn_dropout = nn.Identity()
        self.c_proj = nn.Linear(d, d, bias=False)
        nn.init.eye_(self.c_proj.weight)

    def forward(self, x):
        B, n, d = x.shape
        H = self.n_head
        v = x.view(B, n, H, d // H).transpose(1, 2)                       # [B, H, n, dh]
        att = F.softmax(self.logits[None, :, :n, :n].expand(B, -1, -1, -1), dim=-1)
        att = self.attn_dropout(att)
        y = (att @ v).transpose(1, 2).reshape(B, n, d)
        return self.c_proj(y)


class FixedPolicy(nn.Module):
    """One FixedAttention layer with a residual; the action is a linear head of the readout
    token (the last): {"action", "features"}."""

    def __init__(self, logits: torch.Tensor, d: int, a: int = 3):
        super().__init__()
        self.attn = FixedAttention(logits, d)
        self.head = nn.Linear(d, a, bias=False)

    def forward(self, x):
        z = x + self.attn(x)
        f = z[:, -1]
        return {"action": self.head(f), "features": f}


def one_token_policy(n: int = 6, j: int = 2, d: int = 4, seed: int = 0):
    """A policy whose output depends on token j only: the readout attends (logit 30) to token j
    alone while it is there; only token j carries a vector (the others and the readout's own
    residual are 0), so with j knocked out the output is 0 whatever else is kept."""
    g = torch.Generator().manual_seed(seed)
    logits = torch.zeros(1, n, n)
    logits[0, n - 1, :] = -30.0
    logits[0, n - 1, j] = 30.0
    pol = FixedPolicy(logits, d)
    with torch.no_grad():
        pol.head.weight.copy_(torch.randn(pol.head.weight.shape, generator=g))
    x = torch.zeros(1, n, d)
    x[0, j] = torch.randn(d, generator=g)
    return pol.eval(), x


def disagreeing_policy(d: int = 4):
    """Attention and gradient disagree: head 0 puts almost all of the readout's attention on token
    1, but c_proj drops head 0's output (its gradient is 0); head 1 attends uniformly, and only
    token 3 carries a value there. The target depends on token 3 (and, by renormalisation, a
    little on the others), not on what head 0 attends to."""
    n = 5
    logits = torch.zeros(2, n, n)
    logits[0, n - 1, 1] = 5.0
    pol = FixedPolicy(logits, d)
    with torch.no_grad():
        w = torch.eye(d)
        w[: d // 2, : d // 2] = 0.0                                        # drop head 0
        pol.attn.c_proj.weight.copy_(w)
        pol.head.weight.copy_(torch.tensor([[0.0, 0.0, 1.0, 1.0]] * 3)[:, :d])
    x = torch.zeros(1, n, d)
    x[0, :, : d // 2] = torch.randn(n, d // 2, generator=torch.Generator().manual_seed(1))  # head 0: anything
    x[0, 3, d // 2:] = 2.0                                                 # head 1: token 3 only
    return pol.eval(), x


def action_target(out):
    return 0.5 * out["action"][0].pow(2).sum()


def features_target(out):
    return 0.5 * out["features"][0].pow(2).sum()


TARGETS = {"action": (action_target, "0.5*||a||^2"), "action_features": (features_target, "0.5*||f||^2")}


def nano_knockout_forward(policy, x, removed: Optional[torch.Tensor]):
    """models.NanoPolicy's forward written out, with the tokens of `removed` (bool [n]) knocked
    out by -inf logits at their key columns (every query), which is the same as zeroing their
    post-softmax columns and renormalising; rows with no key left are set to 0. Independent of
    the recorder's hooks."""
    z = policy.inp(x) + policy.pos[:, : x.shape[1]]
    n = x.shape[1]
    for b in policy.blocks:
        m = b.attn
        y = b.ln_1(z)
        B, T, C = y.shape
        q, k, v = m.c_attn(y).split(C, dim=2)
        q = q.view(B, T, m.n_head, C // m.n_head).transpose(1, 2)
        k = k.view(B, T, m.n_head, C // m.n_head).transpose(1, 2)
        v = v.view(B, T, m.n_head, C // m.n_head).transpose(1, 2)
        att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(k.size(-1)))
        mask = m.bias[:, :, :T, :T] == 0
        if removed is not None:
            mask = mask | removed.view(1, 1, 1, n)
        att = att.masked_fill(mask, float("-inf"))
        att = torch.nan_to_num(F.softmax(att, dim=-1), nan=0.0)
        o = (att @ v).transpose(1, 2).contiguous().view(B, T, C)
        z = z + m.c_proj(o)
        z = z + b.mlp(b.ln_2(z))
    f = policy.ln_f(z)[:, -1]
    return {"action": policy.head(f), "features": f}


class ConvPolicy(nn.Module):
    """A camera image [B, 3, 32, 32] through a 4 x 4, stride-4 convolution (non-overlapping
    receptive fields: map cell (i, j) sees pixels 4i..4i+3, 4j..4j+3) and a ReLU, a bias that keeps
    every channel active everywhere: F [B, C, 8, 8] (`enc`'s output). The camera token is made
    from F's top-left quarter alone (the image's top-left 16 x 16), so the target depends on
    nothing else of the image. Tokens: [other, cam, action]; one attention layer; the action from
    the action token."""

    def __init__(self, C: int = 8, d: int = 16, seed: int = 0):
        super().__init__()
        from models import NanoAttention

        torch.manual_seed(seed)
        self.enc = nn.Sequential(nn.Conv2d(3, C, 4, 4), nn.ReLU())
        with torch.no_grad():
            self.enc[0].weight.mul_(0.2)
            self.enc[0].bias.fill_(0.5)
        self.to_tok = nn.Linear(C * 16, d)
        self.other = nn.Linear(5, d)
        self.action_token = nn.Parameter(torch.randn(1, 1, d))
        self.attn = NanoAttention(d, 2, 3)
        self.head = nn.Linear(d, 3)

    def forward(self, img, other):
        fm = self.enc(img)
        tok = self.to_tok(fm[:, :, :4, :4].flatten(1))
        b = img.shape[0]
        x = torch.stack([self.other(other), tok, self.action_token[:, 0].expand(b, -1)], dim=1)
        z = x + self.attn(x)
        f = z[:, -1]
        return {"action": self.head(f), "features": f}
