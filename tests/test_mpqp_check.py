"""The generic engine is never silently wrong: the partition's check of itself, the refusals of
problems it does not solve, and the optimal value / multipliers / active set at θ.

The ill-conditioned problem is PPOPT's positive semi-definite example (its tests'
``psd_qp_program``: 4 variables, 8 rows, θ in [0, 1000]²) made definite with eps·I, as a user
regularising it would; the engine's answers on it are wrong for several eps (measured), and
every time it must say so.
"""

import dataclasses
import warnings

import numpy as np
import pytest

import dipctl
from dipctl.mpqp import AccuracyWarning, check_partition
from dipctl.qp import QPSolver

A = np.array([[1, 1, 0, 0], [0, 0, 1, 1], [-1, 0, -1, 0], [0, -1, 0, -1], [-1, 0, 0, 0],
              [0, -1, 0, 0], [0, 0, -1, 0], [0, 0, 0, -1]], float)
B = np.array([350, 600, 0, 0, 0, 0, 0, 0], float)
C = 25.0 * np.ones(4)
S = np.array([[0, 0], [0, 0], [-1, 0], [0, -1], [0, 0], [0, 0], [0, 0], [0, 0]], float)
Q = 2.0 * np.diag([0.0, 162.0, 162.0, 126.0])


def psd(eps, **kw):
    return dipctl.solve_mpqp(Q + eps * np.eye(4), np.zeros((4, 2)), A, B, S, [0, 0],
                             [1000, 1000], C, tol=1e-6, **kw)


def test_singular_psd_and_mplp_are_refused_with_a_reason():
    with pytest.raises(ValueError, match="semi-definite but singular.*identity"):
        psd(0.0)
    with pytest.raises(ValueError, match="multi-parametric LP"):
        dipctl.solve_mpqp(np.zeros((4, 4)), np.zeros((4, 2)), A, B, S, [0, 0], [1000, 1000], C)
    with pytest.raises(ValueError, match="positive definite.*not convex"):
        dipctl.solve_mpqp(-np.eye(4), np.zeros((4, 2)), A, B, S, [0, 0], [1000, 1000], C)


@pytest.mark.parametrize("eps", [1e-6, 1e-7, 1e-9, 1e-12])
def test_ill_conditioned_problem_is_never_wrong_without_a_word(eps):
    # Where the engine's answer is wrong (checked here independently: the true feasible set
    # is θ1 + θ2 <= 950, and a located θ must get a z meeting every row), it warns.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        part = psd(eps)
    X = np.random.default_rng(1).uniform(0, 1000, (2000, 2))
    Z = part.evaluate(X)
    located = ~np.isnan(Z[:, 0])
    feasible = X.sum(axis=1) <= 950 - 1e-6
    viol = np.array([np.max(A @ z - B - S @ x) for z, x in zip(Z[located], X[located],
                                                                 strict=True)])
    wrong = int((viol > 1e-6 * 1000).sum()) + int((located & ~feasible).sum())
    coverage = (located & feasible).sum() / feasible.sum()
    said = [w for w in caught if issubclass(w.category, AccuracyWarning)]
    if wrong or coverage < 0.99:
        assert said, (eps, wrong, coverage)
        assert "cond(H)" in str(said[0].message)
    assert part.stats["check_failed"] > 0 or part.stats["coverage"] < 0.99 or not said


def test_a_well_posed_partition_checks_clean_and_a_broken_one_does_not():
    sc = dipctl.load_scenario("paper-case1")
    part = dipctl.solve_mpqp(*_study_problem(sc), tol=1e-9)
    good = check_partition(part)
    assert good["check_failed"] == 0 and good["coverage"] == 1.0
    assert part.stats["check_failed"] == 0 and part.stats["coverage"] == 1.0
    bad = dataclasses.replace(part, law_g=part.law_g + 0.5, _cache={})
    assert check_partition(bad)["check_failed"] > 0
    nan = dataclasses.replace(part, law_F=part.law_F * np.nan, _cache={})
    assert check_partition(nan)["check_failed"] == check_partition(nan)["check_points"]


def test_the_certificate_accepts_any_valid_multipliers_and_rejects_a_wrong_active_set():
    # min ½|z|² - θ(z1 + 0.1 z2) s.t. z1 <= 0, z2 <= 0 (and z1 + z2 <= w): for θ in [1, 2]
    # the optimum is z = 0. With w = 0 all three rows are active at that vertex, and the
    # least-norm multipliers of the three, (0.63, -0.27, 0.37) θ, are negative, though
    # λ = (1, 0.1, 0) θ is valid: the certificate must find a valid one (non-negative least
    # squares). With only z1 <= 0 called active no multiplier makes z = 0 stationary; with the
    # cost's second slope reversed (-θ(z1 - 0.1 z2)) only a negative multiplier of z2 <= 0 does.
    from dipctl.mpqp import Partition

    G = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    part = dipctl.solve_mpqp(np.eye(2), np.array([[-1.0], [-0.1]]), G, np.array([0, 0, 1.0]),
                             np.zeros((3, 1)), [1.0], [2.0], tol=1e-9)
    assert part.n_regions == 1 and part.active.tolist() == [[True, True, False]]
    assert part.stats["check_failed"] == 0
    d = part.to_arrays()
    d["W"] = np.zeros(3)
    d["active"] = np.ones((1, 3), dtype=bool)
    assert check_partition(Partition.from_arrays(d))["check_failed"] == 0
    d["active"] = np.array([[True, False, False]])
    wrong = check_partition(Partition.from_arrays(d))
    assert wrong["check_failed"] == wrong["check_points"] > 1000
    d["active"] = np.array([[True, True, False]])
    d["F"] = np.array([[-1.0], [0.1]])
    sign = check_partition(Partition.from_arrays(d))
    assert sign["check_failed"] == sign["check_points"] > 1000


