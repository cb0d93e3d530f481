"""Head fusion on the policy's device (`Reduce(fuse="device")`): the elementwise part of every
relevancy rule done by torch where the tensors are (a GPU where there is one), so that what
crosses to the host and what the core still does is per layer one map per family instead of
one per head; the rules' matrix part (the row path through the layers) stays in attnscope's core.

Per layer l, over the heads h of the step's tensors rounded to the stored type (float16 by
default) and widened to float64, as the core widens them (src/relevancy/kernel.rs, `Fuse`):

- `chefer_mean`: mean_h max(0, A_h * G_h) (the clamp per head, then the mean);
- `chefer_gradnorm`: sum_h w_h max(0, A_h * G_h), w_h = ||G_h||_F / sum ||G||_F (uniform when the
  layer's gradient is all zero);
- `chefer_max`: max_h max(0, A_h * G_h);
- `grad-rollout`: max(0, mean_h A_h * G_h) (the clamp after the mean);
- `gradcam`: max(0, mean_h w_h A_h), w_h = the mean of G_h over the map;
- `raw` and `rollout_mean`: mean_h A_h; `rollout_max`, `rollout_min`: max_h, min_h A_h.

Grad-SAM (`gradsam`: mean over every layer and head of A * max(0, G)) has no matrix part: its
readout rows are computed here whole, on the device, for the readouts the file keeps it for (the
main one, and the extra ones where `gradsam` is among `extra_keys`): the readout's row of A and G
at each layer and head, added up in the core's order (layer by layer, head by head, in float64:
kernel.rs's `gradsam_into`), divided by L * H. Only those rows cross to the host.

Each fused map goes to the core as a step of one head ([L, 1, m, m], float64), with a gradient
of ones where the family takes one: the core's fusion of a single head with those is the
identity, so the core's rows of the fused maps are its rows of the full tensors, computed by the
same row path. What is checked against the core (`tests/test_fuse.py`), on the CPU (and on CUDA
where there is one):

- bit for bit, `chefer_max`, `grad-rollout`, `gradsam`, `raw`, `rollout_mean`, `rollout_max`,
  `rollout_min`: the same operations in the same order, in float64; `chefer_mean` too where the
  head count is a power of two (π0's 8): the core fuses a whole layer as sum_h (1/H) max(0, .)
  (as here) and a single row, where its row path needs few, as (sum_h max(0, .)) / H, which
  round alike only then; elsewhere within 1e-12 of the row's largest magnitude;
- `chefer_gradnorm` and `gradcam` within 1e-9 of the row's largest magnitude: their head weights
  are sums over a head's map, which the core adds in eight lanes and torch in its own order (the
  last bits of a weight differ);
- the received attention within 1e-12, relative (the core averages heads and queries in one
  sum, here the fused head mean is averaged over the queries).

The step is cut to its present tokens on the device first (the core computes over a masked
step's own tokens: the Grad-CAM and gradnorm weights are sums over them), and the rows put back
among the N tokens. Knows no policy family; `attnscope_core` is imported when a step is reduced.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch

from .errors import RecorderError
from .reduce import Reduce, core

ATTENTION_FUSE = {"raw": "mean", "rollout_mean": "mean", "rollout_max": "max", "rollout_min": "min"}
GRADIENT_FUSE = ("chefer_mean", "chefer_gradnorm", "chefer_max", "grad-rollout", "gradcam")
TORCH_DTYPES = {"float16": torch.float16, "float32": torch.float32, "float64": torch.float64}


@dataclass
class FusedStep:
    """One step's fused maps, on the host: `attention[kind]` and `gradient[target][key]` float64
    [L, 1, m, m] over the step's m present tokens `idx` (of n), the readout's attention rows
    [L, H, n] in the stored type, each target's gradient RMS (over every entry of the step's
    tensors, as the writer computes it), and `gradsam[target][readout]`: Grad-SAM's readout row,
    float64 [n] (0 at absent tokens), of each readout asked for that the step has."""

    attention: Dict[str, np.ndarray]
    gradient: Dict[str, Dict[str, np.ndarray]]
    attention_rows: np.ndarray
    idx: np.ndarray
    n: int
    rms: Dict[str, float] = field(default_factory=dict)
    finite: bool = True
    finite_grad: Dict[str, bool] = field(default_factory=dict)
    gradsam: Dict[str, Dict[int, np.ndarray]] = field(default_factory=dict)


def _pos(x: torch.Tensor) -> torch.Tensor:
    """max(0, x) as the core's `pos`: x where x > 0, else +0.0."""
    return torch.where(x > 0, x, torch.zeros((), dtype=x.dtype, device=x.device))


