"""Inner tensors of a step that are not attention: an argument or the output of an inner module
(an encoder's feature map, its pixels, its FiLM conditioning, the trunk's token sequence), kept
on the graph so the recorder can take each target's gradient with respect to them; and the calls
of the module a replay runs again (`CallTap`).

Modules are wrapped (an instance attribute `forward`, removed on detach) rather than hooked, so
that keyword arguments are seen on torch 1.13 too (BAKU calls `encoder(pixels, lang=lang)`), and
so that an argument without autograd history (an image, a frozen encoder's output) can be
replaced by a leaf with the same values that requires grad, without changing what is computed.
"""

from __future__ import annotations

import inspect
from typing import Any, Dict, List, Optional, Tuple, Union

import torch
from torch import nn

from ..errors import RecorderError

OUTPUT = "output"


class Want:
    """One tensor to keep from every call of `module` during a step: positional argument `what`
    (an int), the argument named `what` (a str), or the module's output (`"output"`). `leaf`:
    replace it, where it has no autograd history, by a leaf with the same values that requires
    grad."""

    def __init__(self, key: str, module: nn.Module, path: str, what: Union[int, str], leaf: bool = True,
                 cut: bool = False):
        self.key, self.module, self.path, self.what, self.leaf = key, module, path, what, leaf
        # cut: the argument always becomes a leaf (the graph starts here), and the module runs with
        # gradients enabled even inside a `quiet` module.
        self.cut = cut

    def __repr__(self) -> str:
        return f"Want({self.key!r}: {self.path} {self.what!r})"


def _signature(fn) -> Optional[inspect.Signature]:
    try:
        return inspect.signature(fn)
    except (TypeError, ValueError):
        return None


def _wrap(m: nn.Module, path: str, call):
    """Wraps m.forward: `call(inner, args, kwargs)` runs in its place."""
    if "forward" in m.__dict__:
        raise RecorderError(f"{path or type(m).__name__}: its forward is already replaced (another recorder attached?)")
    inner = m.forward

    def forward(*args, **kwargs):
        return call(inner, args, kwargs)

    m.forward = forward
    return inner


def _unwrap(m: nn.Module) -> None:
    m.__dict__.pop("forward", None)


