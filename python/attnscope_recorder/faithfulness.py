"""Which map is right: faithfulness of each relevancy method, by replay and knockout.

    from attnscope_recorder.faithfulness import evaluate
    summary = evaluate("ep.h5", rec)    # rec: the Recorder (replay=True) that recorded it; adds /faithfulness

    python -m attnscope_recorder.faithfulness EPISODE... --policy baku-arch --seed 0 [--checkpoint P]
    python -m attnscope_recorder.faithfulness EPISODE... --policy baku --baku-root BAKU [--snapshot S] \\
        [--seed 2] [hydra overrides as baku_eval takes them]
    python -m attnscope_recorder.faithfulness EPISODE... --policy MODULE:FUNCTION   # any policy's adapter (POLICIES)

The episode must have been recorded with replay inputs (`Recorder(..., replay=True)`): each step
is run again from them (`replay.py`), first with nothing knocked out, which must reproduce each
recorded target value and the recorded action to 1e-6 relative (a module with other weights is
refused, the difference named), then with tokens knocked out. Per step and target:

- the ordering of each method x heads the inspector offers (`chefer_mean`, `chefer_gradnorm`,
  `chefer_max`, `raw`, `rollout`, `grad-rollout`, `gradcam`, `gradsam`, at the inspector's defaults: fusion
  mean, start layer 0, the last layer for raw and gradcam) and of each precomputed
  `steps/relevancy/<name>` (`relevancy/<name>`): the readout row as the NumPy reference
  `relevancy.py` computes it (the one tested equal to `attnscope relevancy --json`; a step with
  `steps/token_mask` over the tokens it has), its tokens sorted most relevant first, ties by token
  index;
- deletion curve: the tokens removed in that order, k = 0..M (M = the step's tokens but the
  readout; for files of more than 32 tokens at 0, 10, ..., 100% of M, k rounded), the deviation
  ||y_k - y_0|| / ||y_0|| of the target value and of the action at each k; insertion: the reverse
  order (least relevant first); the areas under both over x = k / M in [0, 1] (trapezoids) and
  their gap (deletion - insertion: large for a faithful map);
- random orders: 16 per step (seeded by the seed and the step), the mean and the spread of their
  curves and areas;
- Shapley values of the tokens for the target (players: the step's tokens but the readout;
  value: the target with the other tokens knocked out): exact for steps of at most 10 tokens
  (every subset: 2^M forwards, 16 for BAKU's 5 tokens), else by permutation sampling (antithetic
  pairs; the standard error per token stored); the ordering by |phi| is one more key, `shapley`;
- each method's row against |phi|: Spearman's rank correlation (0 where either is constant) and
  top-1 agreement (the chance that the most relevant token of each, ties drawn at random, is the
  same).

Everything is written to a temporary file beside the episode, which then replaces it (an atomic
rename): a reader never sees half a group.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from . import relevancy as ref
from .errors import RecorderError, UsageError, command
from .recorder import Recorder

KEYS: List[Tuple[str, str, str]] = [
    ("chefer_mean", "chefer", "mean"),
    ("chefer_gradnorm", "chefer", "gradnorm"),
    ("chefer_max", "chefer", "max"),
    ("raw", "raw", "mean"),
    ("rollout", "rollout", "mean"),
    ("grad-rollout", "grad-rollout", "mean"),
    ("gradcam", "gradcam", "mean"),
    ("gradsam", "gradsam", "mean"),
]
SHAPLEY = "shapley"
RANDOM = "random"
GROUP_VERSION = 1
TOLERANCE = 1e-6
EXACT_MAX_TOKENS = 10
FULL_CURVE_MAX_TOKENS = 32


class FaithfulnessError(RecorderError):
    """The episode or the module cannot be evaluated (the message says why)."""


# ---- plain numbers (the reference of FORMAT.md's definitions) -----------------------------------

def curve_points(n_file: int, m: int) -> List[int]:
    """The numbers of removed tokens of a curve: 0..m for files of at most 32 tokens, else at
    0, 10, ..., 100% of m (rounded half to even, as Python's round)."""
    if n_file <= FULL_CURVE_MAX_TOKENS:
        return list(range(m + 1))
    return [int(round(j * m / 10)) for j in range(11)]


def n_points(n_file: int) -> int:
    """K: the curves' width in the file."""
    return n_file if n_file <= FULL_CURVE_MAX_TOKENS else 11


def area(curve: Sequence[float], ks: Sequence[int], m: int) -> float:
    """The area under a curve over x = k / m in [0, 1], by trapezoids (0 when m is 0)."""
    if m == 0 or len(ks) < 2:
        return 0.0
    x = np.asarray(ks, dtype=np.float64) / m
    y = np.asarray(curve, dtype=np.float64)
    return float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2.0))


