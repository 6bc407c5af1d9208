"""The terminal set (dipctl.terminal): Gilbert and Tan's maximal output-admissible set.

Hand-solvable cases first (their O_inf derived in the comments), then the pendulum's LQR set
checked by sampling: invariance under the closed loop, admissibility, and maximality (a point
outside violates a bound within a few steps of the loop).
"""

import numpy as np
import pytest
from cases import scenario_text

from dipctl.design import linear_model, lqr_design, mpc_problem
from dipctl.qp import qp_solver
from dipctl.scenario import parse_scenario
from dipctl.terminal import lqr_admissible_set, maximal_admissible_set


def as_set(ts):
    """The set's rows as a sorted array of [C | d], for comparison with a hand-derived one."""
    rows = np.c_[ts.C, ts.d]
    return rows[np.lexsort(rows.T[::-1])]


def test_scalar_stable_loop_is_the_constraint_itself():
    # x+ = 0.5 x, |0.7 x| <= 1: |0.7 * 0.5^k x| <= |0.7 x|, so O_inf = {|x| <= 1/0.7}, t = 0.
    ts = maximal_admissible_set(np.array([[0.5]]), np.array([[0.7], [-0.7]]), np.ones(2))
    assert ts.n_facets == 2 and ts.steps == 0
    np.testing.assert_allclose(as_set(ts), [[-1, 1 / 0.7], [1, 1 / 0.7]])


def test_deadbeat_double_integrator():
    # x+ = [[0, 1], [0, 0]] x (x1+ = x2, x2+ = 0), |x1| <= 1: x1 at step 1 is x2, and from
    # step 2 on the state is 0. O_inf = {|x1| <= 1, |x2| <= 1}, determined at t = 1.
    Phi = np.array([[0.0, 1.0], [0.0, 0.0]])
    ts = maximal_admissible_set(Phi, np.array([[1.0, 0.0], [-1.0, 0.0]]), np.ones(2))
    assert ts.n_facets == 4 and ts.steps == 1
    np.testing.assert_allclose(as_set(ts), [[-1, 0, 1], [0, -1, 1], [0, 1, 1], [1, 0, 1]])


def test_rotation_removes_redundant_rows():
    # x+ = 0.5 R(90 deg) x, |x1| <= 1: x1 at step 1 is -0.5 x2, at step 2 -0.25 x1, ... so
    # O_inf = {|x1| <= 1, |x2| <= 2}; the step-2 rows (|x1| <= 4) are redundant.
    Phi = 0.5 * np.array([[0.0, -1.0], [1.0, 0.0]])
    ts = maximal_admissible_set(Phi, np.array([[1.0, 0.0], [-1.0, 0.0]]), np.ones(2))
    assert ts.n_facets == 4
    np.testing.assert_allclose(as_set(ts), [[-1, 0, 1], [0, -1, 2], [0, 1, 2], [1, 0, 1]])


def test_unstable_direction_is_refused():
    # x+ = 2 x with |x| <= 1: every step tightens the set (|x| <= 2^-k): not finitely determined.
    with pytest.raises(ValueError, match="not finitely determined"):
        maximal_admissible_set(np.array([[2.0]]), np.array([[1.0], [-1.0]]), np.ones(2),
                               max_steps=50)


def pendulum(cart_bounds=None, setpoints=()):
    # Ts = 50 ms: the set is determined in ~20-30 steps (at the study's 5 ms: 305 steps, 612
    # facets, 20 s of LPs for the input bound alone)
    changes = {"sample_time": 0.05, "simulation.substeps": 10, "mpc.horizon": 20,
               "mpc.terminal_set": "lqr_admissible",
               "mpc.cart_bounds": cart_bounds, "simulation.setpoints": list(setpoints)}
    if setpoints:
        changes["regions.box.setpoint"] = [-0.2, 0.2]
    return parse_scenario(scenario_text(changes), "t.yaml")


