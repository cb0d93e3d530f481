"""The study's statistics, written apart from the inspector's (src/analysis/stats.rs) and drawing
the same numbers: means with percentile-bootstrap 95% intervals over episodes (SplitMix64, the
index of a draw floor(u * n) with u = (x >> 11) * 2^-53, the interval between the 2.5% and 97.5%
quantiles of the resample means, linear between ranks), Kendall's tau-b. Pure Python and NumPy."""

from __future__ import annotations

import math
from typing import List, Sequence, Tuple

_M = (1 << 64) - 1
RESAMPLES = 2000


class SplitMix64:
    def __init__(self, seed: int):
        self.s = seed & _M

    def next_u64(self) -> int:
        self.s = (self.s + 0x9E3779B97F4A7C15) & _M
        z = self.s
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M
        return z ^ (z >> 31)

    def unit(self) -> float:
        return (self.next_u64() >> 11) * (1.0 / (1 << 53))

    def below(self, n: int) -> int:
        return min(int(self.unit() * n), n - 1)


def finite(xs: Sequence[float]) -> List[float]:
    return [float(x) for x in xs if math.isfinite(float(x))]


def mean(xs: Sequence[float]) -> float:
    v = finite(xs)
    if not v:
        return float("nan")
    s = 0.0
    for x in v:
        s += x
    return s / len(v)


def quantile_sorted(v: Sequence[float], q: float) -> float:
    if not v:
        return float("nan")
    pos = min(max(q, 0.0), 1.0) * (len(v) - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, len(v) - 1)
    return v[lo] + (v[hi] - v[lo]) * (pos - lo)


_INDEX_CACHE: dict = {}


def draws(seed: int, count: int, n: int):
    """The first `count` draws of SplitMix64(seed) as indices in 0..n, at once: its state is a
    counter (seed + i * 0x9E3779B97F4A7C15), so every output is a function of i alone."""
    import numpy as np

    key = (seed, count, n)
    if key not in _INDEX_CACHE:
        with np.errstate(over="ignore"):
            i = np.arange(1, count + 1, dtype=np.uint64)
            z = np.uint64(seed & _M) + i * np.uint64(0x9E3779B97F4A7C15)
            z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            z = z ^ (z >> np.uint64(31))
        u = (z >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))
        _INDEX_CACHE[key] = np.minimum((u * n).astype(np.int64), n - 1)
    return _INDEX_CACHE[key]


def bootstrap_mean(xs: Sequence[float], resamples: int = RESAMPLES, level: float = 0.95,
                   seed: int = 0) -> Tuple[float, float, float, int]:
    """(mean, lo, hi, n) over the finite values; one value: (x, x, x, 1). The resamples are the
    draws of SplitMix64(seed) in order, n per resample (what src/analysis/stats.rs draws)."""
    import numpy as np

    v = finite(xs)
    n = len(v)
    m = mean(v)
    if n < 2 or resamples == 0:
        return m, m, m, n
    idx = draws(seed, resamples * n, n).reshape(resamples, n)
    # Summed left to right, as the inspector sums (cumsum is sequential).
    means = np.sort(np.cumsum(np.asarray(v, dtype=np.float64)[idx], axis=1)[:, -1] / n).tolist()
    a = (1.0 - level) / 2.0
    return m, quantile_sorted(means, a), quantile_sorted(means, 1.0 - a), n


def kendall_tau_b(a: Sequence[float], b: Sequence[float]) -> float:
    """Kendall's tau-b over the pairs where both sides are finite; NaN where undefined."""
    idx = [i for i in range(min(len(a), len(b))) if math.isfinite(a[i]) and math.isfinite(b[i])]
    conc = disc = ta = tb = 0
    for p, i in enumerate(idx):
        for j in idx[p + 1:]:
            da, db = a[i] - a[j], b[i] - b[j]
            if da == 0 and db == 0:
                ta += 1
                tb += 1
            elif da == 0:
                ta += 1
            elif db == 0:
                tb += 1
            elif (da > 0) == (db > 0):
                conc += 1
            else:
                disc += 1
    n0 = len(idx) * (len(idx) - 1) // 2
    den = math.sqrt((n0 - ta) * (n0 - tb))
    return (conc - disc) / den if den > 0 and n0 > 0 else float("nan")
