"""Tests of a kept region's clean-up (dipctl.mpqp.cleanup): redundant rows removed, facets
kept, exits on their facets, against HiGHS LPs row by row (an independent reference)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog

from dipctl.mpqp.cleanup import _minimal_rows, _pair_redundant
from dipctl.mpqp.lp import _Counter, _region_radius


def _polytope(seed, n=4, k=40):
    """Unit rows R θ ≤ r around the origin, with redundant rows of the three kinds the
    clean-up meets: loose ones, near-parallel copies shifted outwards (the next step's cart
    bound beside this step's) and positive combinations of two rows, shifted outwards."""
    rng = np.random.default_rng(seed)
    R = rng.standard_normal((k, n))
    R /= np.linalg.norm(R, axis=1)[:, None]
    r = rng.uniform(0.05, 0.6, k)
    near = R[:8] + 1e-3 * rng.standard_normal((8, n))
    nn = np.linalg.norm(near, axis=1)
    comb = R[8:14] + R[14:20]
    nc = np.linalg.norm(comb, axis=1)
    R = np.vstack([R, near / nn[:, None], comb / nc[:, None], np.eye(n)])
    r = np.concatenate([r, (r[:8] + 0.01) / nn, (r[8:14] + r[14:20] + 0.01) / nc,
                        np.full(n, 5.0)])
    order = rng.permutation(len(r))
    return R[order], r[order]


def _lp_max(R, r, i, n):
    """max R_i θ over the other rows and the box [-1, 1]ⁿ, by HiGHS."""
    others = np.delete(np.arange(len(r)), i)
    res = linprog(-R[i], A_ub=R[others], b_ub=r[others], bounds=[(-1.0, 1.0)] * n,
                  method="highs", options={"primal_feasibility_tolerance": 1e-10,
                                           "dual_feasibility_tolerance": 1e-10})
    assert res.status == 0
    return -res.fun


@pytest.mark.parametrize("minrep", ["daqp", "all redundant", "random", "few rows: LPs only"])
@pytest.mark.parametrize("seed", range(4))
def test_facets_kept_redundant_rows_dropped(seed, minrep, monkeypatch):
    # daqp.minrep only saves LPs: whatever it answers (here also a minrep that calls every row
    # redundant, or answers at random), the LPs behind it keep every facet.
    import daqp

    import dipctl.mpqp.cleanup as cleanup

    if minrep.startswith("few"):
        monkeypatch.setattr(cleanup, "_FEW_UNDECIDED", 10 ** 6)  # one LP for every row
    else:
        monkeypatch.setattr(cleanup, "_FEW_UNDECIDED", 0)  # minrep first
    if minrep not in ("daqp", "few rows: LPs only"):
        rng = np.random.default_rng(seed)
        monkeypatch.setattr(daqp, "minrep", lambda A, b: (
            np.ones(len(b), dtype=np.intc) if minrep == "all redundant"
            else rng.integers(0, 2, len(b)).astype(np.intc)))
    n = 4
    R, r = _polytope(seed, n)
    counter = _Counter()
    ball = _region_radius(R, r, n, counter)
    rays = np.random.default_rng(12345).standard_normal((16 * n, n))
    Rm, rm, src, cc, rad, bbox, (pt, dr, reach) = _minimal_rows(R, r, n, counter, rays, ball)
    kept = set(src[src >= 0].tolist())
    depth = np.array([_lp_max(R, r, i, n) - r[i] for i in range(len(r))])
    facets = set(np.flatnonzero(depth > 1e-7).tolist())
    assert facets <= kept  # no facet dropped
    assert all(depth[i] <= 1e-6 for i in set(range(len(r))) - kept)  # dropped: redundant
    if minrep in ("daqp", "few rows: LPs only"):
        # (a slightly redundant row may stay; a wrong minrep only costs redundant rows kept)
        assert len(kept - facets) <= 2
    assert len(facets) < len(r) - 10  # the polytope has redundant rows to drop
    # Exits with a reach lie on their facet, inside every other kept row, and the step of
    # `reach` along the direction stays inside them too.
    for q in np.flatnonzero((src >= 0) & (reach > 0)):
        assert Rm[q] @ pt[q] == pytest.approx(rm[q], abs=1e-9)
        assert Rm[q] @ dr[q] == pytest.approx(1.0, abs=1e-9)
        others = np.delete(np.arange(len(rm)), q)
        for x in (pt[q], pt[q] + 0.999 * reach[q] * dr[q]):
            assert np.all(Rm[others] @ x <= rm[others] + 1e-9)
    assert np.all(bbox[0] <= cc) and np.all(cc <= bbox[1])


def test_pair_redundant_proves_only_implied_rows():
    # A = the next step's bound: nearly parallel to B's row and further out (implied on the
    # box [-1, 1]²), or further in (not implied): only the first is proved.
    B = np.array([[1.0, 0.0]])
    b = np.array([0.5])
    a_dir = np.array([1.0, 0.01]) / np.hypot(1.0, 0.01)
    A = np.vstack([a_dir, a_dir])
    a = np.array([0.52, 0.48])
    bb_c, bb_h = np.zeros(2), np.ones(2)
    assert _pair_redundant(A, a, B, b, bb_c, bb_h).tolist() == [True, False]
    # Within the bound's slack (1e-6) nothing is proved: 0.5 + 0.01 / |a_dir| is the true max.
    edge = (0.5 + 0.01) / np.hypot(1.0, 0.01)
    assert not _pair_redundant(A[:1], np.array([edge]), B, b, bb_c, bb_h)[0]
    assert _pair_redundant(A[:1], np.array([edge + 2e-6]), B, b, bb_c, bb_h)[0]


@pytest.mark.parametrize("branch", ["few rows: LPs only", "minrep first"])
def test_a_shallow_facet_survives_an_lp_that_stops_short(branch, monkeypatch):
    # daqp's LP maximum can stop ~2e-6 short of the true one on thin slabs, more than the
    # slop a drop needs (1e-6). A facet that shaves only 2e-7 off a corner, whose LP
    # (simulated here 2.5e-6 short) says "redundant", must still be kept: a maximum that near
    # the threshold is re-solved by HiGHS. With the re-solve switched off, the same LP drops
    # it (so this test sees the difference).
    import daqp

    import dipctl.mpqp.cleanup as cleanup
    from dipctl.mpqp.lp import _RowsLP

    monkeypatch.setattr(cleanup, "_FEW_UNDECIDED", 10 ** 6 if branch.startswith("few") else 0)
    # (minrep calling every row redundant: each then goes to the LP)
    monkeypatch.setattr(daqp, "minrep", lambda A, b: np.ones(len(b), dtype=np.intc))
    real = _RowsLP.minimise

    def short(self, f):
        x, ok = real(self, f)
        return x + 2.5e-6 * f, ok  # (f = -R_i, a unit row: R_i x falls by 2.5e-6)

    monkeypatch.setattr(_RowsLP, "minimise", short)
    n = 2
    a, s = 1e-2, 2e-5  # (B cuts the corner (0.5, 1) of x <= 0.5 by a * s = 2e-7)
    rows = [[1.0, 0.0], [1.0, a]]
    rhs = [0.5, 0.5 + a * (1.0 - s)]
    rng = np.random.default_rng(0)
    for _ in range(20):  # (loose rows, so that minrep's branch has rows to decide)
        d = rng.standard_normal(2)
        d /= np.linalg.norm(d)
        rows.append(d)
        rhs.append(3.0 + rng.uniform(0.0, 0.1))
    R = np.array(rows)
    norms = np.linalg.norm(R, axis=1)
    R, r = R / norms[:, None], np.array(rhs) / norms
    assert _lp_max(R, r, 1, n) - r[1] > 1e-7  # (B is a facet)
    counter = _Counter()
    ball = _region_radius(R, r, n, counter)
    rays = np.array([[1.0, 0.0], [0.0, -1.0], [-1.0, 0.0]])  # (none hits B first)
    kept = _minimal_rows(R, r, n, counter, rays, ball)[2]
    assert 0 in kept and 1 in kept
    monkeypatch.setattr(cleanup, "_LP_FUZZ", 0.0)  # (no re-solve: the short LP decides)
    kept = _minimal_rows(R, r, n, counter, rays, ball)[2]
    assert 0 in kept and 1 not in kept


def test_the_bounding_box_holds_the_region_when_its_lps_stop_short(monkeypatch):
    # The bounding box decides rows with no LP (a row that holds on all of it is dropped), so
    # it must contain the region even when daqp's LPs stop short of their optimum (~2e-6 on
    # thin slabs; simulated here 2e-6 short): it is padded by that shortfall.
    import daqp

    import dipctl.mpqp.cleanup as cleanup

    real = daqp.solve

    def short(H, f, *args, **kw):
        x, fval, flag, info = real(H, f, *args, **kw)
        return x + 2e-6 * np.asarray(f), fval, flag, info  # (f·x 2e-6 above the minimum)

    monkeypatch.setattr(cleanup.daqp, "solve", short)
    for seed in range(4):
        n = 4
        R, r = _polytope(seed, n)
        box = cleanup._bbox(np.vstack([R, np.eye(n), -np.eye(n)]),
                            np.concatenate([r, np.ones(2 * n)]), n, _Counter())
        for j in range(n):
            e = np.zeros(n)
            e[j] = 1.0
            lo = linprog(e, A_ub=R, b_ub=r, bounds=[(-1.0, 1.0)] * n, method="highs").fun
            hi = -linprog(-e, A_ub=R, b_ub=r, bounds=[(-1.0, 1.0)] * n, method="highs").fun
            assert box[0, j] <= lo and hi <= box[1, j]


def test_the_lps_multipliers_bound_its_minimum_from_below():
    # Weak duality with daqp's multipliers: never above the true minimum (HiGHS), which a
    # drop rests on, and tight to rounding; none without a solve of the workspace.
    from dipctl.mpqp.cleanup import _BOX_ROWS
    from dipctl.mpqp.lp import _highs_min, _RowsLP

    rng = np.random.default_rng(1)
    n = 6
    gaps = []
    for _ in range(40):
        R = rng.standard_normal((80, n))
        R /= np.linalg.norm(R, axis=1, keepdims=True)
        R, r = np.vstack([R, _BOX_ROWS[n]]), np.concatenate([rng.uniform(0.05, 1.0, 80),
                                                             np.ones(2 * n)])
        lp = _RowsLP(R, r, n, _Counter(), warm=True)
        assert lp.dual_bound(R[0]) is None
        for _ in range(5):
            f = rng.standard_normal(n)
            lp.minimise(f)
            true = f @ _highs_min(R, r, f)
            gaps.append(true - lp.dual_bound(f))
            # (any multipliers give a bound, however far from the LP's: smaller ones, and
            # negative ones, which count as 0: then it is the box's, -‖f‖₁)
            lam = lp.lam.copy()
            lp.lam = lam * rng.uniform(0.3, 1.0, len(lam))
            assert lp.dual_bound(f) <= true + 1e-12
            lp.lam = -np.ones(len(lam))
            assert lp.dual_bound(f) == -np.abs(f).sum()
    assert min(gaps) >= -1e-12 and max(gaps) < 1e-9
    assert _RowsLP(R, r, n, _Counter()).dual_bound(f) is None  # (no workspace: no multipliers)


@pytest.mark.parametrize("dual", [True, False])
def test_a_row_redundant_by_little_more_than_the_slop_is_proved_by_the_multipliers(dual,
                                                                                  monkeypatch):
    # A row whose maximum is 2e-6 below its right-hand side (redundant by more than the slop,
    # 1e-6, but within the LP's shortfall, 3e-6, of the threshold) is dropped: the LP's
    # multipliers prove it with no accurate re-solve, or, without them, HiGHS does.
    import daqp

    import dipctl.mpqp.cleanup as cleanup
    from dipctl.mpqp.lp import _RowsLP

    monkeypatch.setattr(cleanup, "_FEW_UNDECIDED", 0)  # (minrep first: the warm workspace)
    # (minrep calling row 1 redundant, and the facet x <= 0.5 and the box not: the rows left
    # after the box test are those, in that order)
    monkeypatch.setattr(daqp, "minrep", lambda A, b: np.array([0, 1] + [0] * (len(b) - 2),
                                                              dtype=np.intc))
    resolved = []
    real_accurate = _RowsLP.accurate_min
    monkeypatch.setattr(_RowsLP, "accurate_min",
                        lambda self, f: resolved.append(f) or real_accurate(self, f))
    if not dual:
        monkeypatch.setattr(_RowsLP, "dual_bound", lambda self, f: None)
    n = 2
    rows = [[1.0, 0.0], [1.0, 1.0]]  # (not nearly parallel: the pair test does not try it)
    rhs = [0.5, 1.5 + 2e-6 * np.sqrt(2.0)]  # (max of row 1: at (0.5, 1))
    rng = np.random.default_rng(0)
    for _ in range(20):
        d = rng.standard_normal(2)
        rows.append(d / np.linalg.norm(d))
        rhs.append(3.0 + rng.uniform(0.0, 0.1))
    R = np.array(rows)
    norms = np.linalg.norm(R, axis=1)
    R, r = R / norms[:, None], np.array(rhs) / norms
    assert 1e-6 < r[1] - _lp_max(R, r, 1, n) < 3e-6
    counter = _Counter()
    kept = _minimal_rows(R, r, n, counter, np.array([[-1.0, 0.0]]),
                         _region_radius(R, r, n, counter))[2]
    assert 0 in kept and 1 not in kept
    assert bool(resolved) != dual
