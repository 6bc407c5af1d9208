"""Tests of the mpQP region engine (dipctl.mpqp, dipctl.regions).

The reference for every comparison is an accurate online solve: daqp (dual active set, tight
primal tolerance) on the least-distance form of the QP, written here independently of the
engine, with z recovered from daqp's active set by a null-space KKT solve; its KKT residuals are
checked. Feasibility of a parameter is decided by the same solve.
"""

from __future__ import annotations

import warnings

import daqp
import numpy as np
import pytest
import scipy.linalg as sla

from dipctl import mpqp
from dipctl.mpqp import BuildLimitError, Partition, solve_mpqp
from dipctl.regions import SearchTree, locate_all

# ----------------------------------------------------------------------------------------------
# Reference solver and checks
# ----------------------------------------------------------------------------------------------


def _nullspace_z(H, F, G, W, S, c, rows, th):
    k = len(rows)
    if k == 0:
        return -np.linalg.solve(H, F @ th + c)
    GA = G[rows]
    Q, R = np.linalg.qr(GA.T, mode="complete")
    Y, N = Q[:, :k], Q[:, k:]
    zY = Y @ np.linalg.solve(R[:k, :k].T, W[rows] + S[rows] @ th)
    if k == H.shape[0]:
        return zY
    return zY - N @ np.linalg.solve(N.T @ H @ N, N.T @ (H @ zY + F @ th + c))


def reference(H, F, G, W, S, c, thetas):
    """Accurate QP solves: (z (n, nz) with NaN rows where infeasible, active sets, max KKT)."""
    L = np.linalg.cholesky(H)
    Mi = sla.solve_triangular(L, G.T, lower=True).T
    nr = np.linalg.norm(Mi, axis=1)
    nr[nr == 0] = 1.0
    nz = H.shape[0]
    zs, acts, kkt = [], [], 0.0
    for th in np.atleast_2d(thetas):
        q = F @ th + c
        Lq = sla.solve_triangular(L, q, lower=True)
        bb = W + S @ th + Mi @ Lq
        x, _, flag, info = daqp.solve(
            np.eye(nz),
            np.zeros(nz),
            Mi / nr[:, None],
            bb / nr,
            np.full(len(bb), -1e30),
            np.zeros(len(bb), dtype=np.int32),
            primal_tol=1e-12,
        )
        if flag != 1:
            zs.append(np.full(nz, np.nan))
            acts.append(None)
            continue
        lam = np.asarray(info["lam"]) / nr
        act = np.flatnonzero(lam > 0)
        z = _nullspace_z(H, F, G, W, S, c, act, th)
        # KKT residuals, relative to the size of the terms.
        stat = H @ z + q + G.T @ lam
        scale = 1.0 + np.abs(H @ z).max() + np.abs(q).max()
        prim = np.max(G @ z - W - S @ th, initial=-np.inf)
        kkt = max(kkt, np.abs(stat).max() / scale, prim / (1.0 + np.abs(W).max()))
        zs.append(z)
        acts.append((act, lam))
    return np.array(zs), acts, kkt


def check_partition(part, n=1500, seed=0, err_tol=1e-6):
    """Explicit vs reference at random points; exactly one region at every feasible point."""
    rng = np.random.default_rng(seed)
    th = rng.uniform(part.lower, part.upper, size=(n, part.ntheta))
    zr, acts, kkt = reference(part.H, part.F, part.G, part.W, part.S, part.c, th)
    assert kkt < 1e-7, f"reference KKT residual {kkt}"
    feas = ~np.isnan(zr[:, 0])
    idx = part.locate(th)
    # Every feasible sample in a region, no infeasible sample in one.
    assert np.all(idx[feas] >= 0), f"{np.sum(idx[feas] < 0)} feasible points in no region"
    assert np.all(idx[~feas] == -1), "infeasible point located in a region"
    # Exactly one region (counting with the tolerance, points away from boundaries).
    slack = part.b[:, None] - part.A @ th.T
    worst = np.minimum.reduceat(slack, part.offsets[:-1], axis=0)
    deep = (worst > 1e-5).sum(axis=0)
    assert np.all(deep[feas] <= 1), "a point lies deep inside two regions"
    count = (worst >= -part.tol).sum(axis=0)
    if part.n_regions >= 2:
        # not near a second region (nearer than tol counts as in it)
        interior = feas & (np.sort(worst, axis=0)[-2] < -max(1e-5, part.tol))
        assert np.all(count[interior] == 1)
    ze = part.evaluate(th)
    err = np.nanmax(np.abs(ze[feas] - zr[feas])) if feas.any() else 0.0
    assert err < err_tol, f"max |z_explicit - z_QP| = {err}"
    # Active sets agree where the reference's is unambiguous (all multipliers clearly positive,
    # all inactive constraints clearly slack).
    agree = 0
    for k in np.flatnonzero(feas):
        act, lam = acts[k]
        sl = part.W + part.S @ th[k] - part.G @ zr[k]
        clear_act = np.all(lam[act] > 1e-6)
        inact = np.setdiff1d(np.arange(part.G.shape[0]), act)
        clear_slack = np.all(sl[inact] > 1e-6)
        if clear_act and clear_slack:
            assert set(np.flatnonzero(part.active[idx[k]])) == set(act)
            agree += 1
    return dict(err=err, feasible=int(feas.sum()), agree=agree)


