"""Replay a recorded step without the environment, with tokens knocked out.

An episode recorded with `Recorder(..., replay=True)` holds, per step, the arguments of the
replayed module's call (`steps/inputs/`, FORMAT.md): for BAKU and the bundled policy the trunk's
input after the encoders. `Replayer` runs that module again on them, with the recorder's own
capture points (the same hooks that recorded the attention) editing the post-softmax attention:

    knockout of a set S of tokens: at every recorded attention layer, for every query, the key
    columns of S are set to 0 and each row that lost mass is divided by its new sum; a row whose
    keys are all removed stays all zero (counted, never divided: no NaN). The readout is never
    removed.

Variants of one step (different S) run as one batched forward: every tensor argument with a
batch axis of 1 is repeated V times, and the targets (written for batch element 0) are evaluated
on each element's slice of the output. Nothing is recomputed upstream of the replayed module:
a replay costs one forward of it.
"""

from __future__ import annotations

import copy
import json
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch
from torch import distributions as _dist
from torch import nn

from .errors import RecorderError
from .recorder import Recorder
from .targets import call as call_fn


class ReplayError(RecorderError):
    """A step cannot be replayed: no inputs, another module, an output that differs."""


def _strs(x) -> List[str]:
    return [v.decode() if isinstance(v, bytes) else str(v) for v in np.asarray(x).reshape(-1).tolist()]


class StepInputs:
    """The stored call of one step: positional and keyword arguments, as torch values."""

    def __init__(self, args: List[Any], kwargs: Dict[str, Any]):
        self.args, self.kwargs = args, kwargs


class InputReader:
    """Reads `steps/inputs/` of an open h5py file, one step at a time."""

    def __init__(self, f, path: str = "episode"):
        if "steps/inputs" not in f:
            raise ReplayError(
                f"{path}: no replay inputs (steps/inputs): record the episode with Recorder(..., replay=True) "
                "(baku_arch.recorder(policy, replay=True), baku_repo.recorder(agent, replay=True), the LIBERO "
                "rollout's --replay, baku_eval's --replay) and evaluate the new file")
        g = f["steps/inputs"]
        a = g.attrs
        self.g = g
        self.module = str(a.get("module", ""))
        self.args = _strs(a.get("args", []))
        self.kwargs = _strs(a.get("kwargs", []))
        self.tensors = set(_strs(a.get("tensors", [])))
        self.scalars = {n: str(g[n].attrs.get("kind", "float")) for n in _strs(a.get("scalars", []))}
        self.constants = json.loads(a.get("constants", "{}"))
        self.layers = _strs(a.get("layers", []))
        self.has_action = "_action" in g
        for n in self.args + self.kwargs:
            if n not in self.tensors and n not in self.scalars and n not in self.constants:
                raise ReplayError(f"{path}: steps/inputs names argument {n!r} but holds no value for it")
            if (n in self.tensors or n in self.scalars) and n not in g:
                raise ReplayError(f"{path}: steps/inputs/{n} is missing")

    def value(self, name: str, t: int) -> Any:
        g = self.g
        if name in self.tensors:
            shape = tuple(int(x) for x in g[f"_shape_{name}"][t])
            arr = g[name][(t,) + tuple(slice(0, s) for s in shape)]
            return torch.from_numpy(np.ascontiguousarray(arr))
        if name in self.scalars:
            v = float(g[name][t])
            kind = self.scalars[name]
            return bool(v) if kind == "bool" else int(round(v)) if kind == "int" else v
        return self.constants[name]

    def step(self, t: int) -> StepInputs:
        return StepInputs([self.value(n, t) for n in self.args], {n: self.value(n, t) for n in self.kwargs})

    def action(self, t: int) -> Optional[np.ndarray]:
        return np.asarray(self.g["_action"][t], dtype=np.float64) if self.has_action else None


