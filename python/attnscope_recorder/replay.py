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

Besides the knockout, a variant may remove tokens by replacing their vectors at the trunk's token
input (the first input of `token_input`, the module whose input is the step's token sequence
[B, n, D]: by default the deepest module above every recorded attention layer that is not a
container): `replace` [V, n] and `values` [V, n, D] (the episode's mean vector of a token, or a
camera token's encoding of another frame). Knockout and replacement variants share one forward.
The same input point gives the tokens' vectors of a plain replay (`token_vectors`) and the
gradients of the targets with respect to them (`token_gradients`: Integrated Gradients, LRP).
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

    def __init__(self, rec: Recorder, token_input: Optional[str] = None):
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
        self.token_input_path, self.token_input = token_input_module(rec, token_input)
        self._tok_handle = None
        # At the token input: rows to replace [V, n] and their values [V, n, D]; or a tensor to
        # use in place of the whole input (a leaf, for gradients); and the input last seen.
        self._replace: Optional[Tuple[torch.Tensor, torch.Tensor]] = None
        self._substitute: Optional[torch.Tensor] = None
        self.last_tokens: Optional[torch.Tensor] = None

    def __enter__(self) -> "Replayer":
        self._modes = [(m, m.training) for m in self.module.modules()]
        self.module.eval()
        self.rec.capture.attach()
        self.rec.taps.attach()
        self.rec.capture.edit = self._edit
        if getattr(self.rec, "reductions", None):
            self.rec.reductions.attach()
        if self.token_input is not None:
            self._tok_handle = self.token_input.register_forward_pre_hook(self._token_hook)
        return self

    def __exit__(self, *exc) -> None:
        self.rec.capture.edit = None
        self.rec.capture.detach()
        self.rec.taps.detach()
        if getattr(self.rec, "reductions", None):
            self.rec.reductions.detach()
        if self._tok_handle is not None:
            self._tok_handle.remove()
            self._tok_handle = None
        for m, mode in self._modes:
            m.training = mode

    # ---- the token input ------------------------------------------------------------------

    def _token_hook(self, module, args):
        if not args or not isinstance(args[0], torch.Tensor) or args[0].dim() != 3:
            raise ReplayError(f"{self.token_input_path or 'the replayed module'}: its first input is not a token "
                              "sequence [B, n, D]; name the module whose input is (token_input=)")
        x = args[0]
        if self._substitute is not None:
            if self._substitute.shape != x.shape:
                raise ReplayError(f"token input of shape {tuple(x.shape)}, the substitute is "
                                  f"{tuple(self._substitute.shape)}")
            x = self._substitute
        elif self._replace is not None:
            rows, values = self._replace
            if rows.shape != x.shape[:2] or values.shape != x.shape:
                raise ReplayError(f"token input of shape {tuple(x.shape)}, the replacement is over "
                                  f"{tuple(rows.shape)} tokens")
            x = torch.where(rows[..., None], values.to(x.dtype), x)
        self.last_tokens = x.detach()
        return (x,) + tuple(args[1:])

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

    def run(self, inputs: StepInputs, removed: Optional[np.ndarray] = None, n_tokens: Optional[int] = None,
            replace: Optional[np.ndarray] = None, values: Optional[np.ndarray] = None) -> ReplayOut:
        """One forward of the replayed module on the step's inputs, batched over the variants:
        `removed` bool [V, n] (True = knocked out), or None (V = 1, nothing edited); `replace`
        bool [V, n] and `values` [V, n, D]: the tokens whose vectors at the token input are
        replaced by `values` (a variant may knock out, replace, or neither)."""
        V = None
        if removed is not None:
            removed = np.asarray(removed, dtype=bool)
            if removed.ndim != 2:
                raise ReplayError(f"removed must be [V, n], not {removed.shape}")
            V = removed.shape[0]
        if replace is not None:
            replace = np.asarray(replace, dtype=bool)
            if self.token_input is None and self.token_input_path is None:
                raise ReplayError("a replacement needs the token input (token_input=)")
            if replace.ndim != 2 or values is None or np.shape(values)[:2] != replace.shape:
                raise ReplayError(f"replace must be [V, n] and values [V, n, D], not {replace.shape} and "
                                  f"{None if values is None else np.shape(values)}")
            if V is not None and replace.shape[0] != V:
                raise ReplayError(f"{V} knockout variants and {replace.shape[0]} replacement variants")
            V = replace.shape[0]
            if removed is None:
                removed = np.zeros_like(replace)
        if V is None:
            V = 1
            self._removed = None
        else:
            self._removed = torch.from_numpy(removed) if removed.any() else None
        self._replace = None if replace is None or not replace.any() else (
            torch.from_numpy(replace), torch.as_tensor(np.asarray(values, dtype=np.float32)))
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
            self._replace = None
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

    def record(self, inputs: StepInputs, targets: List[str]) -> Tuple[np.ndarray, Dict[str, np.ndarray], Dict[str, np.ndarray]]:
        """The step recorded again from its inputs with the module's weights as they are now (the
        sanity check randomises them): the attention [L, H, n, n], each target's gradient with
        respect to it, and the recorder's reductions (`layer_tokens`, where it makes them)."""
        rec = self.rec
        by_name = {t.name: t for t in rec.targets}
        self._ran = {}
        red = rec.reductions if getattr(rec, "reductions", None) else None
        rec.capture.begin()
        rec.taps.begin()
        if red:
            red.begin()
        try:
            with torch.enable_grad():
                out = self.module(*inputs.args, **inputs.kwargs)
                taps = rec.taps.read() if rec.taps else {}
                caps = rec.capture.tensors()
                attn = [rec._shape(l, p) for l, p in zip(rec.layers, caps)]
                red_t = red.tensors() if red and red.gxi else []
                lt: Dict[str, np.ndarray] = {}
                if red and red.value_norm:
                    lt["value_norm"] = red.value_norms(attn, rec.batch_index)
                grads = {}
                for i, name in enumerate(targets):
                    y = torch.as_tensor(call_fn(by_name[name].fn, out, taps)).reshape(())
                    g = torch.autograd.grad(y, list(caps) + red_t, retain_graph=i < len(targets) - 1, allow_unused=True)
                    grads[name] = np.stack([
                        (torch.zeros_like(a) if gi is None else rec._shape(l, gi)).detach().double().numpy()
                        for l, a, gi in zip(rec.layers, attn, g[:len(caps)])])
                    if red_t:
                        lt[f"gxi/{name}"] = red.gxi_of(list(g[len(caps):]), rec.batch_index)
        finally:
            rec.capture.end()
            rec.taps.end()
            rec.taps.values = {}
            if red:
                red.end()
                red.block_in, red.values = {}, {}
        A = np.stack([a.detach().double().numpy() for a in attn])
        return A, grads, lt

    def token_vectors(self, inputs: StepInputs) -> np.ndarray:
        """The step's token vectors at the token input, [n, D], from a plain replay."""
        if self.token_input is None:
            raise ReplayError("no token input module (token_input=)")
        self.run(inputs)
        return self.last_tokens[0].cpu().numpy().astype(np.float64)

    def token_values(self, inputs: StepInputs, x: np.ndarray) -> ReplayOut:
        """A batched replay with the token input set to `x` [V, n, D]."""
        if self.token_input is None:
            raise ReplayError("no token input module (token_input=)")
        self._substitute = torch.from_numpy(np.ascontiguousarray(np.asarray(x, dtype=np.float32)))
        try:
            return self.run(inputs, np.zeros(np.shape(x)[:2], dtype=bool))
        finally:
            self._substitute = None

    def token_gradients(self, inputs: StepInputs, x: np.ndarray, targets: List[str]) -> Dict[str, np.ndarray]:
        """d target / d token vectors at the token input, with the input set to `x` [V, n, D]
        (one batched forward, a backward per target): {target: [V, n, D]}. What the replay's
        modules compute in their backward is theirs (LRP patches them, `lrp.py`)."""
        if self.token_input is None:
            raise ReplayError("no token input module (token_input=)")
        x = np.asarray(x, dtype=np.float32)
        V = x.shape[0]
        leaf = torch.from_numpy(np.ascontiguousarray(x)).requires_grad_(True)
        args = [self._expand(a, V) for a in inputs.args]
        kwargs = {k: self._expand(a, V) for k, a in inputs.kwargs.items()}
        rec = self.rec
        by_name = {t.name: t for t in rec.targets}
        self._ran = {}
        self._substitute = leaf
        rec.taps.begin()
        try:
            with torch.enable_grad():
                out = self.module(*args, **kwargs)
                taps = rec.taps.read() if rec.taps else {}
                ys = {}
                for name in targets:
                    t = by_name[name]
                    tot = 0.0
                    for v in range(V):
                        o = batch_slice(out, v, V) if V > 1 else out
                        tp = {k: batch_slice(xx, v, V) for k, xx in taps.items()} if V > 1 else taps
                        tot = tot + torch.as_tensor(call_fn(t.fn, o, tp)).reshape(())
                    ys[name] = tot
                grads = {}
                for i, name in enumerate(targets):
                    g, = torch.autograd.grad(ys[name], leaf, retain_graph=i < len(targets) - 1, allow_unused=True)
                    grads[name] = np.zeros(x.shape) if g is None else g.detach().cpu().numpy().astype(np.float64)
        finally:
            rec.taps.end()
            rec.taps.values = {}
            self._substitute = None
        return grads

    @staticmethod
    def _expand(a: Any, V: int) -> Any:
        if V > 1 and isinstance(a, torch.Tensor) and a.dim() >= 1 and a.shape[0] == 1:
            return a.repeat(V, *([1] * (a.dim() - 1)))
        return a


_CONTAINERS = (nn.ModuleList, nn.ModuleDict, nn.Sequential)


def token_input_module(rec: Recorder, path: Optional[str] = None) -> Tuple[Optional[str], Optional[nn.Module]]:
    """The module whose first input is the step's token sequence: `path` (relative to the
    recorder's model), or the deepest module above every recorded attention layer that is not a
    container (BAKU's GPT `_policy`, the bundled policy's `trunk`, a model whose layers are its
    own children: the model)."""
    from .capture.select import find_module

    model = rec.model
    if path is not None:
        return path, find_module(model, path, "token_input")
    names = [l.name.split(".") for l in rec.layers]
    common: List[str] = []
    for parts in zip(*names):
        if len(set(parts)) != 1:
            break
        common.append(parts[0])
    # Strictly above the layers (a single layer: its parent).
    if len(common) == min(len(n) for n in names):
        common = common[:-1]
    mods = dict(model.named_modules())
    while common:
        m = mods.get(".".join(common))
        if m is not None and not isinstance(m, _CONTAINERS):
            return ".".join(common), m
        common = common[:-1]
    return "", model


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