def check_continuity(part, n_pairs=150, seed=1):
    """The law is continuous: at points on a facet shared by two regions both laws agree."""
    rng = np.random.default_rng(seed)
    worst = 0.0
    for _ in range(n_pairs):
        a, b = rng.uniform(part.lower, part.upper, size=(2, part.ntheta))
        ia, ib = part.locate(np.vstack([a, b]))
        if ia < 0 or ib < 0 or ia == ib:
            continue
        # Bisect to the exact boundary of region ia (slack ≥ 0, no tolerance).
        Ai = part.A[part.offsets[ia] : part.offsets[ia + 1]]
        bi = part.b[part.offsets[ia] : part.offsets[ia + 1]]
        lo, hi = 0.0, 1.0
        for _ in range(45):
            mid = 0.5 * (lo + hi)
            if np.min(bi - Ai @ (a + mid * (b - a))) >= 0:
                lo = mid
            else:
                hi = mid
        p = a + lo * (b - a)
        j = part.locate(a + hi * (b - a))
        if j < 0:
            continue
        za = part.law_F[ia] @ p + part.law_g[ia]
        zb = part.law_F[j] @ p + part.law_g[j]
        worst = max(worst, np.abs(za - zb).max())
    assert worst < 1e-6, f"law jumps by {worst} across a facet"


# ----------------------------------------------------------------------------------------------
# Problems
# ----------------------------------------------------------------------------------------------

_AC = np.array(
    [
        [0, 0, 0, 1, 0, 0],
        [0, 0, 0, 0, 1, 0],
        [0, 0, 0, 0, 0, 1],
        [0, -8.2762, 0.9197, -0.0066, 0.0105, -0.0037],
        [0, 71.738, -27.590, 0.0166, -0.0983, 0.1104],
        [0, -82.782, 68.064, -0.0056, 0.1104, -0.2760],
    ]
)
_BC = np.array([0, 0, 0, 2.1875, -5.5170, 1.8750])
STUDY_BOX = np.array([0.5, 0.5, 0.5, 2.0, 5.0, 5.0])


def study_problem(Nu=3, N=150, cart_steps=0, Ts=0.005):
    """The study's condensed MPC QP (test-only builder): hold tail, |u| ≤ 12 on the free moves,
    optionally |cart_k| ≤ 0.5 for k = 1..cart_steps. Returns H, F, G, W, S, lower, upper."""
    big = np.zeros((7, 7))
    big[:6, :6] = _AC * Ts
    big[:6, 6] = _BC * Ts
    e = sla.expm(big)
    A, B = e[:6, :6], e[:6, 6:7]
    Q = np.diag([1, 0.375 / (2 * np.pi) ** 2, 0.375 / (2 * np.pi) ** 2, 0, 0, 0])
    R = np.array([[1 / 144]])
    P = sla.solve_discrete_are(A, B, Q, R)
    Ak, Gam = np.eye(6), np.zeros((6, Nu))
    H, F = np.zeros((Nu, Nu)), np.zeros((Nu, 6))
    Gc, Sc = [], []
    for k in range(N):
        Ek = np.zeros((1, Nu))
        Ek[0, min(k, Nu - 1)] = 1
        H += Gam.T @ Q @ Gam + Ek.T @ R @ Ek
        F += Gam.T @ Q @ Ak
        if 1 <= k <= cart_steps:
            Gc += [Gam[0], -Gam[0]]
            Sc += [-Ak[0], Ak[0]]
        Gam = A @ Gam + B @ Ek
        Ak = A @ Ak
    H = 2 * (H + Gam.T @ P @ Gam)
    F = 2 * (F + Gam.T @ P @ Ak)
    H = 0.5 * (H + H.T)
    G = np.vstack([np.eye(Nu), -np.eye(Nu)] + ([np.array(Gc)] if Gc else []))
    W = np.concatenate([np.full(2 * Nu, 12.0), np.full(len(Gc), 0.5)])
    S = np.vstack([np.zeros((2 * Nu, 6))] + ([np.array(Sc)] if Sc else []))
    return H, F, G, W, S, -STUDY_BOX, STUDY_BOX


