"""A functional forward for `torch.nn.MultiheadAttention` that exposes its softmax output.

`nn.MultiheadAttention` returns attention weights that are a side branch of the computation
(averaged, or a view taken after the output was computed; in torch 2 with need_weights=False,
no weights at all: scaled_dot_product_attention or the native fast path). A gradient taken with
respect to those returned weights is zero. While recording, the recorder swaps this forward in:
it computes the module's output from the module's own parameters the way torch's slow path does
(torch 1.13's `F.multi_head_attention_forward`), and hands the post-softmax probabilities to a
callback *before* they multiply the values, so the captured tensor is the one on the path to the
output and its gradient is real.

Uses only operations present in torch 1.13 and 2.x.
"""

from __future__ import annotations

import math
from typing import Callable, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor


def _additive(mask: Optional[Tensor], dtype: torch.dtype, what: str) -> Optional[Tensor]:
    if mask is None:
        return None
    if mask.dtype == torch.uint8:
        mask = mask.to(torch.bool)
    if mask.dtype == torch.bool:
        out = torch.zeros(mask.shape, dtype=dtype, device=mask.device)
        return out.masked_fill_(mask, float("-inf"))
    if not torch.is_floating_point(mask):
        raise TypeError(f"{what}: only bool and float masks are supported, not {mask.dtype}")
    return mask.to(dtype)


def _same_map(fn, query: Tensor, key: Tensor, value: Tensor):
    if key is value:
        if query is key:
            x = fn(query)
            return x, x, x
        k = fn(key)
        return fn(query), k, k
    return fn(query), fn(key), fn(value)