def batch_slice(x: Any, v: int, n: int) -> Any:
    """Batch element v (of n) of an output: tensors whose first axis is n are cut to [v:v+1];
    containers and distributions in turn (a distribution as a shallow copy)."""
    if isinstance(x, torch.Tensor):
        return x[v:v + 1] if x.dim() >= 1 and x.shape[0] == n else x
    if isinstance(x, _dist.Distribution):
        d = copy.copy(x)
        for k, val in vars(x).items():
            if isinstance(val, (torch.Tensor, _dist.Distribution)):
                setattr(d, k, batch_slice(val, v, n))
        bs = getattr(x, "_batch_shape", None)
        if bs is not None and len(bs) >= 1 and bs[0] == n:
            d._batch_shape = torch.Size([1]) + bs[1:]
        return d
    if isinstance(x, tuple) and hasattr(x, "_fields"):
        return type(x)(*(batch_slice(e, v, n) for e in x))
    if isinstance(x, (list, tuple)):
        return type(x)(batch_slice(e, v, n) for e in x)
    if isinstance(x, dict):
        return type(x)((k, batch_slice(e, v, n)) for k, e in x.items())
    return x


class ReplayOut:
    """The outputs of one batched replay: values[target] [V], action [V, A] (or None), and the
    attention rows left all zero (of kept queries, which should not happen, and of removed ones)."""

    def __init__(self, values: Dict[str, np.ndarray], action: Optional[np.ndarray], zero_kept: int, zero_removed: int):
        self.values, self.action = values, action
        self.zero_kept, self.zero_removed = zero_kept, zero_removed