def random_mpqp(seed, nz, nth, m):
    """A random strictly convex mpQP, feasible at θ = 0 (W > 0)."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((nz, nz))
    H = X @ X.T + 0.5 * np.eye(nz)
    F = rng.standard_normal((nz, nth))
    G = rng.standard_normal((m, nz))
    W = rng.uniform(0.5, 1.5, m)
    S = rng.standard_normal((m, nth)) * 0.7
    c = rng.standard_normal(nz) * 0.3
    return H, F, G, W, S, c


# ----------------------------------------------------------------------------------------------
# Hand-solvable problems
# ----------------------------------------------------------------------------------------------


def test_one_dimensional_closed_form():
    # min ½z² - θz s.t. z ≤ 1, θ in [-2, 2]: z = θ for θ ≤ 1, z = 1 for θ ≥ 1.
    part = solve_mpqp([[1.0]], [[-1.0]], [[1.0]], [1.0], [[0.0]], [-2.0], [2.0])
    assert part.n_regions == 2
    assert part.nz == 1 and part.ntheta == 1
    th = np.linspace(-2, 2, 41)[:, None]
    z = part.evaluate(th)
    np.testing.assert_allclose(z[:, 0], np.minimum(th[:, 0], 1.0), atol=1e-12)
    i_free, i_sat = part.locate(np.array([0.0])), part.locate(np.array([1.5]))
    assert i_free != i_sat
    assert not part.active[i_free, 0] and part.active[i_sat, 0]
    np.testing.assert_allclose(part.law_F[i_free], [[1.0]])
    np.testing.assert_allclose(part.law_g[i_sat], [1.0])
    # Shared facet θ = 1: the lowest index wins; outside the box: -1 and NaN.
    assert part.locate(np.array([1.0])) == min(i_free, i_sat)
    assert part.locate(np.array([2.5])) == -1
    assert np.isnan(part.evaluate(np.array([-3.0]))[0])
    # Chebyshev balls: [-2, 1] and [1, 2] -> centres -0.5 and 1.5, scaled radii 0.75 and 0.25.
    np.testing.assert_allclose(np.sort(part.chebyshev_centre[:, 0]), [-0.5, 1.5], atol=1e-9)
    np.testing.assert_allclose(np.sort(part.chebyshev_radius), [0.25, 0.75], atol=1e-9)
    for key in ("lps", "qps", "candidates", "build_seconds", "constraints_used", "facet_steps"):
        assert key in part.stats


def test_two_dimensional_box_projection():
    # min ½‖z - θ‖² s.t. z ≤ 1 componentwise: z = min(θ, 1): four regions.
    part = solve_mpqp(
        np.eye(2), -np.eye(2), np.eye(2), [1.0, 1.0], np.zeros((2, 2)), [-2, -2], [2, 2]
    )
    assert part.n_regions == 4
    th = np.random.default_rng(0).uniform(-2, 2, (500, 2))
    np.testing.assert_allclose(part.evaluate(th), np.minimum(th, 1.0), atol=1e-12)
    # Each region: the box faces where they are facets plus the one or two switching lines.
    sizes = np.diff(part.offsets)
    assert sorted(sizes) == [4, 4, 4, 4]
    check_partition(part)
    check_continuity(part)


def test_four_regions_share_a_vertex_and_a_facet_shared_by_three():
    # z in R², constraints z1 ≤ θ1, z2 ≤ θ2 and z1 + z2 ≤ 1 + θ1 + θ2 (weak): min ½‖z - (1,1)‖².
    # Regions meet along lines through common points: facets shared by more than two regions.
    H = np.eye(2)
    F = np.zeros((2, 2))
    c = -np.ones(2)
    G = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    W = np.array([0.0, 0.0, 0.5])
    S = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    part = solve_mpqp(H, F, G, W, S, [-1, -1], [2, 2], c)
    check_partition(part, n=3000)
    check_continuity(part)


def test_weakly_active_everywhere_gives_one_region():
    # z2 ≥ 0 is active at the unconstrained optimum for every θ, with multiplier 0: the
    # active sets {} and {z2 ≥ 0} describe the same region; exactly one must be kept.
    H = np.eye(2)
    F = np.array([[-1.0], [0.0]])
    G = np.array([[0.0, -1.0]])
    part = solve_mpqp(H, F, G, [0.0], [[0.0]], [-1.0], [1.0])
    assert part.n_regions == 1
    check_partition(part)


def test_weakly_active_on_a_region_boundary():
    # min ½(z - θ)² s.t. z ≤ 0 and z ≤ θ: at θ = 0 both are active, one with λ = 0.
    part = solve_mpqp([[1.0]], [[-1.0]], [[1.0], [1.0]], [0.0, 0.0], [[0.0], [1.0]], [-1.0], [1.0])
    th = np.linspace(-1, 1, 201)[:, None]
    np.testing.assert_allclose(part.evaluate(th)[:, 0], np.minimum(th[:, 0], 0.0), atol=1e-12)
    check_partition(part)


def test_degenerate_vertex_licq_failure():
    # Three constraints through the vertex (1, 1) in z-space (nz = 2): z1 ≤ 1, z2 ≤ 1,
    # z1 + z2 ≤ 2. z = projection of θ. {0,1}, {0,2}, {1,2} all give the vertex; exactly one
    # region must cover each parameter.
    part = solve_mpqp(
        np.eye(2),
        -np.eye(2),
        np.array([[1.0, 0], [0, 1.0], [1.0, 1.0]]),
        [1.0, 1.0, 2.0],
        np.zeros((3, 2)),
        [-3, -3],
        [3, 3],
    )
    check_partition(part, n=3000)
    check_continuity(part)
    th = np.random.default_rng(2).uniform(-3, 3, (400, 2))
    np.testing.assert_allclose(part.evaluate(th), np.minimum(th, 1.0), atol=1e-12)
    assert "licq_failures" in part.stats


def test_a_qp_basis_the_lexicographic_rule_rejects_is_pivoted_to_the_one_it_keeps():
    # min ½‖z‖² - θ(z1 + z2/10) s.t. z1 ≤ 0, z2 ≤ 0, z1 + z2 ≤ 0, θ in [1, 2]: z = 0 with all
    # three rows active for every θ (by hand: λ = θ (1, 1/10) on {0, 1}, θ (9/10, 1/10) on
    # {0, 2}; {1, 2} has λ1 = -9θ/10). daqp answers {0, 1}, which the lexicographic rule
    # rejects (row 2's slack vanishes with a negative perturbation term); the rule keeps
    # {0, 2}, one degenerate pivot away, and no facet leads there. Without the pivot the
    # partition was empty (coverage 0).
    from dipctl.mpqp.candidate import _lex_alternatives
    from dipctl.mpqp.normalise import _normalise

    H, F = np.eye(2), -np.array([[1.0], [0.1]])
    G, W, S = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]), np.zeros(3), np.zeros((3, 1))
    lo, hi = np.array([1.0]), np.array([2.0])
    nrm = _normalise(H, F, G, W, S, np.zeros(2), lo, hi)
    assert sorted(_lex_alternatives(nrm, 0b011)) == [0b101, 0b110]
    assert _lex_alternatives(nrm, 0b101) == []  # (the basis the rule keeps)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # (no AccuracyWarning: the box is covered)
        part = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-6)
    assert part.n_regions == 1 and part.stats["coverage"] == 1.0
    assert part.stats["lex_rejected"] == 1
    assert part.active[0].tolist() == [True, False, True]
    th = np.linspace(1.0, 2.0, 11)[:, None]
    np.testing.assert_array_equal(part.evaluate(th), np.zeros((11, 2)))
    check_partition(part)


def test_the_refinement_and_the_cover_pivot_from_a_rejected_active_set(monkeypatch):
    # The problem above with the walk's pivot switched off (its partition empty): the
    # refinement's sampled misses all have daqp's rejected basis {0, 1}, and the pivot from
    # that seed finds the region the rule keeps, so the target is met.
    import dipctl.mpqp.walk as walk

    monkeypatch.setattr(walk, "_lex_alternatives", lambda nrm, mask: [])
    H, F = np.eye(2), -np.array([[1.0], [0.1]])
    G, W, S = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]), np.zeros(3), np.zeros((3, 1))
    lo, hi = np.array([1.0]), np.array([2.0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        walked = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-6)
    assert walked.n_regions == 0
    part = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-6, coverage=0.999)
    assert part.n_regions == 1 and part.stats["coverage_met"]
    assert part.active[0].tolist() == [True, False, True]
    check_partition(part)
    # (and the closed-loop cover: a state given to it gets the region the rule keeps)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        covered = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-6, cover=np.array([[1.5]]))
    assert covered.n_regions == 1 and covered.stats["cover_added"] == 1
    assert covered.active[0].tolist() == [True, False, True]


def test_dependent_constraints_moving_vertex():
    # nz = 2, four constraints through one θ-dependent point: z1 ≤ θ1, z2 ≤ θ2,
    # z1 + z2 ≤ θ1 + θ2, z1 - z2 ≤ θ1 - θ2 (rank 2 at the vertex for every θ).
    G = np.array([[1.0, 0], [0, 1.0], [1.0, 1.0], [1.0, -1.0]])
    S = np.array([[1.0, 0], [0, 1.0], [1.0, 1.0], [1.0, -1.0]])
    part = solve_mpqp(
        np.diag([1.0, 2.0]),
        np.zeros((2, 2)),
        G,
        np.zeros(4),
        S,
        [-1, -1],
        [1, 1],
        c=np.array([-0.3, 0.2]),
    )
    check_partition(part, n=3000)
    check_continuity(part)


def test_duplicated_constraint_rows():
    # The same constraint twice (and once scaled): duplicates are dropped, reported active
    # together.
    G = np.array([[1.0], [1.0], [2.0]])
    part = solve_mpqp([[1.0]], [[-1.0]], G, [1.0, 1.0, 2.0], np.zeros((3, 1)), [-2.0], [2.0])
    assert part.n_regions == 2
    i_sat = part.locate(np.array([1.5]))
    assert part.active[i_sat].all()
    check_partition(part)


def test_infeasible_in_part_of_the_box():
    # z ≤ 1 - θ1 and z ≥ θ2 (i.e. -z ≤ -θ2): infeasible where θ1 + θ2 > 1.
    G = np.array([[1.0], [-1.0]])
    S = np.array([[-1.0, 0.0], [0.0, -1.0]])
    part = solve_mpqp([[1.0]], [[-1.0, 0.0]], G, [1.0, 0.0], S, [-1, -1], [1, 1])
    res = check_partition(part, n=3000)
    assert 0 < res["feasible"] < 3000
    assert part.locate(np.array([0.9, 0.9])) == -1


def test_infeasible_everywhere_gives_empty_partition():
    # z ≤ -1 and z ≥ 1 for all θ.
    part = solve_mpqp(
        [[1.0]], [[1.0]], [[1.0], [-1.0]], [-1.0, -1.0], np.zeros((2, 1)), [-1.0], [1.0]
    )
    assert part.n_regions == 0
    assert part.locate(np.array([0.0])) == -1
    assert np.isnan(part.evaluate(np.zeros((3, 1)))).all()


def test_parameter_only_constraint_and_centre_infeasible():
    # A zero row in G is a constraint on θ alone: 0 ≤ -0.5 + θ (θ ≥ 0.5); the box centre is
    # infeasible.
    G = np.array([[0.0], [1.0]])
    S = np.array([[1.0], [0.0]])
    part = solve_mpqp([[1.0]], [[-1.0]], G, [-0.5, 1.0], S, [-2.0], [2.0])
    assert part.n_regions == 2
    assert part.locate(np.array([0.0])) == -1
    np.testing.assert_allclose(part.evaluate(np.array([0.75])), [0.75])
    np.testing.assert_allclose(part.evaluate(np.array([1.5])), [1.0])


# ----------------------------------------------------------------------------------------------
# Random problems
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "seed,nz,nth,m",
    [
        (0, 2, 2, 4),
        (1, 2, 2, 6),
        (2, 3, 2, 8),
        (3, 3, 3, 8),
        (4, 4, 2, 10),
        (5, 4, 3, 12),
        (6, 5, 2, 12),
        (7, 5, 4, 10),
        (8, 3, 4, 12),
        (9, 2, 3, 8),
    ],
)
def test_random_mpqp_against_online_qp(seed, nz, nth, m):
    H, F, G, W, S, c = random_mpqp(seed, nz, nth, m)
    lo, hi = -np.ones(nth), np.ones(nth)
    part = solve_mpqp(H, F, G, W, S, lo, hi, c)
    assert part.n_regions >= 1
    check_partition(part, n=800, seed=seed)
    check_continuity(part, n_pairs=150, seed=seed)


def test_random_problem_with_infeasible_part():
    # Append z1 ≤ -0.2 + θ1 and -z1 ≤ -0.2 + θ2: infeasible where θ1 + θ2 < 0.4.
    H, F, G, W, S, c = random_mpqp(11, 3, 2, 8)
    G = np.vstack([G, [[1.0, 0, 0], [-1.0, 0, 0]]])
    W = np.concatenate([W, [-0.2, -0.2]])
    S = np.vstack([S, [[1.0, 0], [0, 1.0]]])
    part = solve_mpqp(H, F, G, W, S, -np.ones(2), np.ones(2), c)
    res = check_partition(part, n=2000)
    assert 0 < res["feasible"] < 2000


# ----------------------------------------------------------------------------------------------
# The study's problem
# ----------------------------------------------------------------------------------------------


def test_study_problem_nu3():
    H, F, G, W, S, lo, hi = study_problem(Nu=3)
    assert np.linalg.cond(H) > 1e9  # the ill-conditioning the engine must survive
    part = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-6)
    # 19 regions in all; 2 of them have a scaled Chebyshev radius of ~2e-9 < tol.
    assert part.n_regions == 17
    res = check_partition(part, n=3000)
    assert res["feasible"] == 3000
    check_continuity(part, n_pairs=200)
    fine = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-12)
    assert fine.n_regions == 19


def test_study_problem_with_cart_bounds_on_ten_steps():
    # Input and cart bounds together: many thin, wedge-shaped regions (the hard case for the
    # LP oracle); explicit = online everywhere sampled, no overlaps, no gaps.
    H, F, G, W, S, lo, hi = study_problem(Nu=3, cart_steps=10)
    part = solve_mpqp(H, F, G, W, S, lo, hi)
    assert part.n_regions > 100
    check_partition(part, n=1500)


def test_worker_processes_give_the_same_partition(monkeypatch):
    # Every round's tasks are independent: run them in two forked workers (even the small
    # rounds) and in-process, and get the same regions in the same order.
    H, F, G, W, S, lo, hi = study_problem(Nu=3, cart_steps=5)
    monkeypatch.setattr(mpqp._Pool, "MIN_BATCH", 2)
    two = solve_mpqp(H, F, G, W, S, lo, hi, workers=2)
    assert two.stats["workers"] == 2
    one = solve_mpqp(H, F, G, W, S, lo, hi, workers=1)
    assert one.stats["workers"] == 1
    assert one.n_regions == two.n_regions > 40
    np.testing.assert_array_equal(one.offsets, two.offsets)
    np.testing.assert_array_equal(one.active, two.active)
    np.testing.assert_allclose(one.A, two.A, rtol=0, atol=0)
    np.testing.assert_allclose(one.law_F, two.law_F, rtol=0, atol=0)


def test_the_workers_read_one_task_dict():
    # solve_mpqp fills _TASK before the workers fork and the tasks read it: it must be one dict
    # for every module of the engine's package (a module binding its own would hand the tasks
    # an empty problem), filled in place and emptied after the build.
    from dipctl.mpqp import cover, solve, walk

    assert solve._TASK is walk._TASK is mpqp._TASK
    assert cover._task is walk._task
    task = mpqp._TASK
    part = solve_mpqp([[1.0]], [[-1.0]], [[1.0]], [1.0], [[0.0]], [-2.0], [2.0])
    assert part.n_regions == 2
    assert mpqp._TASK is task and task == {}


def test_never_active_rows_are_dropped_before_the_walk():
    # z ≤ 100 can never be active for θ in the box (z* stays within ±2): one LP removes it and
    # the partition is the one without it.
    base = solve_mpqp(np.eye(2), -np.eye(2), np.eye(2), [1.0, 1.0], np.zeros((2, 2)),
                      [-2, -2], [2, 2])
    G = np.vstack([np.eye(2), [[1.0, 1.0]]])
    part = solve_mpqp(np.eye(2), -np.eye(2), G, [1.0, 1.0, 100.0], np.zeros((3, 2)),
                      [-2, -2], [2, 2])
    assert part.stats["constraints"] == 3 and part.stats["constraints_used"] == 2
    assert part.n_regions == base.n_regions == 4
    assert not part.active[:, 2].any()
    check_partition(part, n=500)


def test_cart_bounds_on_twenty_steps_coarse_tolerance():
    # The sliver-dominated case at the tolerance the constrained scenarios use: thousands of
    # thin candidates are dropped, the kept regions still agree with the online QP and cover
    # every feasible state sampled (within tol).
    H, F, G, W, S, lo, hi = study_problem(Nu=3, cart_steps=20)
    part = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-3)
    assert part.stats["thin"] > 5 * part.n_regions > 500
    assert part.stats["facet_steps"] > 0
    check_partition(part, n=1500)


# ----------------------------------------------------------------------------------------------
# API: limits, progress, arrays, point location
# ----------------------------------------------------------------------------------------------


def test_limits_raise_build_limit_error():
    H, F, G, W, S, lo, hi = study_problem(Nu=5)
    with pytest.raises(BuildLimitError, match="max_regions=5"):
        solve_mpqp(H, F, G, W, S, lo, hi, max_regions=5)
    with pytest.raises(RuntimeError, match="time limit"):
        solve_mpqp(H, F, G, W, S, lo, hi, time_limit=0.0)


def test_progress_is_called():
    H, F, G, W, S, lo, hi = study_problem(Nu=3)
    calls = []
    solve_mpqp(H, F, G, W, S, lo, hi, progress=lambda r, q, t: calls.append((r, q, t)))
    assert calls and calls[-1][0] == 17 and calls[-1][1] == 0


def test_to_arrays_round_trip():
    H, F, G, W, S, lo, hi = study_problem(Nu=3)
    part = solve_mpqp(H, F, G, W, S, lo, hi)
    d = part.to_arrays()
    for k, v in d.items():
        assert isinstance(v, (np.ndarray, int, float, str)), k
    back = Partition.from_arrays({k: np.asarray(v) for k, v in d.items()})
    assert back.n_regions == part.n_regions
    th = np.random.default_rng(0).uniform(lo, hi, (200, 6))
    np.testing.assert_array_equal(back.locate(th), part.locate(th))
    np.testing.assert_array_equal(back.evaluate(th), part.evaluate(th))
    assert back.stats["lps"] == part.stats["lps"]


def test_search_tree_matches_brute_force():
    H, F, G, W, S, lo, hi = study_problem(Nu=8)
    part = solve_mpqp(H, F, G, W, S, lo, hi)
    assert part.n_regions >= Partition.TREE_MIN_REGIONS
    rng = np.random.default_rng(3)
    th = rng.uniform(lo, hi, (4000, 6))
    # Include points on facets: midpoints between Chebyshev centres of regions.
    cc = part.chebyshev_centre
    th = np.vstack([th, 0.5 * (cc[:-1] + cc[1:]), cc])
    brute = locate_all(part.A, part.b, part.offsets, th, part.tol)
    tree = part.search_tree()
    assert isinstance(tree, SearchTree)
    np.testing.assert_array_equal(tree.locate(part.A, part.b, part.offsets, th, part.tol), brute)
    np.testing.assert_array_equal(part.locate(th), brute)
    check_partition(part, n=1500)


def test_search_tree_in_small_chunks_matches(monkeypatch):
    # SearchTree.locate checks a leaf's points in chunks of at most _BLOCK_ENTRIES slacks:
    # chunks of a few points give the same answers.
    from dipctl import regions

    H, F, G, W, S, lo, hi = study_problem(Nu=8)
    part = solve_mpqp(H, F, G, W, S, lo, hi)
    th = np.random.default_rng(5).uniform(lo, hi, (3000, 6))
    ref = locate_all(part.A, part.b, part.offsets, th, part.tol)
    monkeypatch.setattr(regions, "_BLOCK_ENTRIES", 500)
    got = part.search_tree().locate(part.A, part.b, part.offsets, th, part.tol)
    np.testing.assert_array_equal(got, ref)


def test_locate_shapes_and_bad_input():
    part = solve_mpqp(
        np.eye(2), -np.eye(2), np.eye(2), [1.0, 1.0], np.zeros((2, 2)), [-2, -2], [2, 2]
    )
    assert isinstance(part.locate(np.zeros(2)), int)
    assert part.locate(np.zeros((5, 2))).shape == (5,)
    assert part.evaluate(np.zeros((5, 2))).shape == (5, 2)
    with pytest.raises(ValueError):
        part.locate(np.zeros(3))
    with pytest.raises(ValueError, match="upper > lower"):
        solve_mpqp(np.eye(1), np.eye(1), np.eye(1), [1.0], [[0.0]], [1.0], [1.0])
    with pytest.raises(ValueError, match="positive definite"):
        solve_mpqp(-np.eye(1), np.eye(1), np.eye(1), [1.0], [[0.0]], [0.0], [1.0])


@pytest.mark.parametrize("cart_steps", [0, 10])
def test_kept_rows_are_facets_and_bound_the_region_in_the_box(cart_steps):
    # Each region's rows keep the region in the box (the box faces that are not facets were
    # dropped as redundant, not lost; regions of radius >= 1e-4), and none is redundant (its
    # LP maximum over the other rows reaches it; radius >= 1e-3): on thin slabs the engine's
    # LPs keep rows they cannot prove redundant (both engine versions keep ~700 such rows in
    # the ~1,000 thin regions of the cart-bounded problem below; harmless, the region is the
    # same set). Independent LPs by scipy's HiGHS (without presolve, which declares some of
    # these regions' nearly parallel rows infeasible).
    from scipy.optimize import linprog

    def lp_max(f, A, b):
        """max f θ s.t. A θ <= b: (status, value); HiGHS's simplex without presolve, then
        its interior-point method if that fails (some of these LPs need one or the other)."""
        for method, opts in (("highs-ds", {"presolve": False}), ("highs-ipm", {})):
            res = linprog(-f, A_ub=A, b_ub=b, bounds=[(None, None)] * len(f), method=method,
                          options=opts)
            if res.status in (0, 3):
                return res.status, (None if res.fun is None else -res.fun)
        return res.status, None

    H, F, G, W, S, lo, hi = study_problem(Nu=5, cart_steps=cart_steps)
    part = solve_mpqp(H, F, G, W, S, lo, hi, tol=1e-6 if cart_steps else 1e-9)
    hw = 0.5 * (hi - lo)
    checked = 0
    for i in range(part.n_regions):
        if part.chebyshev_radius[i] < 1e-4:
            continue
        checked += 1
        rows = slice(part.offsets[i], part.offsets[i + 1])
        A, b = part.A[rows] * hw, part.b[rows] - part.A[rows] @ (0.5 * (hi + lo))  # scaled
        for q in range(len(b) if part.chebyshev_radius[i] >= 1e-3 else 0):
            others = np.delete(np.arange(len(b)), q)
            status, top = lp_max(A[q], A[others], b[others] + 1e-6)
            # unbounded without row q, or a maximum that reaches its plane: a facet
            assert status == 3 or top >= b[q] - 2e-6, (i, q)
        for j in range(part.ntheta):
            for sign in (1.0, -1.0):
                status, top = lp_max(sign * np.eye(part.ntheta)[j], A, b)
                assert status == 0 and top <= 1.0 + 1e-6, (i, j, sign)
    assert checked >= 30
