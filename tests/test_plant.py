"""Tests of the nonlinear DIPC model, its linearisation and its discretisation."""

from __future__ import annotations

import dataclasses

import control
import numpy as np
import pytest
import scipy.signal

from dipctl.plant import (
    STATE_NAMES,
    PlantParameters,
    discretize,
    dynamics,
    energy,
    gravity_vector,
    linearize,
    mass_matrix,
    rk4_step,
    velocity_matrix,
)

STUDY = PlantParameters()
UNDAMPED = dataclasses.replace(STUDY, cart_friction=0.0, link1_damping=0.0, link2_damping=0.0)
# A large-angle start: 30 deg and -20 deg, at rest.
LARGE_ANGLE_START = np.array([0.0, np.deg2rad(30.0), np.deg2rad(-20.0), 0.0, 0.0, 0.0])


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


def random_states(rng: np.random.Generator, n: int) -> np.ndarray:
    """States over wide angles and rates, shape (n, 6)."""
    scale = np.array([1.0, np.pi, np.pi, 2.0, 8.0, 8.0])
    return rng.uniform(-1.0, 1.0, size=(n, 6)) * scale


def finite_difference_jacobians(p: PlantParameters, h: float = 1e-6) -> tuple[np.ndarray, ...]:
    """Central differences of ``dynamics`` at the origin: A (6, 6), B (6, 1)."""
    a = np.zeros((6, 6))
    for j in range(6):
        step = np.zeros(6)
        step[j] = h
        a[:, j] = (dynamics(step, 0.0, p) - dynamics(-step, 0.0, p)) / (2.0 * h)
    b = ((dynamics(np.zeros(6), h, p) - dynamics(np.zeros(6), -h, p)) / (2.0 * h))[:, None]
    return a, b


def simulate(x0: np.ndarray, p: PlantParameters, dt: float, steps: int) -> np.ndarray:
    """Unforced RK4 trajectory, shape (steps + 1, 6)."""
    out = np.empty((steps + 1, 6))
    out[0] = x0
    for k in range(steps):
        out[k + 1] = rk4_step(out[k], 0.0, dt, p)
    return out


def test_state_names():
    assert STATE_NAMES == (
        "cart",
        "theta1",
        "theta2",
        "cart_velocity",
        "theta1_rate",
        "theta2_rate",
    )


def test_invalid_parameters_are_refused():
    with pytest.raises(ValueError, match="damping"):
        PlantParameters(damping="joint")
    with pytest.raises(ValueError, match="link1_length"):
        PlantParameters(link1_length=0.0)


@pytest.mark.parametrize("damping", ["absolute", "relative"])
def test_upright_is_an_equilibrium(damping):
    p = dataclasses.replace(STUDY, damping=damping)
    assert np.array_equal(dynamics(np.zeros(6), 0.0, p), np.zeros(6))
    assert np.array_equal(dynamics(np.zeros((3, 6)), np.zeros(3), p), np.zeros((3, 6)))


@pytest.mark.parametrize("damping", ["absolute", "relative"])
@pytest.mark.parametrize("gravity", [9.81, 9.8])
def test_linearisation_equals_finite_differences(damping, gravity):
    p = dataclasses.replace(STUDY, damping=damping, gravity=gravity)
    ac, bc = linearize(p)
    a_fd, b_fd = finite_difference_jacobians(p)
    assert ac.shape == (6, 6) and bc.shape == (6, 1)
    # Relative to the largest entry: the smallest entries (damping, ~1e-3) are far below it.
    np.testing.assert_allclose(ac, a_fd, rtol=1e-6, atol=1e-6 * np.abs(ac).max())
    np.testing.assert_allclose(bc, b_fd, rtol=1e-6, atol=1e-6 * np.abs(bc).max())


def test_mass_matrix_is_symmetric_positive_definite(rng):
    q = random_states(rng, 200)[:, :3]
    d1 = mass_matrix(q, STUDY)
    assert d1.shape == (200, 3, 3)
    np.testing.assert_array_equal(d1, np.swapaxes(d1, -1, -2))
    assert np.linalg.eigvalsh(d1).min() > 0.0
    np.testing.assert_array_equal(mass_matrix(q[7], STUDY), d1[7])