def fuse_attention(a: torch.Tensor, how: str) -> torch.Tensor:
    """[H, m, m] float64 -> [m, m]: mean, max or min over the heads, in the core's order."""
    out = a[0].clone()
    h = a.shape[0]
    if how == "mean":
        for i in range(1, h):
            out = out + a[i]
        return out * (1.0 / h)
    for i in range(1, h):
        out = torch.where(a[i] > out, a[i], out) if how == "max" else torch.where(a[i] < out, a[i], out)
    return out


def _frobenius(g: torch.Tensor) -> torch.Tensor:
    """||g_h||_F for each head of [H, m, m] (float64), without overflow for large finite values."""
    s = (g * g).sum(dim=(1, 2))
    big = ~torch.isfinite(s)
    if not bool(big.any()):
        return s.sqrt()
    m = g.abs().amax(dim=(1, 2))
    safe = torch.where(m > 0, m, torch.ones_like(m))
    s2 = ((g / safe[:, None, None]) ** 2).sum(dim=(1, 2))
    return torch.where(big, m * s2.sqrt(), s.sqrt())


def fuse_gradient(a: torch.Tensor, g: torch.Tensor, key: str) -> torch.Tensor:
    """[H, m, m] attention and gradient (float64) -> the fused map [m, m] of family `key`."""
    h = a.shape[0]
    inv = 1.0 / h
    if key == "chefer_mean":
        # As the core fuses a whole layer (kernel.rs `chefer_band`): sum_h (1/H) max(0, A_h G_h).
        out = torch.zeros_like(a[0])
        for i in range(h):
            out = out + inv * _pos(a[i] * g[i])
        return out
    if key == "chefer_max":
        out = torch.zeros_like(a[0])
        for i in range(h):
            x = a[i] * g[i]
            out = torch.where(x > out, x, out)
        return out
    if key == "chefer_gradnorm":
        w = [float(x) for x in _frobenius(g).cpu()]
        mx = max([0.0] + w)
        if mx == 0.0 or not np.isfinite(mx):
            w = [1.0 / h] * h
        else:
            w = [x / mx for x in w]
            total = 0.0
            for x in w:  # in order, as the core sums them
                total += x
            w = [x / total for x in w]
        out = torch.zeros_like(a[0])
        for i in range(h):
            if w[i] == 0.0:
                continue
            out = out + w[i] * _pos(a[i] * g[i])
        return out
    if key == "grad-rollout":
        out = torch.zeros_like(a[0])
        for i in range(h):
            out = out + a[i] * g[i]
        return _pos(out * inv)
    if key == "gradcam":
        m = max(a.shape[1] * a.shape[2], 1)
        w = g.sum(dim=(1, 2)) / m
        out = torch.zeros_like(a[0])
        for i in range(h):
            out = out + w[i] * a[i]
        return _pos(out * inv)
    raise RecorderError(f"no device fusion for family {key!r}")


def _cut(t: torch.Tensor, idx: Optional[torch.Tensor]) -> torch.Tensor:
    if idx is None:
        return t
    return t.index_select(-2, idx).index_select(-1, idx)


