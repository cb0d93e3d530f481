"""Which map is right: faithfulness of each relevancy method, by replay, under three ways of
removing a token, with ties as the measurement's own uncertainty (FORMAT.md `/faithfulness`,
version 2).

    from attnscope_recorder.faithfulness import evaluate
    summary = evaluate("ep.h5", rec)    # rec: the Recorder (replay=True) that recorded it; adds /faithfulness and /attribution

    python -m attnscope_recorder.faithfulness EPISODE... --policy baku-arch --seed 0 [--checkpoint P]
    python -m attnscope_recorder.faithfulness EPISODE... --policy baku --baku-root BAKU [--snapshot S] \\
        [--seed 2] [hydra overrides as baku_eval takes them]
    python -m attnscope_recorder.faithfulness EPISODE... --policy MODULE:FUNCTION   # any policy's adapter (POLICIES)

The episode must have been recorded with replay inputs (`Recorder(..., replay=True)`): each step
is run again from them (`replay.py`), first with nothing removed, which must reproduce each
recorded target value and the recorded action to 1e-6 relative (a module with other weights is
refused, the difference named). That pass also computes, per step and target, the attributions
a replay gives (`faith/attribution.py`: Integrated Gradients over the tokens' vectors, AttnLRP and
CP-LRP of the trunk), written to `/attribution/<method>/<target>` and ranked like every map.

Then tokens are removed, by each strategy (`STRATEGIES`):
- `knockout`: at every recorded attention layer, the removed tokens' key columns set to 0 and
  each row renormalised (the readout is never removed);
- `mean_token`: the removed tokens' vectors at the trunk's token input replaced by the episode's
  mean vector of that token (over the evaluated steps; a token constant over the episode, such as
  BAKU's action token, is then not moved by its removal);
- `mean_frame`: where the policy's adapter gives a frame encoder (`frames=`), a camera token's
  vector replaced by the encoding of the episode's mean frame of its camera, with the step's own
  conditioning (FiLM's language), through the image encoder; the other tokens as `mean_token`.

All the variants of a step, every strategy's, run in batched forwards of `batch` variants.
Per step, target and strategy:
- the orders: each method's readout row (`relevancy.py`, the reference tested equal to the
  binary's; the file's reductions and the replay's attributions by |value|) over the removable
  tokens, most relevant first; where the row ties tokens, every order consistent with it counts
  (`faith/curves.py`): the curves are their mean (exact where every subset was run: steps of at
  most `exact_max_tokens` tokens; else over `tie_orders` sampled orders, with the standard error),
  and the gap's least and largest value over them is kept;
- the curves: deletion (most relevant first) and insertion (least relevant first), at k = 0..M
  removed (M = the step's tokens but the readout; for files of more than 32 tokens at 0, 10, ...,
  100% of M), of the absolute change of the target (|y_k - y_0|) and of the action
  (||a_k - a_0||); a measure (`faith/measures.py`) scales them: `action_spread`, the default,
  divides by the spread of the episode's actions;
- random orders: 16 per step (seeded by the seed and the step), their curves and areas (the mean
  curve exact, over every subset of each size, where every subset was run);
- Shapley values of the tokens for the target (players: the step's removable tokens; value: the
  target with the other tokens removed): exact for steps of at most 10 tokens (every subset), else
  by permutation sampling (antithetic pairs, the standard error stored); each method's row against
  |phi|: Spearman's rank correlation and top-1;
- the `shapley` key, one more row of the curves: for each quantity, the order by the Shapley values
  of the deviation that curve measures (v(S) = -|y_S - y_0| or -||a_S - a_0||, from the same
  forwards; `deviation_shapley_<q>`, `deviation_order_<q>`): a curve of the action's change is
  ordered by the action's change, not by |phi| of the target, which need not follow it (a removal
  can turn the action without changing 0.5 ||a||^2); its `order` row is |phi|'s.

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
from .faith import attribution as attr
from .faith import curves as cv
from .faith import measures as ms
from .faith.curves import (area, exact_shapley, order_of, permutations, ranks, sampled_shapley,  # noqa: F401
                           spearman, top1)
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
ATTRIBUTIONS = list(attr.METHODS)
SHAPLEY = "shapley"
SHAPLEY_CURVES = ("the shapley key's curves of each quantity q follow deviation_order_q: the tokens by their Shapley "
                  "values for the deviation the curve measures (deviation_shapley_q), largest first")
RANDOM = "random"
GROUP_VERSION = 2
TOLERANCE = 1e-6
EXACT_MAX_TOKENS = 10
FULL_CURVE_MAX_TOKENS = 32
TIE_ORDERS = 16
STRATEGIES = ["knockout", "mean_token", "mean_frame"]
STRATEGY_DESCRIPTIONS = {
    "knockout": "the removed tokens' key columns set to 0 in every recorded attention layer's post-softmax "
                "attention, rows renormalised (a row left without keys stays 0)",
    "mean_token": "the removed tokens' vectors at the trunk's token input replaced by the episode's mean vector of "
                  "each (over the evaluated steps)",
    "mean_frame": "a removed camera token's vector replaced by the image encoder's output on the episode's mean "
                  "frame of its camera, with the step's own conditioning; other tokens as mean_token",
}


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


def deviation(y: np.ndarray, y0: np.ndarray) -> float:
    """||y - y0|| / ||y0|| (||y - y0|| where y0 is 0): version 1's deviation."""
    y, y0 = np.asarray(y, dtype=np.float64).reshape(-1), np.asarray(y0, dtype=np.float64).reshape(-1)
    d = float(np.linalg.norm(y - y0))
    n0 = float(np.linalg.norm(y0))
    return d / n0 if n0 > 0 else d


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


