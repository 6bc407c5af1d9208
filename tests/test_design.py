"""Tests of the controller design: linear model, LQR (cross-checked with scipy) and the condensed
MPC quadratic program (checked against an explicit simulation of the linear prediction)."""

import numpy as np
import pytest
import scipy.linalg as sla

import dipctl
from dipctl.design import lqr_design, mpc_problem
from dipctl.qp import QPSolver
from dipctl.scenario import load_scenario, parse_scenario


def small_scenario(tail="hold", N=12, Nu=3, extra=""):
    """A scenario with the study's plant and weights, short horizons, given tail convention."""
    text = (f"name: small-{tail}\n"
            f"mpc:\n  horizon: {N}\n  control_horizon: {Nu}\n  tail: {tail}\n{extra}")
    return parse_scenario(text)


@pytest.fixture(scope="module")
def case1():
    return load_scenario("paper-case1")


# -- linear model and LQR --------------------------------------------------------------------
def test_linear_model_shapes_and_zoh(case1):
    m = dipctl.linear_model(case1)
    assert m.Ac.shape == (6, 6) and m.A.shape == (6, 6)
    assert m.Bc.shape == (6, 1) and m.B.shape == (6, 1)
    assert m.Ts == pytest.approx(0.005)
    np.testing.assert_allclose(m.A, sla.expm(m.Ac * m.Ts), rtol=0, atol=1e-12)
    # B = int_0^Ts expm(Ac s) ds Bc, from the augmented-matrix exponential.
    aug = np.zeros((7, 7))
    aug[:6, :6], aug[:6, 6:] = m.Ac, m.Bc
    E = sla.expm(aug * m.Ts)
    np.testing.assert_allclose(m.B, E[:6, 6:], rtol=1e-10, atol=1e-14)
    # The upright equilibrium is unstable (the pendulum needs control).
    assert np.max(np.abs(np.linalg.eigvals(m.A))) > 1.0


def test_lqr_matches_scipy_dare(case1):
    m = dipctl.linear_model(case1)
    Q, R = case1.weight_matrices()
    P = sla.solve_discrete_are(m.A, m.B, Q, R)
    K_ref = np.linalg.solve(R + m.B.T @ P @ m.B, m.B.T @ P @ m.A)
    K = dipctl.lqr_gain(case1)
    assert K.shape == (1, 6)
    np.testing.assert_allclose(K, K_ref, rtol=1e-9, atol=1e-9 * np.abs(K_ref).max())
    design = lqr_design(case1)
    np.testing.assert_allclose(design.P, P, rtol=1e-8, atol=1e-8 * np.abs(P).max())
    poles = np.linalg.eigvals(m.A - m.B @ K)
    assert np.max(np.abs(poles)) < 1.0
    np.testing.assert_allclose(np.sort_complex(design.closed_loop_poles), np.sort_complex(poles),
                               atol=1e-9)


# -- condensed QP against an explicit simulation of the prediction ----------------------------
class Prediction:
    """The linear prediction of a scenario, simulated step by step (independent of the QP)."""

    def __init__(self, sc):
        self.model = dipctl.linear_model(sc)
        self.K = dipctl.lqr_gain(sc)
        self.P = lqr_design(sc).P
        self.Q, self.R = sc.weight_matrices()
        self.N, self.Nu, self.tail = sc.mpc.horizon, sc.mpc.control_horizon, sc.mpc.tail

    def run(self, x0, U):
        """States x_0..x_N and inputs u_0..u_{N-1}."""
        A, B = self.model.A, self.model.B[:, 0]
        xs, us = [np.asarray(x0, float)], []
        for k in range(self.N):
            x = xs[-1]
            if k < self.Nu:
                u = U[k]
            elif self.tail == "hold":
                u = U[self.Nu - 1]
            elif self.tail == "zero":
                u = 0.0
            else:
                u = float(-(self.K @ x)[0])
            us.append(u)
            xs.append(A @ x + B * u)
        return np.array(xs), np.array(us)

    def cost(self, x0, U):
        xs, us = self.run(x0, U)
        stage = sum(x @ self.Q @ x + self.R[0, 0] * u * u
                    for x, u in zip(xs[:-1], us, strict=True))
        return stage + xs[-1] @ self.P @ xs[-1]


