"""Tests of the accurate online QP solver (dipctl.qp) on the study's problem and on small QPs."""

import numpy as np
import pytest

from dipctl.design import mpc_problem
from dipctl.qp import QPSolver, qp_solver
from dipctl.scenario import load_scenario


@pytest.fixture(scope="module")
def study():
    """The study's problem (paper-case1), both backends, and ~300 random states in its box."""
    p = mpc_problem(load_scenario("paper-case1"))
    X = np.random.default_rng(2024).uniform(p.lower, p.upper, size=(300, 6))
    prox = qp_solver(p, "proxsuite")
    daqp = qp_solver(p, "daqp")
    return p, X, [prox.solve(x) for x in X], [daqp.solve(x) for x in X]


def original_kkt(p, x, z, lam):
    """KKT residuals of (z, lam) for min 1/2 z'Hz + (Fx + c)'z s.t. Gz <= W + Sx, computed here.

    Each residual is relative to the size of the terms it is made of (so that rounding in a
    badly conditioned H does not count as an error).
    """
    q = p.F @ x + p.c
    r = p.H @ z + q + p.G.T @ lam
    scale = np.abs(p.H) @ np.abs(z) + np.abs(q) + np.abs(p.G.T) @ np.abs(lam)
    stationarity = np.max(np.abs(r) / np.maximum(scale, 1.0))
    rhs = p.W + p.S @ x
    slack = rhs - p.G @ z
    row_scale = np.maximum(1.0, np.abs(rhs) + np.abs(p.G) @ np.abs(z))
    primal = max(0.0, np.max(-slack / row_scale))
    dual = max(0.0, -lam.min())
    comp = np.max(np.abs(lam * slack) / row_scale) / max(1.0, np.abs(lam).max())
    return stationarity, primal, dual, comp


def test_study_problem_all_solved_with_small_kkt_residual(study):
    p, X, sols, _ = study
    assert all(s.status == "solved" for s in sols)
    assert max(s.kkt_residual for s in sols) < 1e-9
    # the sample exercises the constraints: many states have an active input bound
    assert sum(bool(s.active.any()) for s in sols) > 100
    assert sum(not s.active.any() for s in sols) > 0


def test_backends_agree(study):
    _, _, prox, daqp = study
    for a, b in zip(prox, daqp, strict=True):
        assert b.status == "solved"
        np.testing.assert_allclose(a.z, b.z, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(a.active, b.active)


def test_kkt_in_original_coordinates(study):
    p, X, sols, _ = study
    worst = np.zeros(4)
    for x, s in zip(X, sols, strict=True):
        assert s.z.shape == (p.nz,) and s.multipliers.shape == (p.n_constraints,)
        worst = np.maximum(worst, original_kkt(p, x, s.z, s.multipliers))
    stationarity, primal, dual, comp = worst
    assert stationarity < 1e-9
    assert primal < 1e-9
    assert dual == 0.0
    assert comp < 1e-9


def test_solution_respects_bounds_and_active_flags(study):
    p, X, sols, _ = study
    u_lo, u_hi = -12.0, 12.0
    for x, s in zip(X, sols, strict=True):
        assert np.all(s.z <= u_hi + 1e-9) and np.all(s.z >= u_lo - 1e-9)
        slack = p.W + p.S @ x - p.G @ s.z
        # a row flagged active is tight; a row with a clearly positive multiplier is flagged
        assert np.all(np.abs(slack[s.active]) < 1e-8)
        assert np.all(s.active[s.multipliers > 1e-6])


def test_kkt_check_detects_a_wrong_solution(study):
    """The test's own KKT check is not vacuous: a slightly perturbed optimiser fails it."""
    p, X, sols, _ = study
    x, s = X[0], sols[0]
    stationarity, *_ = original_kkt(p, x, s.z + 1e-6, s.multipliers)
    assert stationarity > 1e-9


# -- small problems with known answers ---------------------------------------------------------
def hand_qp():
    """min 1/2 (z1^2 + 2 z2^2) - 2 z1 - 2 z2 + x z1  s.t.  z1 <= 1 + x.

    Unconstrained: z1 = 2 - x, z2 = 1. The bound is active when 2 - x > 1 + x, i.e. x < 1/2:
    then z1 = 1 + x and the multiplier is lam = 2 - x - z1 = 1 - 2x.
    """
    H = np.diag([1.0, 2.0])
    F = np.array([[1.0], [0.0]])
    c = np.array([-2.0, -2.0])
    G = np.array([[1.0, 0.0]])
    W = np.array([1.0])
    S = np.array([[1.0]])
    return H, F, c, G, W, S


@pytest.mark.parametrize("backend", ["proxsuite", "daqp"])
@pytest.mark.parametrize("x", [0.0, 0.25, -1.0])
def test_hand_solvable_active_bound(backend, x):
    sol = QPSolver(*hand_qp(), backend=backend).solve(np.array([x]))
    assert sol.status == "solved"
    np.testing.assert_allclose(sol.z, [1.0 + x, 1.0], atol=1e-12)
    np.testing.assert_allclose(sol.multipliers, [1.0 - 2.0 * x], atol=1e-12)
    assert sol.active.tolist() == [True]


@pytest.mark.parametrize("backend", ["proxsuite", "daqp"])
def test_hand_solvable_inactive_bound(backend):
    sol = QPSolver(*hand_qp(), backend=backend).solve(np.array([0.75]))
    assert sol.status == "solved"
    np.testing.assert_allclose(sol.z, [2.0 - 0.75, 1.0], atol=1e-12)
    np.testing.assert_allclose(sol.multipliers, [0.0], atol=1e-12)
    assert sol.active.tolist() == [False]


@pytest.mark.parametrize("backend", ["proxsuite", "daqp"])
def test_infeasible_qp(backend):
    """z1 <= -1 and z1 >= 1 cannot both hold."""
    H, F, c, _, _, _ = hand_qp()
    G = np.array([[1.0, 0.0], [-1.0, 0.0]])
    W = np.array([-1.0, -1.0])
    S = np.zeros((2, 1))
    sol = QPSolver(H, F, c, G, W, S, backend=backend).solve(np.array([0.0]))
    assert sol.status == "infeasible"
    assert np.all(np.isnan(sol.z))


def test_infeasible_state_only_row():
    """A row without z (0 <= W + S x) that the state violates makes the QP infeasible."""
    H, F, c, G, W, S = hand_qp()
    G = np.vstack([G, [0.0, 0.0]])
    W = np.r_[W, 1.0]
    S = np.vstack([S, [[-1.0]]])  # 0 <= 1 - x: infeasible for x > 1
    solver = QPSolver(H, F, c, G, W, S)
    assert solver.solve(np.array([0.5])).status == "solved"
    assert solver.solve(np.array([2.0])).status == "infeasible"


def test_unknown_backend_rejected():
    with pytest.raises(ValueError):
        QPSolver(*hand_qp(), backend="osqp")