def _deviation_game(tab: "_Table", strategy: str, target: str, q: str, full: int) -> Callable[[int], float]:
    """The game whose Shapley values order the `shapley` row of quantity q's curves: v(kept) = minus
    the deviation that curve measures with every removable token outside `kept` removed
    (-|y - y_0| for the target, -||a - a_0|| for the action), so v(all) = 0, the values sum to the
    deviation with every token removed, and a token's value is the mean rise of the deviation its
    removal adds (Covert, Lundberg and Lee 2021's prediction-loss game, the loss the deviation)."""
    if q == "target":
        y0 = tab.values[(strategy, 0)][target]
        return lambda kept: -abs(tab.values[(strategy, full ^ kept)][target] - y0)
    a0 = tab.actions[(strategy, 0)]
    return lambda kept: -float(np.linalg.norm(tab.actions[(strategy, full ^ kept)] - a0))


class _Table:
    """One step's removals: the value of every target and the action, by (strategy, bitmask over
    the removable tokens), filled by batched replays of every strategy's variants."""

    def __init__(self, R, inputs, present: np.ndarray, cand: List[int], batch: int,
                 replacements: Dict[str, np.ndarray]):
        self.R, self.inputs, self.batch = R, inputs, batch
        self.cand = cand
        self.m = len(cand)
        pos = {int(i): j for j, i in enumerate(present)}
        self.cand_pos = [pos[i] for i in cand]
        self.n = len(present)
        self.replacements = replacements       # strategy -> [n, D] vectors in place of the removed
        self.values: Dict[Tuple[str, int], Dict[str, float]] = {}
        self.actions: Dict[Tuple[str, int], np.ndarray] = {}
        self.zero_kept: Dict[str, int] = {}
        self.zero_removed: Dict[str, int] = {}
        self.forwards: Dict[str, int] = {}

    def removed_row(self, mask: int) -> np.ndarray:
        r = np.zeros(self.n, dtype=bool)
        for j in range(self.m):
            if mask >> j & 1:
                r[self.cand_pos[j]] = True
        return r

    def ensure(self, need: Dict[str, set]) -> None:
        """Runs every (strategy, mask) not yet known; mask 0 is the same for every strategy."""
        todo = []
        for strat, masks in need.items():
            for x in sorted({int(v) for v in masks}):
                if x == 0 and any(k[1] == 0 for k in self.values):
                    src = next(k for k in self.values if k[1] == 0)
                    self.values[(strat, 0)] = self.values[src]
                    if src in self.actions:
                        self.actions[(strat, 0)] = self.actions[src]
                    continue
                if (strat, x) not in self.values:
                    todo.append((strat, x))
        for i in range(0, len(todo), self.batch):
            chunk = todo[i:i + self.batch]
            rows = np.stack([self.removed_row(x) for _, x in chunk])
            knock = np.stack([r if s == "knockout" else np.zeros_like(r) for (s, _), r in zip(chunk, rows)])
            repl = np.stack([r if s != "knockout" else np.zeros_like(r) for (s, _), r in zip(chunk, rows)])
            if repl.any():
                D = next(iter(self.replacements.values())).shape[-1]
                vals = np.zeros((len(chunk), self.n, D), dtype=np.float32)
                for v, (s, _) in enumerate(chunk):
                    if s != "knockout":
                        vals[v] = self.replacements[s]
                out = self.R.run(self.inputs, knock, replace=repl, values=vals)
            else:
                out = self.R.run(self.inputs, knock)
            for s, _ in chunk:
                self.forwards[s] = self.forwards.get(s, 0) + 1
            ks = sum(1 for s, _ in chunk if s == "knockout")
            if ks:
                self.zero_kept["knockout"] = self.zero_kept.get("knockout", 0) + out.zero_kept
                self.zero_removed["knockout"] = self.zero_removed.get("knockout", 0) + out.zero_removed
            for v, key in enumerate(chunk):
                self.values[key] = {k: float(a[v]) for k, a in out.values.items()}
                if out.action is not None:
                    self.actions[key] = out.action[v]


def _present_rows(data: np.ndarray, mask: np.ndarray, readout: int) -> np.ndarray:
    """A [T, N] (or [T, N, N]: the readout's row) map put at the present tokens, the readout 0."""
    T, N = mask.shape
    r = np.zeros((T, N))
    for s in range(T):
        row = np.asarray(data[s], dtype=np.float64)
        row = row[readout] if row.ndim == 2 else row
        r[s] = np.where(mask[s], row, 0.0)
        r[s, readout] = 0.0
    return r


