"""The hooks that keep each selected layer's post-softmax attention for the step, and taps that
keep an inner module's input or output for a target.

How a layer's attention is captured (`capture`, "auto" by default):
- "mha": a `torch.nn.MultiheadAttention`. Its forward is swapped, while attached, for a
  functional one that exposes its softmax output on the path to the output (see `mha.py`).
- "input": the input of the module, for a module that receives the post-softmax probabilities
  (nanoGPT's and BAKU's `attn_dropout`). "auto" picks the `attn_dropout` child of a named
  attention module, or the module itself when it has none (an `nn.Softmax`: its output).
- "output": the output of the module (an `nn.Softmax`, say).
"""

from __future__ import annotations

import types
from typing import Any, Dict, List, Mapping, Optional, Tuple, Union

import torch
from torch import nn

from ..errors import RecorderError
from .mha import mha_forward
from .select import find_module

CAPTURE_MODES = ("auto", "input", "output", "mha")


class Layer:
    """One recorded attention layer: its kind (self, encoder, decoder, cross), its index within
    the kind, its path, the module named, how it is captured, and the module hooked."""

    def __init__(self, kind: str, index: int, name: str, module: nn.Module, mode: str, hooked: nn.Module):
        self.kind, self.index, self.name, self.module = kind, index, name, module
        self.mode, self.hooked = mode, hooked
        self.handle = None

    def __repr__(self) -> str:
        return f"Layer({self.kind}[{self.index}] {self.name!r}, {self.mode})"


def resolve(kind: str, i: int, name: str, m: nn.Module, capture: str) -> Layer:
    """How to capture from module `m` (see the module docstring)."""
    if capture not in CAPTURE_MODES:
        raise RecorderError(f"capture must be one of {', '.join(CAPTURE_MODES)}, not {capture!r}")
    if capture == "mha" or (capture == "auto" and isinstance(m, nn.MultiheadAttention)):
        if not isinstance(m, nn.MultiheadAttention):
            raise RecorderError(f"{name}: capture='mha' needs an nn.MultiheadAttention, not {type(m).__name__}")
        return Layer(kind, i, name, m, "mha", m)
    if capture == "auto":
        sub = getattr(m, "attn_dropout", None)
        if isinstance(sub, nn.Module):
            return Layer(kind, i, name, m, "input", sub)
        if isinstance(m, nn.Softmax):
            return Layer(kind, i, name, m, "output", m)
        return Layer(kind, i, name, m, "input", m)
    return Layer(kind, i, name, m, capture, m)


