"""The package's layers (attnscope_recorder/__init__.py): every module imports alone, in a fresh
interpreter, with nothing but torch, NumPy and h5py installed (LIBERO, BAKU, hydra only when a
function that needs them runs); no module imports one of a higher layer; and no import cycle,
counting every import statement of a module, at its top or inside a function (a cycle through
lazy imports is still a cycle: each side needs the other to run)."""

from __future__ import annotations

import ast
import fnmatch
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from typing import Dict, List, Set

import pytest

PY = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PKG = os.path.join(PY, "attnscope_recorder")
ROOT = "attnscope_recorder"

# Lower first. A module's layer is the first whose patterns match its dotted name (the package
# name left out; "" is the package's __init__). A new module must be placed here.
LAYERS = [
    ("leaves", ["_version", "errors"]),
    ("recorder", ["", "capture", "capture.*", "targets", "recording", "checks", "writer", "spatial", "reduce", "fuse",
                  "recorder", "relevancy", "replay", "faithfulness", "reductions", "faith", "faith.*"]),
    ("policies and adapters", ["policies", "policies.*", "encoders", "encoders.*", "baku_repo", "lerobot",
                               "lerobot_smolvla"]),
    ("environments and rollouts", ["libero", "libero.*", "baku_eval", "lerobot_eval"]),
]


def modules() -> Dict[str, str]:
    """Dotted name (without the package) -> file, for every module of the package."""
    out = {}
    for d, dirs, files in os.walk(PKG):
        dirs[:] = sorted(x for x in dirs if not x.startswith((".", "__pycache__")))
        for f in sorted(files):
            if not f.endswith(".py"):
                continue
            rel = os.path.relpath(os.path.join(d, f), PKG)[:-3].split(os.sep)
            if rel[-1] == "__init__":
                rel = rel[:-1]
            out[".".join(rel)] = os.path.join(d, f)
    return out


MODULES = modules()


def layer_of(name: str) -> int:
    for i, (_, pats) in enumerate(LAYERS):
        if any(fnmatch.fnmatchcase(name, p) for p in pats):
            return i
    return -1


def _resolve(base: List[str], level: int, module: str) -> List[str]:
    """The package-relative parts of `from <level dots><module> import ...` in a module whose
    package parts are `base`."""
    head = base[: len(base) - (level - 1)] if level > 1 else list(base)
    return head + (module.split(".") if module else [])


def imports_of(name: str, path: str) -> Set[str]:
    """The package's modules `name` imports anywhere in its file."""
    tree = ast.parse(open(path, encoding="utf-8").read(), path)
    is_pkg = os.path.basename(path) == "__init__.py"
    parts = name.split(".") if name else []
    base = parts if is_pkg else parts[:-1]
    out: Set[str] = set()

    def add(target: List[str]) -> None:
        dotted = ".".join(target)
        if dotted in MODULES and dotted != name:
            out.add(dotted)

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == ROOT or a.name.startswith(ROOT + "."):
                    add(a.name.split(".")[1:])
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                target = _resolve(base, node.level, node.module or "")
            elif node.module and (node.module == ROOT or node.module.startswith(ROOT + ".")):
                target = node.module.split(".")[1:]
            else:
                continue
            for a in node.names:  # `from . import relevancy`: the submodule, where there is one
                sub = ".".join(target + [a.name])
                add(target + [a.name] if sub in MODULES else target)
    return out


GRAPH = {m: imports_of(m, p) for m, p in MODULES.items()}


def test_every_module_has_a_layer():
    unplaced = [m or "__init__" for m in MODULES if layer_of(m) < 0]
    assert not unplaced, f"modules in no layer of tests/test_layers.py's LAYERS: {unplaced}"


def test_no_module_imports_a_higher_layer():
    bad = []
    for m, deps in sorted(GRAPH.items()):
        for d in sorted(deps):
            if layer_of(d) > layer_of(m):
                bad.append(f"{ROOT}.{m} ({LAYERS[layer_of(m)][0]}) imports {ROOT}.{d} ({LAYERS[layer_of(d)][0]})")
    assert not bad, "lower layers import higher ones:\n" + "\n".join(bad)


def find_cycle(graph: Dict[str, Set[str]]) -> List[str]:
    """One cycle of the graph (its modules, the first repeated at the end), or []."""
    state: Dict[str, int] = {}
    stack: List[str] = []

    def visit(n: str) -> List[str]:
        state[n] = 1
        stack.append(n)
        for d in sorted(graph.get(n, ())):
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state:
                c = visit(d)
                if c:
                    return c
        stack.pop()
        state[n] = 2
        return []

    for n in sorted(graph):
        if n not in state:
            c = visit(n)
            if c:
                return c
    return []


def test_no_import_cycle():
    c = find_cycle(GRAPH)
    assert not c, "import cycle: " + " -> ".join(f"{ROOT}.{m}" if m else ROOT for m in c)


def test_the_checks_see_a_cycle_and_a_lazy_import():
    """The graph counts imports inside functions, and the cycle finder finds one."""
    assert "faithfulness" in GRAPH["libero.rollout"]           # imported inside rollout.record
    assert "libero.env" in GRAPH["baku_eval"]                  # inside baku_eval's set-up
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) == []


def _import_alone(name: str):
    mod = f"{ROOT}.{name}" if name else ROOT
    env = dict(os.environ, PYTHONPATH=PY + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-c", f"import {mod}"], capture_output=True, text=True, cwd=PY,
                       env=env, timeout=300)
    return mod, p.returncode, p.stderr


def test_every_module_imports_alone_in_a_fresh_interpreter():
    names = sorted(MODULES)
    assert len(names) > 30 and "libero.env" in names and "faithfulness" in names
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(_import_alone, names))
    failed = [f"{mod}:\n{err.strip().splitlines()[-1] if err.strip() else '(no message)'}"
              for mod, rc, err in results if rc != 0]
    assert not failed, "modules that do not import alone:\n" + "\n".join(failed)


@pytest.mark.parametrize("name", ["errors", "relevancy", "checks", "libero.env", "libero.render"])
def test_lower_modules_import_without_torch(name):
    """The leaves and the NumPy reference need no torch: importing them does not import it."""
    code = f"import sys, {ROOT}.{name}; print('torch' in sys.modules)"
    env = dict(os.environ, PYTHONPATH=PY + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=PY, env=env, timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "False"