def evaluate(episode_path: str, recorder: Recorder, targets: Optional[Sequence[str]] = None,
             methods: Optional[Sequence[str]] = None, *, seed: int = 0, random_orders: int = 16,
             shapley_permutations: int = 64, exact_max_tokens: int = EXACT_MAX_TOKENS, batch: int = 64,
             steps: Optional[Sequence[int]] = None, policy: str = "", log=None,
             strategies: Optional[Sequence[str]] = None, frames: Optional[Callable[..., Any]] = None,
             attributions: bool = True, ig_steps: int = attr.IG_STEPS, tie_orders: int = TIE_ORDERS,
             token_input: Optional[str] = None, sanity_steps: int = 0) -> Dict[str, Any]:
    """Adds `/faithfulness` (FORMAT.md, version 2) and `/attribution` to the HDF5 episode at
    `episode_path`, replacing any, and returns a summary
    {strategy: {target: {measure: {key: {deletion_area, insertion_area, gap, ...}, "ranking": [...]}}}}.

    recorder: the `Recorder` the episode was recorded with (detached; made with `replay=True`):
        faithfulness knows no policy family, the policy's adapter makes it
        (`baku_arch.recorder(policy, replay=True)`, `baku_repo.recorder(agent, replay=True)`).
    targets: names (default: every recorded target the file has values for).
    methods: keys (default: every key of `KEYS`, the replay's attributions, then each
        precomputed `relevancy/<name>`; `shapley` is always computed).
    steps: a subset of the steps (default all); the others' rows are zero, `k` -1.
    strategies: default `knockout`, `mean_token`, and `mean_frame` where `frames` is given.
    frames: fn(camera, frame [H, W, 3] float in [0, 1] upright, tokens [n, D] the step's token
        vectors, present [n] file token indices) -> the camera token's vector at the token input.
    attributions: compute IG, AttnLRP and CP-LRP (where the trunk's patches apply).
    token_input: the module whose first input is the token sequence (default: found above the
        attention layers, `replay.token_input_module`).
    sanity_steps: the model-parameter randomisation test (`faith/sanity.py`) on this many
        evaluated steps, evenly spaced (0: not run).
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
    c_start = time.process_time()
    say = (lambda msg: print(msg, file=log, flush=True)) if log is not None else (lambda msg: None)
    if frames is None:
        frames = getattr(rec, "frame_encoder", None)
    asked = strategies is not None
    if strategies is None:
        strategies = [s for s in STRATEGIES if s != "mean_frame" or frames is not None]
    strategies = list(strategies)
    for st_ in strategies:
        if st_ not in STRATEGIES:
            raise FaithfulnessError(f"strategy {st_!r}: expected one of {STRATEGIES}")
        if st_ == "mean_frame" and frames is None:
            raise FaithfulnessError("strategy mean_frame needs the policy's frame encoder (frames=)")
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
        cams = _strs(f["tokens/camera"][()]) if "tokens/camera" in f else [""] * N
        offsets = f["tokens/step_offset"][()].astype(np.int64) if "tokens/step_offset" in f else np.zeros(N, np.int64)
        sel = list(range(T)) if steps is None else sorted({int(s) for s in steps})
        if any(not 0 <= s < T for s in sel):
            raise FaithfulnessError(f"steps {list(steps)}: the episode has steps 0..{T - 1}")

        R = Replayer(rec, token_input)
        lrp_ok = True
        if attributions:
            from .faith import lrp as _lrp
            try:
                with _lrp.patched(R.token_input, "attnlrp"):
                    pass
            except _lrp.LRPError as e:
                lrp_ok = False
                say(f"{path}: no AttnLRP/CP-LRP ({e})")
        attr_methods = ([m for m in ATTRIBUTIONS if lrp_ok or m == "ig"] if attributions else [])
        # The methods over the recorder's reductions (steps/layer_tokens), where the file has them.
        lt = f["steps/layer_tokens"] if "steps/layer_tokens" in f else None
        red_methods = []
        if lt is not None and "gxi" in lt and all(t in lt["gxi"] for t in targets):
            red_methods.append("attcat")
        if lt is not None and "value_norm" in lt:
            red_methods.append("value-norm")
        all_keys = [k for k, _, _ in KEYS] + red_methods + attr_methods + [f"relevancy/{p}" for p in precomputed]
        if methods is None:
            methods = all_keys
        methods = [m for m in methods if m != SHAPLEY]
        for m in methods:
            if m not in all_keys:
                raise FaithfulnessError(f"method {m!r}: expected one of {all_keys}")
        attr_methods = [m for m in attr_methods if m in methods]
        pre = {p: f[f"steps/relevancy/{p}"][()] for p in precomputed if f"relevancy/{p}" in methods}

        # The rows the inspector shows: relevancy.py, the reference tested equal to the binary's.
        rows: Dict[str, Dict[str, np.ndarray]] = {}
        for t in targets:
            rows[t] = {}
            for key, method, heads in KEYS:
                if key in methods:
                    rows[t][key] = ref.episode_rows(path, target=t, readout=readout, method=method, heads=heads)
            for p, data in pre.items():
                rows[t][f"relevancy/{p}"] = _present_rows(data, mask, readout)
            if "attcat" in methods or "value-norm" in methods:
                A = f["steps/attn/self"]
                for key in ("attcat", "value-norm"):
                    if key in methods:
                        rows[t][key] = np.zeros((T, N))
                for s in range(T):
                    pr = np.flatnonzero(mask[s])
                    if "attcat" in methods:
                        a = A[s].astype(np.float64)[:, :, pr[:, None], pr[None, :]]
                        c = lt[f"gxi/{t}"][s].astype(np.float64)[:, pr]
                        rows[t]["attcat"][s, pr] = np.abs(ref.attcat(a, c))
                    if "value-norm" in methods:
                        rows[t]["value-norm"][s] = ref.value_norm(lt["value_norm"][s], readout)
                    for key in ("attcat", "value-norm"):
                        if key in methods:
                            rows[t][key][s, readout] = 0.0

        K = n_points(N)
        has_action = reader.has_action and rec.action_fn is not None
        keys = methods + [SHAPLEY]
        P = len(keys)
        frames_data = {}
        lacking = [c for c in sorted({c for c in cams if c}) if f"frames/{c}" not in f]
        if "mean_frame" in strategies and (lacking or not any(cams)):
            why = (f"no frames/{lacking[0]} for the camera token(s) of {lacking[0]}" if lacking
                   else "no token of the file is a camera's")
            if asked:
                raise FaithfulnessError(f"{path}: strategy mean_frame: {why}")
            say(f"{path}: strategy mean_frame left out: {why}")
            strategies.remove("mean_frame")
        if "mean_frame" in strategies:
            for c in sorted({c for c in cams if c}):
                fr = f[f"frames/{c}"]
                origin = str(fr.attrs.get("origin", f["frames"].attrs.get("origin", "upper")))
                acc = np.zeros(fr.shape[1:], dtype=np.float64)
                for s in sel:
                    acc += fr[s]
                meanf = acc / max(1, len(sel)) / 255.0
                frames_data[c] = meanf[::-1] if origin == "lower" else meanf

        with R:
            # 1. Nothing removed: the recording, reproduced; the tokens' vectors; the attributions.
            worst = {t: (0.0, 0) for t in valued}
            worst_a = (0.0, 0)
            a0 = np.zeros((T, 0))
            tok: Dict[int, np.ndarray] = {}
            attr_rows = {m: {t: np.zeros((T, N)) for t in targets} for m in attr_methods}
            ig_err = {t: 0.0 for t in targets}
            for s in sel:
                o = R.run(reader.step(s))
                if R.last_tokens is not None:
                    tok[s] = R.last_tokens[0].cpu().numpy().astype(np.float64)
                for t in valued:
                    d = relative_difference(o.values[t][0], recorded[t][s])
                    if d > worst[t][0]:
                        worst[t] = (d, s)
                    if d > TOLERANCE:
                        raise FaithfulnessError(
                            f"{path}: the module's replay differs from the recording at step {s}: target {t!r} "
                            f"recorded {recorded[t][s]:.9g}, replayed {o.values[t][0]:.9g} (relative difference "
                            f"{d:.2e} > {TOLERANCE:g}). Is it the policy, with the weights, that recorded the episode? "
                            "Refused: no removal was run")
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
                            "that recorded the episode? Refused: no removal was run")
                    if a0.shape[1] == 0:
                        a0 = np.zeros((T, o.action.shape[1]))
                    a0[s] = o.action[0]
            say(f"{path}: replay reproduces the recording ({len(sel)} steps; largest relative difference: "
                + ", ".join(f"target {t} {worst[t][0]:.1e}" for t in valued)
                + (f", the action {worst_a[0]:.1e}" if has_action else "") + ")")
            if any(st_ != "knockout" for st_ in strategies) and len(tok) != len(sel):
                raise FaithfulnessError(f"{path}: strategies {strategies} replace tokens at the trunk's token input, and "
                                        f"{R.token_input_path!r} gave no token sequence")
            # The episode's mean vector of each token (file position), over the steps it is present.
            D = next(iter(tok.values())).shape[-1] if tok else 0
            means = np.zeros((N, D))
            counts = np.zeros(N)
            for s, x in tok.items():
                present = np.flatnonzero(mask[s])
                if len(present) != x.shape[0]:
                    raise FaithfulnessError(f"{path}: step {s} has {len(present)} tokens and {x.shape[0]} vectors at "
                                            f"{R.token_input_path!r}")
                means[present] += x
                counts[present] += 1
            means = means / np.maximum(counts, 1)[:, None]
            if "mean_frame" in strategies:
                # The encoder must give back the step's own camera tokens from its own frames.
                s = sel[0]
                present = np.flatnonzero(mask[s])
                for r_, i in enumerate(present):
                    c = cams[i]
                    if not c or offsets[i] != 0:
                        continue
                    fr = f[f"frames/{c}"]
                    origin = str(fr.attrs.get("origin", f["frames"].attrs.get("origin", "upper")))
                    own = fr[s].astype(np.float64) / 255.0
                    own = own[::-1] if origin == "lower" else own
                    got = np.asarray(frames(c, own, tok[s], present), dtype=np.float64)
                    d = relative_difference(got, tok[s][r_])
                    if d > 1e-4:
                        raise FaithfulnessError(
                            f"{path}: strategy mean_frame: the frame encoder does not give back step {s}'s {c} token "
                            f"from its own frame (relative difference {d:.2e}): the frames on file are not what the "
                            "policy saw, or the encoder is not the policy's")
            t_attr = time.time()
            for s in sel if attr_methods else []:
                x = tok.get(s)
                if x is None:
                    raise FaithfulnessError(f"{path}: attributions need the token vectors at the trunk's input")
                inp = reader.step(s)
                present = np.flatnonzero(mask[s])
                if "ig" in attr_methods:
                    ig, err = attr.integrated_gradients(R, inp, x, targets, steps=ig_steps, batch=batch)
                    for t in targets:
                        attr_rows["ig"][t][s, present] = ig[t]
                        ig_err[t] = max(ig_err[t], err[t])
                for rule in ("attnlrp", "cp-lrp"):
                    if rule in attr_methods:
                        r = attr.lrp_relevance(R, inp, x, targets, rule)
                        for t in targets:
                            attr_rows[rule][t][s, present] = r[t]
            t_attr = time.time() - t_attr
            for m_ in attr_methods:
                for t in targets:
                    a = np.abs(attr_rows[m_][t])
                    a[:, readout] = 0.0
                    rows[t][m_] = a

            # 2. Removals, step by step.
            out: Dict[str, np.ndarray] = {
                "k": np.full((T, K), -1, np.int32), "n_removable": np.zeros(T, np.int32),
                "seconds": np.zeros(T, np.float32)}
            strat: Dict[str, Dict[str, np.ndarray]] = {
                st_: {"forwards": np.zeros(T, np.int32), "zero_rows": np.zeros(T, np.int64),
                      "zero_rows_removed": np.zeros(T, np.int64)} for st_ in strategies}
            quantities = ["target"] + (["action"] if has_action else [])
            per: Dict[str, Dict[str, Dict[str, np.ndarray]]] = {}
            for st_ in strategies:
                per[st_] = {}
                for t in targets:
                    d = {"order": np.full((T, P, N), -1, np.int16), "ties": np.zeros((T, P), np.int16),
                         "spearman": np.zeros((T, P), np.float32), "top1": np.zeros((T, P), np.float32),
                         "shapley_values": np.zeros((T, N), np.float32), "shapley_stderr": np.zeros((T, N), np.float32),
                         "shapley_exact": np.zeros(T, np.uint8)}
                    for q in quantities:
                        d[f"deviation_shapley_{q}"] = np.zeros((T, N), np.float32)
                        d[f"deviation_shapley_stderr_{q}"] = np.zeros((T, N), np.float32)
                        d[f"deviation_order_{q}"] = np.full((T, N), -1, np.int16)
                        d[f"curves_{q}"] = np.zeros((T, P, 2, K), np.float32)
                        d[f"curves_se_{q}"] = np.zeros((T, P, 2, K), np.float32)
                        d[f"gap_range_{q}"] = np.zeros((T, P, 2), np.float32)
                        d[f"random_{q}"] = np.zeros((T, 2, K), np.float32)
                        d[f"random_area_{q}"] = np.zeros((T, 2), np.float32)
                    per[st_][t] = d
            y0s = {t: np.zeros(T) for t in targets}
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
                repl: Dict[str, np.ndarray] = {}
                if "mean_token" in strategies or "mean_frame" in strategies:
                    repl["mean_token"] = means[present].astype(np.float32)
                if "mean_frame" in strategies:
                    v = means[present].astype(np.float64).copy()
                    for r_, i in enumerate(present):
                        if cams[i]:
                            v[r_] = np.asarray(frames(cams[i], frames_data[cams[i]], tok[s], present), dtype=np.float64)
                    repl["mean_frame"] = v.astype(np.float32)
                tab = _Table(R, reader.step(s), present, cand, batch, repl)
                full = (1 << m) - 1
                complete = len(present) <= exact_max_tokens
                rng = np.random.default_rng([seed, s])
                rand_orders = [list(rng.permutation(m)) for _ in range(random_orders)]
                perms = [] if complete else permutations(m, shapley_permutations, np.random.default_rng([seed, s, 1]))
                need = {0}
                if complete:
                    need |= set(range(1 << m))
                for p_ in perms:
                    kept = 0
                    for j in p_:
                        kept |= 1 << j
                        need.add(full ^ kept)
                    need.add(full)
                groups: Dict[str, Dict[str, List[List[int]]]] = {}
                samp: Dict[str, Dict[str, List[List[int]]]] = {}
                tie_rng = np.random.default_rng([seed, s, 2])
                for t in targets:
                    groups[t], samp[t] = {}, {}
                    for key in methods:
                        g = cv.tie_groups(rows[t][key][s][cand])
                        groups[t][key] = g
                        nd, orders = cv.masks_needed(g, ks, complete, tie_orders, tie_rng)
                        samp[t][key] = orders
                        need |= nd
                for o in rand_orders:
                    need |= set(cv.prefix_masks(o, ks))
                tab.ensure({st_: need for st_ in strategies})
                dev_phi: Dict[Tuple[str, str], Tuple[np.ndarray, np.ndarray]] = {}
                for st_ in strategies:
                    # Shapley needs the table; its ordering's prefixes come after.
                    for t in targets:
                        def v(kept, _t=t, _s=st_):
                            return tab.values[(_s, full ^ kept)][_t]

                        if complete:
                            phi, se = exact_shapley(v, m), np.zeros(m)
                        else:
                            phi, se = sampled_shapley(v, m, perms)
                        d = per[st_][t]
                        d["shapley_values"][s, cand] = phi
                        d["shapley_stderr"][s, cand] = se
                        d["shapley_exact"][s] = 1 if complete else 0
                        groups[t][(st_, SHAPLEY)] = cv.tie_groups(np.abs(phi))    # its `order` row
                        # The `shapley` row of each quantity's curves: the Shapley values of the deviation that
                        # curve measures (v(kept) = -|y - y_0| or -||a - a_0|| with the others removed), from the
                        # same table; the action's are the same for every target.
                        for q in quantities:
                            if q == "action" and (st_, q) in dev_phi:
                                phi_q, se_q = dev_phi[(st_, q)]
                            else:
                                vq = _deviation_game(tab, st_, t, q, full)
                                phi_q, se_q = (exact_shapley(vq, m), np.zeros(m)) if complete else \
                                    sampled_shapley(vq, m, perms)
                                if q == "action":
                                    dev_phi[(st_, q)] = (phi_q, se_q)
                            d[f"deviation_shapley_{q}"][s, cand] = phi_q
                            d[f"deviation_shapley_stderr_{q}"][s, cand] = se_q
                            g = cv.tie_groups(phi_q)
                            groups[t][(st_, SHAPLEY, q)] = g
                            d[f"deviation_order_{q}"][s, :m] = [cand[j] for g_ in g for j in g_]
                            nd, orders = cv.masks_needed(g, ks, complete, tie_orders, tie_rng)
                            samp[t][(st_, SHAPLEY, q)] = orders
                            if nd:
                                tab.ensure({st_: nd})
                for st_ in strategies:
                    y0 = {t: tab.values[(st_, 0)][t] for t in targets}
                    a_0 = tab.actions.get((st_, 0))
                    for t in targets:
                        y0s[t][s] = y0[t]
                        d = per[st_][t]
                        truth = np.abs(d["shapley_values"][s, cand].astype(np.float64))
                        for q in quantities:
                            if q == "target":
                                def val(x, _t=t, _s=st_):
                                    return abs(tab.values[(_s, x)][_t] - y0[_t])
                            else:
                                def val(x, _s=st_):
                                    return float(np.linalg.norm(tab.actions[(_s, x)] - a_0))
                            for p_i, key in enumerate(keys):
                                gk = (st_, SHAPLEY, q) if key == SHAPLEY else key
                                c = cv.curves(groups[t][gk], ks, m, val, complete, samp[t][gk], tie_rng)
                                d[f"curves_{q}"][s, p_i, 0, :len(ks)] = c.deletion
                                d[f"curves_{q}"][s, p_i, 1, :len(ks)] = c.insertion
                                d[f"curves_se_{q}"][s, p_i, 0, :len(ks)] = c.se_del
                                d[f"curves_se_{q}"][s, p_i, 1, :len(ks)] = c.se_ins
                                d[f"gap_range_{q}"][s, p_i] = (c.gap_min, c.gap_max)
                            rm, rs, am, asd = cv.random_curves(m, ks, val, complete, rand_orders)
                            d[f"random_{q}"][s, 0, :len(ks)] = rm
                            d[f"random_{q}"][s, 1, :len(ks)] = rs
                            d[f"random_area_{q}"][s] = (am, asd)
                        for p_i, key in enumerate(keys):
                            gk = (st_, SHAPLEY) if key == SHAPLEY else key
                            o = [j for g in groups[t][gk] for j in g]
                            d["order"][s, p_i, :m] = [cand[j] for j in o]
                            score = truth if key == SHAPLEY else rows[t][key][s][cand]
                            d["ties"][s, p_i] = cv.tied(score)
                            d["spearman"][s, p_i] = spearman(score, truth)
                            d["top1"][s, p_i] = top1(score, truth)
                    strat[st_]["forwards"][s] = tab.forwards.get(st_, 0)
                    strat[st_]["zero_rows"][s] = tab.zero_kept.get(st_, 0)
                    strat[st_]["zero_rows_removed"][s] = tab.zero_removed.get(st_, 0)
                    if tab.zero_kept.get(st_, 0):
                        say(f"{path}: step {s}: {tab.zero_kept[st_]} attention rows of kept tokens lost every key to the "
                            "knockout and were left at 0 (see faithfulness/knockout/zero_rows)")
                out["seconds"][s] = time.time() - t0

            # 3. The sanity check: the maps of a few steps as the layers are randomised from the top.
            sanity = None
            t_san = time.time()
            san_methods = [k for k in methods if not k.startswith("relevancy/")]
            if sanity_steps > 0 and san_methods:
                from .faith import sanity as sn

                pick = [sel[int(i)] for i in np.unique(np.linspace(0, len(sel) - 1, min(sanity_steps, len(sel))).round())]
                blocks = rec.reductions.blocks if getattr(rec, "reductions", None) else []
                if not blocks:
                    from .reductions import _parent
                    blocks = [_parent(rec.model, l.name) for l in rec.layers]
                levels = sn.layers_from_the_top(rec.model, blocks, lambda: R.run(reader.step(pick[0])))
                trained = {}
                for s in pick:
                    present = np.flatnonzero(mask[s])
                    rpos = int(np.flatnonzero(present == readout)[0])
                    trained[s] = sn.method_rows(R, reader.step(s), targets, san_methods, rpos, lrp_ok, ig_steps, batch)
                rho = np.zeros((len(targets), len(levels), len(san_methods)))
                for li in range(len(levels)):
                    with sn.randomised([m for _, m in levels[:li + 1]], seed + li):
                        for s in pick:
                            present = np.flatnonzero(mask[s])
                            rpos = int(np.flatnonzero(present == readout)[0])
                            keep = [j for j in range(len(present)) if j != rpos]
                            now = sn.method_rows(R, reader.step(s), targets, san_methods, rpos, lrp_ok, ig_steps, batch)
                            for ti, t in enumerate(targets):
                                for mi, k in enumerate(san_methods):
                                    rho[ti, li, mi] += spearman(now[t][k][keep], trained[s][t][k][keep]) / len(pick)
                sanity = dict(levels=[n for n, _ in levels], methods=san_methods, steps=pick, spearman=rho,
                              flagged={t: [k for mi, k in enumerate(san_methods) if rho[ti, -1, mi] >= sn.FLAG]
                                       for ti, t in enumerate(targets)})
                say(f"{path}: sanity check over {len(levels)} levels x {len(pick)} steps: "
                    + "; ".join(f"{t}: flagged {sanity['flagged'][t] or 'none'}" for t in targets))
            t_san = time.time() - t_san
        seconds = time.time() - t_start
        cpu = time.process_time() - c_start

    # ---- measures, means and the group -----------------------------------------------------
    idx = np.asarray(sel, dtype=np.int64)
    measures = ms.available(has_action)
    means_attrs: Dict[Tuple[str, str, str], Dict[str, Any]] = {}
    summary: Dict[str, Any] = {}
    x_of = np.zeros((T, K))
    for s in sel:
        m = int(out["n_removable"][s])
        kk = out["k"][s]
        x_of[s] = np.where(kk >= 0, kk / m if m else 0.0, 0.0)
    for st_ in strategies:
        summary[st_] = {}
        for t in targets:
            summary[st_][t] = {}
            d = per[st_][t]
            for meas in measures:
                q, _ = ms.MEASURES[meas]
                fac, scale = ms.factors(meas, y0s[t], a0, sel)
                c = d[f"curves_{q}"].astype(np.float64)
                areas = np.zeros((T, P, 2))
                for s in sel:
                    npts = int((out["k"][s] >= 0).sum())
                    xs = x_of[s, :npts]
                    for p_i in range(P):
                        for j in range(2):
                            y = c[s, p_i, j, :npts] * fac[s]
                            areas[s, p_i, j] = float(np.sum((xs[1:] - xs[:-1]) * (y[1:] + y[:-1]) / 2.0)) if npts > 1 else 0.0
                gap = areas[..., 0] - areas[..., 1]
                rand = d[f"random_area_{q}"].astype(np.float64)[:, 0] * fac
                gr = d[f"gap_range_{q}"].astype(np.float64) * fac[:, None, None]
                row = {
                    "deletion_area": areas[idx, :, 0].mean(axis=0), "insertion_area": areas[idx, :, 1].mean(axis=0),
                    "gap": gap[idx].mean(axis=0), "vs_random": (areas[idx, :, 0] - rand[idx, None]).mean(axis=0),
                    "gap_min": gr[idx, :, 0].mean(axis=0), "gap_max": gr[idx, :, 1].mean(axis=0),
                    "spearman": d["spearman"][idx].astype(np.float64).mean(axis=0),
                    "top1": d["top1"][idx].astype(np.float64).mean(axis=0),
                    "tie_steps": (d["ties"][idx] > 0).sum(axis=0).astype(np.int64)}
                ranked = sorted(methods, key=lambda k_: (-row["gap"][keys.index(k_)], methods.index(k_)))
                rank = np.zeros(P, np.int64)
                for r_, k_ in enumerate(ranked):
                    rank[keys.index(k_)] = r_ + 1
                ra = d[f"random_area_{q}"].astype(np.float64)
                entry = dict(row, rank=rank, ranking=ranked, scale=scale, description=ms.DESCRIPTIONS[meas],
                             random_area_mean=float((ra[idx, 0] * fac[idx]).mean()),
                             random_area_std=float((ra[idx, 1] * fac[idx]).mean()))
                means_attrs[(st_, t, meas)] = entry
                summary[st_][t][meas] = {k_: {a: float(row[a][i]) for a in row} for i, k_ in enumerate(keys)}
                summary[st_][t][meas]["ranking"] = ranked
                summary[st_][t][meas][RANDOM] = {"area_mean": entry["random_area_mean"],
                                                 "area_std": entry["random_area_std"]}
    top = dict(
        format_version=GROUP_VERSION, targets=targets, methods=keys, strategies=strategies, measures=measures,
        strategy=strategies[0], measure=measures[0], points=K, random_orders=random_orders,
        seed=seed, exact_max_tokens=exact_max_tokens, shapley_permutations=shapley_permutations, tie_orders=tie_orders,
        tie_break="the mean over the orders consistent with the row", tolerance=TOLERANCE,
        shapley_curves=SHAPLEY_CURVES,
        module=rec.replay_path or "", token_input=R.token_input_path or "",
        action="yes" if has_action else "no", policy=policy, steps_evaluated=len(sel),
        forwards=int(sum(int(strat[st_]["forwards"].sum()) for st_ in strategies)), seconds=round(seconds, 3),
        cpu_seconds=round(cpu, 3),
        seconds_attributions=round(t_attr, 3), seconds_sanity=round(t_san, 3), replay="passed",
        **{f"replay_target_{t}": float(worst[t][0]) for t in valued},
        **({"replay_action": float(worst_a[0])} if has_action else {}))
    attribution = {m_: {t: attr_rows[m_][t].astype(np.float32) for t in targets} for m_ in attr_methods}
    _write(path, top, out, strat, per, means_attrs, y0s, a0 if has_action else None, attribution,
           {t: ig_err[t] for t in targets}, ig_steps, sanity)
    say(f"{path}: faithfulness of {len(keys)} orderings x {len(targets)} targets x {len(strategies)} strategies over "
        f"{len(sel)} steps, {top['forwards']} forwards, {seconds:.1f} s ({t_attr:.1f} s of it the attributions)")
    return summary


def headline(summary: Dict[str, Any]) -> Dict[str, Any]:
    """The part of `evaluate`'s summary a log line wants: per target, the default strategy's and
    measure's numbers ({target: {key: {...}, "ranking": [...], "random": {...}}})."""
    if not summary:
        return {}
    st0 = next(iter(summary))
    return {t: by_m[next(iter(by_m))] for t, by_m in summary[st0].items()}


