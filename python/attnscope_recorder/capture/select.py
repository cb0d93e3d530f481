"""Which modules to record: the policy as an `nn.Module`, and the attention layers a spec names.

A spec is an exact module path, a glob over module paths ("blocks.*.attn", matched in
registration order), a list of either (in the list's order), or a predicate(name, module).
A spec that matches nothing is refused with the paths that do hold attention, and a policy
object that is not an `nn.Module` (BAKU's `BCAgent`) with the modules it holds.
"""

from __future__ import annotations

import fnmatch
import re
from typing import Any, Callable, List, Sequence, Tuple, Union

from torch import nn

from ..errors import RecorderError

LayerSpec = Union[str, Sequence[str], Callable[[str, nn.Module], bool]]


def module_attributes(obj: Any) -> List[Tuple[str, str]]:
    """(attribute, type name) of every `nn.Module` an object holds directly, or in a dict or
    list attribute (BAKU keeps one encoder per camera in a dict)."""
    out = []
    for name, v in sorted(getattr(obj, "__dict__", {}).items()):
        if isinstance(v, nn.Module):
            out.append((name, type(v).__name__))
        elif isinstance(v, dict):
            out += [(f"{name}[{k!r}]", type(m).__name__) for k, m in v.items() if isinstance(m, nn.Module)]
        elif isinstance(v, (list, tuple)):
            out += [(f"{name}[{i}]", type(m).__name__) for i, m in enumerate(v) if isinstance(m, nn.Module)]
    return out


def as_module(policy: Any) -> nn.Module:
    """`policy` itself when it is an `nn.Module`; otherwise a `RecorderError` naming the modules
    it holds, so the caller can pass the one whose call is one step."""
    if isinstance(policy, nn.Module):
        return policy
    kind = type(policy).__name__
    attrs = module_attributes(policy)
    if attrs:
        held = ", ".join(f"{n} ({t})" for n, t in attrs)
        first = attrs[0][0]
        hint = (f"; record the module whose call is one policy step, e.g. "
                f"Recorder(policy.{first}, ...) with entry= naming it")
        msg = f"{kind} is not a torch.nn.Module, so it has no modules to hook; its module attributes: {held}{hint}"
    else:
        msg = f"{kind} is not a torch.nn.Module and holds no nn.Module attribute: nothing to record"
    if kind == "BCAgent":
        msg += ". For BAKU's BCAgent, attnscope_recorder.baku_repo.recorder(agent) does this"
    raise RecorderError(msg)


def holds_attention(module: nn.Module) -> bool:
    """A module the recorder can capture attention from without being told more: an
    `nn.MultiheadAttention`, a module with an `attn_dropout` child (nanoGPT, minGPT, BAKU), or a
    module whose class is named *Attention*."""
    return (
        isinstance(module, nn.MultiheadAttention)
        or isinstance(getattr(module, "attn_dropout", None), nn.Module)
        or "attention" in type(module).__name__.lower()
    )


def attention_paths(model: nn.Module) -> List[str]:
    """The paths of the modules that hold attention, in registration order."""
    return [n for n, m in model.named_modules() if n and holds_attention(m)]


def as_globs(paths: Sequence[str]) -> List[str]:
    """Paths with their numeric parts as `*` ("h.0.attn", "h.1.attn" -> "h.*.attn"), in order."""
    return list(dict.fromkeys(re.sub(r"(?<=\.)\d+(?=\.|$)|^\d+(?=\.)", "*", p) for p in paths))


def _no_match(model: nn.Module, pattern: str) -> RecorderError:
    paths = attention_paths(model)
    kind = type(model).__name__
    if paths:
        shown = ", ".join(paths[:12]) + (f", ... ({len(paths)} in all)" if len(paths) > 12 else "")
        return RecorderError(
            f"no module of {kind} matches {pattern!r}; the modules that hold attention are {shown} "
            f"(as globs: {', '.join(repr(g) for g in as_globs(paths))})"
        )
    top = ", ".join(n for n, _ in model.named_children()) or "none"
    return RecorderError(
        f"no module of {kind} matches {pattern!r}, and none looks like attention (an "
        f"nn.MultiheadAttention, a module with an attn_dropout child, or a class named *Attention*); "
        f"its top-level modules: {top}"
    )


def select_modules(model: nn.Module, spec: LayerSpec) -> List[Tuple[str, nn.Module]]:
    """The modules `spec` names, in order, each once."""
    named = list(as_module(model).named_modules())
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
            raise _no_match(model, p)
        out.extend(hits)
    seen = set()
    uniq = []
    for n, m in out:
        if n not in seen:
            seen.add(n)
            uniq.append((n, m))
    return uniq


def find_module(model: nn.Module, path: str, what: str) -> nn.Module:
    """The module at `path`, or a `RecorderError` saying which `what` (entry, tap) it was for."""
    by_name = dict(as_module(model).named_modules())
    if path not in by_name:
        near = [n for n in by_name if n and n.split(".")[-1] == path.split(".")[-1]]
        hint = f"; modules named like it: {', '.join(near[:8])}" if near else ""
        raise RecorderError(f"{what}: {type(model).__name__} has no module {path!r}{hint}")
    return by_name[path]