@pytest.fixture(scope="module")
def lqr_set():
    sc = pendulum(cart_bounds=[-0.5, 0.5])
    model = linear_model(sc)
    lqr = lqr_design(sc, model)
    return sc, model, lqr, lqr_admissible_set(sc, model, lqr, has_setpoint=False)


def test_pendulum_lqr_set_is_invariant_admissible_and_maximal(lqr_set):
    sc, model, lqr, ts = lqr_set
    Phi = model.A - model.B @ lqr.K
    rng = np.random.default_rng(3)
    # Points in the set: scale random directions to a random depth inside (ray to its boundary).
    D = rng.standard_normal((3000, 6)) * [0.3, 0.05, 0.05, 0.5, 1.0, 1.0]
    with np.errstate(divide="ignore"):
        reach = np.min(np.where(D @ ts.C.T > 0, ts.d / (D @ ts.C.T), np.inf), axis=1)
    inside = D * (reach * rng.uniform(0.0, 1.0, D.shape[0]))[:, None]
    outside = D * (reach * rng.uniform(1.001, 1.5, D.shape[0]))[:, None]
    assert ts.contains(inside).all() and not ts.contains(outside).any()
    u_lo, u_hi = sc.input_bounds()
    # invariant: one closed-loop step stays inside; admissible: the bounds hold
    assert ts.contains(inside @ Phi.T, tol=1e-9).all()
    u = -inside @ lqr.K.T
    assert (u >= u_lo - 1e-9).all() and (u <= u_hi + 1e-9).all()
    assert (np.abs(inside[:, 0]) <= 0.5 + 1e-9).all()
    # maximal: a point outside breaks a bound somewhere along its closed loop
    Z, broken = outside.copy(), np.zeros(outside.shape[0], bool)
    for _ in range(ts.steps + 1):
        u = -Z @ lqr.K.T[:, 0]
        broken |= (u < u_lo - 1e-12) | (u > u_hi + 1e-12) | (np.abs(Z[:, 0]) > 0.5 + 1e-12)
        Z = Z @ Phi.T
    assert broken.all()
    assert ts.n_facets >= 4


def test_mpc_with_terminal_set_ends_its_prediction_inside(lqr_set):
    sc, model, lqr, ts = lqr_set
    p = mpc_problem(sc)
    assert p.terminal_facets == ts.n_facets
    labels = [lab for lab in p.row_labels if lab.startswith("terminal[")]
    assert len(labels) == ts.n_facets
    solver = qp_solver(p)
    rng = np.random.default_rng(5)
    A, B = model.A, model.B[:, 0]
    N, Nu = sc.mpc.horizon, sc.mpc.control_horizon
    solved = 0
    for x in rng.uniform(p.lower, p.upper, (40, 6)) * 0.3:
        sol = solver.solve(x)
        if sol.status != "solved":
            continue
        solved += 1
        xk = x.copy()
        for k in range(N):  # the prediction, simulated here (hold tail)
            xk = A @ xk + B * sol.z[min(k, Nu - 1)]
        assert ts.contains(xk, tol=1e-7)
    assert solved >= 10


def test_terminal_set_with_setpoint_parameter():
    sc = pendulum(cart_bounds=[-0.5, 0.5], setpoints=[{"time": 1.0, "cart": 0.2}])
    p = mpc_problem(sc)
    assert p.has_setpoint and p.terminal_facets is not None
    model = linear_model(sc)
    ts = lqr_admissible_set(sc, model, lqr_design(sc, model), has_setpoint=True)
    assert ts.C.shape[1] == 7
    # at the equilibrium of any setpoint in the range: inside; a setpoint past it: outside
    for r in (-0.2, 0.0, 0.2):
        assert ts.contains(np.r_[np.zeros(6), r])
    assert not ts.contains(np.r_[np.zeros(6), 0.25])
    # the cart bound reads (x - r e_cart)[0] + r: a state at the bound relative to r = 0.2
    assert not ts.contains(np.r_[0.31, np.zeros(5), 0.2])