@pytest.mark.parametrize("tail", ["hold", "zero", "lqr"])
def test_condensed_cost_equals_simulated_cost(tail):
    sc = small_scenario(tail)
    p = mpc_problem(sc)
    assert p.H.shape == (3, 3) and p.F.shape == (3, 6) and p.c.shape == (3,)
    np.testing.assert_allclose(p.H, p.H.T, rtol=0, atol=0)
    assert np.all(np.linalg.eigvalsh(p.H) > 0)
    pred = Prediction(sc)
    rng = np.random.default_rng(42)
    lo, hi = p.lower, p.upper
    for _ in range(20):
        x = rng.uniform(lo, hi)
        U1, U2 = rng.normal(scale=5.0, size=3), rng.normal(scale=5.0, size=3)

        def qp_cost(U, x=x):
            return 0.5 * U @ p.H @ U + x @ p.F.T @ U + p.c @ U

        d_qp = qp_cost(U1) - qp_cost(U2)
        c1, c2 = pred.cost(x, U1), pred.cost(x, U2)
        d_sim = c1 - c2
        scale = max(abs(c1), abs(c2), 1.0)
        assert d_qp == pytest.approx(d_sim, abs=1e-10 * scale)


def test_tails_give_different_problems():
    """The three tail conventions are really different problems (guards the test above)."""
    Hs = [mpc_problem(small_scenario(t)).H for t in ("hold", "zero", "lqr")]
    for i in range(3):
        for j in range(i + 1, 3):
            assert np.abs(Hs[i] - Hs[j]).max() > 1e-6 * np.abs(Hs[i]).max()


@pytest.mark.parametrize("N,Nu", [(12, 3), (30, 1), (20, 5)])
def test_unconstrained_lqr_tail_law_is_lqr(N, Nu):
    """With tail lqr and terminal weight P the unconstrained MPC is the infinite-horizon LQR."""
    sc = small_scenario("lqr", N=N, Nu=Nu)
    p = mpc_problem(sc)
    K = dipctl.lqr_gain(sc)
    gain = np.linalg.solve(p.H, p.F)  # U* = -H^{-1} F x
    np.testing.assert_allclose(gain[0], K[0], rtol=1e-7, atol=1e-7 * np.abs(K).max())
    # and every free move is the LQR move along the closed-loop trajectory
    m = dipctl.linear_model(sc)
    Acl = m.A - m.B @ K
    for k in range(Nu):
        np.testing.assert_allclose(gain[k], (K @ np.linalg.matrix_power(Acl, k))[0],
                                   rtol=1e-6, atol=1e-6 * np.abs(K).max())


def test_unconstrained_hold_law_is_not_lqr():
    """The same check fails for the hold tail (so the check above can fail)."""
    sc = small_scenario("hold")
    p = mpc_problem(sc)
    gain = np.linalg.solve(p.H, p.F)[0]
    K = dipctl.lqr_gain(sc)[0]
    assert np.abs(gain - K).max() > 1e-3 * np.abs(K).max()


# -- constraints -------------------------------------------------------------------------------
@pytest.mark.parametrize("tail", ["hold", "zero", "lqr"])
def test_input_bound_rows(tail):
    sc = small_scenario(tail, extra="  input_bounds: [-7, 9]\n")
    p = mpc_problem(sc)
    assert p.G.shape == (6, 3) and p.W.shape == (6,) and p.S.shape == (6, 6)
    rng = np.random.default_rng(0)
    for _ in range(5):
        U, x = rng.normal(size=3), rng.normal(size=6)
        lhs = p.G @ U - p.S @ x
        # rows: u[k] <= 9 then -u[k] <= 7, per move
        np.testing.assert_allclose(lhs[0::2], U, atol=1e-14)
        np.testing.assert_allclose(lhs[1::2], -U, atol=1e-14)
    np.testing.assert_array_equal(p.W, [9, 7, 9, 7, 9, 7])


