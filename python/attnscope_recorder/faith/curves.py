"""Deletion and insertion curves over a table of removal values, with ties as the measurement's
own uncertainty (NumPy only).

A method's row orders the removable tokens most relevant first. Where the row ties tokens (equal
values: Grad-CAM's zeros, a rule's clamp), any order of the tied tokens is consistent with it; the
tie rule of FORMAT.md version 1 (lower token index first) picked one, and with it the score. Here a
curve is the mean over every order consistent with the row:

- exactly, when the value of every subset of the removable tokens is known (the step's table is
  complete: steps of at most `exact_max_tokens` tokens): at k removed, the tokens of the groups
  above the tie are in, and of the tied group g (of size |g|, r = k - before) every r-subset is
  equally likely, so the curve's point is the mean of the value over those C(|g|, r) subsets;
- by sampling otherwise: `n` orders drawn uniformly among the consistent ones (each tied group
  shuffled), the curve the mean of theirs, with its standard error.

The gap's spread over the consistent orders is kept too: its least and largest value over every
consistent order (enumerated when there are at most `ENUMERATE_MAX` of them, else over the
sampled ones: then a lower bound on the range), so a verdict the tie rule alone would decide can
be told from one that holds for every order.

`value(mask)`: the absolute deviation (target or action) with the tokens of `mask` (a bitmask over
the removable tokens, bit j = removable token j) removed. Insertion removes least relevant first:
the reverse of a deletion order, so its consistent orders are the reverses of the deletion's.
"""

from __future__ import annotations

import math
from itertools import combinations, permutations as _perms
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

ENUMERATE_MAX = 720


def order_of(scores: Sequence[float]) -> List[int]:
    """Indices most relevant first; ties by index (the lower first): FORMAT.md's tie rule."""
    s = np.asarray(scores, dtype=np.float64)
    return sorted(range(len(s)), key=lambda j: (-s[j], j))


def tie_groups(scores: Sequence[float]) -> List[List[int]]:
    """The tokens grouped by equal value, most relevant group first (each group by index)."""
    s = np.asarray(scores, dtype=np.float64)
    out: List[List[int]] = []
    for j in order_of(s):
        if out and s[out[-1][0]] == s[j]:
            out[-1].append(j)
        else:
            out.append([j])
    return out


def tied(scores: Sequence[float]) -> int:
    """Tokens whose value another token shares (0: the row orders every token by itself)."""
    return sum(len(g) for g in tie_groups(scores) if len(g) > 1)


def n_consistent(groups: Sequence[Sequence[int]]) -> int:
    """How many orders are consistent with the row: the product of the groups' factorials."""
    n = 1
    for g in groups:
        n *= math.factorial(len(g))
    return n


def consistent_orders(groups: Sequence[Sequence[int]]) -> List[List[int]]:
    """Every order consistent with the groups (callers keep their number small)."""
    orders: List[List[int]] = [[]]
    for g in groups:
        orders = [o + list(p) for o in orders for p in _perms(g)]
    return orders


def sample_orders(groups: Sequence[Sequence[int]], n: int, rng: np.random.Generator) -> List[List[int]]:
    """n orders drawn uniformly among the consistent ones."""
    out = []
    for _ in range(n):
        o: List[int] = []
        for g in groups:
            o += [g[i] for i in rng.permutation(len(g))] if len(g) > 1 else list(g)
        out.append(o)
    return out


def prefix_masks(order: Sequence[int], ks: Sequence[int]) -> List[int]:
    """The bitmasks of the first k tokens of `order`, for each k of ks."""
    acc, masks = 0, [0]
    for j in order[: max(ks) if len(ks) else 0]:
        acc |= 1 << j
        masks.append(acc)
    return [masks[k] for k in ks]


def area(curve: Sequence[float], ks: Sequence[int], m: int) -> float:
    """The area under a curve over x = k / m in [0, 1], by trapezoids (0 when m is 0)."""
    if m == 0 or len(ks) < 2:
        return 0.0
    x = np.asarray(ks, dtype=np.float64) / m
    y = np.asarray(curve, dtype=np.float64)
    return float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2.0))


def exact_mean_curve(groups: Sequence[Sequence[int]], ks: Sequence[int],
                     value: Callable[[int], float]) -> List[float]:
    """The curve averaged over every order consistent with `groups` (in removal order), from a
    complete table: at each k, the full groups before the tie and the mean over the r-subsets of
    the tied group."""
    out = []
    for k in ks:
        before, acc = 0, 0
        res = None
        for g in groups:
            if before + len(g) <= k:
                for j in g:
                    acc |= 1 << j
                before += len(g)
                continue
            r = k - before
            if r == 0:
                res = value(acc)
            else:
                subs = [sum(1 << j for j in c) for c in combinations(g, r)]
                res = float(np.mean([value(acc | s) for s in subs]))
            break
        out.append(value(acc) if res is None else res)
    return out