def fuse_step(attn: Sequence[torch.Tensor], grads: Mapping[str, Sequence[torch.Tensor]], readout: int, dtype: str,
              present: Optional[np.ndarray] = None, keys: Optional[Sequence[str]] = None,
              extra_readouts: Sequence[int] = ()) -> FusedStep:
    """The fused maps of one step: `attn` the L layers' [H, n, n] tensors (any device), `grads`
    each target's, `present` the step's token mask [n] (or None: every token), `dtype` the
    stored type the tensors are rounded to first. `keys`: the gradient families (default all).
    Grad-SAM's rows are computed for `readout` and `extra_readouts` (those the step has)."""
    if not attn:
        raise RecorderError("fuse_step: no layer")
    dev = attn[0].device
    tdt = TORCH_DTYPES[dtype]
    n = int(attn[0].shape[-1])
    if present is not None:
        idx_np = np.flatnonzero(np.asarray(present) != 0).astype(np.int64)
    else:
        idx_np = np.arange(n, dtype=np.int64)
    idx = None if present is None else torch.from_numpy(idx_np).to(dev)
    keys = list(keys) if keys is not None else list(GRADIENT_FUSE)
    L = len(attn)
    fused_a: Dict[str, List[torch.Tensor]] = {"mean": [], "max": [], "min": []}
    fused_g: Dict[str, Dict[str, List[torch.Tensor]]] = {t: {k: [] for k in keys} for t in grads}
    rows: List[torch.Tensor] = []
    rms: Dict[str, float] = {}
    finite = True
    finite_grad = {t: True for t in grads}
    sq = {t: 0.0 for t in grads}
    count = {t: 0 for t in grads}
    where = {int(t): i for i, t in enumerate(idx_np)}
    sam_ro = [r for r in dict.fromkeys([int(readout)] + [int(r) for r in extra_readouts]) if r in where]
    sam_pos = torch.tensor([where[r] for r in sam_ro], dtype=torch.int64, device=dev)
    sam = {t: torch.zeros((len(sam_ro), len(idx_np)), dtype=torch.float64, device=dev) for t in grads}
    with torch.no_grad():
        for l in range(L):
            a16 = attn[l].detach().to(tdt)
            rows.append(a16[:, readout, :].to("cpu"))
            a = _cut(a16, idx).double()
            finite = finite and bool(torch.isfinite(a).all())
            for how in fused_a:
                fused_a[how].append(fuse_attention(a, how))
            for t, gs in grads.items():
                g16 = gs[l].detach().to(tdt)
                g64 = g16.double()
                sq[t] += float((g64 * g64).sum())
                count[t] += g64.numel()
                g = _cut(g64, idx)
                finite_grad[t] = finite_grad[t] and bool(torch.isfinite(g).all())
                for k in keys:
                    fused_g[t][k].append(fuse_gradient(a, g, k))
                # Grad-SAM's rows: sum over layers, then heads, of A * max(0, G), in that order.
                ar, gr = a.index_select(1, sam_pos), g.index_select(1, sam_pos)
                for h in range(a.shape[0]):
                    sam[t] = sam[t] + ar[h] * _pos(gr[h])
    for t in grads:
        rms[t] = (sq[t] / count[t]) ** 0.5 if count[t] else 0.0
    heads = int(attn[0].shape[0])
    gradsam: Dict[str, Dict[int, np.ndarray]] = {}
    for t, acc in sam.items():
        rows_t = (acc / float(max(L * heads, 1))).to("cpu").numpy()
        gradsam[t] = {}
        for i, r in enumerate(sam_ro):
            full = np.zeros(n, dtype=np.float64)
            full[idx_np] = rows_t[i]
            gradsam[t][r] = full

    def host(maps: List[torch.Tensor]) -> np.ndarray:
        return torch.stack(maps)[:, None].to("cpu").numpy()

    mean = host(fused_a["mean"])
    attention = {"raw": mean, "rollout_mean": mean, "rollout_max": host(fused_a["max"]),
                 "rollout_min": host(fused_a["min"])}
    gradient = {t: {k: host(v) for k, v in by.items()} for t, by in fused_g.items()}
    arow = torch.stack(rows).numpy()
    return FusedStep(attention, gradient, arow, idx_np, n, rms, finite, finite_grad, gradsam)


