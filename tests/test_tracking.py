"""Cart setpoint tracking and input-rate limits (issue #16, items 1-2), online and explicit.

The reference QP is built here from the model by simulating the predictions (not through
dipctl's condensing), in the plant's own coordinates (cost on x - r e_cart, cart bound on the
cart itself, rate rows against u_prev), and solved exactly (tests/exact.py, rational arithmetic).
"""

import numpy as np
import pytest
import scipy.linalg as sla
from cases import scenario_text
from exact import exact_solution

from dipctl.closed_loop import run
from dipctl.controllers import lqr_controller, online_mpc
from dipctl.design import linear_model, mpc_problem
from dipctl.explicit import explicit_controller
from dipctl.scenario import parse_scenario

N, NU, K_CART, DU = 30, 3, 10, 0.5
C_LO, C_HI = -0.35, 0.35


def small(**changes):
    """paper-case1 with a short horizon, a cart bound on K_CART steps, a rate limit and a
    setpoint schedule (each overridable)."""
    base = {"mpc.horizon": N, "mpc.control_horizon": NU, "mpc.cart_bounds": [C_LO, C_HI],
            "mpc.cart_bound_steps": K_CART, "mpc.input_rate_bound": DU,
            "simulation.duration": 2.0,
            "simulation.setpoints": [{"time": 0.2, "cart": 0.3}],
            "regions.box.setpoint": [-0.3, 0.3], "regions.tolerance": 1e-3}
    base.update(changes)
    return parse_scenario(scenario_text(base), "small.yaml")


def reference_qp(sc, x, r, u_prev):
    """The tracking QP at (x, r, u_prev) built from A, B by simulation: (H, f, G, w) of
    min 1/2 U'HU + f'U s.t. GU <= w, U the Nu free moves (hold tail)."""
    m = linear_model(sc)
    A, B = m.A, m.B[:, 0]
    Q, R = sc.weight_matrices()
    P = sla.solve_discrete_are(A, m.B, Q, R) if sc.mpc.terminal_weight == "dare" else Q
    e = np.eye(6)[0]
    mpc = sc.mpc

    def predict(U):
        """States x_0..x_N and inputs u_0..u_{N-1} for free moves U (affine in U)."""
        xs, us, xk = [np.asarray(x, float)], [], np.asarray(x, float)
        for k in range(N):
            uk = U[min(k, NU - 1)]
            us.append(uk)
            xk = A @ xk + B * uk
            xs.append(xk)
        return np.array(xs), np.array(us)

    def cost(U):
        xs, us = predict(U)
        d = xs - r * e
        return (sum(d[k] @ Q @ d[k] for k in range(N)) + R[0, 0] * (us @ us)
                + d[N] @ P @ d[N])

    # The cost is quadratic in U: read H and f off it exactly enough by polarisation.
    c0 = cost(np.zeros(NU))
    E = np.eye(NU)
    H = np.zeros((NU, NU))
    for i in range(NU):
        for j in range(NU):
            H[i, j] = (cost(E[i] + E[j]) - cost(E[i]) - cost(E[j]) + c0)
    f = np.array([(cost(E[i]) - cost(-E[i])) / 2 for i in range(NU)])
    rows, rhs = [], []
    lo, hi = mpc.input_bounds
    for k in range(NU):
        rows += [E[k], -E[k]]
        rhs += [hi, -lo]
    x0s, _ = predict(np.zeros(NU))
    for k in range(1, K_CART + 1):
        gk = np.array([predict(E[i])[0][k, 0] - x0s[k, 0] for i in range(NU)])
        rows += [gk, -gk]
        rhs += [C_HI - x0s[k, 0], -C_LO + x0s[k, 0]]
    for k in range(NU):
        d = E[k] - (E[k - 1] if k else 0)
        prev = 0.0 if k else u_prev
        rows += [d, -d]
        rhs += [mpc.input_rate_bound + prev, mpc.input_rate_bound - prev]
    return H, f, np.array(rows), np.array(rhs)


def reference_u0(sc, x, r, u_prev):
    """(u0, active rows) of the reference QP, or None where no U meets its rows (an LP)."""
    from scipy.optimize import linprog

    H, f, G, w = reference_qp(sc, x, r, u_prev)
    m = G.shape[0]
    lp = linprog(np.r_[np.zeros(NU), 1.0], A_ub=np.hstack([G, -np.ones((m, 1))]), b_ub=w,
                 bounds=[(None, None)] * (NU + 1), method="highs")
    if lp.x[-1] > 1e-9:
        return None
    out = exact_solution(H, np.zeros((NU, 1)), f, G, w, np.zeros((m, 1)), np.zeros(1))
    assert out is not None
    z, act = out
    return float(z[0]), act


