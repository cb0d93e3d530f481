"""Record attention and its gradients from any `torch.nn.Module` policy.

    rec = Recorder(policy,
                   layers="trunk.blocks.*.attn",            # paths, globs, or a predicate
                   targets={"action": (lambda out: 0.5 * out["action"][0, 0].pow(2).sum(),
                                       "0.5*||a_t||^2")})
    with rec:                                               # attach the hooks
        rec.begin_episode("ep.h5", tokens=["lang", ..., "action"], meta={...})
        for t in range(T):
            with torch.no_grad():                           # the evaluation loop as it was
                out = policy(obs)                           # one recorded step
            ...
            rec.log(action=a, proprio=p, frames={"agentview": img}, reward=r, success=s)
        rec.end_episode()

Each call of the entry module (the policy, by default) is one step. The call runs with
gradients enabled whatever the caller's grad mode (the values computed are the same); when it
returns, each target is evaluated on its output and `torch.autograd.grad` of it with respect to
every captured attention tensor is taken from that one forward pass (`retain_graph`), and the
output goes back to the caller detached if the caller had gradients disabled.

How a layer's attention is captured (`capture`, "auto" by default):
- "mha": a `torch.nn.MultiheadAttention`. Its forward is swapped, while attached, for a
  functional one that exposes its softmax output on the path to the output (see `mha.py`).
- "input": the input of the module, for a module that receives the post-softmax probabilities
  (nanoGPT's and BAKU's `attn_dropout`). "auto" picks the `attn_dropout` child of a named
  attention module, or the module itself when it has none.
- "output": the output of the module (an `nn.Softmax`, say).
"""

from __future__ import annotations

import fnmatch
import types
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import nn

from . import __version__
from .capture.mha import mha_forward
from .writer import EpisodeWriter, Tokens

LayerSpec = Union[str, Sequence[str], Callable[[str, nn.Module], bool]]


class RecorderError(RuntimeError):
    """The recorder cannot do what it was asked; the message says why."""


class Target:
    """A scalar target: `fn(output) -> 0-d tensor`, with a description for the file."""

    def __init__(self, name: str, fn: Callable[[Any], torch.Tensor], description: str = ""):
        if not name or "/" in name:
            raise RecorderError(f"target name {name!r} must be non-empty and contain no '/'")
        self.name, self.fn, self.description = name, fn, description

    def __repr__(self) -> str:
        return f"Target({self.name!r})"


def _as_targets(targets: Any) -> List[Target]:
    if isinstance(targets, Mapping):
        out = []
        for name, v in targets.items():
            if isinstance(v, Target):
                out.append(v)
            elif callable(v):
                out.append(Target(name, v))
            else:
                fn, desc = v
                out.append(Target(name, fn, desc))
        return out
    return list(targets)


def select_modules(model: nn.Module, spec: LayerSpec) -> List[Tuple[str, nn.Module]]:
    """The modules `spec` names, in order: an exact path, a glob over module paths (matched in
    registration order), a list of either (in the list's order), or a predicate(name, module)."""
    named = list(model.named_modules())
    by_name = dict(named)
    if callable(spec) and not isinstance(spec, str):
        return [(n, m) for n, m in named if spec(n, m)]
    pats = [spec] if isinstance(spec, str) else list(spec)
    out: List[Tuple[str, nn.Module]] = []
    for p in pats:
        if p in by_name:
            out.append((p, by_name[p]))
            continue
        hits = [(n, m) for n, m in named if n and fnmatch.fnmatchcase(n, p)]
        if not hits:
            raise RecorderError(f"no module of {type(model).__name__} matches {p!r}")
        out.extend(hits)
    seen = set()
    uniq = []
    for n, m in out:
        if n not in seen:
            seen.add(n)
            uniq.append((n, m))
    return uniq


def _detach(x: Any) -> Any:
    if isinstance(x, torch.Tensor):
        return x.detach()
    if isinstance(x, tuple) and hasattr(x, "_fields"):
        return type(x)(*(_detach(v) for v in x))
    if isinstance(x, (list, tuple)):
        return type(x)(_detach(v) for v in x)
    if isinstance(x, dict):
        return type(x)((k, _detach(v)) for k, v in x.items())
    return x