def deviation(y: np.ndarray, y0: np.ndarray) -> float:
    """||y - y0|| / ||y0|| (||y - y0|| where y0 is 0)."""
    y, y0 = np.asarray(y, dtype=np.float64).reshape(-1), np.asarray(y0, dtype=np.float64).reshape(-1)
    d = float(np.linalg.norm(y - y0))
    n0 = float(np.linalg.norm(y0))
    return d / n0 if n0 > 0 else d


def order_of(scores: Sequence[float]) -> List[int]:
    """Indices most relevant first; ties by index (the lower first)."""
    s = np.asarray(scores, dtype=np.float64)
    return sorted(range(len(s)), key=lambda j: (-s[j], j))


def ranks(x: Sequence[float]) -> np.ndarray:
    """Ranks 1..n, ties given their mean rank."""
    x = np.asarray(x, dtype=np.float64)
    order = np.argsort(x, kind="mergesort")
    r = np.empty(len(x))
    i = 0
    while i < len(x):
        j = i
        while j + 1 < len(x) and x[order[j + 1]] == x[order[i]]:
            j += 1
        r[order[i:j + 1]] = (i + j) / 2.0 + 1.0
        i = j + 1
    return r


def spearman(a: Sequence[float], b: Sequence[float]) -> float:
    """Spearman's rank correlation (Pearson's of the mean ranks); 0 where either side is constant
    or has fewer than 2 entries."""
    if len(a) < 2:
        return 0.0
    ra, rb = ranks(a), ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    den = math.sqrt(float((ra ** 2).sum() * (rb ** 2).sum()))
    return float((ra * rb).sum() / den) if den > 0 else 0.0


def top1(a: Sequence[float], b: Sequence[float]) -> float:
    """The chance that the top entry of a and the top entry of b are the same, ties at the top of
    each drawn uniformly: |top(a) & top(b)| / (|top(a)| |top(b)|)."""
    if len(a) == 0:
        return 0.0
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    ta, tb = set(np.flatnonzero(a == a.max())), set(np.flatnonzero(b == b.max()))
    return len(ta & tb) / (len(ta) * len(tb))


def exact_shapley(v: Callable[[int], float], m: int) -> np.ndarray:
    """Shapley values of m players for v(kept bitmask), every subset."""
    fact = [math.factorial(i) for i in range(m + 1)]
    phi = np.zeros(m)
    for j in range(m):
        bit = 1 << j
        for kept in range(1 << m):
            if kept & bit:
                continue
            s = bin(kept).count("1")
            w = fact[s] * fact[m - s - 1] / fact[m]
            phi[j] += w * (v(kept | bit) - v(kept))
    return phi