@pytest.mark.parametrize("tail", ["hold", "zero", "lqr"])
def test_cart_bound_rows_predict_cart(tail):
    sc = small_scenario(tail, extra="  cart_bounds: [-0.3, 0.4]\n")
    p = mpc_problem(sc)
    N = sc.mpc.horizon
    labels = p.row_labels
    upper = [i for i, lab in enumerate(labels) if lab.startswith("cart[") and "<=" in lab]
    lower = [i for i, lab in enumerate(labels) if lab.startswith("cart[") and ">=" in lab]
    assert len(upper) == N and len(lower) == N
    assert p.G.shape == (2 * 3 + 2 * N, 3)
    pred = Prediction(sc)
    rng = np.random.default_rng(7)
    for _ in range(10):
        x, U = rng.uniform(p.lower, p.upper), rng.normal(scale=5.0, size=3)
        xs, _ = pred.run(x, U)
        for i in upper:
            k = int(labels[i].split("[")[1].split("]")[0])
            assert p.G[i] @ U - p.S[i] @ x == pytest.approx(xs[k, 0], abs=1e-11)
            assert p.W[i] == pytest.approx(0.4)
        for i in lower:
            k = int(labels[i].split("[")[1].split("]")[0])
            assert p.G[i] @ U - p.S[i] @ x == pytest.approx(-xs[k, 0], abs=1e-11)
            assert p.W[i] == pytest.approx(0.3)
    steps = sorted(int(labels[i].split("[")[1].split("]")[0]) for i in upper)
    assert steps == list(range(1, N + 1))


def soft_and_hard(bounds="[-0.05, 0.05]"):
    extra = f"  cart_bounds: {bounds}\n"
    hard = mpc_problem(small_scenario("hold", extra=extra))
    soft = mpc_problem(small_scenario("hold", extra=extra + "  cart_constraint: soft\n"))
    return hard, soft


def test_soft_cart_bound_shapes():
    hard, soft = soft_and_hard()
    m = hard.G.shape[0]
    assert soft.H.shape == (4, 4) and soft.F.shape == (4, 6) and soft.c.shape == (4,)
    assert soft.G.shape == (m + 1, 4) and soft.W.shape == (m + 1,) and soft.S.shape == (m + 1, 6)
    np.testing.assert_allclose(soft.H[:3, :3], hard.H)
    np.testing.assert_allclose(soft.F[:3], hard.F)
    assert soft.c[3] > 0 and np.all(soft.c[:3] == 0)
    assert np.all(np.linalg.eigvalsh(soft.H) > 0)
    # the slack relaxes the cart rows only, and eps >= 0 is the last row
    is_cart = np.array([lab.startswith("cart[") for lab in hard.row_labels])
    np.testing.assert_array_equal(soft.G[:m, 3], -is_cart.astype(float))
    np.testing.assert_array_equal(soft.G[m], [0, 0, 0, -1])
    assert soft.W[m] == 0 and np.all(soft.S[m] == 0)


def test_soft_solution_equals_hard_where_feasible():
    hard, soft = soft_and_hard()
    sh = QPSolver(hard.H, hard.F, hard.c, hard.G, hard.W, hard.S)
    ss = QPSolver(soft.H, soft.F, soft.c, soft.G, soft.W, soft.S)
    is_cart = np.array([lab.startswith("cart[") for lab in hard.row_labels])
    rng = np.random.default_rng(1)
    compared = cart_active = infeasible = 0
    states = [0.1 * rng.uniform(hard.lower, hard.upper) for _ in range(150)]
    states += [np.array([0.2, 0, 0, 0, 0, 0]), np.array([-0.1, 0, 0, -1.0, 0, 0])]
    for x in states:
        a, b = sh.solve(x), ss.solve(x)
        assert b.status == "solved"  # the soft problem is always feasible
        if a.status != "solved":
            infeasible += 1
            assert b.z[3] > 1e-6  # then the slack is needed
            continue
        compared += 1
        cart_active += bool(np.any(a.multipliers[is_cart] > 1e-8))
        np.testing.assert_allclose(b.z[:3], a.z, atol=1e-7 * max(1.0, np.abs(a.z).max()))
        assert abs(b.z[3]) < 1e-9
    # the comparison covered states where the cart bound binds, and some where it cannot hold
    assert compared >= 50 and cart_active >= 5 and infeasible >= 1
