"""How far a removal moved the policy's output: the deviations a faithfulness curve is drawn in.

The evaluation stores, per curve point, the absolute change of two quantities: the target's value
(`target`: |y_k - y_0|) and the action vector (`action`: ||a_k - a_0||, the action in the network's
space). A measure divides one of them by a scale:

- `action_spread` (the default where the file has the action): ||a_k - a_0|| / s_a, s_a the spread
  of the episode's actions, sqrt(mean_t ||a_t - mean a||^2) over the evaluated steps: how far the
  action moved, in units of how far it moves over the episode;
- `target_spread` (the default otherwise): |y_k - y_0| / s_y, s_y the standard deviation of the
  target's value over the evaluated steps;
- `target_relative`, `action_relative`: FORMAT.md version 1's deviations, ||y_k - y_0|| / ||y_0||
  per step. Ill-conditioned: where ||y_0|| is near zero (a small action's 0.5 ||a||^2) a small
  change explodes, and the mean over steps is the mean of those few; kept for comparison.

A scale of 0 (a constant output) is replaced by 1 (the absolute change), and said in the measure's
description. Every measure is the absolute change times a factor per step, so areas, gaps and
tie averages scale the same way.
"""

from __future__ import annotations

from typing import Dict, Sequence, Tuple

import numpy as np

MEASURES: Dict[str, Tuple[str, str]] = {
    "action_spread": ("action", "spread"),
    "target_spread": ("target", "spread"),
    "target_relative": ("target", "relative"),
    "action_relative": ("action", "relative"),
}

DESCRIPTIONS = {
    "action_spread": "||a_k - a_0|| / s_a, s_a = sqrt(mean_t ||a_t - mean a||^2) over the evaluated steps",
    "target_spread": "|y_k - y_0| / s_y, s_y = the standard deviation of y_0 over the evaluated steps",
    "target_relative": "|y_k - y_0| / |y_0| (FORMAT.md version 1's deviation)",
    "action_relative": "||a_k - a_0|| / ||a_0|| (FORMAT.md version 1's action deviation)",
}


def available(has_action: bool):
    """The measures a file gets, the default first."""
    if has_action:
        return ["action_spread", "target_spread", "target_relative", "action_relative"]
    return ["target_spread", "target_relative"]


def spread(y0: np.ndarray, sel: Sequence[int], quantity: str) -> float:
    """The episode's spread of a quantity over the evaluated steps: the standard deviation of the
    target's value, or sqrt(mean ||a_t - mean a||^2) of the action."""
    v = np.asarray(y0, dtype=np.float64)[np.asarray(sel, dtype=np.int64)]
    if quantity == "target":
        return float(v.reshape(len(sel), -1)[:, 0].std()) if len(sel) else 0.0
    v = v.reshape(len(sel), -1)
    return float(np.sqrt(((v - v.mean(axis=0)) ** 2).sum(axis=1).mean())) if len(sel) else 0.0


def factors(measure: str, y0: np.ndarray, a0: np.ndarray, sel: Sequence[int]) -> Tuple[np.ndarray, float]:
    """The per-step factor [T] that turns the measure's quantity's absolute change into the
    measure, and the scale it divides by (the spread; NaN for a relative measure)."""
    quantity, kind = MEASURES[measure]
    base = np.asarray(y0 if quantity == "target" else a0, dtype=np.float64)
    T = base.shape[0]
    if kind == "relative":
        norm = np.linalg.norm(base.reshape(T, -1), axis=1)
        return np.where(norm > 0, 1.0 / np.where(norm > 0, norm, 1.0), 1.0), float("nan")
    s = spread(base, sel, quantity)
    return np.full(T, 1.0 / s if s > 0 else 1.0), s