def _write(path: str, top: Dict[str, Any], out: Dict[str, np.ndarray], strat: Dict[str, Dict[str, np.ndarray]],
           per: Dict[str, Dict[str, Dict[str, np.ndarray]]], means: Dict[Tuple[str, str, str], Dict[str, Any]],
           y0s: Dict[str, np.ndarray], a0: Optional[np.ndarray], attribution: Dict[str, Dict[str, np.ndarray]],
           ig_err: Dict[str, float], ig_steps: int, sanity: Optional[Dict[str, Any]] = None) -> None:
    import h5py

    from .writer import LIBVER, copy_attrs, copy_object  # the recorder's file format: the copy's sizes are the original's

    s = h5py.string_dtype("utf-8")

    def put_attrs(g, attrs):
        for k, v in attrs.items():
            if isinstance(v, (list, tuple)) and (not v or isinstance(v[0], str)):
                g.attrs[k] = np.array(list(v), dtype=object).astype(s)
            elif isinstance(v, np.ndarray):
                g.attrs[k] = v
            elif isinstance(v, bool):
                g.attrs[k] = v
            elif isinstance(v, int):
                g.attrs[k] = np.int64(v)
            else:
                g.attrs[k] = v

    tmp = path + ".faithfulness.part"
    try:
        with h5py.File(path, "r") as src:
            redo = "faithfulness" in src or "attribution" in src
        if redo:
            # Copy everything else into a new file (deleting a group leaves its space behind),
            # not by HDF5's copy of the attributes, which segfaults before HDF5 1.14.4 (copy_object).
            with h5py.File(path, "r") as src, h5py.File(tmp, "w", libver=LIBVER) as dst:
                copy_attrs(src, dst)
                for name in src:
                    if name not in ("faithfulness", "attribution"):
                        copy_object(src[name], dst, name)
        else:
            shutil.copyfile(path, tmp)
        z = dict(compression="gzip", shuffle=True)
        with h5py.File(tmp, "a") as f:
            g = f.create_group("faithfulness")
            put_attrs(g, top)
            for k, v in out.items():
                g.create_dataset(k, data=v)
            yg = g.create_group("y0")
            for t, v in y0s.items():
                yg.create_dataset(t, data=v)
            if a0 is not None:
                g.create_dataset("a0", data=a0)
            for st_, ds in strat.items():
                sg = g.create_group(st_)
                sg.attrs["description"] = STRATEGY_DESCRIPTIONS[st_]
                for k, v in ds.items():
                    sg.create_dataset(k, data=v)
                for t, tds in per[st_].items():
                    tg = sg.create_group(t)
                    for k, v in tds.items():
                        tg.create_dataset(k, data=v, **z)
                    mg = tg.create_group("measures")
                    for (st2, t2, meas), e in means.items():
                        if st2 == st_ and t2 == t:
                            put_attrs(mg.create_group(meas), e)
            if sanity is not None:
                from .faith.sanity import FLAG as sn_flag

                sg = g.create_group("sanity")
                put_attrs(sg, dict(levels=sanity["levels"], methods=sanity["methods"],
                                   steps=np.asarray(sanity["steps"], np.int64), flag=float(sn_flag),
                                   description="Spearman correlation of each method's map (mean over the steps) with "
                                               "the trained policy's, after re-initialising the replayed module's "
                                               "layers from the top down to each level (cumulative)"))
                for ti, t in enumerate(sanity["flagged"]):
                    tg = sg.create_group(t)
                    tg.create_dataset("spearman", data=sanity["spearman"][ti].astype(np.float32))
                    put_attrs(tg, dict(flagged=sanity["flagged"][t]))
            if attribution:
                ag = f.create_group("attribution")
                ag.attrs["methods"] = np.array(list(attribution), dtype=object).astype(s)
                for m_, by_t in attribution.items():
                    mg = ag.create_group(m_)
                    mg.attrs["description"] = attr.DESCRIPTIONS[m_]
                    mg.attrs["targets"] = np.array(list(by_t), dtype=object).astype(s)
                    if m_ == "ig":
                        mg.attrs["steps"] = np.int64(ig_steps)
                        mg.attrs["baseline"] = "zero"
                    for t, v in by_t.items():
                        d = mg.create_dataset(t, data=v, **z)
                        if m_ == "ig":
                            d.attrs["completeness_error"] = float(ig_err[t])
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


