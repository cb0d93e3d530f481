"""Scalar targets and per-step series, computed from the output of the step's entry call.

A target's `fn(output)` returns a 0-d tensor on the graph; the recorder takes its gradient with
respect to every captured attention tensor. A function of two parameters, `fn(output, taps)`,
also gets the step's tapped tensors (`Recorder(taps=...)`): an inner module's input or output,
e.g. the residual stream before the final LayerNorm, without a hand-made hook.

The output may be anything the entry returns: a tensor, a dict or tuple of them, or a
`torch.distributions.Distribution` (BAKU's actor returns `utils.TruncatedNormal`; its `.loc`
and `.mean` are on the graph).
"""

from __future__ import annotations

import inspect
from typing import Any, Callable, Dict, List, Mapping

import torch

from .errors import RecorderError


def _takes_taps(fn: Callable) -> bool:
    """True when `fn` takes a second positional argument (the taps)."""
    try:
        params = list(inspect.signature(fn).parameters.values())
    except (TypeError, ValueError):
        return False
    if any(p.kind == p.VAR_POSITIONAL for p in params):
        return True
    pos = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    return len(pos) >= 2


def call(fn: Callable, out: Any, taps: Mapping[str, torch.Tensor]) -> Any:
    """`fn(out)` or `fn(out, taps)`, as `fn` takes."""
    return fn(out, taps) if _takes_taps(fn) else fn(out)


class Target:
    """A scalar target: `fn(output) -> 0-d tensor` (or `fn(output, taps)`), with a description
    for the file."""

    def __init__(self, name: str, fn: Callable[..., torch.Tensor], description: str = ""):
        if not name or "/" in name:
            raise RecorderError(f"target name {name!r} must be non-empty and contain no '/'")
        if not callable(fn):
            raise RecorderError(f"target {name!r}: {type(fn).__name__} is not callable")
        self.name, self.fn, self.description = name, fn, description

    def value(self, out: Any, taps: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The target's scalar for this step, checked."""
        y = call(self.fn, out, taps)
        if not isinstance(y, torch.Tensor) or y.numel() != 1:
            raise RecorderError(f"target {self.name!r} must return a scalar tensor, got {type(y).__name__}"
                                + (f" of shape {tuple(y.shape)}" if isinstance(y, torch.Tensor) else ""))
        if not y.requires_grad:
            raise RecorderError(f"target {self.name!r} does not depend on the attention (no grad_fn)")
        return y.reshape(())

    def __repr__(self) -> str:
        return f"Target({self.name!r})"


def as_targets(targets: Any) -> List[Target]:
    """{name: fn}, {name: (fn, description)}, {name: Target} or a list of `Target`."""
    if isinstance(targets, Mapping):
        out = []
        for name, v in targets.items():
            if isinstance(v, Target):
                out.append(v)
            elif callable(v):
                out.append(Target(name, v))
            elif isinstance(v, (tuple, list)) and len(v) == 2:
                out.append(Target(name, v[0], v[1]))
            else:
                raise RecorderError(f"target {name!r}: expected fn or (fn, description), got {type(v).__name__}")
        ts = out
    else:
        ts = list(targets)
        bad = [type(t).__name__ for t in ts if not isinstance(t, Target)]
        if bad:
            raise RecorderError(f"targets: a list must hold Target objects, not {', '.join(bad)}")
    names = [t.name for t in ts]
    if len(set(names)) != len(names):
        raise RecorderError(f"duplicate target names: {names}")
    return ts


def series_values(fns: Mapping[str, Callable], out: Any, taps: Mapping[str, torch.Tensor]) -> Dict[str, Any]:
    """Each series function on the step's output (no graph is kept)."""
    with torch.no_grad():
        return {name: call(fn, out, taps) for name, fn in fns.items()}
