"""Small models with each kind of attention module, and independent references for the tests."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class Keep(nn.Module):
    """Identity that keeps its input: swapped in for `attn_dropout` to get, without any hook, the
    very tensor the attention module computed and used."""

    def __init__(self):
        super().__init__()
        self.kept = []

    def forward(self, x):
        self.kept.append(x)
        return x


class NanoAttention(nn.Module):
    """nanoGPT's CausalSelfAttention, the non-flash branch."""

    def __init__(self, d: int, h: int, n_max: int, dropout: float = 0.0):
        super().__init__()
        self.n_head = h
        self.c_attn = nn.Linear(d, 3 * d)
        self.c_proj = nn.Linear(d, d)
        self.attn_dropout = nn.Dropout(dropout)
        self.resid_dropout = nn.Dropout(dropout)
        self.register_buffer("bias", torch.tril(torch.ones(n_max, n_max)).view(1, 1, n_max, n_max))

    def forward(self, x):
        B, T, C = x.size()
        q, k, v = self.c_attn(x).split(C, dim=2)
        k = k.view(B, T, self.n_head, C // self.n_head).transpose(1, 2)
        q = q.view(B, T, self.n_head, C // self.n_head).transpose(1, 2)
        v = v.view(B, T, self.n_head, C // self.n_head).transpose(1, 2)
        att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(k.size(-1)))
        att = att.masked_fill(self.bias[:, :, :T, :T] == 0, float("-inf"))
        att = F.softmax(att, dim=-1)
        att = self.attn_dropout(att)
        y = att @ v
        y = y.transpose(1, 2).contiguous().view(B, T, C)
        return self.resid_dropout(self.c_proj(y))


class NanoBlock(nn.Module):
    def __init__(self, d, h, n_max):
        super().__init__()
        self.ln_1 = nn.LayerNorm(d)
        self.attn = NanoAttention(d, h, n_max)
        self.ln_2 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))

    def forward(self, x):
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


class NanoPolicy(nn.Module):
    """Tokens in, a dict out: an action from the last token and its features."""

    def __init__(self, d=32, h=4, layers=3, n=5, a=7, din=6):
        super().__init__()
        self.inp = nn.Linear(din, d)
        self.pos = nn.Parameter(torch.randn(1, n, d) * 0.1)
        self.blocks = nn.ModuleList(NanoBlock(d, h, n) for _ in range(layers))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, a)

    def forward(self, x):
        z = self.inp(x) + self.pos[:, : x.shape[1]]
        for b in self.blocks:
            z = b(z)
        f = self.ln_f(z)[:, -1]
        return {"action": self.head(f), "features": f}


class MHABlock(nn.Module):
    def __init__(self, d, h, batch_first):
        super().__init__()
        self.ln_1 = nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, h, batch_first=batch_first)
        self.ln_2 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))
        self.batch_first = batch_first

    def forward(self, x, mask):
        y = self.ln_1(x)
        # need_weights=False: torch 2 takes scaled_dot_product_attention (no weights at all);
        # torch 1.13 computes them off the path. Either way the recorder must get the real ones.
        a, _ = self.attn(y, y, y, attn_mask=mask, need_weights=False)
        x = x + a
        return x + self.mlp(self.ln_2(x))


class MHAPolicy(nn.Module):
    def __init__(self, d=32, h=4, layers=3, n=5, a=7, din=6, batch_first=True):
        super().__init__()
        self.batch_first = batch_first
        self.inp = nn.Linear(din, d)
        self.pos = nn.Parameter(torch.randn(1, n, d) * 0.1)
        self.blocks = nn.ModuleList(MHABlock(d, h, batch_first) for _ in range(layers))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, a)
        self.register_buffer("mask", torch.ones(n, n, dtype=torch.bool).triu(1))

    def forward(self, x):
        z = self.inp(x) + self.pos[:, : x.shape[1]]
        if not self.batch_first:
            z = z.transpose(0, 1)
        for b in self.blocks:
            z = b(z, self.mask)
        if not self.batch_first:
            z = z.transpose(0, 1)
        f = self.ln_f(z)[:, -1]
        return {"action": self.head(f), "features": f}


def mha_reference(policy: MHAPolicy, x):
    """MHAPolicy's forward written out with einsum from its parameters: returns the output and
    the softmax tensor of each layer, the very tensors the output is computed from."""
    z = policy.inp(x) + policy.pos[:, : x.shape[1]]
    atts = []
    n = x.shape[1]
    mask = torch.zeros(n, n).masked_fill(policy.mask, float("-inf"))
    for b in policy.blocks:
        m = b.attn
        y = b.ln_1(z)
        d = y.shape[-1]
        h = m.num_heads
        q, k, v = (F.linear(y, w, bb) for w, bb in zip(m.in_proj_weight.chunk(3), m.in_proj_bias.chunk(3)))
        q, k, v = (t.reshape(t.shape[0], n, h, d // h) for t in (q, k, v))
        s = torch.einsum("bihc,bjhc->bhij", q, k) / math.sqrt(d // h) + mask
        att = torch.softmax(s, dim=-1)
        atts.append(att)
        o = torch.einsum("bhij,bjhc->bihc", att, v).reshape(y.shape)
        z = z + m.out_proj(o)
        z = z + b.mlp(b.ln_2(z))
    f = policy.ln_f(z)[:, -1]
    return {"action": policy.head(f), "features": f}, atts


def target_action(out):
    return 0.5 * out["action"][0].pow(2).sum()


def target_features(out):
    return 0.5 * out["features"][0].pow(2).sum()


TARGETS = {
    "action": (target_action, "0.5*||a||^2"),
    "action_features": (target_features, "0.5*||f||^2"),
}
