"""The same steps recorded both ways, full tensors (float16) and reduced (FORMAT.md
`steps/reduced`), give the same numbers in the inspector: `attnscope relevancy --json` for every
method (Grad-SAM's among them), head weighting, fusion, start layer and layer it offers, `summary`,
`diff` and `export` (each step's rows) of the
two files, within the stated bound (a reduced row is the core's float64 row rounded to float32:
at most 2^-24 of each entry, relative, plus the float32 rounding of what is computed from it);
and the inspector's screen (`print`: its relevancy panes, character for character) of every
step, method and head weighting.

The policy is a π0-shaped one at a small size (3 cameras of 2 x 2 patches, the third empty;
padded language; a state token; 6 action tokens), so the padding (token mask) and the extra
readouts (the action tokens) are part of what is compared.

Needs the attnscope binary (as tests/test_rust_cli.py finds it) and attnscope_core. A binary
that cannot read reduced files yet (it asks for `steps/attn/self`) makes these tests skip, saying
so.
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess

import numpy as np
import pytest
import torch

try:
    import attnscope_core  # noqa: F401
except ImportError:  # pragma: no cover - depends on the environment
    attnscope_core = None
    if os.environ.get("ATTNSCOPE_REQUIRE_CORE") == "1":
        raise

from attnscope_recorder.policies import pi0_arch as P
from attnscope_recorder.reduce import Reduce

from test_rust_cli import find_bin

pytestmark = [pytest.mark.skipif(attnscope_core is None, reason="attnscope_core is not installed"),
              pytest.mark.filterwarnings("ignore::attnscope_recorder.checks.TargetWarning")]

CFG = P.Pi0Config(image_size=28, patch=14, vision_width=16, vision_layers=1, vision_heads=2, vision_mlp=32,
                  width=32, mlp=64, layers=3, heads=4, head_dim=8, expert_width=16, expert_mlp=32, max_lang=10,
                  chunk=6, flow_steps=3)
STEPS = 4
BOUND = 2.0 ** -23  # relative, per entry: the float32 rounding of the row (2^-24), and of a share of it


def _record(path, reduce):
    pol = P.build(0, CFG)
    prompt = P.Prompt("open the top drawer", CFG.max_lang)
    with P.recorder(pol, reduce=reduce) as rec:
        rec.begin_episode(path, tokens=P.tokens(CFG, prompt), attn_dtype=None if reduce else np.float16,
                          names={"action": P.ACTION_NAMES})
        for s in range(STEPS):
            rng = np.random.default_rng(s)
            imgs = [rng.integers(0, 255, (28, 28, 3), dtype=np.uint8) for _ in range(2)] + [None]
            args = P.inputs(pol, imgs, prompt, rng.standard_normal(8))
            noise = torch.randn(1, CFG.chunk, CFG.action_dim, generator=torch.Generator().manual_seed(s))
            with torch.no_grad():
                out = pol(*args, noise=noise)
            frames = {c: (im if im is not None else np.zeros((28, 28, 3), np.uint8)) for c, im in zip(CFG.cameras, imgs)}
            rec.log(frames=frames, action=out["action"][0].numpy(), success=s == STEPS - 1)
        rec.end_episode()
    return path


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("both")
    full = _record(str(d / "full.h5"), False)
    red = _record(str(d / "reduced.h5"), Reduce(extra_readouts=[i for i in CFG.action_tokens if i != CFG.readout]))
    binary = find_bin()
    p = subprocess.run([binary, "info", red, "--json"], capture_output=True, text=True, timeout=120)
    if p.returncode != 0 and "steps/attn/self" in p.stderr:
        pytest.skip(f"this attnscope ({binary}) cannot read reduced files yet: {p.stderr.strip()}")
    assert p.returncode == 0, p.stderr
    return binary, full, red


def _run(args):
    p = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, f"{' '.join(args)} exited {p.returncode}:\n{p.stderr}"
    return json.loads(p.stdout)


def _close(a, b, what):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    assert a.shape == b.shape, what
    tol = BOUND * np.maximum(np.abs(a), np.abs(b)) + 1e-300
    bad = np.abs(a - b) > tol
    assert not bad.any(), f"{what}: {np.abs(a - b)[bad].max()} over the bound at {np.flatnonzero(bad)[:5]}"


def requests():
    """Every method, head weighting, fusion, start layer and layer `relevancy` offers."""
    L = CFG.layers
    for heads, k in itertools.product(("mean", "gradnorm", "max"), range(L)):
        yield ["--method", "chefer", "--heads", heads, "--start-layer", str(k)]
    for fusion, k in itertools.product(("mean", "max", "min"), range(L)):
        yield ["--method", "rollout", "--fusion", fusion, "--start-layer", str(k)]
    for k in range(L):
        yield ["--method", "grad-rollout", "--start-layer", str(k)]
        yield ["--method", "raw", "--layer", str(k)]
        yield ["--method", "gradcam", "--layer", str(k)]
    yield ["--method", "chefer", "--start-layer", "-1"]
    yield ["--method", "raw", "--layer", "-2"]
    # Grad-SAM takes no head weighting, start layer or layer, but is offered with each: its one
    # stored row must be what the full tensors give under every one.
    yield ["--method", "gradsam"]
    for heads in ("mean", "gradnorm", "max"):
        yield ["--method", "gradsam", "--heads", heads]
    for k in list(range(L)) + [-1]:
        yield ["--method", "gradsam", "--start-layer", str(k)]
        yield ["--method", "gradsam", "--layer", str(k)]


def test_relevancy_of_every_request_is_the_same_both_ways(pair):
    binary, full, red = pair
    n = 0
    for req in requests():
        a = _run([binary, "relevancy", full, "--json"] + req)
        b = _run([binary, "relevancy", red, "--json"] + req)
        assert a["tokens"] == b["tokens"] and a["readout"] == b["readout"] == CFG.readout
        assert [s["step"] for s in a["steps"]] == [s["step"] for s in b["steps"]] == list(range(STEPS))
        for sa, sb in zip(a["steps"], b["steps"]):
            _close(sa["row"], sb["row"], f"{req} step {sa['step']}")
            n += 1
        # The padding (the empty camera, the prompt's pads) is absent and takes nothing.
        for sa, sb in zip(a["steps"], b["steps"]):
            assert sa.get("absent") == sb.get("absent") == list(range(8, 12)) + list(range(18, 22)), req
            assert (np.asarray(sb["row"])[sb["absent"]] == 0).all(), req
    assert n == STEPS * len(list(requests()))


def test_summary_and_diff_are_the_same_both_ways(pair):
    binary, full, red = pair
    for method, heads in (("chefer", "mean"), ("chefer", "gradnorm"), ("chefer", "max"), ("rollout", "mean"),
                          ("raw", "mean"), ("grad-rollout", "mean"), ("gradcam", "mean"), ("gradsam", "mean")):
        a = _run([binary, "summary", full, "--format", "json", "--method", method, "--heads", heads])
        b = _run([binary, "summary", red, "--format", "json", "--method", method, "--heads", heads])
        assert len(a["episodes"]) == len(b["episodes"]) == 1
        ea, eb = a["episodes"][0], b["episodes"][0]
        for k in ("steps", "success", "first_success_step"):
            assert ea.get(k) == eb.get(k), k

        def numbers(x, pre=""):
            if isinstance(x, dict):
                for k, v in x.items():
                    yield from numbers(v, f"{pre}.{k}")
            elif isinstance(x, list):
                for i, v in enumerate(x):
                    yield from numbers(v, f"{pre}[{i}]")
            elif isinstance(x, float):
                yield pre, x

        na, nb = dict(numbers(ea)), dict(numbers(eb))
        assert na.keys() == nb.keys()
        for k in na:
            if "path" in k:
                continue
            _close(na[k], nb[k], f"summary {method}/{heads} {k}")
        d = _run([binary, "diff", full, red, "--format", "json", "--method", method, "--heads", heads])
        diffs = [v for k, v in numbers(d) if k.endswith("_diff")]
        assert diffs and max(abs(v) for v in diffs) <= 1e-6, f"diff {method}/{heads}"


def test_the_inspectors_relevancy_panes_are_the_same_both_ways(pair):
    """`attnscope print`: the inspector's screen of each step, method and head weighting; its
    relevancy panes (the token heatmap and the modality share plot, the screen's left column)
    are the same characters both ways. (The right column lists the file: its name and meta.)"""
    binary, full, red = pair
    for step, method, heads in itertools.product(range(STEPS),
                                                 ("chefer", "rollout", "raw", "grad-rollout", "gradcam", "gradsam"),
                                                 ("mean", "gradnorm", "max")):
        screens = []
        for path in (full, red):
            p = subprocess.run([binary, "print", path, "--step", str(step), "--method", method, "--heads", heads,
                                "--color", "never", "--width", "160", "--height", "48"],
                               capture_output=True, text=True, timeout=120)
            assert p.returncode == 0, p.stderr
            lines = p.stdout.splitlines()
            cut = lines[1].index("┐┌") + 1  # the left column's right edge
            screens.append([line[:cut] for line in lines[1:]])
        a, b = screens
        assert len(a) == len(b) > 20
        bad = [i for i, (x, y) in enumerate(zip(a, b)) if x != y]
        assert not bad, f"step {step} {method}/{heads}: lines {bad[:5]} differ:\n{a[bad[0]]}\n{b[bad[0]]}"


def test_export_writes_the_same_rows_both_ways(pair, tmp_path):
    """`attnscope export --all-steps`: each step's JSON holds the readout row of every method
    (Grad-SAM's among them) and target; the reduced file's are the full file's within the bound
    (the reduced file keeps no full tensors, so it writes no attention figure and says so)."""
    binary, full, red = pair
    for method in ("gradsam", "chefer"):
        outs = []
        for path, name in ((full, "full"), (red, "reduced")):
            out = tmp_path / f"{name}-{method}"
            p = subprocess.run([binary, "export", path, "--all-steps", "--method", method, "--out", str(out)],
                               capture_output=True, text=True, timeout=300)
            assert p.returncode == 0, p.stderr
            if path == red:
                assert "not exported: the attention figure" in p.stderr, p.stderr
            outs.append(out)
        seen = set()
        for s in range(STEPS):
            a, b = (json.loads((o / f"step{s:04d}.json").read_text()) for o in outs)
            assert len(a["rows"]) == len(b["rows"]) > 0
            for ra, rb in zip(a["rows"], b["rows"]):
                what = f"{method} step {s} {ra.get('target')} {ra['method']}"
                assert (ra.get("target"), ra["method"]) == (rb.get("target"), rb["method"]), what
                assert "row" in ra, what
                assert "row" in rb, f"{what}: {rb.get('invalid')}"
                _close(ra["row"], rb["row"], what)
                seen.add(ra["method"])
        assert "gradsam" in seen, seen
