"""The test that proves a candidate thin with no LP (dipctl.mpqp.kernels._thin_at, through
dipctl.mpqp.candidate._thin_without_lp) against HiGHS's Chebyshev radius, and the partition
with it against the partition without it (the same, bit for bit)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog

from dipctl.mpqp import candidate, critical_region, kernels, solve_mpqp
from dipctl.mpqp.lp import _Counter
from tests.cases import assert_same_partition
from tests.test_mpqp import study_problem

FLOOR = candidate._POINT_FLOOR


def _radius(R, r, n):
    """The Chebyshev radius of {R θ ≤ r} ∩ [-1, 1]ⁿ (unit rows, every row kept), negative when
    empty (the smallest uniform relaxation), by HiGHS with tight tolerances."""
    A = np.vstack([np.hstack([R, np.ones((len(r), 1))]),
                   np.hstack([np.eye(n), np.ones((n, 1))]),
                   np.hstack([-np.eye(n), np.ones((n, 1))])])
    b = np.concatenate([r, np.ones(2 * n)])
    cost = np.zeros(n + 1)
    cost[-1] = -1.0
    res = linprog(cost, A_ub=A, b_ub=b, bounds=[(None, None)] * n + [(None, 1.0)],
                  method="highs", options={"primal_feasibility_tolerance": 1e-10,
                                           "dual_feasibility_tolerance": 1e-10})
    assert res.status == 0
    return -res.fun


def _sliver(rng, n, width, tilt):
    """A slab between two nearly opposite unit rows (the second tilted by ``tilt``) of
    ``width`` (negative: the two rows are inconsistent) across the box, cut by random rows,
    and a point: on the slab's mid-plane, moved off it by up to the width."""
    a = rng.standard_normal(n)
    a /= np.linalg.norm(a)
    a2 = -a + tilt * rng.standard_normal(n)
    a2 /= np.linalg.norm(a2)
    off = rng.uniform(-0.3, 0.3)
    cut = rng.standard_normal((12, n))
    cut /= np.linalg.norm(cut, axis=1)[:, None]
    R = np.vstack([a, a2, cut])
    r = np.concatenate([[off + width / 2, -off + width / 2], rng.uniform(0.3, 1.2, 12)])
    order = rng.permutation(len(r))
    x = rng.uniform(-0.6, 0.6, n)
    x += (off - a @ x) * a + rng.uniform(-1, 1) * abs(width) * a
    return R[order], r[order], x


@pytest.mark.parametrize("n", [3, 6])
def test_thin_at_proves_only_what_the_radius_lp_says(n):
    rng = np.random.default_rng(n)
    tol = 1e-3
    proved = thin_inside = 0
    for _ in range(400):
        width = rng.choice([rng.uniform(-3e-5, 0.0), rng.uniform(0.0, 2.2e-3),
                            rng.uniform(2e-3, 0.05)])
        tilt = rng.choice([0.0, 1e-5, 1e-3, 3e-2])
        R, r, x = _sliver(rng, n, width, tilt)
        rad = _radius(R, r, n)
        ok = kernels._thin_at(R, r, x, tol, FLOOR)
        if ok:
            proved += 1
            assert FLOOR - 1e-9 <= rad < tol  # never kept by mistake, never empty
        slack = min(np.min(r - R @ x), np.min(1 - np.abs(x)))
        if 0.0 <= rad < 0.8 * tol and slack >= FLOOR and tilt <= 1e-5:
            thin_inside += 1
            assert ok  # a thin slab, a point in it: proved (the pair search is complete)
    assert proved > 15 and thin_inside > 10
    # A NaN point proves nothing (a comparison with NaN is false).
    assert not kernels._thin_at(R, r, np.full(n, np.nan), tol, FLOOR)


def test_the_least_distance_point_proves_slivers_and_declines_the_rest():
    rng = np.random.default_rng(11)
    n, tol = 6, 1e-3
    counter = _Counter()
    critical_region._start_kernels()
    verdicts = []
    for _ in range(200):
        width = rng.choice([rng.uniform(-3e-5, -2e-5), rng.uniform(1e-5, 1.5e-3),
                            rng.uniform(0.01, 0.05)])
        R, r, _x = _sliver(rng, n, width, 1e-6)
        ok = candidate._thin_without_lp(R, r, n, tol, counter)
        rad = _radius(R, r, n)
        verdicts.append((ok, rad))
        if ok:
            assert FLOOR - 1e-9 <= rad < tol
    thin = [ok for ok, rad in verdicts if 0.0 <= rad < 0.8 * tol]
    assert len(thin) > 30 and np.mean(thin) > 0.8  # most slivers: no LP
    assert not any(ok for ok, rad in verdicts if rad < 2 * FLOOR or rad >= tol)


def test_the_partition_is_the_same_without_the_thin_test(monkeypatch):
    # The study's problem with the cart bound on 10 steps at tol 1e-3: slivers, most of the
    # candidates thin. The test only spares LPs: the same regions, bit for bit, and the same
    # thin and empty counts, with far fewer LPs.
    H, F, G, W, S, lo, hi = study_problem(Nu=3, cart_steps=10)
    monkeypatch.setattr(critical_region, "_STARTED", {"kernels": None, "formed": 0})
    monkeypatch.setattr(critical_region, "_NUMPY_FIRST", 0)  # (the kernels at once)
    calls = []
    real = kernels._thin_at
    monkeypatch.setattr(kernels, "_thin_at", lambda *a: calls.append(real(*a)) or calls[-1])
    fast = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3, workers=1)
    monkeypatch.setattr(candidate, "_THIN_TEST_MIN_TOL", np.inf)
    slow = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3, workers=1)
    assert fast.n_regions > 50
    assert_same_partition(fast, slow)
    for key in ("thin", "empty", "candidates"):
        assert fast.stats[key] == slow.stats[key], key
    assert sum(calls) > 0.2 * fast.stats["thin"]  # (a third here; 87 % on both-constraints)
    assert fast.stats["lps"] < slow.stats["lps"] - sum(calls) // 2