class Capture:
    """Hooks on the layers; while a step is open, each layer's probabilities are kept once."""

    def __init__(self, layers: List[Layer]):
        hooked = [id(l.hooked) for l in layers]
        if len(set(hooked)) != len(hooked):
            raise RecorderError("two selected layers capture from the same module: " +
                                ", ".join(l.name for l in layers))
        self.layers = layers
        self.open = False
        self.kept: Dict[int, torch.Tensor] = {}
        # Replay: edit(layer, p) -> the probabilities to use in place of p (a knockout), applied
        # before anything is kept; None when not replaying.
        self.edit = None

    # ---- a step ---------------------------------------------------------------------------

    def begin(self) -> None:
        self.kept = {}
        self.open = True

    def end(self) -> None:
        self.kept = {}
        self.open = False

    def keep(self, layer: Layer, p: torch.Tensor) -> Optional[torch.Tensor]:
        """Keep `p` for this step; returns a stand-in to use when `p` has no autograd history
        (or, while replaying, the edited probabilities)."""
        if self.edit is not None:
            q = self.edit(layer, p)
            if not self.open:
                return q
            p = q
        if not self.open:
            return None
        key = id(layer)
        if key in self.kept:
            raise RecorderError(
                f"layer {layer.name} ran twice in one step; name each call of a shared module separately"
            )
        replaced = p if self.edit is not None else None
        if not p.requires_grad:
            # Nothing upstream requires grad (frozen weights, a first layer): the same values as
            # a leaf, so the gradient with respect to them can still be taken.
            p = p.detach().requires_grad_(True)
            replaced = p
        self.kept[key] = p
        return replaced

    def missing(self) -> List[str]:
        return [l.name for l in self.layers if id(l) not in self.kept]

    def tensors(self) -> List[torch.Tensor]:
        """The kept tensors in layer order (every layer must have run: see `missing`)."""
        return [self.kept[id(l)] for l in self.layers]

    # ---- hooks ----------------------------------------------------------------------------

    def _pre_hook(self, layer: Layer):
        def hook(module, args):
            if not args or not isinstance(args[0], torch.Tensor):
                raise RecorderError(f"{layer.name}: expected the attention probabilities as first input")
            rep = self.keep(layer, args[0])
            if rep is not None:
                return (rep,) + tuple(args[1:])
            return None

        return hook

    def _fwd_hook(self, layer: Layer):
        def hook(module, args, out):
            if not isinstance(out, torch.Tensor):
                raise RecorderError(f"{layer.name}: capture='output' needs a tensor output")
            return self.keep(layer, out)

        return hook

    def attach(self) -> None:
        for l in self.layers:
            if l.mode == "input":
                l.handle = l.hooked.register_forward_pre_hook(self._pre_hook(l))
            elif l.mode == "output":
                l.handle = l.hooked.register_forward_hook(self._fwd_hook(l))
            else:
                m = l.hooked
                if "forward" in m.__dict__:
                    raise RecorderError(f"{l.name}: its forward is already replaced (another recorder?)")

                def fwd(mod, *args, _layer=l, **kwargs):
                    return mha_forward(mod, lambda p: self.keep(_layer, p), *args, **kwargs)

                m.forward = types.MethodType(fwd, m)

    def detach(self) -> None:
        for l in self.layers:
            if l.mode == "mha":
                l.hooked.__dict__.pop("forward", None)
            elif l.handle is not None:
                l.handle.remove()
                l.handle = None


TapSpec = Union[str, Tuple[str, str]]


class Taps:
    """Inner tensors for targets and series, read with hooks while a step is open.

    `taps = {"pre_ln_f": ("_policy.transformer.ln_f", "input"), "h": "blocks.3"}`: the first
    positional input (or the output, the default) of each named module, as the tensor on the
    graph, so a target may differentiate it. A tapped module must run exactly once per step."""

    def __init__(self, model: nn.Module, taps: Optional[Mapping[str, TapSpec]]):
        self.specs: Dict[str, Tuple[str, str, nn.Module]] = {}
        for name, spec in (taps or {}).items():
            path, where = (spec, "output") if isinstance(spec, str) else tuple(spec)
            if where not in ("input", "output"):
                raise RecorderError(f"tap {name!r}: where must be 'input' or 'output', not {where!r}")
            self.specs[name] = (path, where, find_module(model, path, f"tap {name!r}"))
        self.values: Dict[str, torch.Tensor] = {}
        self.open = False
        self._handles: List[Any] = []

    def __bool__(self) -> bool:
        return bool(self.specs)

    def begin(self) -> None:
        self.values = {}
        self.open = True

    def end(self) -> None:
        self.open = False

    def _put(self, name: str, path: str, x: Any) -> None:
        if not self.open:
            return
        if name in self.values:
            raise RecorderError(f"tap {name!r}: module {path} ran twice in one step")
        if not isinstance(x, torch.Tensor):
            raise RecorderError(f"tap {name!r}: module {path} gave a {type(x).__name__}, not a tensor")
        self.values[name] = x

    def attach(self) -> None:
        for name, (path, where, m) in self.specs.items():
            if where == "input":
                def pre(mod, args, _n=name, _p=path):
                    self._put(_n, _p, args[0] if args else None)
                self._handles.append(m.register_forward_pre_hook(pre))
            else:
                def post(mod, args, out, _n=name, _p=path):
                    self._put(_n, _p, out)
                self._handles.append(m.register_forward_hook(post))

    def detach(self) -> None:
        for h in self._handles:
            h.remove()
        self._handles = []

    def read(self) -> Dict[str, torch.Tensor]:
        missing = [f"{n} ({p})" for n, (p, _, _) in self.specs.items() if n not in self.values]
        if missing:
            raise RecorderError("tapped modules did not run during the step: " + ", ".join(missing))
        return dict(self.values)