_ONES: Dict[tuple, np.ndarray] = {}


def _ones(shape: tuple) -> np.ndarray:
    """A read-only float64 array of ones of `shape` (one per shape, kept: π0's is 108 MB)."""
    a = _ONES.get(shape)
    if a is None:
        _ONES.clear()
        a = np.ones(shape, dtype=np.float64)
        a.setflags(write=False)
        _ONES[shape] = a
    return a


def reduce_fused(fs: FusedStep, readout: int, opts: Reduce) -> Dict[str, np.ndarray]:
    """The datasets of `steps/reduced` (as `attnscope_core.reduce_step` lays them out) from a
    step's fused maps: the core's rows of each fused map, put back among the n tokens."""
    c = core()
    n, idx = fs.n, fs.idx
    where = {int(t): i for i, t in enumerate(idx)}
    if readout not in where:
        raise RecorderError(f"the readout token {readout} is absent at this step")
    extras = [r for r in opts.extra_readouts if r != readout]
    missing = [r for r in extras if r not in where]
    if missing:
        raise RecorderError(f"extra readouts {missing} are absent at this step")
    rs = [where[readout]] + [where[r] for r in extras]
    extra_keys = list(opts.extra_keys) if opts.extra_keys is not None else list(c.EXTRA_KEYS)
    L = fs.attention_rows.shape[0]
    out: Dict[str, np.ndarray] = {}

    def put(path_of, key: str, fused: np.ndarray, grad: Optional[np.ndarray], ok: bool) -> None:
        by_layer = key in ("raw", "gradcam")
        default = L - 1 if by_layer else 0
        want_extra = key in extra_keys
        try:
            if not ok:
                raise ValueError("not finite")
            r = c.rows(fused, grad, keys=[key], readouts=rs if want_extra else rs[:1])[key]
        except ValueError:
            r = np.full((len(rs) if want_extra else 1, L, len(idx)), np.nan)
        full = np.zeros(r.shape[:2] + (n,), dtype=np.float64)
        full[:, :, idx] = r
        out[path_of(readout, key)] = full[0].astype(np.float32)
        if want_extra:
            for i, ro in enumerate(extras, start=1):
                out[path_of(ro, key)] = full[i, default:default + 1].astype(np.float32)

    for t, by in fs.gradient.items():
        ok = fs.finite and fs.finite_grad.get(t, True)
        for key, fused in by.items():
            put(lambda ro, k, t=t: f"readout/{ro}/{t}/{k}", key, fused, _ones(fused.shape), ok)
        # Grad-SAM's rows, computed whole on the device: one row (index 0) per readout.
        sam = fs.gradsam.get(t, {})
        for ro in [readout] + (extras if "gradsam" in extra_keys else []):
            row = sam.get(ro)
            if row is None:
                raise RecorderError(f"fuse_step computed no Grad-SAM row of readout {ro} (pass it in extra_readouts)")
            if not ok or not np.isfinite(row).all():
                row = np.full(n, np.nan)
            out[f"readout/{ro}/{t}/gradsam"] = row[None].astype(np.float32)
    for key, fused in fs.attention.items():
        put(lambda ro, k: f"readout/{ro}/{k}", key, fused, None, fs.finite)
    out[f"readout/{readout}/attention"] = fs.attention_rows
    if fs.finite:
        rec = c.received(fs.attention["raw"])
    else:
        rec = np.full((L, len(idx)), np.nan)
    full = np.zeros((L, n))
    full[:, idx] = rec
    out["received"] = full.astype(np.float32)
    return out


__all__ = ["FusedStep", "fuse_attention", "fuse_gradient", "fuse_step", "reduce_fused"]