def test_dynamics_vectorised_equals_loop(rng):
    x = random_states(rng, 50)
    u = rng.uniform(-12.0, 12.0, size=50)
    batched = dynamics(x, u, STUDY)
    looped = np.array([dynamics(x[i], u[i], STUDY) for i in range(50)])
    np.testing.assert_allclose(batched, looped, rtol=1e-13, atol=1e-13)
    # u as (n, 1), and a single state with u of shape (1,), give the same numbers.
    np.testing.assert_allclose(dynamics(x, u[:, None], STUDY), batched, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(dynamics(x[3], u[3:4], STUDY), batched[3], rtol=1e-13, atol=1e-13)
    stepped = rk4_step(x, u, 0.01, STUDY, substeps=2)
    looped = np.array([rk4_step(x[i], u[i], 0.01, STUDY, substeps=2) for i in range(50)])
    np.testing.assert_allclose(stepped, looped, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("damping", ["absolute", "relative"])
def test_dynamics_equals_the_matrix_form(rng, damping):
    """The closed-form solve in dynamics equals D1^-1 (H u - D2 qdot - D3) solved by LAPACK."""
    p = dataclasses.replace(STUDY, damping=damping)
    x = random_states(rng, 30)
    u = rng.uniform(-12.0, 12.0, size=30)
    q, qdot = x[:, :3], x[:, 3:]
    rhs = -np.einsum("nij,nj->ni", velocity_matrix(q, qdot, p), qdot) - gravity_vector(q, p)
    rhs[:, 0] += u
    qddot = np.linalg.solve(mass_matrix(q, p), rhs[..., None])[..., 0]
    np.testing.assert_allclose(dynamics(x, u, p), np.hstack([qdot, qddot]), rtol=1e-12, atol=1e-12)


def test_dynamics_refuses_mismatched_input(rng):
    with pytest.raises(ValueError, match="u has shape"):
        dynamics(random_states(rng, 4), np.zeros(3), STUDY)


def test_energy_conserved_without_damping_and_input():
    # 2 s: both links fall through the bottom and whirl (rates up to ~25 rad/s).
    trajectory = simulate(LARGE_ANGLE_START, UNDAMPED, dt=2.5e-4, steps=8000)
    e = energy(trajectory, UNDAMPED)
    # The motion must really be large and fast, or conservation would prove little.
    assert np.abs(trajectory[:, 1:3]).max() > 1.0 and np.abs(trajectory[:, 4:]).max() > 3.0
    assert np.abs(e - e[0]).max() / abs(e[0]) < 1e-8


def test_energy_decreases_monotonically_with_damping():
    trajectory = simulate(LARGE_ANGLE_START, STUDY, dt=1e-3, steps=2000)
    e = energy(trajectory, STUDY)
    assert np.all(np.diff(e) < 0.0)
    assert e[0] - e[-1] > 1e-3


@pytest.mark.parametrize("damping", ["absolute", "relative"])
def test_power_balance_matches_the_dissipation_function(rng, damping):
    """dE/dt = u * cart_velocity - 2 R: checks the signs of both damping models."""
    p = dataclasses.replace(STUDY, damping=damping)
    x = random_states(rng, 20)
    u = rng.uniform(-12.0, 12.0, size=20)
    h = 1e-6
    f = dynamics(x, u, p)
    de_dt = (energy(x + h * f, p) - energy(x - h * f, p)) / (2.0 * h)
    v, w1, w2 = x[:, 3], x[:, 4], x[:, 5]
    if damping == "absolute":
        two_r = p.cart_friction * v**2 + p.link1_damping * w1**2 + p.link2_damping * w2**2
    else:
        two_r = p.cart_friction * v**2 + p.link1_damping * w1**2 + p.link2_damping * (w2 - w1) ** 2
    np.testing.assert_allclose(de_dt, u * v - two_r, rtol=1e-6, atol=1e-6)


def test_rk4_is_fourth_order():
    x0 = LARGE_ANGLE_START + np.array([0.0, 0.0, 0.0, 0.5, 1.0, -1.0])
    # 0.3 s: long enough to be strongly nonlinear (theta1 30 -> 68 deg, theta2 -20 -> -91 deg),
    # short enough that steps of 7.5 and 3.75 ms are in the asymptotic regime.
    t_final, u = 0.3, 2.0
    reference = rk4_step(x0, u, t_final, STUDY, substeps=1280)
    errors = [
        np.abs(rk4_step(x0, u, t_final, STUDY, substeps=n) - reference).max() for n in (40, 80)
    ]
    assert 12.0 < errors[0] / errors[1] < 20.0


def test_rk4_substeps_equal_repeated_steps():
    x0 = LARGE_ANGLE_START
    once = rk4_step(x0, 1.5, 0.02, STUDY, substeps=4)
    repeated = x0
    for _ in range(4):
        repeated = rk4_step(repeated, 1.5, 0.005, STUDY)
    np.testing.assert_allclose(once, repeated, rtol=1e-14, atol=1e-14)


def test_rk4_near_upright_equals_the_zoh_model(rng):
    """Small deviations: the nonlinear step over Ts matches A x + B u of the ZOH model."""
    ts = 0.01
    a, b = discretize(*linearize(STUDY), ts)
    x0 = 1e-6 * rng.standard_normal(6)
    u = 1e-6
    stepped = rk4_step(x0, u, ts, STUDY, substeps=10)
    linear = a @ x0 + b[:, 0] * u
    # Nonlinear terms are O(|x|^3) here and RK4's error O((Ts/10)^4): both far below 1e-9.
    assert np.abs(stepped - linear).max() < 1e-9 * np.abs(linear).max()


@pytest.mark.parametrize("ts", [0.01, 0.05])
def test_zoh_equals_python_control_and_scipy(ts):
    ac, bc = linearize(STUDY)
    a, b = discretize(ac, bc, ts)
    sys_d = control.c2d(control.ss(ac, bc, np.eye(6), np.zeros((6, 1))), ts, "zoh")
    np.testing.assert_allclose(a, sys_d.A, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(b, sys_d.B, rtol=0.0, atol=1e-12)
    a_sp, b_sp, *_ = scipy.signal.cont2discrete((ac, bc, np.eye(6), np.zeros((6, 1))), ts, "zoh")
    np.testing.assert_allclose(a, a_sp, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(b, b_sp, rtol=0.0, atol=1e-12)


# The study's eq. (18): rows 4-6 of Ac and Bc, as printed (2-3 significant digits).
PRINTED_AC_LOWER = np.array(
    [
        [0.0, -8.27, 0.92, -0.0066, 0.011, -0.0037],
        [0.0, 71.66, -27.56, 0.017, -0.098, 0.11],
        [0.0, -82.69, 67.99, 0.0056, 0.11, -0.28],
    ]
)
PRINTED_BC_LOWER = np.array([2.19, -5.63, -1.88])
# Half a unit in the last printed digit of each entry (printed zeros are exact).
PRINTED_AC_HALF_UNIT = 0.5 * np.array(
    [
        [0.0, 0.01, 0.01, 0.0001, 0.001, 0.0001],
        [0.0, 0.01, 0.01, 0.001, 0.001, 0.01],
        [0.0, 0.01, 0.01, 0.0001, 0.01, 0.01],
    ]
)
PRINTED_BC_HALF_UNIT = 0.5 * np.array([0.01, 0.01, 0.01])
# Entries (0-based, in the full 6x6 / 6x1) where the study's print is wrong: its row 6 has the
# opposite sign of what the derivation gives, and the symmetry of D1(0)^-1 confirms it
# (Ac[5, 3] = -v1 * inv(D1)[2, 0] and Bc[5] = inv(D1)[2, 0], while inv(D1)[0, 2] = inv(D1)[2, 0]
# gives Ac[3, 5] = -v3 * inv(D1)[0, 2] = -0.00375 < 0, printed with the sign we get).
EXCLUDED_AC = [(5, 3)]
EXCLUDED_BC = [5]


def test_linearisation_agrees_with_the_study_eq18_at_g_9_8():
    ac, bc = linearize(dataclasses.replace(STUDY, gravity=9.8))
    np.testing.assert_array_equal(ac[:3], np.hstack([np.zeros((3, 3)), np.eye(3)]))
    np.testing.assert_array_equal(bc[:3], np.zeros((3, 1)))

    included_ac = np.ones((3, 6), dtype=bool)
    for i, j in EXCLUDED_AC:
        included_ac[i - 3, j] = False
    included_bc = np.ones(3, dtype=bool)
    for i in EXCLUDED_BC:
        included_bc[i - 3] = False
    # A 0.1 % margin only so that exact halves (e.g. -0.00375 printed -0.0037) pass.
    ac_miss = np.abs(ac[3:] - PRINTED_AC_LOWER) - 1.001 * PRINTED_AC_HALF_UNIT
    bc_miss = np.abs(bc[3:, 0] - PRINTED_BC_LOWER) - 1.001 * PRINTED_BC_HALF_UNIT
    assert np.all(ac_miss[included_ac] <= 0.0), ac[3:]
    assert np.all(bc_miss[included_bc] <= 0.0), bc[3:, 0]

    # The excluded entries: ours are the printed magnitudes with the opposite sign.
    assert ac[5, 3] == pytest.approx(-0.005625, rel=1e-12)
    assert bc[5, 0] == pytest.approx(1.875, rel=1e-12)
    assert not ac_miss[2, 3] <= 0.0 and not bc_miss[2] <= 0.0


def test_eq18_gravity_entries_do_not_match_the_stated_g_9_81():
    ac, _ = linearize(STUDY)
    gravity_entries = [(3, 1), (4, 1), (4, 2), (5, 1), (5, 2)]
    for i, j in gravity_entries:
        miss = abs(ac[i, j] - PRINTED_AC_LOWER[i - 3, j]) - PRINTED_AC_HALF_UNIT[i - 3, j]
        assert miss > 0.0, (i, j, ac[i, j])


def test_input_matrix_is_plus_inverse_mass_matrix_times_h():
    _, bc = linearize(STUDY)
    expected = np.linalg.solve(mass_matrix(np.zeros(3), STUDY), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(bc[3:, 0], expected, rtol=1e-14)
    assert bc[3, 0] > 0.0  # pushing the cart forward accelerates it forward


def rod_integral(mass: float, length: float, weights: np.ndarray, speed_sq: np.ndarray) -> float:
    """1/2 (mass/length) * integral of |v|^2 ds over [0, length] by Gauss-Legendre weights."""
    # The weights are for [-1, 1]; mapping to [0, length] scales ds by length / 2.
    return float(0.5 * (mass / length) * (0.5 * length) * np.sum(weights * speed_sq))


def rod_kinetic_energy(q: np.ndarray, qdot: np.ndarray, p: PlantParameters) -> float:
    """Kinetic energy by integrating 1/2 rho |v(s)|^2 along each rod.

    Independent of the hand derivation: positions of the material points come straight from the
    geometry (eq. 1), their velocities from a complex-step derivative of those positions along
    ``q + t qdot``, and the integral over each rod from Gauss-Legendre quadrature (exact here,
    the integrand is quadratic in the arc length).
    """
    nodes, weights = np.polynomial.legendre.leggauss(16)

    def points(qc: np.ndarray) -> tuple[np.ndarray, ...]:
        cart, th1, th2 = qc
        s1 = 0.5 * p.link1_length * (nodes + 1.0)
        s2 = 0.5 * p.link2_length * (nodes + 1.0)
        rod1 = np.stack([cart + s1 * np.sin(th1), s1 * np.cos(th1)])
        elbow = np.array([cart + p.link1_length * np.sin(th1), p.link1_length * np.cos(th1)])
        rod2 = elbow[:, None] + np.stack([s2 * np.sin(th2), s2 * np.cos(th2)])
        return np.array([cart, 0.0]), rod1, rod2

    h = 1e-30
    cart_v, rod1_v, rod2_v = (z.imag / h for z in points(q + 1j * h * qdot))
    t_cart = 0.5 * p.cart_mass * np.sum(cart_v**2)
    t_rod1 = rod_integral(p.link1_mass, p.link1_length, weights, np.sum(rod1_v**2, axis=0))
    t_rod2 = rod_integral(p.link2_mass, p.link2_length, weights, np.sum(rod2_v**2, axis=0))
    return float(t_cart + t_rod1 + t_rod2)


def test_mass_matrix_matches_kinetic_energy_of_the_rods(rng):
    # Unequal links so that a swapped L1/L2 or m1/m2 would show.
    p = dataclasses.replace(
        STUDY, link1_mass=0.3, link2_mass=0.15, link1_length=0.6, link2_length=0.35
    )
    for x in random_states(rng, 20):
        q, qdot = x[:3], x[3:]
        ours = 0.5 * qdot @ mass_matrix(q, p) @ qdot
        assert ours == pytest.approx(rod_kinetic_energy(q, qdot, p), rel=1e-12)


def test_velocity_matrix_gives_the_lagrange_velocity_terms(rng):
    """D2 qdot (without damping) = dD1/dt qdot - dT/dq, with T = 1/2 qdot^T D1(q) qdot."""
    h = 1e-6
    for x in random_states(rng, 5):
        q, qdot = x[:3], x[3:]

        def kinetic(qq: np.ndarray, qdot: np.ndarray = qdot) -> float:
            return 0.5 * qdot @ mass_matrix(qq, UNDAMPED) @ qdot

        d1_dot = (mass_matrix(q + h * qdot, UNDAMPED) - mass_matrix(q - h * qdot, UNDAMPED)) / (
            2 * h
        )
        grad_t = np.array([(kinetic(q + h * e) - kinetic(q - h * e)) / (2 * h) for e in np.eye(3)])
        expected = d1_dot @ qdot - grad_t
        np.testing.assert_allclose(
            velocity_matrix(q, qdot, UNDAMPED) @ qdot, expected, rtol=1e-6, atol=1e-7
        )
