"""Tests of the closed loop (dipctl.simulate) and of the online MPC controller's interface."""

import numpy as np
import pytest
from cases import scenario_text

import dipctl
from dipctl.metrics import METRIC_KEYS
from dipctl.scenario import parse_scenario


def variant(base: str, changes: dict):
    """A packaged scenario with some keys changed (dotted paths), read through parse_scenario."""
    return parse_scenario(scenario_text(changes, base), source=f"{base}-variant.yaml")


@pytest.fixture(scope="module")
def case1_lqr():
    sc = variant("paper-case1", {"simulation.duration": 4.0})
    return sc, dipctl.simulate(sc, "lqr")


class Constant:
    """A controller returning a constant input (counts its calls)."""

    def __init__(self, value):
        self.value = value
        self.calls = 0

    def evaluate(self, x, **_):
        assert np.shape(x) == (6,)
        self.calls += 1
        return np.array([self.value])


def test_result_shapes_and_metric_keys(case1_lqr):
    sc, r = case1_lqr
    n = int(round(4.0 / sc.sample_time))
    assert r.t.shape == (n + 1,) and r.x.shape == (n + 1, 6)
    assert r.u.shape == (n,) and r.step_times.shape == (n,)
    np.testing.assert_allclose(r.t, np.arange(n + 1) * 0.005, atol=1e-12)
    np.testing.assert_allclose(r.x[0], [0.02, np.radians(5), np.radians(5), 0, 0, 0])
    assert set(METRIC_KEYS) <= set(r.metrics)
    assert np.all(r.step_times >= 0)
    assert r.metrics["step_time_max_us"] == pytest.approx(r.step_times.max() * 1e6)


def test_lqr_stabilises_case1(case1_lqr):
    sc, r = case1_lqr
    m = r.metrics
    assert m["stabilized"] is True
    assert np.all(np.abs(r.x[-1]) < 1e-3)
    # the study: 0.25 m cart overshoot
    assert 0.2 < m["cart_peak_m"] < 0.3
    assert m["cart_peak_m"] == pytest.approx(np.abs(r.x[:, 0]).max())
    assert m["cart_limit_held"] is True
    # the applied input is the LQR law (inside the bounds here)
    K = dipctl.lqr_gain(sc)
    np.testing.assert_allclose(r.u, np.clip(-(r.x[:-1] @ K.T)[:, 0], -12, 12), atol=1e-12)


def test_upright_equilibrium_with_zero_input_stays():
    sc = variant("paper-case1", {"simulation.duration": 1.0, "simulation.initial_state": {}})
    ctrl = Constant(0.0)
    r = dipctl.simulate(sc, ctrl)
    assert ctrl.calls == r.u.size == 200
    assert np.all(r.x == 0.0)
    assert r.metrics["stabilized"] is True


def test_zero_input_from_tilted_start_falls():
    """Without control the pendulum falls, and the metrics say so."""
    sc = variant("paper-case1", {"simulation.duration": 2.0})
    r = dipctl.simulate(sc, Constant(0.0))
    assert np.abs(r.x[:, 1:3]).max() > np.pi / 2
    assert r.metrics["stabilized"] is False


def test_custom_controller_object_is_used():
    sc = variant("paper-case1", {"simulation.duration": 0.5})
    K = dipctl.lqr_gain(sc)

    class Half:
        name = "half-lqr"

        def evaluate(self, x, **_):
            return -0.5 * (K @ x)

    r = dipctl.simulate(sc, Half())
    assert r.controller == "half-lqr"
    np.testing.assert_allclose(r.u, -0.5 * (r.x[:-1] @ K.T)[:, 0], atol=1e-12)
    ref = dipctl.simulate(sc, "lqr")
    assert np.abs(r.u - ref.u).max() > 0.1  # really a different controller


@pytest.mark.parametrize("value,expected", [(1e6, 12.0), (-1e6, -12.0), (3.5, 3.5)])
def test_actuator_saturates(value, expected):
    sc = variant("paper-case1", {"simulation.duration": 0.05})
    r = dipctl.simulate(sc, Constant(value))
    assert np.all(r.u == expected)
    assert r.metrics["u_peak"] == abs(expected)