def test_the_certificate_of_many_regions_at_once_fails_where_each_law_is_wrong():
    # Every region's law checked at once: a law made wrong in one region in three must fail at
    # exactly the points located there, and nowhere else.
    part = dipctl.solve_mpqp(*_study_problem(dipctl.load_scenario("paper-case1")), tol=1e-9)
    law_g = part.law_g.copy()
    law_g[::3] += 1e-3
    bad = dataclasses.replace(part, law_g=law_g, _cache={})
    X = np.random.default_rng(5).uniform(part.lower, part.upper, (3000, part.ntheta))
    idx = part.locate(X)
    from dipctl.mpqp.check import _certify

    ok = _certify(bad, idx, X, 1e-8)
    assert np.array_equal(ok, idx % 3 != 0) and 0 < ok.sum() < len(X)


def test_a_region_repeated_is_counted():
    # The engine keeps one region per active set; the check counts any repeat (here region 3
    # appended again, as the refinement's step once did).
    from dipctl.mpqp import Partition

    part = dipctl.solve_mpqp(*_study_problem(dipctl.load_scenario("paper-case1")), tol=1e-9)
    assert check_partition(part)["check_duplicates"] == 0
    assert part.stats["check_duplicates"] == 0
    d = part.to_arrays()
    lo, hi = d["offsets"][3], d["offsets"][4]
    d["A"] = np.vstack([d["A"], d["A"][lo:hi]])
    d["b"] = np.concatenate([d["b"], d["b"][lo:hi]])
    d["offsets"] = np.append(d["offsets"], d["offsets"][-1] + hi - lo)
    for key in ("law_F", "law_g", "active", "chebyshev_centre", "chebyshev_radius", "bbox"):
        d[key] = np.concatenate([d[key], d[key][3:4]])
    d["n_regions"] += 1
    twice = Partition.from_arrays(d)
    assert twice.n_regions == part.n_regions + 1
    assert check_partition(twice)["check_duplicates"] == 1


def _study_problem(sc):
    p = dipctl.mpc_problem(sc)
    return p.H, p.F, p.G, p.W, p.S, p.lower, p.upper, p.c


def test_value_multipliers_and_active_set_match_the_qp():
    sc = dipctl.load_scenario("paper-case1")
    H, F, G, W, Sx, lo, hi, c = _study_problem(sc)
    part = dipctl.solve_mpqp(H, F, G, W, Sx, lo, hi, c, tol=1e-9)
    solver = QPSolver(H, F, c, G, W, Sx)
    X = np.random.default_rng(4).uniform(lo, hi, (200, 6))
    vals, lams, acts = part.value(X), part.multipliers(X), part.active_set(X)
    assert vals.shape == (200,) and lams.shape == (200, G.shape[0]) and acts.shape == lams.shape
    for x, v, lam, act in zip(X, vals, lams, acts, strict=True):
        sol = solver.solve(x)
        z = sol.z
        ref = 0.5 * z @ H @ z + (F @ x + c) @ z
        assert v == pytest.approx(ref, rel=1e-9, abs=1e-6)
        np.testing.assert_allclose(lam, sol.multipliers, rtol=1e-6, atol=1e-6)
        assert np.array_equal(act, sol.multipliers > 1e-9) or not np.all(
            (sol.multipliers > 1e-6) | ((W + Sx @ x - G @ z) > 1e-6))
    assert isinstance(part.value(X[0]), float) and part.multipliers(X[0]).shape == (G.shape[0],)
    far = hi * 10
    assert np.isnan(part.value(far)) and np.isnan(part.multipliers(far)).all()
    assert not part.active_set(far).any()


def test_on_a_large_partition_the_infeasible_samples_checked_are_capped_not_skipped(monkeypatch):
    # A region widened to the whole box holds the infeasible parameters |θ| > 3a + w of
    # min ½z² s.t. θ - a <= z <= θ + a, 2(θ - a) - w <= z <= 2(θ + a) + w. On the large-partition
    # path (forced here) the check locates at least CHECK_INFEASIBLE_MIN of the infeasible
    # samples however many rows there are, and those expose the region.
    from dipctl.mpqp import Partition
    from dipctl.mpqp import check as check_module

    a, w = 0.25, 1e-3
    G = np.array([[-1.0], [-1.0], [1.0], [1.0]])
    W = np.array([a, 2 * a + w, a, 2 * a + w])
    S = np.array([[-1.0], [-2.0], [1.0], [2.0]])
    part = dipctl.solve_mpqp(np.eye(1), np.zeros((1, 1)), G, W, S, [-1.0], [1.0], tol=1e-9)
    d = part.to_arrays()
    d["A"] = np.vstack([[[1.0]], [[-1.0]], d["A"][d["offsets"][1]:]])
    d["b"] = np.concatenate([[1.0, 1.0], d["b"][d["offsets"][1]:]])
    d["offsets"] = np.concatenate([[0], d["offsets"][1:] - d["offsets"][1] + 2])
    wide = Partition.from_arrays(d)
    monkeypatch.setattr(check_module, "_LOCATE_ALL_ENTRIES", 0)  # the large-partition path
    monkeypatch.setattr(check_module, "_INFEASIBLE_ROWS", 0)  # as if it had millions of rows
    assert check_partition(wide)["check_failed"] >= 10  # (~25 infeasible samples located)
    assert check_partition(part)["check_failed"] == 0
    monkeypatch.setattr(check_module, "CHECK_INFEASIBLE_MIN", 0)  # none located: not caught
    assert check_partition(wide)["check_failed"] == 0