class Curves:
    """A method's curves at one step: deletion and insertion (tie-averaged), their standard
    errors (0 where exact), the gap's least and largest value over the consistent orders, and
    whether the average is exact."""

    def __init__(self, deletion, insertion, se_del, se_ins, gap_min, gap_max, exact: bool):
        self.deletion, self.insertion = list(deletion), list(insertion)
        self.se_del, self.se_ins = list(se_del), list(se_ins)
        self.gap_min, self.gap_max, self.exact = gap_min, gap_max, exact


def masks_needed(groups: Sequence[Sequence[int]], ks: Sequence[int], complete: bool, n_samples: int,
                 rng: np.random.Generator) -> Tuple[set, List[List[int]]]:
    """The removal masks a method's curves need, and the orders they come from: none beyond the
    table where it is complete; else the prefixes (deletion) and reversed prefixes (insertion) of
    the tie rule's order where the row has no tie, or of `n_samples` sampled consistent orders."""
    if complete:
        return set(), []
    if all(len(g) == 1 for g in groups):
        orders = [[g[0] for g in groups]]
    elif n_consistent(groups) <= n_samples:
        orders = consistent_orders(groups)
    else:
        orders = sample_orders(groups, n_samples, rng)
    need = set()
    for o in orders:
        need |= set(prefix_masks(o, ks)) | set(prefix_masks(o[::-1], ks))
    return need, orders


def curves(groups: Sequence[Sequence[int]], ks: Sequence[int], m: int, value: Callable[[int], float],
           complete: bool, orders: Optional[List[List[int]]] = None,
           rng: Optional[np.random.Generator] = None) -> Curves:
    """The tie-averaged curves of a method whose row's groups (most relevant first) are `groups`.
    complete: the table holds every subset (exact average; the gap's range over every consistent
    order where there are at most ENUMERATE_MAX, else over ENUMERATE_MAX sampled ones); otherwise
    `orders` (from `masks_needed`) are averaged."""
    K = len(ks)
    if complete:
        dele = exact_mean_curve(groups, ks, value)
        ins = exact_mean_curve(list(reversed([list(g) for g in groups])), ks, value)
        if n_consistent(groups) <= ENUMERATE_MAX:
            pool = consistent_orders(groups)
        else:
            pool = sample_orders(groups, ENUMERATE_MAX, rng if rng is not None else np.random.default_rng(0))
        gaps = [area([value(x) for x in prefix_masks(o, ks)], ks, m)
                - area([value(x) for x in prefix_masks(o[::-1], ks)], ks, m) for o in pool]
        return Curves(dele, ins, [0.0] * K, [0.0] * K, min(gaps), max(gaps), True)
    if not orders:
        raise ValueError("an incomplete table needs the orders masks_needed gave")
    d = np.asarray([[value(x) for x in prefix_masks(o, ks)] for o in orders], dtype=np.float64)
    i = np.asarray([[value(x) for x in prefix_masks(o[::-1], ks)] for o in orders], dtype=np.float64)
    gaps = [area(a, ks, m) - area(b, ks, m) for a, b in zip(d, i)]
    n = len(orders)
    exact = n == n_consistent(groups)
    se = (lambda a: np.zeros(K) if exact or n < 2 else a.std(axis=0, ddof=1) / math.sqrt(n))
    return Curves(d.mean(axis=0), i.mean(axis=0), se(d), se(i), min(gaps), max(gaps), exact)


def random_curves(m: int, ks: Sequence[int], value: Callable[[int], float], complete: bool,
                  orders: Sequence[Sequence[int]]) -> Tuple[np.ndarray, np.ndarray, float, float]:
    """The random baseline: the mean deletion curve (exact, over every subset of each size, where
    the table is complete; else over `orders`), its spread and the mean and spread of the areas over
    `orders` (random orders of the m tokens)."""
    cs = np.asarray([[value(x) for x in prefix_masks(o, ks)] for o in orders], dtype=np.float64)
    ar = np.asarray([area(c, ks, m) for c in cs])
    if complete:
        mean = np.asarray([np.mean([value(sum(1 << j for j in c)) for c in combinations(range(m), k)])
                           for k in ks])
        return mean, cs.std(axis=0), area(mean, ks, m), float(ar.std())
    return cs.mean(axis=0), cs.std(axis=0), float(ar.mean()), float(ar.std())


# ---- Shapley values and agreement ---------------------------------------------------------------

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
