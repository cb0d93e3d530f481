"""Checks over a whole episode's targets, written into the file as attr `warning` on
/steps/grad/<target> (FORMAT.md) and raised as `TargetWarning`.

- constant: the target's value hardly moves over the episode, its relative spread
  (max - min) / max |value| below `CONSTANT_SPREAD`. Its gradients then say nothing about the
  input: BAKU's 0.5*||f||^2 after LayerNorm and an orthogonal projection is 128 at every step,
  and its gradient is LayerNorm's epsilon at work.
- faint: its gradient, relative to its own size, is `FAINT_RATIO` times or more below another
  target's: r = RMS of the gradient (over every step, layer, head and entry) / RMS of the
  target's value (over the steps). A target's gradient scales with the target (0.5 ||a||^2 of a
  trained policy's small actions has small gradients, and its maps are as well conditioned as
  any: no warning); r does not, so a low r says the target hardly responds to the attention for
  its size: its maps rest on gradients that are numerically negligible (BAKU's 0.5 ||f||^2 after
  LayerNorm: r is 1e6 times below the action's). Per-step normalisation in a viewer hides this.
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
    # The gradient relative to the target's own size (see the module docstring).
    rel: Dict[str, float] = {}
    for name, g in grad_rms.items():
        v = np.asarray(values.get(name, []), dtype=np.float64)
        size = float(np.sqrt(np.mean(v ** 2))) if v.size else 0.0
        if size > 0:
            rel[name] = g / size
    for name, g in grad_rms.items():
        others = {k: r for k, r in rel.items() if k != name and r > 0}
        if not others:
            continue
        best = max(others, key=others.get)
        if g == 0:
            out.setdefault(name, []).append(
                f"its gradients are all zero (its maps are 0: the target does not depend on the attention); "
                f"{best}'s are not")
        elif name in rel and others[best] / rel[name] >= FAINT_RATIO:
            out.setdefault(name, []).append(
                f"its gradients, for its size (gradient RMS {g:.3g} / value RMS {g / rel[name]:.3g} = "
                f"{rel[name]:.3g}), are {others[best] / rel[name]:.0f}x below {best}'s ({others[best]:.3g}; warned "
                f"at >= {FAINT_RATIO:g}x): the target hardly responds to the attention, and its maps rest on "
                "gradients that are numerically negligible"
            )
    return {k: "; ".join(v) for k, v in out.items() if v}