def test_actuator_uses_scenario_bounds():
    sc = variant("paper-case1", {"simulation.duration": 0.05, "mpc.input_bounds": [-3, 5]})
    assert np.all(dipctl.simulate(sc, Constant(1e6)).u == 5.0)
    assert np.all(dipctl.simulate(sc, Constant(-1e6)).u == -3.0)


def test_case4_disturbance_and_metric_window():
    sc = variant("paper-case4", {"simulation.duration": 3.0,
                                 "simulation.initial_state": {"theta1_deg": 3}})
    r = dipctl.simulate(sc, "lqr")
    k = int(np.flatnonzero(np.isclose(r.t, 0.5))[0])
    assert k == 100
    assert r.x[k, 0] == 0.1  # set exactly at t = 0.5 s
    assert abs(r.x[k - 1, 0] - 0.1) > 1e-3  # and not before
    # the other components keep their values: continuous across the reset
    assert np.abs(r.x[k, 1:] - r.x[k - 1, 1:]).max() < 0.05
    # metrics over t >= 0.5 s only, computed here from the trajectory
    w = r.t >= 0.5 - 1e-12
    tw, xw = r.t[w], r.x[w]
    m = r.metrics
    assert m["theta1_peak_deg"] == pytest.approx(np.degrees(np.abs(xw[:, 1]).max()))
    assert m["theta1_peak_deg"] < 3.0 - 1e-3  # the initial 3 degrees are before the window
    assert m["cart_peak_m"] == pytest.approx(np.abs(xw[:, 0]).max())
    a = np.abs(xw[:, 0])
    last = np.flatnonzero(a > 0.02 * a.max())[-1]
    assert m["cart_settling_s"] == pytest.approx(tw[last] - 0.5)
    assert m["u_peak"] == pytest.approx(np.abs(r.u[w[:-1]]).max())


def test_case4_packaged_disturbance_from_rest():
    sc = variant("paper-case4", {"simulation.duration": 1.0})
    r = dipctl.simulate(sc, "lqr")
    assert np.all(r.x[:100] == 0.0)
    assert r.x[100, 0] == 0.1 and np.all(r.x[100, 1:] == 0.0)
    assert r.metrics["cart_peak_m"] >= 0.1


def test_online_mpc_evaluate_shapes_and_values():
    sc = variant("paper-case1", {})
    mpc = dipctl.online_mpc(sc)
    rng = np.random.default_rng(5)
    lo, hi = sc.box_bounds()
    X = rng.uniform(lo, hi, size=(8, 6))
    single = mpc.evaluate(X[0])
    assert single.shape == (1,)
    batch = mpc.evaluate(X)
    assert batch.shape == (8, 1)
    for i in range(8):
        assert batch[i, 0] == pytest.approx(mpc.evaluate(X[i])[0], abs=1e-12)
    assert np.all(batch >= -12 - 1e-9) and np.all(batch <= 12 + 1e-9)
    # near the origin the constraints are inactive: the law is linear, u = -(H^-1 F)[0] x
    p = mpc.problem
    x = 1e-3 * X[1]
    gain = np.linalg.solve(p.H, p.F)[0]
    assert mpc.evaluate(x)[0] == pytest.approx(-(gain @ x), rel=1e-6)
    assert mpc.evaluate(-x)[0] == pytest.approx(gain @ x, rel=1e-6)


def test_online_mpc_closed_loop_short():
    sc = variant("paper-case1", {"simulation.duration": 0.5})
    r = dipctl.simulate(sc, "mpc")
    assert r.controller == "mpc"
    assert r.metrics.get("unsolved_steps", 0) == 0
    assert np.all(np.abs(r.u) <= 12)
    # starts close to LQR and the cart moves the same way
    K = dipctl.lqr_gain(sc)
    assert np.sign(r.u[0]) == np.sign(-(K @ r.x[0])[0])
