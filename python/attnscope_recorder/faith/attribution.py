"""Per-token attributions by replay: Integrated Gradients over the tokens' input vectors, and
AttnLRP / CP-LRP of the trunk (`lrp.py`), each a signed relevance per token and target.

- `ig` (Sundararajan, Taly & Yan 2017): IG_j = sum_d (x_jd - x'_jd) * integral_0^1 dy/dx_jd at
  x' + a (x - x') da, over every token at once, the integral by 50-point Gauss-Legendre quadrature
  on [0, 1] (Captum's default method and steps), all 50 points in one batched forward and one
  backward per target. Baseline x': the zero vector at the trunk's token input (Captum's default
  baseline), for every token. Completeness, sum_j IG_j = y(x) - y(x'), is checked per step and
  its largest relative error kept (relative to the larger of |y(x) - y(x')| and sum_j |IG_j|).
- `attnlrp`, `cp-lrp`: R_j = sum_d x_jd * dy/dx_jd with the trunk's backward patched by the rules
  (`lrp.py`), one forward and a backward per target.
"""

from __future__ import annotations

from typing import Dict, List, Tuple

import numpy as np

from . import lrp

IG_STEPS = 50
METHODS = ("attnlrp", "cp-lrp", "ig")
DESCRIPTIONS = {
    "attnlrp": "AttnLRP (Achtibat et al. 2024) of the trunk: sum_d x * dy/dx at the trunk's token input, the "
               "backward patched by LXT's rules (LayerNorm identity, GELU identity, q and k gradients / 4, v / 2, "
               "dropout off); the head's plain gradient",
    "cp-lrp": "CP-LRP of the trunk: as attnlrp, with the gradient stopped at q and k (relevance through the values "
              "only)",
    "ig": "Integrated Gradients over the tokens' vectors at the trunk's token input: 50-point Gauss-Legendre "
          "quadrature on [0, 1], baseline the zero vector for every token",
}


def gauss_legendre(n: int) -> Tuple[np.ndarray, np.ndarray]:
    """Nodes and weights on [0, 1]."""
    x, w = np.polynomial.legendre.leggauss(n)
    return (x + 1.0) / 2.0, w / 2.0


def integrated_gradients(R, inputs, x: np.ndarray, targets: List[str], steps: int = IG_STEPS,
                         baseline: np.ndarray = None, batch: int = 64) -> Tuple[Dict[str, np.ndarray], Dict[str, float]]:
    """IG per token [n] for each target, and each target's completeness error
    |sum_j IG_j - (y(x) - y(x'))| / max(|y(x) - y(x')|, sum_j |IG_j|, tiny) (a change near zero
    is not divided by its own size)."""
    x = np.asarray(x, dtype=np.float64)
    base = np.zeros_like(x) if baseline is None else np.asarray(baseline, dtype=np.float64)
    alpha, w = gauss_legendre(steps)
    pts = base[None] + alpha[:, None, None] * (x - base)[None]
    acc = {t: np.zeros_like(x) for t in targets}
    for i in range(0, steps, batch):
        g = R.token_gradients(inputs, pts[i:i + batch], targets)
        for t in targets:
            acc[t] += np.tensordot(w[i:i + batch], g[t], axes=(0, 0))
    ig = {t: ((x - base) * acc[t]).sum(axis=-1) for t in targets}
    ends = R.token_values(inputs, np.stack([x, base])).values
    err = {}
    for t in targets:
        dy = ends[t][0] - ends[t][1]
        err[t] = float(abs(ig[t].sum() - dy) / max(abs(dy), float(np.abs(ig[t]).sum()), 1e-12))
    return ig, err


def lrp_relevance(R, inputs, x: np.ndarray, targets: List[str], rule: str) -> Dict[str, np.ndarray]:
    """AttnLRP or CP-LRP per token [n] for each target."""
    x = np.asarray(x, dtype=np.float64)
    with lrp.patched(R.token_input, rule):
        g = R.token_gradients(inputs, x[None], targets)
    return {t: (x * g[t][0]).sum(axis=-1) for t in targets}