class Replayer:
    """Runs the replayed module of a `Recorder` (detached) again, with knockouts, under no_grad
    and in eval mode (restored after).

        with Replayer(rec) as r:
            out = r.run(inputs, removed)      # removed: bool [V, n] over the step's n tokens
    """

    def __init__(self, rec: Recorder):
        if not isinstance(rec, Recorder):
            raise ReplayError(f"Replayer needs the Recorder the episode was recorded with, not {type(rec).__name__}")
        if rec.replay_module is None:
            raise ReplayError("the Recorder was made without replay=: it names no module to replay")
        if rec.attached:
            raise ReplayError("the Recorder is attached (inside its with block): a replay would be recorded; "
                              "leave the with block first")
        if set(rec.kinds) != {"self"}:
            raise ReplayError(f"knockout replays single-stream (self) attention; this recorder has {rec.kinds}")
        self.rec = rec
        self.module = rec.replay_module
        self._modes: List[Tuple[nn.Module, bool]] = []
        self._removed: Optional[torch.Tensor] = None
        self._ran: Dict[int, int] = {}
        self.zero_kept = 0
        self.zero_removed = 0

    def __enter__(self) -> "Replayer":
        self._modes = [(m, m.training) for m in self.module.modules()]
        self.module.eval()
        self.rec.capture.attach()
        self.rec.taps.attach()
        self.rec.capture.edit = self._edit
        return self

    def __exit__(self, *exc) -> None:
        self.rec.capture.edit = None
        self.rec.capture.detach()
        self.rec.taps.detach()
        for m, mode in self._modes:
            m.training = mode

    # ---- the knockout ---------------------------------------------------------------------

    def _edit(self, layer, p: torch.Tensor) -> torch.Tensor:
        self._ran[id(layer)] = self._ran.get(id(layer), 0) + 1
        removed = self._removed
        if removed is None:
            return p
        V, n = removed.shape
        if p.shape[-1] != n:
            raise ReplayError(f"{layer.name}: attention over {p.shape[-1]} keys, the knockout is over {n} tokens")
        q = p if p.dim() == 4 else p.reshape(V, -1, p.shape[-2], n)
        if q.shape[0] != V:
            raise ReplayError(f"{layer.name}: attention of batch {q.shape[0]}, {V} variants were run")
        rem = removed.to(q.dtype)[:, None, None, :]
        lost = (q * rem).sum(-1, keepdim=True)
        kept = q * (1.0 - rem)
        s = kept.sum(-1, keepdim=True)
        zero = s == 0
        renorm = torch.where(zero, torch.zeros_like(kept), kept / torch.where(zero, torch.ones_like(s), s))
        out = torch.where(lost > 0, renorm, q)
        zr = zero[..., 0]                                  # [V, H, n] rows left all zero
        rq = removed[:, None, :].expand_as(zr)
        self.zero_kept += int((zr & ~rq).sum())
        self.zero_removed += int((zr & rq).sum())
        return out.reshape(p.shape)

    # ---- a batched replay -----------------------------------------------------------------

    def run(self, inputs: StepInputs, removed: Optional[np.ndarray] = None, n_tokens: Optional[int] = None) -> ReplayOut:
        """One forward of the replayed module on the step's inputs, batched over the variants:
        `removed` bool [V, n] (True = knocked out), or None (V = 1, nothing edited)."""
        if removed is None:
            V = 1
            self._removed = None
        else:
            removed = np.asarray(removed, dtype=bool)
            if removed.ndim != 2:
                raise ReplayError(f"removed must be [V, n], not {removed.shape}")
            V = removed.shape[0]
            self._removed = torch.from_numpy(removed)
        args = [self._expand(a, V) for a in inputs.args]
        kwargs = {k: self._expand(a, V) for k, a in inputs.kwargs.items()}
        self._ran = {}
        self.zero_kept = self.zero_removed = 0
        rec = self.rec
        rec.taps.begin()
        try:
            with torch.no_grad():
                out = self.module(*args, **kwargs)
            taps = rec.taps.read() if rec.taps else {}
        finally:
            rec.taps.end()
            rec.taps.values = {}
            self._removed = None
        missing = [l.name for l in rec.layers if self._ran.get(id(l), 0) != 1]
        if missing:
            raise ReplayError(
                "during the replay, these attention layers did not run exactly once: " + ", ".join(missing) +
                " (a fused fast path that skips the attention module?)")
        values = {t.name: np.zeros(V) for t in rec.targets}
        action = None
        for v in range(V):
            o = batch_slice(out, v, V) if V > 1 else out
            tp = {k: batch_slice(x, v, V) for k, x in taps.items()} if V > 1 else taps
            for t in rec.targets:
                y = call_fn(t.fn, o, tp)
                values[t.name][v] = float(torch.as_tensor(y).reshape(()))
            if rec.action_fn is not None:
                a = np.asarray(torch.as_tensor(call_fn(rec.action_fn, o, tp)).detach().cpu().numpy(),
                               dtype=np.float64).reshape(-1)
                if action is None:
                    action = np.zeros((V, a.size))
                action[v] = a
        return ReplayOut(values, action, self.zero_kept, self.zero_removed)

    @staticmethod
    def _expand(a: Any, V: int) -> Any:
        if V > 1 and isinstance(a, torch.Tensor) and a.dim() >= 1 and a.shape[0] == 1:
            return a.repeat(V, *([1] * (a.dim() - 1)))
        return a


def check_module(rec: Recorder, reader: InputReader, path: str = "episode") -> None:
    """The file's replayed module and layers are the recorder's."""
    if reader.module != (rec.replay_path or ""):
        raise ReplayError(f"{path}: its replay inputs are of module {reader.module!r}; the recorder replays "
                          f"{rec.replay_path!r}")
    names = [l.name for l in rec.layers]
    if reader.layers and reader.layers != names:
        raise ReplayError(f"{path}: recorded with attention layers {reader.layers}; the recorder has {names}")
    missing = [a for a in reader.args + reader.kwargs if a not in (reader.tensors | set(reader.scalars) | set(reader.constants))]
    if missing:
        raise ReplayError(f"{path}: steps/inputs lacks {missing}")


def relative_difference(a: np.ndarray, b: np.ndarray) -> float:
    """||a - b|| / ||b|| (|a - b| where b is 0)."""
    a, b = np.asarray(a, dtype=np.float64).reshape(-1), np.asarray(b, dtype=np.float64).reshape(-1)
    d = float(np.linalg.norm(a - b))
    nb = float(np.linalg.norm(b))
    return d / nb if nb > 0 else d