@pytest.fixture(scope="module")
def sc():
    return small()


def states(n, seed, near_bound=False):
    """n plant states, setpoints and previous inputs: in a box around upright, or near the
    cart bound and moving towards it with the setpoint on that side (where the bound's rows
    become active, or the QP infeasible)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-0.3, -0.05, -0.05, -0.3, -0.5, -0.5], [0.3, 0.05, 0.05, 0.3, 0.5, 0.5],
                    size=(n, 6))
    R, Up = rng.uniform(-0.3, 0.3, n), rng.uniform(-6, 6, n)
    if near_bound:
        side = rng.choice([-1.0, 1.0], n)
        X[:, 0] = side * rng.uniform(0.25, 0.35, n)
        X[:, 3] = side * rng.uniform(0.0, 0.6, n)
        X[:, 4:] = 0.0
        R, Up = side * rng.uniform(0, 0.3, n), rng.uniform(-12, 12, n)
    return X, R, Up


def test_parameter_is_state_relative_to_setpoint_then_setpoint_then_previous_input(sc):
    p = mpc_problem(sc)
    assert p.has_setpoint and p.has_previous_input and p.n_theta == 8
    assert p.parameter_names[6:] == ("setpoint", "previous_input")
    theta = p.parameter(np.arange(6.0), 0.25, -3.0)
    np.testing.assert_array_equal(theta, [-0.25, 1, 2, 3, 4, 5, 0.25, -3.0])
    assert p.lower[6:].tolist() == [-0.3, -12.0] and p.upper[6:].tolist() == [0.3, 12.0]
    # the cart position does not enter the dynamics: what makes the shift exact
    A = linear_model(sc).A
    np.testing.assert_array_equal(A[:, 0], np.eye(6)[0])


def test_online_first_move_equals_independent_tracking_qp():
    # (a looser rate limit than the closed loops': at 0.5 N the cart rows are active at few
    # states, and the QP is infeasible at many near the bound)
    sc = small(**{"mpc.input_rate_bound": 2.0})
    ctrl = online_mpc(sc)
    p = mpc_problem(sc)
    X, R, Up = states(20, 1)
    # states near the bound where the cart rows are active (picked by dipctl's solver; the
    # comparison below is with the independent QP)
    Xb, Rb, Ub = states(400, 2, near_bound=True)
    pick = [i for i in range(400) if any(
        p.row_labels[j].startswith("cart") for j in np.flatnonzero(
            ctrl.solver.solve(p.parameter(Xb[i], Rb[i], Ub[i])).active))][:8]
    X, R, Up = np.vstack([X, Xb[pick]]), np.r_[R, Rb[pick]], np.r_[Up, Ub[pick]]
    X, R, Up = np.vstack([X, Xb[:8]]), np.r_[R, Rb[:8]], np.r_[Up, Ub[:8]]
    kinds = set()
    solved = 0
    for x, r, up in zip(X, R, Up, strict=True):
        out = reference_u0(sc, x, r, up)
        sol = ctrl.solver.solve(p.parameter(x, r, up))
        if out is None:  # the hard QP is infeasible there: dipctl's solver says so too
            assert sol.status == "infeasible"
            continue
        solved += 1
        ref, act = out
        u = float(ctrl.evaluate(x, reference=r, u_prev=up)[0])
        assert abs(u - ref) <= 1e-8 * max(1.0, abs(ref)), (x, r, up, u, ref)
        n_in = 2 * NU
        kinds.update("input" if a < n_in else "cart" if a < n_in + 2 * K_CART else "rate"
                     for a in act)
    # the sample exercised the rate limit and the setpoint-dependent cart bound
    assert {"rate", "cart"} <= kinds and solved >= 25


def test_setpoint_without_cart_bound_is_not_a_parameter_and_shifts_the_law():
    sc = small(**{"mpc.cart_bounds": None, "mpc.cart_bound_steps": None,
                  "mpc.input_rate_bound": None})
    reg = small(**{"mpc.cart_bounds": None, "mpc.cart_bound_steps": None,
                   "mpc.input_rate_bound": None, "simulation.setpoints": []})
    p, q = mpc_problem(sc), mpc_problem(reg)
    assert p.n_theta == 6 and not p.has_setpoint
    for a in ("H", "F", "G", "W", "S"):
        np.testing.assert_array_equal(getattr(p, a), getattr(q, a))
    X, R, _ = states(5, 2)
    ctrl, ctrl_reg = online_mpc(sc), online_mpc(reg)
    for x, r in zip(X, R, strict=True):
        u = ctrl.evaluate(x, reference=r)[0]
        assert u == ctrl_reg.evaluate(x - r * np.eye(6)[0])[0]


def test_lqr_tracks_by_shifting_its_state(sc):
    ctrl = lqr_controller(sc)
    x = np.array([0.1, 0.01, -0.02, 0.0, 0.1, 0.0])
    np.testing.assert_allclose(ctrl.evaluate(x, reference=0.3),
                               -ctrl.K @ (x - 0.3 * np.eye(6)[0]), rtol=0, atol=1e-15)
    # and the batch form takes one setpoint per state
    U = ctrl.evaluate(np.vstack([x, x]), reference=np.array([0.0, 0.3]))
    np.testing.assert_allclose(U[:, 0], [-(ctrl.K @ x)[0], -(ctrl.K @ (x - 0.3 * np.eye(6)[0]))[0]])


@pytest.fixture(scope="module")
def loops(sc, tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    return {"mpc": run(sc, online_mpc(sc)),
            "empc": run(sc, explicit_controller(sc, cache)),
            "lqr": run(sc, lqr_controller(sc))}


def test_rate_limit_never_exceeded_by_the_applied_input(loops):
    for name in ("mpc", "empc"):
        u = loops[name].u
        du = np.abs(np.diff(np.r_[0.0, u]))
        assert du.max() <= DU + 1e-9, name
        # it is active: the input moves at the limit at the setpoint step
        assert du.max() >= DU - 1e-9, name
        assert loops[name].metrics["du_peak"] == pytest.approx(du.max(), abs=0)
    assert loops["lqr"].metrics["du_peak"] > DU  # (the LQR knows no rate limit)


def test_explicit_and_online_agree_along_the_tracking_loop(loops):
    np.testing.assert_allclose(loops["empc"].u, loops["mpc"].u, rtol=0, atol=1e-6)
    assert loops["empc"].metrics["outside_partition_steps"] < loops["empc"].u.size
    # the setpoint was followed: the cart ends nearer to 0.3 m than where it started
    for name in ("mpc", "empc", "lqr"):
        res = loops[name]
        np.testing.assert_array_equal(res.setpoint[res.t >= 0.2 - 1e-9], 0.3)
        assert res.metrics["cart_final_error_m"] < 0.3
        err = res.x[:, 0] - res.setpoint
        assert res.metrics["cart_rms_error_m"] == pytest.approx(np.sqrt(np.mean(err ** 2)))


def test_closed_loop_passes_the_previous_applied_input():
    seen = []

    class Probe:
        def evaluate(self, x, reference=0.0, u_prev=0.0):
            seen.append((reference, u_prev))
            return np.array([20.0 if len(seen) % 2 else -1.0])  # saturated to 12 N

    sc = small(**{"simulation.duration": 0.3})
    res = run(sc, Probe())
    assert [s[1] for s in seen] == [0.0, *res.u[:-1].tolist()]
    assert res.u[0] == 12.0 and seen[1][1] == 12.0  # the applied (saturated) input
    # the setpoint due at each sample: 0 before 0.2 s, 0.3 m from then on
    assert [s[0] for s in seen] == [0.3 if t >= 0.2 - 1e-9 else 0.0 for t in res.t[:-1]]


def test_schema_rejects_bad_tracking_fields():
    from dipctl.scenario import ScenarioError

    bad = [({"mpc.input_rate_bound": 0}, "mpc.input_rate_bound"),
           ({"simulation.setpoints": [{"time": 1.0, "cart": 0.1}, {"time": 0.5, "cart": 0}]},
            "simulation.setpoints.1.time"),
           ({"simulation.setpoints": [{"time": 3.0, "cart": 0.1}]}, "simulation.setpoints.0.time"),
           ({"regions.box.setpoint": [0.3, -0.3]}, "regions.box.setpoint"),
           ({"mpc.terminal_set": "maximal"}, "mpc.terminal_set")]
    for changes, where in bad:
        with pytest.raises(ScenarioError) as err:
            small(**changes)
        assert "small.yaml:" in str(err.value) and where in str(err.value), str(err.value)


def test_expectation_equal_within_a_tolerance():
    from dipctl.expectations import ExpectationSyntaxError, check_expectation, evaluate

    exp = check_expectation("empc.cart_peak_m == mpc.cart_peak_m within 1e-6", ("mpc", "empc"))
    near = {"mpc": {"cart_peak_m": 0.3}, "empc": {"cart_peak_m": 0.3 + 9e-7}}
    far = {"mpc": {"cart_peak_m": 0.3}, "empc": {"cart_peak_m": 0.3 + 2e-6}}
    assert evaluate(exp, near).ok and not evaluate(exp, far).ok
    for bad in ("empc.cart_peak_m <= mpc.cart_peak_m within 1e-6",
                "empc.stabilized == true within 1", "empc.u_peak == 1 within"):
        with pytest.raises(ExpectationSyntaxError):
            check_expectation(bad, ("mpc", "empc"))


def test_verify_samples_setpoints_and_previous_inputs(sc, tmp_path):
    from dipctl.verify import verify_scenario

    rep = verify_scenario(sc, tmp_path, samples=400, seed=1)
    assert rep["ok"], rep
    assert rep["closed_loop_states"] == 3 * 400  # three controllers, 2 s at 5 ms
    assert rep["feasible_states"] > 0 and rep["max_du"] <= 1e-6
    # the worst state is a parameter: state, setpoint and previous input (8 numbers), the
    # latter two inside their box ranges
    w = np.array(rep["worst_state"])
    assert w.size == 8 and -0.3 <= w[6] <= 0.3 and -12 <= w[7] <= 12


def test_tracking_figure(loops):
    from dipctl import plots

    fig = plots.tracking_figure(loops, rate_bound=DU, cart_limits=(C_LO, C_HI))
    axes = fig.axes
    assert len(axes) == 3
    # the rate limit is drawn where it is, and each controller's steps are plotted
    assert any(np.allclose(line.get_ydata(), DU) for line in axes[2].get_lines())
    assert len(axes[2].get_lines()) == len(loops) + 1


def test_box_warning_for_a_setpoint_outside_its_range():
    from dipctl.explicit import box_warnings

    assert not box_warnings(small())
    warn = box_warnings(small(**{"simulation.setpoints": [{"time": 0.2, "cart": 0.32}]}))
    assert len(warn) == 1 and "regions.box.setpoint" in warn[0]


def test_terminal_weight_q_against_the_independent_qp():
    sc = small(**{"mpc.terminal_weight": "q", "mpc.input_rate_bound": 2.0})
    ctrl = online_mpc(sc)
    X, R, Up = states(8, 4)
    differs = 0
    dare = online_mpc(small(**{"mpc.input_rate_bound": 2.0}))
    for x, r, up in zip(X, R, Up, strict=True):
        out = reference_u0(sc, x, r, up)
        if out is None:
            continue
        u = float(ctrl.evaluate(x, reference=r, u_prev=up)[0])
        assert abs(u - out[0]) <= 1e-8 * max(1.0, abs(out[0]))
        differs += abs(u - float(dare.evaluate(x, reference=r, u_prev=up)[0])) > 1e-6
    assert differs  # (Q is not the DARE solution: the law changes)


def test_new_options_off_keep_the_problem_and_the_cache_key():
    from cases import scenario_data

    from dipctl.cache import cache_key
    from dipctl.explicit import closed_loop_definition, partition_settings, problem_arrays

    def key(sc):
        p = mpc_problem(sc)
        return cache_key(problem_arrays(p), partition_settings(p, 1e-6,
                                                               closed_loop_definition(sc)))

    import yaml

    data = scenario_data()
    for section, keys in (("mpc", ("input_rate_bound", "terminal_weight", "terminal_set")),
                          ("simulation", ("setpoints",))):
        for k in keys:
            data[section].pop(k, None)  # the scenario as written before these fields existed
    before = parse_scenario(yaml.safe_dump(data), "old.yaml")
    now = parse_scenario(scenario_text({}), "now.yaml")
    assert key(before) == key(now)
    for changes in ({"mpc.input_rate_bound": 1.0}, {"mpc.terminal_weight": "q"},
                    {"simulation.setpoints": [{"time": 1.0, "cart": 0.1}]}):
        assert key(parse_scenario(scenario_text(changes), "x.yaml")) != key(now), changes


def test_section_subtitles_name_the_parameters_past_the_state():
    from types import SimpleNamespace

    from dipctl.plant import STATE_NAMES
    from dipctl.plots import _fixed_text

    rate_only = SimpleNamespace(at=np.r_[np.zeros(6), 2.0], plane=(0, 1))
    text = _fixed_text(rate_only, (*STATE_NAMES, "previous_input"))
    assert text.endswith("u_prev = 2 N") and "r =" not in text
    both = SimpleNamespace(at=np.r_[np.zeros(6), 0.1, -3.0], plane=(0, 1))
    assert _fixed_text(both, mpc_problem(small()).parameter_names).endswith(
        "r = 0.1 m, u_prev = -3 N")