def permutations(m: int, n_perm: int, rng: np.random.Generator) -> List[List[int]]:
    """n_perm orders of m players in antithetic pairs (an order, then its reverse)."""
    out = []
    for _ in range(max(1, n_perm // 2)):
        p = list(rng.permutation(m))
        out += [p, p[::-1]]
    return out


def sampled_shapley(v: Callable[[int], float], m: int, perms: List[List[int]]) -> Tuple[np.ndarray, np.ndarray]:
    """Shapley values by permutation sampling and their standard errors (from the antithetic
    pairs' means: std / sqrt(pairs))."""
    marg = np.zeros((len(perms), m))
    for i, p in enumerate(perms):
        kept, prev = 0, v(0)
        for j in p:
            kept |= 1 << j
            cur = v(kept)
            marg[i, j] = cur - prev
            prev = cur
    pairs = marg.reshape(-1, 2, m).mean(axis=1)
    phi = pairs.mean(axis=0)
    se = pairs.std(axis=0, ddof=1) / math.sqrt(len(pairs)) if len(pairs) > 1 else np.zeros(m)
    return phi, se


# ---- the episode -------------------------------------------------------------------------------

def _require_recorder(module: Any):
    if isinstance(module, Recorder):
        return module
    raise FaithfulnessError(
        f"evaluate: a {type(module).__name__} is not a policy faithfulness knows: it takes the Recorder the episode "
        "was recorded with (it names the layers, the targets and the replayed module), made by the policy's own "
        "adapter with replay=True (baku_arch.recorder(policy, replay=True), baku_repo.recorder(agent, replay=True))")


def _strs(x) -> List[str]:
    return [v.decode() if isinstance(v, bytes) else str(v) for v in np.asarray(x).reshape(-1).tolist()]


class _Step:
    """One step's knockouts: the value table by removed-set bitmask over the step's candidates."""

    def __init__(self, R, inputs, present: np.ndarray, cand: List[int], batch: int):
        self.R, self.inputs, self.batch = R, inputs, batch
        self.cand = cand
        self.m = len(cand)
        pos = {int(i): j for j, i in enumerate(present)}
        self.cand_pos = [pos[i] for i in cand]
        self.n = len(present)
        self.values: Dict[int, Dict[str, float]] = {}
        self.actions: Dict[int, np.ndarray] = {}
        self.zero_kept = 0
        self.zero_removed = 0

    def removed_row(self, mask: int) -> np.ndarray:
        r = np.zeros(self.n, dtype=bool)
        for j in range(self.m):
            if mask >> j & 1:
                r[self.cand_pos[j]] = True
        return r

    def ensure(self, masks) -> None:
        todo = sorted({int(x) for x in masks} - set(self.values))
        for i in range(0, len(todo), self.batch):
            chunk = todo[i:i + self.batch]
            out = self.R.run(self.inputs, np.stack([self.removed_row(x) for x in chunk]))
            self.zero_kept += out.zero_kept
            self.zero_removed += out.zero_removed
            for v, x in enumerate(chunk):
                self.values[x] = {k: float(a[v]) for k, a in out.values.items()}
                if out.action is not None:
                    self.actions[x] = out.action[v]


def _prefix_masks(order: Sequence[int], ks: Sequence[int]) -> List[int]:
    """The removed-set bitmasks of the first k of `order`, for each k of ks."""
    acc, masks = 0, [0]
    for j in order[: max(ks) if ks else 0]:
        acc |= 1 << j
        masks.append(acc)
    return [masks[k] for k in ks]


def evaluate(episode_path: str, recorder: Recorder, targets: Optional[Sequence[str]] = None,
             methods: Optional[Sequence[str]] = None, *, seed: int = 0, random_orders: int = 16,
             shapley_permutations: int = 64, exact_max_tokens: int = EXACT_MAX_TOKENS, batch: int = 64,
             steps: Optional[Sequence[int]] = None, policy: str = "", log=None) -> Dict[str, Any]:
    """Adds `/faithfulness` (FORMAT.md) to the HDF5 episode at `episode_path`, replacing any, and
    returns a summary {target: {key: {deletion_area, insertion_area, gap, spearman, top1, ...}}}.

    recorder: the `Recorder` the episode was recorded with (detached; made with `replay=True`):
        faithfulness knows no policy family, the policy's adapter makes it
        (`baku_arch.recorder(policy, replay=True)`, `baku_repo.recorder(agent, replay=True)`).
    targets: names (default: every recorded target the file has values for).
    methods: keys (default: every key of `KEYS`, then each precomputed `relevancy/<name>`;
        `shapley` is always computed).
    steps: a subset of the steps (default all); the others' rows are zero, `k` -1.
    """
    import h5py

    from .replay import InputReader, Replayer, check_module, relative_difference

    path = os.fspath(episode_path)
    if not os.path.isfile(path):
        raise FaithfulnessError(f"{path}: no such file")
    if path.endswith((".pkl", ".pickle")):
        raise FaithfulnessError(f"{path}: faithfulness reads HDF5 episodes (record with a .h5 path)")
    rec = _require_recorder(recorder)
    t_start = time.time()
    say = (lambda msg: print(msg, file=log, flush=True)) if log is not None else (lambda msg: None)
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise FaithfulnessError(f"{path}: not an HDF5 file ({e})") from e
    with f:
        reader = InputReader(f, path)
        check_module(rec, reader, path)
        if "steps/attn/self" not in f:
            raise FaithfulnessError(f"{path}: no steps/attn/self (faithfulness evaluates single-stream models)")
        T, L, H, N, _ = f["steps/attn/self"].shape
        readout = int(f["tokens"].attrs.get("readout", N - 1))
        mask = f["steps/token_mask"][()].astype(bool) if "steps/token_mask" in f else np.ones((T, N), bool)
        file_targets = _strs(f["steps/grad"].attrs["targets"]) if "targets" in f["steps/grad"].attrs else sorted(f["steps/grad"])
        rec_targets = [t.name for t in rec.targets]
        valued = [t for t in rec_targets if f"steps/target/{t}" in f]
        if targets is None:
            targets = [t for t in file_targets if t in valued]
        targets = list(targets)
        for t in targets:
            if t not in file_targets:
                raise FaithfulnessError(f"{path}: no target {t!r} in the file (it has {file_targets})")
            if t not in rec_targets:
                raise FaithfulnessError(f"target {t!r}: the recorder has no such target ({rec_targets})")
            if t not in valued:
                raise FaithfulnessError(f"{path}: no steps/target/{t}: the replay could not be checked against it")
        if not targets:
            raise FaithfulnessError(f"{path}: no target to evaluate")
        recorded = {t: f[f"steps/target/{t}"][()].astype(np.float64) for t in valued}
        precomputed = sorted(f["steps/relevancy"]) if "steps/relevancy" in f else []
        all_keys = [k for k, _, _ in KEYS] + [f"relevancy/{p}" for p in precomputed]
        if methods is None:
            methods = all_keys
        methods = [m for m in methods if m != SHAPLEY]
        for m in methods:
            if m not in all_keys:
                raise FaithfulnessError(f"method {m!r}: expected one of {all_keys}")
        pre = {p: f[f"steps/relevancy/{p}"][()] for p in precomputed if f"relevancy/{p}" in methods}
        sel = list(range(T)) if steps is None else sorted({int(s) for s in steps})
        if any(not 0 <= s < T for s in sel):
            raise FaithfulnessError(f"steps {list(steps)}: the episode has steps 0..{T - 1}")

        # The rows the inspector shows: relevancy.py, the reference tested equal to the binary's.
        rows: Dict[str, Dict[str, np.ndarray]] = {}
        for t in targets:
            rows[t] = {}
            for key, method, heads in KEYS:
                if key in methods:
                    rows[t][key] = ref.episode_rows(path, target=t, readout=readout, method=method, heads=heads)
            for p, data in pre.items():
                r = np.zeros((T, N))
                for s in range(T):
                    row = np.asarray(data[s], dtype=np.float64)
                    row = row[readout] if row.ndim == 2 else row
                    r[s] = np.where(mask[s], row, 0.0)
                    r[s, readout] = 0.0
                rows[t][f"relevancy/{p}"] = r

        K = n_points(N)
        has_action = reader.has_action and rec.action_fn is not None
        keys = methods + [SHAPLEY]
        out: Dict[str, np.ndarray] = {
            "k": np.full((T, K), -1, np.int32), "n_removable": np.zeros(T, np.int32),
            "zero_rows": np.zeros(T, np.int64), "zero_rows_removed": np.zeros(T, np.int64),
            "forwards": np.zeros(T, np.int32), "seconds": np.zeros(T, np.float32)}
        per: Dict[str, Dict[str, np.ndarray]] = {}
        kinds = [""] + (["_action"] if has_action else [])
        for t in targets:
            per[t] = {"y0": np.zeros(T), "shapley/values": np.zeros((T, N), np.float32),
                      "shapley/stderr": np.zeros((T, N), np.float32), "shapley/exact": np.zeros(T, np.uint8)}
            for key in keys:
                for a in kinds:
                    for c in ("deletion", "insertion"):
                        per[t][f"{key}/{c}{a}"] = np.zeros((T, K), np.float32)
                        per[t][f"{key}/{c}_area{a}"] = np.zeros(T, np.float32)
                    per[t][f"{key}/gap{a}"] = np.zeros(T, np.float32)
                per[t][f"{key}/order"] = np.full((T, N), -1, np.int16)
                per[t][f"{key}/spearman"] = np.zeros(T, np.float32)
                per[t][f"{key}/top1"] = np.zeros(T, np.float32)
            for a in kinds:
                for s_ in ("deletion_mean", "deletion_std"):
                    per[t][f"{RANDOM}/{s_}{a}"] = np.zeros((T, K), np.float32)
                for s_ in ("area_mean", "area_std"):
                    per[t][f"{RANDOM}/{s_}{a}"] = np.zeros(T, np.float32)

        with Replayer(rec) as R:
            # 1. Nothing knocked out: the recording, reproduced.
            worst = {t: (0.0, 0) for t in valued}
            worst_a = (0.0, 0)
            base_vals: Dict[int, Dict[str, float]] = {}
            base_act: Dict[int, np.ndarray] = {}
            for s in sel:
                o = R.run(reader.step(s))
                base_vals[s] = {t: float(o.values[t][0]) for t in valued}
                for t in valued:
                    d = relative_difference(o.values[t][0], recorded[t][s])
                    if d > worst[t][0]:
                        worst[t] = (d, s)
                    if d > TOLERANCE:
                        raise FaithfulnessError(
                            f"{path}: the module's replay differs from the recording at step {s}: target {t!r} "
                            f"recorded {recorded[t][s]:.9g}, replayed {o.values[t][0]:.9g} (relative difference "
                            f"{d:.2e} > {TOLERANCE:g}). Is it the policy, with the weights, that recorded the episode? "
                            "Refused: no knockout was run")
                if has_action:
                    a_rec = reader.action(s)
                    d = relative_difference(o.action[0], a_rec)
                    if d > worst_a[0]:
                        worst_a = (d, s)
                    if d > TOLERANCE:
                        raise FaithfulnessError(
                            f"{path}: the module's replay differs from the recording at step {s}: the action "
                            f"recorded {np.round(a_rec, 6).tolist()}, replayed {np.round(o.action[0], 6).tolist()} "
                            f"(relative difference {d:.2e} > {TOLERANCE:g}). Is it the policy, with the weights, "
                            "that recorded the episode? Refused: no knockout was run")
                    base_act[s] = o.action[0]
            say(f"{path}: replay reproduces the recording ({len(sel)} steps; largest relative difference: "
                + ", ".join(f"target {t} {worst[t][0]:.1e}" for t in valued)
                + (f", the action {worst_a[0]:.1e}" if has_action else "") + ")")

            # 2. Knockouts, step by step.
            for s in sel:
                t0 = time.time()
                present = np.flatnonzero(mask[s])
                if readout not in present:
                    raise FaithfulnessError(f"{path}: step {s} lacks the readout token {readout}")
                cand = [int(i) for i in present if i != readout]
                m = len(cand)
                ks = curve_points(N, m)
                out["k"][s, :len(ks)] = ks
                out["n_removable"][s] = m
                st = _Step(R, reader.step(s), present, cand, batch)
                full = (1 << m) - 1
                exact = len(present) <= exact_max_tokens
                rng = np.random.default_rng([seed, s])
                rand_orders = [list(rng.permutation(m)) for _ in range(random_orders)]
                perms = [] if exact else permutations(m, shapley_permutations, np.random.default_rng([seed, s, 1]))
                need = {0}
                if exact:
                    need |= set(range(1 << m))
                for p in perms:
                    kept = 0
                    for j in p:
                        kept |= 1 << j
                        need.add(full ^ kept)
                    need.add(full)
                orders: Dict[str, Dict[str, List[int]]] = {}
                for t in targets:
                    orders[t] = {}
                    for key in methods:
                        orders[t][key] = order_of(rows[t][key][s][cand])
                for t in targets:
                    for key, o in orders[t].items():
                        need |= set(_prefix_masks(o, ks)) | set(_prefix_masks(o[::-1], ks))
                for o in rand_orders:
                    need |= set(_prefix_masks(o, ks))
                st.ensure(need)
                # Shapley needs the table; its ordering's prefixes come after.
                for t in targets:
                    y0 = st.values[0][t]
                    per[t]["y0"][s] = y0

                    def v(kept, _t=t):
                        return st.values[full ^ kept][_t]

                    if exact:
                        phi, se = exact_shapley(v, m), np.zeros(m)
                    else:
                        phi, se = sampled_shapley(v, m, perms)
                    per[t]["shapley/values"][s, cand] = phi
                    per[t]["shapley/stderr"][s, cand] = se
                    per[t]["shapley/exact"][s] = 1 if exact else 0
                    orders[t][SHAPLEY] = order_of(np.abs(phi))
                    st.ensure(set(_prefix_masks(orders[t][SHAPLEY], ks)) | set(_prefix_masks(orders[t][SHAPLEY][::-1], ks)))
                a0 = st.actions.get(0)
                for t in targets:
                    y0 = np.asarray([st.values[0][t]])
                    truth = np.abs(per[t]["shapley/values"][s, cand].astype(np.float64))

                    def curves(order):
                        res = {}
                        for c, o in (("deletion", order), ("insertion", order[::-1])):
                            msk = _prefix_masks(o, ks)
                            res[c] = [deviation([st.values[x][t]], y0) for x in msk]
                            if has_action:
                                res[c + "_action"] = [deviation(st.actions[x], a0) for x in msk]
                        return res

                    for key in keys:
                        o = orders[t][key]
                        cv = curves(o)
                        for a in kinds:
                            for c in ("deletion", "insertion"):
                                per[t][f"{key}/{c}{a}"][s, :len(ks)] = cv[c + a]
                                per[t][f"{key}/{c}_area{a}"][s] = area(cv[c + a], ks, m)
                            per[t][f"{key}/gap{a}"][s] = per[t][f"{key}/deletion_area{a}"][s] - per[t][f"{key}/insertion_area{a}"][s]
                        per[t][f"{key}/order"][s, :m] = [cand[j] for j in o]
                        score = truth if key == SHAPLEY else rows[t][key][s][cand]
                        per[t][f"{key}/spearman"][s] = spearman(score, truth)
                        per[t][f"{key}/top1"][s] = top1(score, truth)
                    for a in kinds:
                        cs = []
                        for o in rand_orders:
                            msk = _prefix_masks(o, ks)
                            if a:
                                cs.append([deviation(st.actions[x], a0) for x in msk])
                            else:
                                cs.append([deviation([st.values[x][t]], y0) for x in msk])
                        cs = np.asarray(cs, dtype=np.float64)
                        ar = np.asarray([area(c, ks, m) for c in cs])
                        per[t][f"{RANDOM}/deletion_mean{a}"][s, :len(ks)] = cs.mean(axis=0)
                        per[t][f"{RANDOM}/deletion_std{a}"][s, :len(ks)] = cs.std(axis=0)
                        per[t][f"{RANDOM}/area_mean{a}"][s] = ar.mean()
                        per[t][f"{RANDOM}/area_std{a}"][s] = ar.std()
                out["zero_rows"][s] = st.zero_kept
                out["zero_rows_removed"][s] = st.zero_removed
                out["forwards"][s] = len(st.values)
                out["seconds"][s] = time.time() - t0
                if st.zero_kept:
                    say(f"{path}: step {s}: {st.zero_kept} attention rows of kept tokens lost every key to the "
                        "knockout and were left at 0 (see faithfulness/zero_rows)")
        seconds = time.time() - t_start

    # ---- aggregates and the group ----------------------------------------------------------
    summary: Dict[str, Any] = {}
    idx = np.asarray(sel, dtype=np.int64)
    stats = ["deletion_area", "insertion_area", "gap", "spearman", "top1"] + (
        ["deletion_area_action", "insertion_area_action", "gap_action"] if has_action else [])
    for t in targets:
        summary[t] = {}
        for key in keys:
            summary[t][key] = {st_: float(np.mean(per[t][f"{key}/{st_}"][idx])) for st_ in stats}
        summary[t][RANDOM] = {"area_mean": float(np.mean(per[t][f"{RANDOM}/area_mean"][idx])),
                              "area_std": float(np.mean(per[t][f"{RANDOM}/area_std"][idx]))}
        if has_action:
            summary[t][RANDOM].update(area_mean_action=float(np.mean(per[t][f"{RANDOM}/area_mean_action"][idx])),
                                      area_std_action=float(np.mean(per[t][f"{RANDOM}/area_std_action"][idx])))
        ranking = sorted(methods, key=lambda k: (-summary[t][k]["gap"], methods.index(k)))
        summary[t]["ranking"] = ranking
    _write(path, out, per, summary, dict(
        format_version=GROUP_VERSION, targets=targets, methods=keys, points=K, random_orders=random_orders,
        seed=seed, exact_max_tokens=exact_max_tokens, shapley_permutations=shapley_permutations,
        tie_break="token index", tolerance=TOLERANCE, module=rec.replay_path or "",
        action="yes" if has_action else "no", policy=policy, steps_evaluated=len(sel),
        forwards=int(out["forwards"].sum()), seconds=round(seconds, 3),
        replay="passed", **{f"replay_target_{t}": float(worst[t][0]) for t in valued},
        **({"replay_action": float(worst_a[0])} if has_action else {})))
    say(f"{path}: faithfulness of {len(keys)} orderings x {len(targets)} targets over {len(sel)} steps, "
        f"{int(out['forwards'].sum())} forwards, {seconds:.1f} s")
    return summary


def _write(path: str, out: Dict[str, np.ndarray], per: Dict[str, Dict[str, np.ndarray]], summary: Dict[str, Any],
           attrs: Dict[str, Any]) -> None:
    import h5py

    from .writer import LIBVER  # the recorder's file format: the copy's sizes are the original's

    s = h5py.string_dtype("utf-8")
    tmp = path + ".faithfulness.part"
    try:
        with h5py.File(path, "r") as src:
            redo = "faithfulness" in src
        if redo:
            # Copy everything else into a new file (deleting a group leaves its space behind).
            with h5py.File(path, "r") as src, h5py.File(tmp, "w", libver=LIBVER) as dst:
                for k, v in src.attrs.items():
                    dst.attrs[k] = v
                for name in src:
                    if name != "faithfulness":
                        src.copy(src[name], dst, name=name)
        else:
            shutil.copyfile(path, tmp)
        with h5py.File(tmp, "a") as f:
            g = f.create_group("faithfulness")
            for k, v in attrs.items():
                if isinstance(v, list):
                    g.attrs[k] = np.array(v, dtype=object).astype(s)
                elif isinstance(v, int) and not isinstance(v, bool):
                    g.attrs[k] = np.int64(v)
                else:
                    g.attrs[k] = v
            for k, v in out.items():
                g.create_dataset(k, data=v)
            for t, ds in per.items():
                tg = g.create_group(t)
                for k, v in ds.items():
                    tg.create_dataset(k, data=v, compression="gzip", shuffle=True)
                tg.attrs["ranking"] = np.array(summary[t]["ranking"], dtype=object).astype(s)
                for key, st_ in summary[t].items():
                    if key == "ranking":
                        continue
                    kg = tg[key]
                    for a, val in st_.items():
                        kg.attrs[a] = float(val)
                for r, key in enumerate(summary[t]["ranking"]):
                    tg[key].attrs["rank"] = np.int64(r + 1)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


# ---- the command line ----------------------------------------------------------------------------
# `--policy NAME` names the adapter that makes the recorder of the policy that recorded a file:
# a `MODULE:FUNCTION` taking (the open h5py file, the parsed options) and returning (the Recorder
# with replay, a note naming the weights), imported when the command runs. The names below are
# aliases of the adapters in this package; faithfulness itself imports none of them.

POLICIES = {
    "baku-arch": "attnscope_recorder.policies.baku_arch:faithfulness_recorder",
    "baku": "attnscope_recorder.baku_repo:faithfulness_recorder",
}


def adapter(name: str) -> Callable[[Any, argparse.Namespace], Tuple[Recorder, str]]:
    """The function `--policy name` names (an alias of `POLICIES`, or MODULE:FUNCTION)."""
    import importlib

    spec = POLICIES.get(name, name)
    mod, sep, fn = spec.partition(":")
    if not sep or not mod or not fn:
        raise UsageError(f"--policy {name}: expected one of {', '.join(POLICIES)} or MODULE:FUNCTION")
    try:
        return getattr(importlib.import_module(mod), fn)
    except (ImportError, AttributeError) as e:
        raise UsageError(f"--policy {name}: cannot import {spec} ({type(e).__name__}: {e})") from e


@command("faithfulness")
def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m attnscope_recorder.faithfulness", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("episodes", nargs="+", help="HDF5 episode files recorded with replay inputs")
    ap.add_argument("--policy", default="baku-arch", metavar="NAME",
                    help=f"the recorder's adapter: {' or '.join(POLICIES)}, or MODULE:FUNCTION (see POLICIES)")
    ap.add_argument("--seed", type=int, default=0, help="the policy's init seed (baku-arch: 0; BAKU: its config's seed)")
    ap.add_argument("--checkpoint", default=None, help="baku-arch: a checkpoint (baku_arch.save or libero.train)")
    ap.add_argument("--baku-root", default=None, help="baku: the BAKU checkout")
    ap.add_argument("--snapshot", default=None, help="baku: a snapshot.pt of BAKU's training")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--max-state-dim", type=int, default=64, help="baku: the feature size BAKU's config wants (unused by pixels)")
    ap.add_argument("--targets", nargs="+", default=None)
    ap.add_argument("--methods", nargs="+", default=None)
    ap.add_argument("--random-orders", type=int, default=16)
    ap.add_argument("--shapley-permutations", type=int, default=64)
    ap.add_argument("--batch", type=int, default=64, help="variants per forward")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true", help="print each file's summary as JSON on stdout")
    args = ap.parse_args(argv)
    # BAKU's hydra overrides (suite.history=true ...) may stand among the episodes, as baku_eval takes them.
    eps = [e for e in args.episodes if "=" not in e]
    args.overrides = [e for e in args.episodes if "=" in e]
    import h5py
    import torch

    torch.set_num_threads(args.threads)
    make = adapter(args.policy)
    rc = 0
    results = {}
    for p in eps:
        try:
            with h5py.File(p, "r") as f:
                rec, note = make(f, args)
            summary = evaluate(p, rec, targets=args.targets, methods=args.methods, seed=0,
                               random_orders=args.random_orders, shapley_permutations=args.shapley_permutations,
                               batch=args.batch, policy=note, log=sys.stderr)
        except (RecorderError, OSError) as e:
            print(f"faithfulness: {e}", file=sys.stderr)
            rc = 1
            continue
        results[p] = summary
        for t, s in summary.items():
            print(f"{p}: {t}: most faithful {s['ranking'][0]} (gap {s[s['ranking'][0]]['gap']:.4f}; "
                  f"random deletion area {s['random']['area_mean']:.4f})", file=sys.stderr)
    if args.json:
        json.dump(results, sys.stdout, indent=1)
        print()
    return rc


if __name__ == "__main__":
    sys.exit(main())