def _evaluated(path: str, strategies: Optional[Sequence[str]]) -> bool:
    """Whether a file already has a version 2 group (of the strategies asked, where given)."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            g = f.get("faithfulness")
            if g is None or int(g.attrs.get("format_version", 1)) < GROUP_VERSION:
                return False
            return strategies is None or set(strategies) <= set(_strs(g.attrs["strategies"]))
    except OSError:
        return False


@command("faithfulness")
def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m attnscope_recorder.faithfulness", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("episodes", nargs="+", help="HDF5 episode files recorded with replay inputs, or directories of them "
                                                "(searched recursively: then the study over them is printed)")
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
    ap.add_argument("--strategies", nargs="+", default=None, choices=STRATEGIES)
    ap.add_argument("--random-orders", type=int, default=16)
    ap.add_argument("--shapley-permutations", type=int, default=64)
    ap.add_argument("--tie-orders", type=int, default=TIE_ORDERS)
    ap.add_argument("--sanity-steps", type=int, default=0, help="the randomisation test on this many steps (0: not run)")
    ap.add_argument("--every", type=int, default=1, metavar="N",
                    help="evaluate every N-th step (0, N, 2N, ...; the others' rows stay zero, k -1): the episode's "
                         "means are over the steps evaluated (default 1: every step)")
    ap.add_argument("--batch", type=int, default=64, help="variants per forward")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--redo", action="store_true", help="evaluate files that have a version 2 group again "
                                                         "(a directory's are otherwise skipped: the study resumes)")
    ap.add_argument("--study-only", action="store_true", help="evaluate nothing: the study of the files as they are")
    ap.add_argument("--json", action="store_true", help="print each file's summary (a directory: the study) as JSON")
    args = ap.parse_args(argv)
    if args.every < 1:
        ap.error(f"--every {args.every}: expected >= 1")
    # BAKU's hydra overrides (suite.history=true ...) may stand among the episodes, as baku_eval takes them.
    given = [e for e in args.episodes if "=" not in e]
    args.overrides = [e for e in args.episodes if "=" in e]
    from .faith import study as st

    dirs = any(os.path.isdir(e) for e in given)
    eps = st.episode_files(given)
    import h5py
    import torch

    torch.set_num_threads(args.threads)
    # The adapter first: a usage error (exit 2) is the first line on stderr, before any note of the BLAS.
    make = adapter(args.policy)
    from .faith import blas

    slow = blas.warning()
    if slow and not args.study_only:
        print(f"faithfulness: {slow}", file=sys.stderr)
    rc = 0
    results = {}
    for i, p in enumerate([] if args.study_only else eps):
        if dirs and not args.redo and _evaluated(p, args.strategies):
            print(f"{p}: evaluated already (--redo to evaluate it again)", file=sys.stderr)
            continue
        try:
            with h5py.File(p, "r") as f:
                rec, note = make(f, args)
                n_steps = int(f["steps/attn/self"].shape[0]) if "steps/attn/self" in f else 0
            summary = evaluate(p, rec, targets=args.targets, methods=args.methods, seed=0,
                               random_orders=args.random_orders, shapley_permutations=args.shapley_permutations,
                               batch=args.batch, policy=note, log=sys.stderr, strategies=args.strategies,
                               tie_orders=args.tie_orders, sanity_steps=args.sanity_steps,
                               steps=None if args.every == 1 or not n_steps else range(0, n_steps, args.every))
        except (RecorderError, OSError) as e:
            print(f"faithfulness: {e}", file=sys.stderr)
            rc = 1
            continue
        results[p] = summary
        st0 = next(iter(summary))
        for t, by_m in summary[st0].items():
            meas = next(iter(by_m))
            s = by_m[meas]
            print(f"{p}: {t}: most faithful {s['ranking'][0]} (gap {s[s['ranking'][0]]['gap']:.4f} by {meas}, "
                  f"{st0}; random deletion area {s['random']['area_mean']:.4f})", file=sys.stderr)
    if dirs or args.study_only:
        s = st.study(eps)
        for e in s["errors"]:
            print(f"faithfulness: {e}", file=sys.stderr)
        if args.json:
            json.dump(s, sys.stdout, indent=1)
            print()
        else:
            sys.stdout.write(st.table(s))
        return rc
    if args.json:
        json.dump(results, sys.stdout, indent=1)
        print()
    return rc


if __name__ == "__main__":
    sys.exit(main())
