"""Checks over a whole episode's targets, written into the file as attr `warning` on
/steps/grad/<target> (FORMAT.md) and raised as `TargetWarning`.

- constant: the target's value hardly moves over the episode, its relative spread
  (max - min) / max |value| below `CONSTANT_SPREAD`. Its gradients then say nothing about the
  input: BAKU's 0.5*||f||^2 after LayerNorm and an orthogonal projection is 128 at every step,
  and its gradient is LayerNorm's epsilon at work.
- faint: its gradient's RMS (over every step, layer, head and entry) is `FAINT_RATIO` times or
  more below another target's. Per-step normalisation in a viewer hides this.
"""

from __future__ import annotations

from typing import Dict, Mapping, Sequence

import numpy as np

CONSTANT_SPREAD = 1e-5
FAINT_RATIO = 100.0


class TargetWarning(UserWarning):
    """A target of the episode is degenerate; the file's attr `warning` says how."""


def target_warnings(values: Mapping[str, Sequence[float]], grad_rms: Mapping[str, float]) -> Dict[str, str]:
    """{target: message} for the targets that are constant or faint (see the module docstring).
    `values`: each target's value per step; `grad_rms`: each target's gradient RMS."""
    out: Dict[str, list] = {name: [] for name in values}
    for name, v in values.items():
        v = np.asarray(v, dtype=np.float64)
        if v.size < 2:
            continue
        lo, hi, top = float(v.min()), float(v.max()), float(np.abs(v).max())
        spread = (hi - lo) / top if top > 0 else 0.0
        if spread < CONSTANT_SPREAD:
            out[name].append(
                f"constant over the episode: {lo:.9g} to {hi:.9g} over {v.size} steps (relative spread "
                f"{spread:.2g} < {CONSTANT_SPREAD:g}); its gradients do not follow the input"
            )
    for name, g in grad_rms.items():
        others = {k: r for k, r in grad_rms.items() if k != name and r > 0}
        if not others:
            continue
        best = max(others, key=others.get)
        if g == 0:
            out.setdefault(name, []).append(f"its gradients are all zero; {best}'s RMS is {others[best]:.3g}")
        elif others[best] / g >= FAINT_RATIO:
            out.setdefault(name, []).append(
                f"its gradients (RMS {g:.3g}) are {others[best] / g:.0f}x below {best}'s "
                f"(RMS {others[best]:.3g}; warned at >= {FAINT_RATIO:g}x)"
            )
    return {k: "; ".join(v) for k, v in out.items() if v}
