"""A faithfulness study: many evaluated episodes (FORMAT.md `/faithfulness` version 2), per method,
strategy, target and measure, the mean over episodes of each episode's mean with a 95% percentile
bootstrap interval over episodes (2000 resamples; the same resampling of episodes for every method,
so their intervals are paired), overall and per task; the methods ranked by the mean gap; the rank
agreement of the strategies (Kendall's tau-b of the methods' mean gaps, and its mean over
episodes); the steps whose rows tied tokens; the sanity check where episodes have one.

The inspector computes the same (`attnscope faithfulness DIR`, src/analysis/study.rs) from the same
files with the same generator (`stats.py`): their JSON agree (tested).

    python -m attnscope_recorder.faithfulness DIR --study-only [--json]
"""

from __future__ import annotations

import math
import os
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from . import stats

STATS = ("gap", "deletion_area", "insertion_area", "vs_random", "spearman", "top1", "gap_min", "gap_max")
SEED = 0


def _strs(x) -> List[str]:
    return [v.decode() if isinstance(v, bytes) else str(v) for v in np.asarray(x).reshape(-1).tolist()]


def episode_files(paths: Sequence[str]) -> List[str]:
    """HDF5 files under the paths (directories searched recursively), sorted."""
    out = []
    for p in paths:
        if os.path.isdir(p):
            for root, _, files in os.walk(p):
                out += [os.path.join(root, f) for f in files if f.endswith((".h5", ".hdf5"))]
        else:
            out.append(p)
    return sorted(out)


class Episode:
    """One evaluated episode's means: {(strategy, target, measure): {key: {stat: value}}}."""

    def __init__(self, path: str):
        import h5py

        with h5py.File(path, "r") as f:
            if "faithfulness" not in f:
                raise ValueError(f"{path}: no faithfulness group")
            g = f["faithfulness"]
            if int(g.attrs.get("format_version", 1)) < 2:
                raise ValueError(f"{path}: a version 1 faithfulness group (re-evaluate it: the study needs "
                                 "version 2's strategies and tie-averaged curves)")
            self.path = path
            m = f["meta"].attrs if "meta" in f else {}
            self.task = str(m.get("task_name", "")) or "(no task)"
            self.success = None
            if "steps/success" in f:
                self.success = bool(np.asarray(f["steps/success"][()]).astype(bool).any())
            self.keys = _strs(g.attrs["methods"])
            self.strategies = _strs(g.attrs["strategies"])
            self.targets = _strs(g.attrs["targets"])
            self.measures = _strs(g.attrs["measures"])
            self.steps = int(g.attrs.get("steps_evaluated", 0))
            self.means: Dict[tuple, Dict[str, Dict[str, float]]] = {}
            for st in self.strategies:
                for t in self.targets:
                    for meas in self.measures:
                        a = g[f"{st}/{t}/measures/{meas}"].attrs
                        self.means[(st, t, meas)] = {
                            k: dict({s: float(a[s][i]) for s in STATS}, tie_steps=int(a["tie_steps"][i]))
                            for i, k in enumerate(self.keys)}
            self.sanity: Dict[str, Dict[str, float]] = {}
            if "sanity" in g:
                sg = g["sanity"]
                ms = _strs(sg.attrs["methods"])
                for t in self.targets:
                    if t in sg:
                        rho = sg[f"{t}/spearman"][()]
                        self.sanity[t] = {k: float(rho[-1, i]) for i, k in enumerate(ms)}


def _interval(xs: Sequence[float]) -> Dict[str, float]:
    m, lo, hi, n = stats.bootstrap_mean(xs, stats.RESAMPLES, 0.95, SEED)
    return {"mean": m, "lo": lo, "hi": hi, "n": n}