class InnerTaps:
    """Keeps, while a step is open, the wanted tensors of each call of the wanted modules:
    `kept[key]` is a list with one tensor per call, in call order."""

    def __init__(self, wants: List[Want], quiet: Optional[List[Tuple[nn.Module, str]]] = None):
        """`quiet`: modules that run without gradients while a step is open (an encoder whose
        graph nothing needs below a `cut` want inside it)."""
        keys = [w.key for w in wants]
        if len(set(keys)) != len(keys):
            raise RecorderError(f"duplicate inner tensor keys: {keys}")
        self.wants = wants
        self.by_module: Dict[int, List[Want]] = {}
        self.modules: Dict[int, Tuple[nn.Module, str]] = {}
        for w in wants:
            self.by_module.setdefault(id(w.module), []).append(w)
            self.modules[id(w.module)] = (w.module, w.path)
        self.quiet = set()
        for m, path in quiet or []:
            if id(m) in self.modules:
                raise RecorderError(f"{path}: a module whose tensors are kept cannot run without gradients")
            self.quiet.add(id(m))
            self.modules[id(m)] = (m, path)
            self.by_module[id(m)] = []
        self.kept: Dict[str, List[torch.Tensor]] = {}
        self._sigs: Dict[int, Optional[inspect.Signature]] = {}
        self.open = False
        self.attached = False

    def __bool__(self) -> bool:
        return bool(self.wants)

    def begin(self) -> None:
        self.kept = {w.key: [] for w in self.wants}
        self.open = True

    def end(self) -> None:
        self.open = False

    def clear(self) -> None:
        self.kept = {}

    def _call(self, mid: int, inner, args, kwargs):
        if not self.open:
            return inner(*args, **kwargs)
        if mid in self.quiet:
            with torch.no_grad():
                return inner(*args, **kwargs)
        wants = self.by_module[mid]
        if any(w.cut for w in wants):
            with torch.enable_grad():
                return self._keep(mid, wants, inner, args, kwargs)
        return self._keep(mid, wants, inner, args, kwargs)

    def _keep(self, mid: int, wants: List[Want], inner, args, kwargs):
        _, path = self.modules[mid]
        arg_wants = [w for w in wants if w.what != OUTPUT]
        if arg_wants:
            sig = self._sigs.get(mid)
            if sig is None:
                sig = self._sigs[mid] = _signature(inner)
            if sig is None:
                raise RecorderError(f"{path}: its forward has no signature to find the arguments in")
            try:
                bound = sig.bind(*args, **kwargs)
            except TypeError as e:
                raise RecorderError(f"{path}: {e}") from e
            names = list(sig.parameters)
            for w in arg_wants:
                if isinstance(w.what, int):
                    if w.what >= len(names) or sig.parameters[names[w.what]].kind not in (
                            inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD):
                        raise RecorderError(f"{path}: its forward{sig} has no positional argument {w.what}")
                    name = names[w.what]
                else:
                    name = w.what
                    if name not in sig.parameters:
                        raise RecorderError(f"{path}: its forward{sig} has no argument {name!r}")
                x = bound.arguments.get(name, sig.parameters[name].default)
                if not isinstance(x, torch.Tensor):
                    raise RecorderError(f"{path}: argument {name!r} is a {type(x).__name__}, not a tensor "
                                        f"(for {w.key})")
                if w.cut or (w.leaf and not x.requires_grad):
                    x = x.detach().requires_grad_(True)
                    bound.arguments[name] = x
                self.kept[w.key].append(x)
            args, kwargs = bound.args, bound.kwargs
        out = inner(*args, **kwargs)
        for w in wants:
            if w.what != OUTPUT:
                continue
            if not isinstance(out, torch.Tensor):
                raise RecorderError(f"{path}: its output is a {type(out).__name__}, not a tensor (for {w.key})")
            if w.leaf and not out.requires_grad:
                out = out.detach().requires_grad_(True)
            self.kept[w.key].append(out)
        return out

    def attach(self) -> None:
        if self.attached:
            return
        done = []
        try:
            for mid, (m, path) in self.modules.items():
                _wrap(m, path, lambda inner, a, k, _mid=mid: self._call(_mid, inner, a, k))
                done.append(m)
        except BaseException:
            for m in done:
                _unwrap(m)
            raise
        self.attached = True

    def detach(self) -> None:
        for m, _ in self.modules.values():
            _unwrap(m)
        self.attached = False

    def tensors(self) -> List[torch.Tensor]:
        """Every kept tensor once (by identity), in want order then call order."""
        seen, out = set(), []
        for w in self.wants:
            for x in self.kept.get(w.key, []):
                if id(x) not in seen:
                    seen.add(id(x))
                    out.append(x)
        return out


class CallTap:
    """Keeps the arguments and the output of each call of one module while a step is open (the
    module a replay runs again)."""

    def __init__(self, module: nn.Module, path: str):
        self.module, self.path = module, path
        self.calls: List[Tuple[tuple, dict, Any]] = []
        self.open = False
        self.attached = False
        self.inner = None

    def begin(self) -> None:
        self.calls = []
        self.open = True

    def end(self) -> None:
        self.open = False

    def _call(self, inner, args, kwargs):
        out = inner(*args, **kwargs)
        if self.open:
            self.calls.append((args, kwargs, out))
        return out

    def attach(self) -> None:
        if not self.attached:
            self.inner = _wrap(self.module, self.path, self._call)
            self.attached = True

    def detach(self) -> None:
        _unwrap(self.module)
        self.attached = False
