"""The measurement noise and the steady-state Kalman filter, against independent references."""

import textwrap

import control
import numpy as np
import pytest
import scipy.linalg

import dipctl
from dipctl.design import linear_model
from dipctl.estimator import kalman_filter, measurement_noise, scenario_kalman
from dipctl.metrics import ESTIMATE_METRICS
from dipctl.scenario import ScenarioError, parse_scenario

RIG = """
measurement:
  states: [cart, theta1, theta2]
  noise: {cart: 0.001, theta1_deg: 0.1, theta2_deg: 0.1}
  seed: 7
  estimator: kalman
  process_noise: 0.5
"""


def scenario(extra: str = RIG, duration: float = 2.0, name: str = "noisy"):
    text = f"name: {name}\nsimulation:\n  duration: {duration}\n  initial_state: " \
           "{theta1_deg: 2}\n" + textwrap.dedent(extra)
    return parse_scenario(text, source=f"{name}.yaml")


@pytest.fixture(scope="module")
def design():
    sc = scenario()
    model = linear_model(sc)
    return sc, model, scenario_kalman(sc)


def test_gain_is_python_controls_and_solves_the_dare(design):
    sc, model, kf = design
    C = np.eye(6)[[0, 1, 2]]
    R = np.diag([0.001, np.radians(0.1), np.radians(0.1)]) ** 2
    W = np.array([[0.5**2]])
    # python-control, called here on its own: the predictor gain L = A M.
    L, _, poles = control.dlqe(model.A, model.B, C, W, R)
    np.testing.assert_allclose(kf.L, L, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(model.A @ kf.M, L, rtol=1e-8, atol=1e-10)
    # The Riccati equation solved by scipy, and the filtered gain from its solution.
    P = scipy.linalg.solve_discrete_are(model.A.T, C.T, model.B @ W @ model.B.T, R)
    np.testing.assert_allclose(kf.P, P, rtol=1e-7, atol=1e-14)
    M = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
    np.testing.assert_allclose(kf.M, M, rtol=1e-7, atol=1e-10)
    # Stable error dynamics.
    assert np.abs(np.linalg.eigvals(model.A - L @ C)).max() < 1.0
    np.testing.assert_allclose(np.sort_complex(kf.poles), np.sort_complex(poles), atol=1e-9)


def test_estimate_converges_on_the_linear_model_without_noise(design):
    """From a wrong prior, the error decays to zero (error dynamics (I - M C) A)."""
    sc, model, kf = design
    K = dipctl.lqr_gain(sc)
    rng = np.random.default_rng(1)
    x = np.array([0.02, 0.03, -0.02, 0.1, 0.2, -0.3])
    prior = np.zeros(6)
    errors = []
    for _ in range(3000):
        x_est = kf.correct(prior, x[list(kf.measured)])
        errors.append(np.abs(x_est - x).max())
        # The LQR on the estimate keeps the (unstable) model bounded; a dither excites it.
        u = float(-(K @ x_est)[0] + rng.uniform(-1, 1))
        x = model.A @ x + model.B[:, 0] * u
        prior = kf.predict(x_est, u)
    assert errors[0] > 1e-2
    assert errors[-1] < 1e-9 * errors[0]
    # at the rate of the slowest pole of the error dynamics (I - M C) A
    C = np.eye(6)[list(kf.measured)]
    rho = np.abs(np.linalg.eigvals((np.eye(6) - kf.M @ C) @ model.A)).max()
    assert errors[2000] / errors[1000] == pytest.approx(rho**1000, rel=0.5)


def test_error_covariance_matches_the_theory(design):
    """With the noise the filter was designed for, the empirical covariance of the estimate's
    error is the filtered covariance (I - M C) P (Monte Carlo, 40,000 samples)."""
    sc, model, kf = design
    K = dipctl.lqr_gain(sc)
    rng = np.random.default_rng(2)
    C = np.eye(6)[list(kf.measured)]
    std = np.array([0.001, np.radians(0.1), np.radians(0.1)])
    n = 40_000
    x = np.zeros(6)
    x_est = np.zeros(6)
    err = np.empty((n, 6))
    w = rng.standard_normal(n) * 0.5
    v = rng.standard_normal((n, 3)) * std
    for k in range(n):
        # The model the filter assumes: a force noise through B, noise on the measurements.
        # (the LQR on the estimate keeps the unstable model bounded; the error does not
        # depend on the input)
        u = float(-(K @ x_est)[0])
        prior = kf.predict(x_est, u)
        x = model.A @ x + model.B[:, 0] * (u + w[k])
        x_est = kf.correct(prior, C @ x + v[k])
        err[k] = x_est - x
    expected = (np.eye(6) - kf.M @ C) @ kf.P
    empirical = np.cov(err[1000:].T)
    np.testing.assert_allclose(np.sqrt(np.diag(empirical)), np.sqrt(np.diag(expected)),
                               rtol=0.05)


def test_noise_is_seeded_and_the_same_for_every_controller():
    sc = scenario()
    a, b = measurement_noise(sc, 400), measurement_noise(sc, 400)
    assert np.array_equal(a, b) and a.shape == (400, 3)
    np.testing.assert_allclose(a.std(axis=0), [0.001, np.radians(0.1), np.radians(0.1)],
                               rtol=0.15)
    other = measurement_noise(scenario(RIG.replace("seed: 7", "seed: 8")), 400)
    assert not np.allclose(a, other)


class Recorder:
    """A gain (the LQR's) that records the states it is given."""

    def __init__(self, K):
        self.K = K
        self.seen = []

    def evaluate(self, x):
        self.seen.append(np.array(x))
        return -(self.K @ x)


def test_the_controller_gets_the_estimate_rebuilt_from_the_documented_noise():
    sc = scenario()
    kf = scenario_kalman(sc)
    ctrl = Recorder(dipctl.lqr_gain(sc))
    r = dipctl.simulate(sc, ctrl)
    n = r.u.size
    assert np.array_equal(np.array(ctrl.seen), r.x_est)
    # The estimate, sample by sample, from the true states, the noise of measurement_noise and
    # the applied inputs (the filter's prior starts at the initial state).
    noise = measurement_noise(sc, n)
    prior = sc.initial_state()
    for k in range(n):
        if k:
            prior = kf.A @ r.x_est[k - 1] + kf.B[:, 0] * r.u[k - 1]
        y = r.x[k, [0, 1, 2]] + noise[k]
        expected = prior + kf.M @ (y - prior[[0, 1, 2]])
        np.testing.assert_allclose(r.x_est[k], expected, rtol=1e-12, atol=1e-15)
    # The metrics are of the true state; the estimate's error is reported on its own.
    assert r.metrics["theta1_peak_deg"] == pytest.approx(np.degrees(np.abs(r.x[:, 1]).max()))
    err = r.x_est - r.x[:-1]
    assert r.metrics["estimate_rms_error_cart_m"] == pytest.approx(
        np.sqrt(np.mean(err[:, 0] ** 2)))
    assert r.metrics["estimate_rms_error_theta2_rate_degps"] == pytest.approx(
        np.degrees(np.sqrt(np.mean(err[:, 5] ** 2))))
    # Filtering: the angle estimates are better than the raw measurements (0.1 deg).
    assert r.metrics["estimate_rms_error_theta1_deg"] < 0.1


def test_two_controllers_see_the_same_noise():
    """mpc and lqr differ in their inputs but see the same measurement noise: the innovation
    y_k - C x_k, rebuilt from each run, is the same noise."""
    sc = scenario(duration=0.3)
    kf = scenario_kalman(sc)
    runs = [dipctl.simulate(sc, name) for name in ("lqr", "mpc")]
    recovered = []
    for r in runs:
        n = r.u.size
        prior = np.vstack([sc.initial_state(), r.x_est[:-1] @ kf.A.T + np.outer(r.u[:-1],
                                                                               kf.B[:, 0])])
        # x_est = prior + M (y - C prior): M has full column rank, so y - C prior is recovered.
        innovation = np.linalg.lstsq(kf.M, (r.x_est - prior).T, rcond=None)[0].T
        recovered.append(innovation + prior[:, :3] - r.x[:n, :3])
    assert not np.allclose(runs[0].u, runs[1].u)
    np.testing.assert_allclose(recovered[0], recovered[1], atol=1e-12)
    np.testing.assert_allclose(recovered[0], measurement_noise(sc, runs[0].u.size), atol=1e-12)


def test_true_state_estimator_ignores_the_noise():
    noisy = scenario(RIG.replace("estimator: kalman", "estimator: true_state"))
    plain = scenario("")
    a, b = dipctl.simulate(noisy, "lqr"), dipctl.simulate(plain, "lqr")
    assert np.array_equal(a.x, b.x) and a.x_est is None
    assert not set(ESTIMATE_METRICS) & set(a.metrics)


def test_kalman_filter_refuses_nothing_it_needs(design):
    _, model, _ = design
    kf = kalman_filter(model.A, model.B, (0, 2), [0.01, 0.01], 2.0)
    assert kf.M.shape == (6, 2) and np.abs(kf.poles).max() < 1.0


def test_unknown_measured_state_is_named():
    with pytest.raises(ScenarioError) as info:
        parse_scenario("name: bad\nmeasurement: {states: [theta3]}\n", source="bad.yaml")
    assert any(p.startswith("bad.yaml:2: measurement.states.0: must be 'cart'")
               for p in info.value.problems), info.value.problems


@pytest.mark.parametrize("section, path, fragment", [
    ("measurement: {noise: {cart: -0.1}}", "measurement.noise.cart", "must be >= 0"),
    ("measurement: {states: [cart], noise: {theta1: 0.1}}", "measurement.noise.theta1",
     "is not measured"),
    ("measurement: {states: [cart], noise: {theta1_deg: 0.1}}", "measurement.noise.theta1_deg",
     "is not measured"),
    ("measurement: {states: [cart, theta1], noise: {cart: 0.1}, estimator: kalman}",
     "measurement.states.1", "needs a noise > 0"),
    ("measurement: {states: [cart, cart]}", "measurement.states.1", "duplicate state"),
    ("measurement: {states: []}", "measurement.states", "at least 1"),
    ("measurement: {states: [cart_velocity], noise: {cart_velocity: 0.1}, estimator: kalman}",
     "measurement.states", "does not show in the measured states"),
    ("measurement: {seed: -1}", "measurement.seed", "between 0 and"),
    ("measurement: {seed: 1.5}", "measurement.seed", "integer"),
    ("measurement: {process_noise: 0}", "measurement.process_noise", "greater than 0"),
    ("measurement: {estimator: luenberger}", "measurement.estimator", "'true_state' or"),
    ("measurement: {noise: {cart: .inf}}", "measurement.noise.cart", "finite"),
])
def test_bad_measurement_is_refused_by_line(section, path, fragment):
    text = f"name: bad\n{section}\n"
    with pytest.raises(ScenarioError) as info:
        parse_scenario(text, source="bad.yaml")
    problems = info.value.problems
    assert len(problems) == 1, problems
    assert problems[0].startswith("bad.yaml:2: ") and f": {path}: " in problems[0], problems
    assert fragment in problems[0], problems
