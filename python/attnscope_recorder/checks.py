"""Checks over a whole episode's targets, written into the file as attr `warning` on
/steps/grad/<target> (FORMAT.md) and raised as `TargetWarning`.

- constant: the target's value hardly moves over the episode, its relative spread
  (max - min) / max |value| below `CONSTANT_SPREAD`. Its gradients then say nothing about the
  input: BAKU's 0.5*||f||^2 after LayerNorm and an orthogonal projection is 128 at every step,
  and its gradient is LayerNorm's epsilon at work.
- faint: its gradient, relative to its own size, is `FAINT_RATIO` times or more below another
  target's: r = RMS of the gradient (over every step, layer, head and entry) / RMS of the
  target's value (over the steps). A target's gradient scales with the target (0.5 ||a||^2 of a
  trained policy's small actions has small gradients, and its maps are as well conditioned as
  any: no warning); r does not, so a low r says the target hardly responds to the attention for
  its size: its maps rest on gradients that are numerically negligible (BAKU's 0.5 ||f||^2 after
  LayerNorm: r is 1e6 times below the action's). Per-step normalisation in a viewer hides this.
"""

from __future__ import annotations

from typing import Dict, Mapping, Sequence

import numpy as np

CONSTANT_SPREAD = 1e-5
FAINT_RATIO = 100.0


class TargetWarning(UserWarning):
    """A target of the episode is degenerate; the file's attr `warning` says how."""


def target_warnings(values: Mapping[str, Sequence[float]], grad_rms: Mapping[str, float]) -> Dict[str, str]:
    """{target: message} for the targets that are constant or faint (see the module docstring).
    `values`: each target's value per step; `grad_rms`: each target's gradient RMS."""
    out: Dict[str, list] = {name: [] for name in values}
    for name, v in values.items():
        v = np.asarray(v, dtype=np.float64)
        if v.size < 2:
            continue
        lo, hi, top = float(v.min()), float(v.max()), float(np.abs(v).max())
        spread = (hi - lo) / top if top > 0 else 0.0
        if spread < CONSTANT_SPREAD:
            out[name].append(
                f"constant over the episode: {lo:.9g} to {hi:.9g} over {v.size} steps (relative spread "
                f"{spread:.2g} < {CONSTANT_SPREAD:g}); its gradients do not follow the input"
            )
    # The gradient relative to the target's own size (see the module docstring).
    rel: Dict[str, float] = {}
    for name, g in grad_rms.items():
        v = np.asarray(values.get(name, []), dtype=np.float64)
        size = float(np.sqrt(np.mean(v ** 2))) if v.size else 0.0
        if size > 0:
            rel[name] = g / size
    for name, g in grad_rms.items():
        others = {k: r for k, r in rel.items() if k != name and r > 0}
        if not others:
            continue
        best = max(others, key=others.get)
        if g == 0:
            out.setdefault(name, []).append(
                f"its gradients are all zero (its maps are 0: the target does not depend on the attention); "
                f"{best}'s are not")
        elif name in rel and others[best] / rel[name] >= FAINT_RATIO:
            out.setdefault(name, []).append(
                f"its gradients, for its size (gradient RMS {g:.3g} / value RMS {g / rel[name]:.3g} = "
                f"{rel[name]:.3g}), are {others[best] / rel[name]:.0f}x below {best}'s ({others[best]:.3g}; warned "
                f"at >= {FAINT_RATIO:g}x): the target hardly responds to the attention, and its maps rest on "
                "gradients that are numerically negligible"
            )
    return {k: "; ".join(v) for k, v in out.items() if v}


def file_warnings(path: str) -> Dict[str, str]:
    """The checks on what an HDF5 episode stores, as its writer makes them: each target's values
    (`steps/target/<t>`) and each step's gradient RMS (`steps/grad/<t>/rms`, or, in files written
    before it was stored, the RMS of the step's gradient tensors `steps/grad/<t>/<kind>`)."""
    import h5py

    from .errors import UsageError

    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise UsageError(f"{path}: not an HDF5 episode ({e})") from e
    with f:
        if "steps/grad" not in f:
            raise UsageError(f"{path}: no steps/grad: no target to check")
        values: Dict[str, np.ndarray] = {}
        rms: Dict[str, float] = {}
        for t in f["steps/grad"]:
            g = f[f"steps/grad/{t}"]
            if f"steps/target/{t}" in f:
                values[t] = f[f"steps/target/{t}"][()].astype(np.float64).reshape(-1)
            if "rms" in g:
                r = g["rms"][()].astype(np.float64).reshape(-1)
            else:
                kinds = [g[k] for k in g if isinstance(g[k], h5py.Dataset)]
                T = min((d.shape[0] for d in kinds), default=0)
                r = np.zeros(T)
                for s in range(T):
                    s2 = sum(float(np.sum(d[s].astype(np.float64) ** 2)) for d in kinds)
                    n = sum(int(np.prod(d.shape[1:])) for d in kinds)
                    r[s] = (s2 / n) ** 0.5 if n else 0.0
            # The episode's: the root of the mean of the steps' squares, summed in step order.
            rms[t] = float(np.sqrt(sum(x * x for x in r) / len(r))) if len(r) else 0.0
    return target_warnings({t: v for t, v in values.items() if v.size}, rms)


def rewrite(path: str) -> Dict[str, tuple]:
    """Replaces the `warning` attrs of `path`'s targets by what the checks say now
    (`file_warnings`; a target without one loses its attr). Returns {target: (old, new)} for the
    targets whose words changed."""
    import h5py

    new = file_warnings(path)
    changed = {}
    with h5py.File(path, "r+") as f:
        for t in f["steps/grad"]:
            g = f[f"steps/grad/{t}"]
            old = g.attrs.get("warning")
            old = old.decode() if isinstance(old, bytes) else (None if old is None else str(old))
            if old == new.get(t):
                continue
            if t in new:
                g.attrs["warning"] = new[t]
            else:
                del g.attrs["warning"]
            changed[t] = (old, new.get(t))
    return changed


def main(argv=None) -> int:
    """`python -m attnscope_recorder.checks FILE... [--rewrite]`: each target's warning as the
    checks make it now on what the file stores, beside the one the file holds; `--rewrite`
    replaces the file's (a file recorded before a check changed)."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m attnscope_recorder.checks", description=main.__doc__)
    ap.add_argument("files", nargs="+")
    ap.add_argument("--rewrite", action="store_true", help="replace the files' warning attrs by these")
    a = ap.parse_args(argv)
    import h5py

    for p in a.files:
        if a.rewrite:
            ch = rewrite(p)
            for t, (old, new) in ch.items():
                print(f"{p}: target {t!r}: {'was: ' + old if old else 'had no warning'}; "
                      f"now: {new or 'no warning'}")
            if not ch:
                print(f"{p}: the warnings are current")
            continue
        now = file_warnings(p)
        with h5py.File(p, "r") as f:
            for t in f["steps/grad"]:
                old = f[f"steps/grad/{t}"].attrs.get("warning")
                print(f"{p}: target {t!r}: file: {old if old is not None else 'no warning'}; "
                      f"now: {now.get(t, 'no warning')}")
    return 0


if __name__ == "__main__":
    import sys

    from .errors import command

    sys.exit(command("checks")(main)())