def mha_forward(
    m: torch.nn.MultiheadAttention,
    on_probs: Callable[[Tensor], Optional[Tensor]],
    query: Tensor,
    key: Tensor,
    value: Tensor,
    key_padding_mask: Optional[Tensor] = None,
    need_weights: bool = True,
    attn_mask: Optional[Tensor] = None,
    average_attn_weights: bool = True,
    is_causal: bool = False,
) -> Tuple[Tensor, Optional[Tensor]]:
    """The forward of `m`, as `nn.MultiheadAttention.forward` (torch 1.13 and 2.x signature).

    `on_probs` receives the post-softmax probabilities as [B, H, T, S] and may return a tensor of
    the same values to use in their place (the recorder returns a leaf that requires grad when the
    probabilities have no autograd history)."""
    batch_first = getattr(m, "batch_first", False)
    is_batched = query.dim() == 3
    # Keep `query is key is value` true through the transposes: it picks the packed projection.
    if batch_first and is_batched:
        query, key, value = _same_map(lambda x: x.transpose(1, 0), query, key, value)
    if not is_batched:
        query, key, value = _same_map(lambda x: x.unsqueeze(1), query, key, value)
        if key_padding_mask is not None:
            key_padding_mask = key_padding_mask.unsqueeze(0)

    tgt_len, bsz, embed_dim = query.shape
    num_heads = m.num_heads
    head_dim = embed_dim // num_heads
    if embed_dim != m.embed_dim or head_dim * num_heads != embed_dim:
        raise RuntimeError(f"expected embedding dimension {m.embed_dim}, got {embed_dim}")

    # In-projection, as torch's _in_projection_packed / _in_projection.
    if m._qkv_same_embed_dim:
        w, b = m.in_proj_weight, m.in_proj_bias
        if key is value:
            if query is key:
                q, k, v = F.linear(query, w, b).chunk(3, dim=-1)
            else:
                w_q, w_kv = w.split([embed_dim, embed_dim * 2])
                b_q, b_kv = (None, None) if b is None else b.split([embed_dim, embed_dim * 2])
                q = F.linear(query, w_q, b_q)
                k, v = F.linear(key, w_kv, b_kv).chunk(2, dim=-1)
        else:
            w_q, w_k, w_v = w.chunk(3)
            b_q, b_k, b_v = (None, None, None) if b is None else b.chunk(3)
            q, k, v = F.linear(query, w_q, b_q), F.linear(key, w_k, b_k), F.linear(value, w_v, b_v)
    else:
        b = m.in_proj_bias
        b_q, b_k, b_v = (None, None, None) if b is None else b.chunk(3)
        q = F.linear(query, m.q_proj_weight, b_q)
        k = F.linear(key, m.k_proj_weight, b_k)
        v = F.linear(value, m.v_proj_weight, b_v)

    src_len = key.shape[0]
    if is_causal and attn_mask is None:
        attn_mask = torch.ones(tgt_len, src_len, dtype=torch.bool, device=query.device).triu(1)
    attn_mask = _additive(attn_mask, q.dtype, "attn_mask")
    key_padding_mask = _additive(key_padding_mask, q.dtype, "key_padding_mask")
    if attn_mask is not None:
        if attn_mask.dim() == 2:
            attn_mask = attn_mask.unsqueeze(0)
        elif attn_mask.dim() != 3:
            raise RuntimeError(f"attn_mask's dimension {attn_mask.dim()} is not supported")

    if m.bias_k is not None and m.bias_v is not None:
        k = torch.cat([k, m.bias_k.repeat(1, bsz, 1)])
        v = torch.cat([v, m.bias_v.repeat(1, bsz, 1)])
        if attn_mask is not None:
            attn_mask = F.pad(attn_mask, (0, 1))
        if key_padding_mask is not None:
            key_padding_mask = F.pad(key_padding_mask, (0, 1))

    q = q.contiguous().view(tgt_len, bsz * num_heads, head_dim).transpose(0, 1)
    k = k.contiguous().view(k.shape[0], bsz * num_heads, head_dim).transpose(0, 1)
    v = v.contiguous().view(v.shape[0], bsz * num_heads, head_dim).transpose(0, 1)

    if m.add_zero_attn:
        zeros = torch.zeros((bsz * num_heads, 1, head_dim), dtype=k.dtype, device=k.device)
        k = torch.cat([k, zeros], dim=1)
        v = torch.cat([v, zeros.to(v.dtype)], dim=1)
        if attn_mask is not None:
            attn_mask = F.pad(attn_mask, (0, 1))
        if key_padding_mask is not None:
            key_padding_mask = F.pad(key_padding_mask, (0, 1))
    src_len = k.size(1)

    if key_padding_mask is not None:
        if key_padding_mask.shape != (bsz, src_len):
            raise RuntimeError(
                f"expecting key_padding_mask shape of {(bsz, src_len)}, but got {tuple(key_padding_mask.shape)}"
            )
        kpm = key_padding_mask.view(bsz, 1, 1, src_len).expand(-1, num_heads, -1, -1)
        kpm = kpm.reshape(bsz * num_heads, 1, src_len)
        attn_mask = kpm if attn_mask is None else attn_mask + kpm

    q_scaled = q / math.sqrt(head_dim)
    if attn_mask is not None:
        scores = torch.baddbmm(attn_mask, q_scaled, k.transpose(-2, -1))
    else:
        scores = torch.bmm(q_scaled, k.transpose(-2, -1))
    probs = F.softmax(scores, dim=-1)
    probs4 = probs.view(bsz, num_heads, tgt_len, src_len)
    replaced = on_probs(probs4)
    if replaced is not None:
        probs4 = replaced
    weights = probs4.reshape(bsz * num_heads, tgt_len, src_len)
    if m.training and m.dropout > 0.0:
        weights = F.dropout(weights, p=m.dropout)

    out = torch.bmm(weights, v)
    out = out.transpose(0, 1).contiguous().view(tgt_len * bsz, embed_dim)
    out = F.linear(out, m.out_proj.weight, m.out_proj.bias)
    out = out.view(tgt_len, bsz, out.size(1))

    w_out: Optional[Tensor] = None
    if need_weights:
        w_out = probs4
        if average_attn_weights:
            w_out = w_out.sum(dim=1) / num_heads
        if not is_batched:
            w_out = w_out.squeeze(0)
    if not is_batched:
        out = out.squeeze(1)
    elif batch_first:
        out = out.transpose(0, 1)
    return out, w_out
