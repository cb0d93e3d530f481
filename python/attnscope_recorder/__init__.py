"""attnscope_recorder: record attention and its gradients from PyTorch policies into attnscope
episode files (docs/FORMAT.md).

The layers, lower first; a module imports only modules of its own layer or below, and no two
modules import each other, directly or round a loop (tests/test_layers.py checks both, and
imports every module alone in a fresh interpreter):

1. leaves: `errors` (the library errors; the command lines turn them into exit codes),
   `_version`.
2. the recorder, knowing no policy family: `capture` (module selection, hooks, the MHA
   forward), `targets` (targets, series, taps), `recording` (`StepRecord`, one step), `checks`
   (degenerate targets), `writer` (FORMAT.md), `reduce` (steps reduced by attnscope's core,
   on a worker thread) and `fuse` (heads fused on the policy's device), `spatial` (image-space
   maps), `recorder`
   (`Recorder`, which puts them together), `relevancy` (the NumPy reference), `replay` (a
   recorded step run again, with tokens knocked out) and `faithfulness` (which map is right,
   taking a `Recorder`).
3. policies and their adapters: `policies` (`baku_arch`, the bundled policy; `pi0_arch`, a
   π0-shaped one), `encoders`
   (MiniLM), `baku_repo` (BAKU's own code); each makes the `Recorder` of its policy.
4. environments and rollouts: `libero` (`env`, the leaf of LIBERO's set-up; `rollout`,
   `evaluate`, `expert`, `demos`, `train`; `pi0`, the π0-shaped policy's rollouts, and `remote`,
   an env in another interpreter) and `baku_eval` (BAKU's evaluation, recorded).

The names below are imported on first use (`from attnscope_recorder import Recorder`), so that
importing one module of a lower layer (`attnscope_recorder.relevancy`, `.errors`) imports only
what that module needs.
"""

from __future__ import annotations

import importlib
from typing import Any, List

from ._version import __version__
from .errors import RecorderError, SetupError, UsageError

_LAZY = {
    "EpisodeWriter": "writer",
    "FormatError": "writer",
    "Tokens": "writer",
    "FORMAT": "writer",
    "FORMAT_VERSION": "writer",
    "TargetWarning": "checks",
    "StepRecord": "recording",
    "Target": "targets",
    "select_modules": "capture.select",
    "Recorder": "recorder",
    "Reduce": "reduce",
}

__all__ = [
    "EpisodeWriter",
    "FormatError",
    "Tokens",
    "FORMAT",
    "FORMAT_VERSION",
    "Recorder",
    "RecorderError",
    "Reduce",
    "SetupError",
    "UsageError",
    "StepRecord",
    "Target",
    "TargetWarning",
    "select_modules",
    "__version__",
]


def __getattr__(name: str) -> Any:
    where = _LAZY.get(name)
    if where is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{where}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> List[str]:
    return sorted(set(globals()) | set(_LAZY))