def _np(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


class _Layer:
    def __init__(self, kind: str, index: int, name: str, module: nn.Module, mode: str, hooked: nn.Module):
        self.kind, self.index, self.name, self.module = kind, index, name, module
        self.mode, self.hooked = mode, hooked
        self.handle = None


class Recorder:
    """Records post-softmax attention and d target / d attention for every call of `entry`.

    Parameters
    ----------
    model: the policy.
    layers: which attention layers, layer 0 first: a module path, a glob ("blocks.*.attn"), a
        list of them, or a predicate(name, module). A dict {"self": spec} or {"encoder": spec,
        "decoder": spec, "cross": spec} names the attention kind of FORMAT.md (default "self").
    targets: {name: fn} or {name: (fn, description)} or a list of `Target`; fn(output) -> scalar.
    series: {name: fn(output) -> array} stored per step under /steps/<name> (e.g.
        "action_chunk", "action_features").
    entry: the module (or its path) whose call is one step; the model by default.
    capture: "auto", "input", "output" or "mha" (see the module docstring).
    heads: the head count, for modules whose probabilities are [B*H, N, N].
    batch_index: the batch element recorded (a rollout has batch 1).
    """

    def __init__(
        self,
        model: nn.Module,
        layers: Union[LayerSpec, Mapping[str, LayerSpec]],
        targets: Any,
        series: Optional[Mapping[str, Callable[[Any], Any]]] = None,
        entry: Union[None, str, nn.Module] = None,
        capture: str = "auto",
        heads: Optional[int] = None,
        batch_index: int = 0,
    ):
        self.model = model
        self.targets = _as_targets(targets)
        names = [t.name for t in self.targets]
        if len(set(names)) != len(names):
            raise RecorderError(f"duplicate target names: {names}")
        self.series_fns = dict(series or {})
        if entry is None:
            entry = model
        elif isinstance(entry, str):
            entry = dict(model.named_modules())[entry]
        self.entry = entry
        if capture not in ("auto", "input", "output", "mha"):
            raise RecorderError(f"capture must be auto, input, output or mha, not {capture!r}")
        self.heads = heads
        self.batch_index = batch_index
        spec = layers if isinstance(layers, Mapping) else {"self": layers}
        self.layers: List[_Layer] = []
        for kind, s in spec.items():
            if kind not in ("self", "encoder", "decoder", "cross"):
                raise RecorderError(f"attention kind {kind!r} is not one of self, encoder, decoder, cross")
            mods = select_modules(model, s)
            if not mods:
                raise RecorderError(f"the layer spec for {kind!r} selects no module")
            for i, (n, m) in enumerate(mods):
                self.layers.append(self._resolve(kind, i, n, m, capture))
        hooked = [id(l.hooked) for l in self.layers]
        if len(set(hooked)) != len(hooked):
            raise RecorderError("two selected layers capture from the same module: " +
                                ", ".join(l.name for l in self.layers))
        self.kinds = list(dict.fromkeys(l.kind for l in self.layers))
        self.attached = False
        self.writer: Optional[EpisodeWriter] = None
        self.last: Optional[Dict[str, Any]] = None
        self.steps_recorded = 0
        self._depth = 0
        self._caps: Dict[int, torch.Tensor] = {}
        self._pending: Optional[Dict[str, Any]] = None

    # ---- layers ---------------------------------------------------------------------------

    @staticmethod
    def _resolve(kind: str, i: int, name: str, m: nn.Module, capture: str) -> _Layer:
        if capture == "mha" or (capture == "auto" and isinstance(m, nn.MultiheadAttention)):
            if not isinstance(m, nn.MultiheadAttention):
                raise RecorderError(f"{name}: capture='mha' needs an nn.MultiheadAttention, not {type(m).__name__}")
            return _Layer(kind, i, name, m, "mha", m)
        if capture == "auto":
            sub = getattr(m, "attn_dropout", None)
            if isinstance(sub, nn.Module):
                return _Layer(kind, i, name, m, "input", sub)
            if isinstance(m, nn.Softmax):
                return _Layer(kind, i, name, m, "output", m)
            return _Layer(kind, i, name, m, "input", m)
        return _Layer(kind, i, name, m, capture, m)

    def _capture(self, layer: _Layer, p: torch.Tensor) -> Optional[torch.Tensor]:
        """Keep `p` for this step; returns a stand-in to use when `p` has no autograd history."""
        if self._depth == 0:
            return None
        key = id(layer)
        if key in self._caps:
            raise RecorderError(
                f"layer {layer.name} ran twice in one step; name each call of a shared module separately"
            )
        replaced = None
        if not p.requires_grad:
            # Nothing upstream requires grad (frozen weights, a first layer): the same values as
            # a leaf, so the gradient with respect to them can still be taken.
            p = p.detach().requires_grad_(True)
            replaced = p
        self._caps[key] = p
        return replaced

    def _pre_hook(self, layer: _Layer):
        def hook(module, args):
            if not args or not isinstance(args[0], torch.Tensor):
                raise RecorderError(f"{layer.name}: expected the attention probabilities as first input")
            rep = self._capture(layer, args[0])
            if rep is not None:
                return (rep,) + tuple(args[1:])
            return None

        return hook

    def _fwd_hook(self, layer: _Layer):
        def hook(module, args, out):
            if not isinstance(out, torch.Tensor):
                raise RecorderError(f"{layer.name}: capture='output' needs a tensor output")
            return self._capture(layer, out)

        return hook

    # ---- attach / detach ------------------------------------------------------------------

    def attach(self) -> "Recorder":
        if self.attached:
            return self
        for l in self.layers:
            if l.mode == "input":
                l.handle = l.hooked.register_forward_pre_hook(self._pre_hook(l))
            elif l.mode == "output":
                l.handle = l.hooked.register_forward_hook(self._fwd_hook(l))
            else:
                m = l.hooked
                if "forward" in m.__dict__:
                    raise RecorderError(f"{l.name}: its forward is already replaced (another recorder?)")
                layer = l

                def fwd(mod, *args, _layer=layer, **kwargs):
                    return mha_forward(mod, lambda p: self._capture(_layer, p), *args, **kwargs)

                m.forward = types.MethodType(fwd, m)
        self._wrap_entry()
        self.attached = True
        return self

    def detach(self) -> None:
        if not self.attached:
            return
        for l in self.layers:
            if l.mode == "mha":
                l.hooked.__dict__.pop("forward", None)
            elif l.handle is not None:
                l.handle.remove()
                l.handle = None
        self.entry.__dict__.pop("forward", None)
        if self._orig_entry_forward is not None:
            self.entry.forward = self._orig_entry_forward
        self.attached = False

    def __enter__(self) -> "Recorder":
        return self.attach()

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.writer is not None:
            if exc_type is None:
                self.end_episode()
            else:
                self.writer.abort()
                self.writer = None
        self.detach()

    def _wrap_entry(self) -> None:
        e = self.entry
        self._orig_entry_forward = e.__dict__.get("forward")
        inner = e.forward

        def forward(*args, **kwargs):
            if self._depth > 0:
                return inner(*args, **kwargs)
            if torch.is_inference_mode_enabled():
                raise RecorderError(
                    "the policy runs under torch.inference_mode(): its tensors cannot take part in "
                    "autograd; use torch.no_grad() in the evaluation loop while recording"
                )
            grad_was = torch.is_grad_enabled()
            self._flush()
            self._caps = {}
            self._depth += 1
            # torch >= 2.2: keep TransformerEncoderLayer & co. off their native fast path, which
            # skips the self_attn module (the gradient check keeps them off it otherwise).
            mha_backend = getattr(getattr(torch, "backends", None), "mha", None)
            fast = None
            if mha_backend is not None and hasattr(mha_backend, "set_fastpath_enabled"):
                fast = mha_backend.get_fastpath_enabled()
                mha_backend.set_fastpath_enabled(False)
            try:
                with torch.enable_grad():
                    out = inner(*args, **kwargs)
                    self._finish(out, keep_graph=grad_was)
            finally:
                self._depth -= 1
                self._caps = {}
                if fast is not None:
                    mha_backend.set_fastpath_enabled(fast)
            return out if grad_was else _detach(out)

        e.forward = forward

    # ---- one step -------------------------------------------------------------------------

    def _shape(self, l: _Layer, p: torch.Tensor) -> torch.Tensor:
        if p.dim() == 4:
            return p[self.batch_index]
        if p.dim() == 3:
            if self.heads is None:
                raise RecorderError(
                    f"{l.name}: attention of shape {tuple(p.shape)} is [B*H, N, N]; pass heads= to the Recorder"
                )
            b = p.shape[0] // self.heads
            return p.view(b, self.heads, *p.shape[1:])[self.batch_index]
        raise RecorderError(f"{l.name}: attention of shape {tuple(p.shape)}, expected [B, H, N, N]")

    def _finish(self, out: Any, keep_graph: bool) -> None:
        missing = [l.name for l in self.layers if id(l) not in self._caps]
        if missing:
            raise RecorderError(
                "no attention was captured from " + ", ".join(missing) + " during the step. Is the "
                "module on the path (a fused fast path such as scaled_dot_product_attention or "
                "TransformerEncoderLayer's native kernel skips submodules)?"
            )
        caps = [self._caps[id(l)] for l in self.layers]
        attn = [self._shape(l, p) for l, p in zip(self.layers, caps)]
        grads: Dict[str, List[torch.Tensor]] = {}
        for j, t in enumerate(self.targets):
            y = t.fn(out)
            if not isinstance(y, torch.Tensor) or y.numel() != 1:
                raise RecorderError(f"target {t.name!r} must return a scalar tensor, got {type(y).__name__}"
                                    + (f" of shape {tuple(y.shape)}" if isinstance(y, torch.Tensor) else ""))
            if not y.requires_grad:
                raise RecorderError(f"target {t.name!r} does not depend on the attention (no grad_fn)")
            last = j == len(self.targets) - 1
            g = torch.autograd.grad(
                y.reshape(()), caps, retain_graph=keep_graph or not last, allow_unused=True
            )
            grads[t.name] = [
                self._shape(l, torch.zeros_like(p) if gi is None else gi)
                for l, p, gi in zip(self.layers, caps, g)
            ]
        rec_attn: Dict[str, np.ndarray] = {}
        rec_grad: Dict[str, Dict[str, np.ndarray]] = {t.name: {} for t in self.targets}
        for kind in self.kinds:
            idx = [i for i, l in enumerate(self.layers) if l.kind == kind]
            try:
                rec_attn[kind] = np.stack([_np(attn[i]) for i in idx])
                for t in self.targets:
                    rec_grad[t.name][kind] = np.stack([_np(grads[t.name][i]) for i in idx])
            except ValueError as e:
                shapes = [tuple(attn[i].shape) for i in idx]
                raise RecorderError(f"{kind} layers have different attention shapes {shapes}") from e
        series = {}
        with torch.no_grad():
            for name, fn in self.series_fns.items():
                series[name] = _np(fn(out))
        self.last = {"attn": rec_attn, "grad": rec_grad, "series": series,
                     "tensors": caps, "grads": grads}
        self.steps_recorded += 1
        if self.writer is not None:
            self._pending = {"attn": rec_attn, "grad": rec_grad, "series": dict(series), "frames": {}, "t": None}

    def log(self, frames: Optional[Mapping[str, np.ndarray]] = None, t: Optional[int] = None, **series: Any) -> None:
        """Adds what the environment side knows to the current step: frames, proprio, action
        (executed), reward, success, or any other per-step series."""
        if self.writer is None:
            return
        if self._pending is None:
            raise RecorderError("log() before the policy was called for this step")
        for k, v in series.items():
            self._pending["series"][k] = _np(v) if v is not None else None
        for k, v in (frames or {}).items():
            self._pending["frames"][k] = _np(v)
        if t is not None:
            self._pending["t"] = int(t)

    def _flush(self) -> None:
        if self._pending is None or self.writer is None:
            return
        p, self._pending = self._pending, None
        self.writer.append(p["attn"], p["grad"], series=p["series"], frames=p["frames"], t=p["t"])

    # ---- episodes -------------------------------------------------------------------------

    def begin_episode(
        self,
        path: str,
        tokens: Any,
        meta: Optional[Mapping[str, Any]] = None,
        names: Optional[Mapping[str, Sequence[str]]] = None,
        frames_origin: Any = "upper",
        kind: Optional[str] = None,
        attn_dtype: Any = np.float32,
    ) -> EpisodeWriter:
        if self.writer is not None:
            raise RecorderError(f"an episode is open ({self.writer.path}); end it first")
        meta = dict(meta or {})
        meta.setdefault("recorder", f"attnscope_recorder {__version__}, torch {torch.__version__}")
        self.writer = EpisodeWriter(
            path,
            tokens,
            meta=meta,
            targets=[t.name for t in self.targets],
            descriptions={t.name: t.description for t in self.targets if t.description},
            frames_origin=frames_origin,
            names=names,
            kind=kind,
            attn_dtype=attn_dtype,
        )
        self._pending = None
        return self.writer

    def end_episode(self) -> str:
        if self.writer is None:
            raise RecorderError("no episode is open")
        try:
            self._flush()
            path = self.writer.close()
        except BaseException:
            self.writer.abort()
            raise
        finally:
            self.writer = None
            self._pending = None
        return path