def study(paths: Sequence[str]) -> Dict[str, Any]:
    """The study's numbers (see the module docstring), JSON-ready."""
    eps, errors = [], []
    for p in episode_files(paths):
        try:
            eps.append(Episode(p))
        except (ValueError, OSError, KeyError) as e:
            errors.append(str(e))
    out: Dict[str, Any] = {"episodes": len(eps), "errors": errors, "resamples": stats.RESAMPLES, "level": 0.95,
                           "strategies": eps[0].strategies if eps else [], "measures": eps[0].measures if eps else [],
                           "tasks": {}, "cells": [], "agreement": [], "sanity": []}
    if not eps:
        return out
    tasks = sorted({e.task for e in eps})
    out["tasks"] = {t: sum(e.task == t for e in eps) for t in tasks}
    sels = sorted({s for e in eps for s in e.means}, key=lambda s: (s[0], s[1], s[2]))
    keys = [k for k in eps[0].keys]
    for sel in sels:
        have = [e for e in eps if sel in e.means]
        for scope in ["all"] + tasks:
            group = [e for e in have if scope == "all" or e.task == scope]
            if not group:
                continue
            rows = []
            for k in keys:
                vals = [e.means[sel][k] for e in group if k in e.means[sel]]
                cell = {"strategy": sel[0], "target": sel[1], "measure": sel[2], "key": k, "scope": scope,
                        "episodes": len(vals)}
                for s in STATS:
                    cell[s] = _interval([v[s] for v in vals])
                cell["tie_steps"] = int(sum(v["tie_steps"] for v in vals))
                cell["steps"] = int(sum(e.steps for e in group))
                rows.append(cell)
            ranked = sorted([c for c in rows if c["key"] != "shapley"],
                            key=lambda c: (-c["gap"]["mean"] if math.isfinite(c["gap"]["mean"]) else math.inf,
                                           keys.index(c["key"])))
            for r, c in enumerate(ranked):
                c["rank"] = r + 1
            for c in rows:
                c.setdefault("rank", 0)
            out["cells"] += rows
    # The strategies' agreement, per target and measure: tau of the overall mean gaps, and the
    # mean over episodes of each episode's tau.
    strategies = sorted({s[0] for s in sels}, key=lambda s: eps[0].strategies.index(s) if s in eps[0].strategies else 99)
    ranked_keys = [k for k in keys if k != "shapley"]
    for t in sorted({s[1] for s in sels}):
        for meas in sorted({s[2] for s in sels}):
            for i, a in enumerate(strategies):
                for b in strategies[i + 1:]:
                    def overall(st):
                        m = {c["key"]: c["gap"]["mean"] for c in out["cells"]
                             if c["scope"] == "all" and c["strategy"] == st and c["target"] == t and c["measure"] == meas}
                        return [m.get(k, math.nan) for k in ranked_keys]
                    per = [stats.kendall_tau_b([e.means[(a, t, meas)][k]["gap"] for k in ranked_keys],
                                               [e.means[(b, t, meas)][k]["gap"] for k in ranked_keys])
                           for e in eps if (a, t, meas) in e.means and (b, t, meas) in e.means]
                    out["agreement"].append({"target": t, "measure": meas, "a": a, "b": b,
                                             "tau": stats.kendall_tau_b(overall(a), overall(b)),
                                             "tau_episodes": _interval(per)})
    for t in sorted({t for e in eps for t in e.sanity}):
        group = [e for e in eps if t in e.sanity]
        for k in sorted({k for e in group for k in e.sanity[t]}, key=lambda k: keys.index(k) if k in keys else 99):
            vals = [e.sanity[t][k] for e in group if k in e.sanity[t]]
            out["sanity"].append({"target": t, "key": k, "spearman_random": _interval(vals)})
    return out


def _num(x: float) -> str:
    return f"{x:.4f}" if math.isfinite(x) else "—"


def table(s: Dict[str, Any], measure: Optional[str] = None) -> str:
    """The study as text: per strategy and target, the methods by overall mean gap with their
    intervals, then the strategies' agreement."""
    out = [f"faithfulness study: {s['episodes']} episodes ("
           + ", ".join(f"{t}: {n}" for t, n in s["tasks"].items()) + f"); 95% bootstrap intervals over episodes "
           f"({s['resamples']} resamples)"]
    cells = s["cells"]
    if not cells:
        return "\n".join(out + ["no evaluated episode"]) + "\n"
    meas = measure or (s["measures"][0] if s["measures"] else cells[0]["measure"])
    for st in dict.fromkeys(c["strategy"] for c in cells):
        for t in dict.fromkeys(c["target"] for c in cells):
            rows = [c for c in cells if c["strategy"] == st and c["target"] == t and c["measure"] == meas
                    and c["scope"] == "all"]
            if not rows:
                continue
            out.append(f"\nstrategy {st}, target {t}, measure {meas}")
            out.append(f"{'rank':>4}  {'method':<16} {'gap':>8} {'95% interval':>20} {'vs rand':>8} {'spearman':>8} "
                       f"{'ties':>9}")
            for c in sorted(rows, key=lambda c: (c["rank"] == 0, c["rank"])):
                g = c["gap"]
                out.append(f"{c['rank'] or '-':>4}  {c['key']:<16} {_num(g['mean']):>8} "
                           f"{'[' + _num(g['lo']) + ', ' + _num(g['hi']) + ']':>20} {_num(c['vs_random']['mean']):>8} "
                           f"{_num(c['spearman']['mean']):>8} {str(c['tie_steps']) + '/' + str(c['steps']):>9}")
    for a in s["agreement"]:
        if a["measure"] == meas:
            te = a["tau_episodes"]
            out.append(f"Kendall's tau {a['a']} vs {a['b']} ({a['target']}): {_num(a['tau'])} of the means; per episode "
                       f"{_num(te['mean'])} [{_num(te['lo'])}, {_num(te['hi'])}]")
    return "\n".join(out) + "\n"
