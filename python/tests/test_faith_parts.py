"""The faithfulness evaluation's parts alone: tie-averaged curves against enumeration, sampled
ones within their error, the measures' factors, and the study's statistics against the
inspector's (src/analysis/stats.rs draws the same numbers: the reference values here are its)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from attnscope_recorder.faith import curves as cv
from attnscope_recorder.faith import measures as ms
from attnscope_recorder.faith import stats


def _value(seed=0, m=5):
    rng = np.random.default_rng(seed)
    table = rng.random(1 << m)
    table[0] = 0.0
    return lambda mask: float(table[mask])


def test_exact_tie_average_equals_every_consistent_order():
    m = 5
    v = _value(1, m)
    scores = [0.3, 0.0, 0.3, 0.0, 0.0]                 # groups: {0, 2} then {1, 3, 4}
    groups = cv.tie_groups(scores)
    assert groups == [[0, 2], [1, 3, 4]] and cv.tied(scores) == 5 and cv.n_consistent(groups) == 12
    ks = list(range(m + 1))
    orders = cv.consistent_orders(groups)
    assert len(orders) == 12 and len({tuple(o) for o in orders}) == 12
    want_d = np.mean([[v(x) for x in cv.prefix_masks(o, ks)] for o in orders], axis=0)
    want_i = np.mean([[v(x) for x in cv.prefix_masks(o[::-1], ks)] for o in orders], axis=0)
    c = cv.curves(groups, ks, m, v, complete=True)
    np.testing.assert_allclose(c.deletion, want_d, rtol=1e-12)
    np.testing.assert_allclose(c.insertion, want_i, rtol=1e-12)
    gaps = [cv.area([v(x) for x in cv.prefix_masks(o, ks)], ks, m) - cv.area([v(x) for x in cv.prefix_masks(o[::-1], ks)], ks, m)
            for o in orders]
    assert c.gap_min == pytest.approx(min(gaps)) and c.gap_max == pytest.approx(max(gaps)) and c.exact
    # No tie: the one order, exactly.
    c1 = cv.curves(cv.tie_groups([0.5, 0.1, 0.4, 0.2, 0.3]), ks, m, v, complete=True)
    o = cv.order_of([0.5, 0.1, 0.4, 0.2, 0.3])
    np.testing.assert_allclose(c1.deletion, [v(x) for x in cv.prefix_masks(o, ks)])
    assert c1.gap_min == c1.gap_max


def test_sampled_tie_average_is_within_its_standard_error():
    m = 8
    v = _value(2, m)
    scores = [1.0] + [0.0] * 7                        # 7 tied: 5040 orders
    groups = cv.tie_groups(scores)
    ks = list(range(m + 1))
    exact = cv.curves(groups, ks, m, v, complete=True)
    rng = np.random.default_rng(0)
    need, orders = cv.masks_needed(groups, ks, False, 64, rng)
    assert len(orders) == 64 and all(o[0] == 0 for o in orders)
    s = cv.curves(groups, ks, m, v, complete=False, orders=orders)
    assert not s.exact and max(s.se_del) > 0
    assert np.all(np.abs(np.asarray(s.deletion) - exact.deletion) <= 4 * np.asarray(s.se_del) + 1e-12)
    # Few enough orders are enumerated, exactly.
    g2 = cv.tie_groups([1.0, 0.0, 0.0, 0.5])
    _, o2 = cv.masks_needed(g2, list(range(5)), False, 64, rng)
    assert len(o2) == 2


def test_random_baseline_mean_is_exact_on_a_complete_table():
    m = 4
    v = _value(3, m)
    ks = list(range(m + 1))
    orders = [list(p) for p in itertools.permutations(range(m))]
    mean, _, am, _ = cv.random_curves(m, ks, v, True, orders[:3])
    want = np.mean([[v(x) for x in cv.prefix_masks(o, ks)] for o in orders], axis=0)
    np.testing.assert_allclose(mean, want, rtol=1e-12)
    assert am == pytest.approx(cv.area(want, ks, m))


def test_measure_factors():
    y0 = np.array([1.0, -3.0, 0.0, 2.0])
    a0 = np.array([[1.0, 0.0], [0.0, 2.0], [0.0, 0.0], [3.0, 4.0]])
    sel = [0, 1, 3]
    f, s = ms.factors("target_relative", y0, a0, sel)
    np.testing.assert_allclose(f, [1.0, 1 / 3, 1.0, 0.5]) and math.isnan(s)
    f, s = ms.factors("action_spread", y0, a0, sel)
    v = a0[sel]
    sd = math.sqrt(((v - v.mean(0)) ** 2).sum(1).mean())
    assert s == pytest.approx(sd) and np.allclose(f, 1 / sd)
    f, s = ms.factors("target_spread", np.array([2.0, 2.0]), a0[:2], [0, 1])
    assert s == 0.0 and np.allclose(f, 1.0)             # a constant target: not scaled


def test_stats_twin_of_the_inspector():
    r = stats.SplitMix64(0)
    assert r.next_u64() == 0xE220A8397B1DCDAF
    r = stats.SplitMix64(1234567)
    assert [r.next_u64() for _ in range(3)] == [6457827717110365317, 3203168211198807973, 9817491932198370423]
    assert stats.kendall_tau_b([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(4 / 6)
    assert stats.kendall_tau_b([1, 1, 2], [1, 2, 3]) == pytest.approx(2 / math.sqrt(6))
    assert math.isnan(stats.kendall_tau_b([1, 1], [1, 2]))
    m, lo, hi, n = stats.bootstrap_mean([float(i % 7) for i in range(40)], 2000, 0.95, 1)
    assert lo < m < hi and n == 40
    assert stats.bootstrap_mean([2.5])[:3] == (2.5, 2.5, 2.5)
