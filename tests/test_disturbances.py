"""Force and torque disturbances inside the plant integration, against exact references."""

import dataclasses
import textwrap

import numpy as np
import pytest

import dipctl
from dipctl.plant import (
    ExternalLoad,
    PlantParameters,
    dynamics,
    integrate_sample,
    mass_matrix,
    rk4_step,
)
from dipctl.scenario import ScenarioError, parse_scenario

# No cart friction: the horizontal momentum then changes only by the external forces. The link
# damping stays (it acts on the angles only).
FREE = dataclasses.replace(PlantParameters(), cart_friction=0.0)


def momentum(x, p):
    """Horizontal momentum of cart and links, dT/d(cart_velocity) (kg m/s)."""
    return (mass_matrix(x[..., :3], p)[..., 0, :] * x[..., 3:]).sum(axis=-1)


def centre_of_mass(x, p):
    """Horizontal position of the centre of mass of cart and links (m)."""
    m, m1, m2 = p.cart_mass, p.link1_mass, p.link2_mass
    l1, l2 = p.link1_length, p.link2_length
    th1, th2 = x[..., 1], x[..., 2]
    total = (m * x[..., 0] + m1 * (x[..., 0] + 0.5 * l1 * np.sin(th1))
             + m2 * (x[..., 0] + l1 * np.sin(th1) + 0.5 * l2 * np.sin(th2)))
    return total / (m + m1 + m2)


def run_samples(x0, loads, p, ts=0.005, samples=60, substeps=1, u=0.0):
    """The plant sample by sample with integrate_sample; states (samples + 1, 6)."""
    x = np.empty((samples + 1, 6))
    x[0] = x0
    for k in range(samples):
        x[k + 1] = integrate_sample(x[k], u, k * ts, ts, p, substeps, loads)
    return x


def test_torque_is_the_generalised_force_on_its_own_link():
    """dynamics with couples = without + D1(q)^-1 [0, tau1, tau2] (the matrix form)."""
    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, (20, 6)) * [1, np.pi, np.pi, 2, 8, 8]
    tau = (0.7, -0.3)
    diff = dynamics(x, 1.5, FREE, tau) - dynamics(x, 1.5, FREE)
    # (b as a stack of column vectors: numpy < 2 reads a 1-D b against a stack as a matrix)
    b = np.broadcast_to(np.array([0.0, *tau])[:, None], (len(x), 3, 1))
    expected = np.linalg.solve(mass_matrix(x[:, :3], FREE), b)[..., 0]
    np.testing.assert_allclose(diff[:, :3], 0.0, atol=0)
    np.testing.assert_allclose(diff[:, 3:], expected, rtol=1e-10, atol=1e-12)
    # One state and a batch of states take the same path.
    one = rk4_step(x[0], 1.5, 0.01, FREE, 2, tau)
    np.testing.assert_allclose(rk4_step(x[:3], 1.5, 0.01, FREE, 2, tau)[0], one,
                               rtol=1e-13, atol=1e-14)


def test_power_balance_with_couples():
    """dE/dt = u v + tau1 w1 + tau2 w2 - 2R: a couple does work on its own link's angle."""
    rng = np.random.default_rng(5)
    x = rng.uniform(-1, 1, (20, 6)) * [1, np.pi, np.pi, 2, 8, 8]
    tau = (0.4, -0.9)
    h = 1e-6
    f = dynamics(x, 0.0, FREE, tau)
    de_dt = (dipctl.plant.energy(x + h * f, FREE) - dipctl.plant.energy(x - h * f, FREE)) / (2 * h)
    two_r = FREE.link1_damping * x[:, 4] ** 2 + FREE.link2_damping * x[:, 5] ** 2
    np.testing.assert_allclose(de_dt, tau[0] * x[:, 4] + tau[1] * x[:, 5] - two_r,
                               rtol=1e-6, atol=1e-6)


def test_cart_push_moves_the_centre_of_mass_as_a_free_mass():
    """With no cart friction and u = 0, M x_cm'' = F(t) exactly, whatever the links do: the
    centre of mass moves as a free cart of mass M under the push, and the momentum grows by
    F * duration. The push starts and ends inside samples (0.5012 s, 0.0977 s at Ts = 5 ms)."""
    start, duration, force = 0.1012, 0.0977, 5.0
    loads = (ExternalLoad(start, start + duration, force=force),)
    x0 = np.array([0.0, 0.05, -0.03, 0.0, 0.2, -0.1])
    ts, samples = 0.005, 60
    x = run_samples(x0, loads, FREE, ts, samples, substeps=4)
    total_mass = FREE.cart_mass + FREE.link1_mass + FREE.link2_mass
    t_end = samples * ts
    # Hand integration of the free mass: v_cm jumps by F T / M, x_cm is piecewise quadratic.
    v0 = momentum(x0, FREE) / total_mass
    end = start + duration
    expected_x = (centre_of_mass(x0, FREE) + v0 * t_end
                  + force / total_mass * (0.5 * duration**2 + duration * (t_end - end)))
    assert momentum(x[-1], FREE) - momentum(x0, FREE) == pytest.approx(force * duration,
                                                                        rel=1e-9)
    assert centre_of_mass(x[-1], FREE) == pytest.approx(expected_x, abs=1e-10)
    # The links really moved (the check is not of a rigid body).
    assert np.abs(x[:, 1:3] - x0[1:3]).max() > 0.05
    # A push rounded to the sample grid would miss the momentum by F * (rounding) >> 1e-9.
    rounded = (ExternalLoad(0.1, 0.2, force=force),)
    xr = run_samples(x0, rounded, FREE, ts, samples, substeps=4)
    assert abs(momentum(xr[-1], FREE) - momentum(x0, FREE) - force * duration) > 1e-3


def test_couples_leave_the_horizontal_momentum_unchanged():
    loads = (ExternalLoad(0.0213, 0.0731, torque1=0.3, torque2=-0.2),)
    x0 = np.array([0.0, 0.05, -0.03, 0.1, 0.0, 0.0])
    x = run_samples(x0, loads, FREE, samples=40, substeps=4)
    free = run_samples(x0, (), FREE, samples=40, substeps=4)
    # (to RK4's accuracy: the momentum is not linear in the state, so RK4 does not keep it
    # exactly; a couple mapped onto the cart would change it by ~1e-2)
    assert momentum(x[-1], FREE) == pytest.approx(momentum(x0, FREE), abs=1e-10)
    assert np.abs(x[-1] - free[-1]).max() > 1e-2  # and they act


def test_split_integration_converges_at_fourth_order():
    """A push switched inside the sub-steps: halving them cuts the error ~16x (a step across
    the switch would give first order)."""
    loads = (ExternalLoad(0.0113, 0.0671, force=4.0, torque2=0.05),)
    x0 = np.array([0.0, 0.3, -0.2, 0.0, 0.0, 0.0])

    def final(substeps):
        return integrate_sample(x0, 1.0, 0.0, 0.1, FREE, substeps, loads)

    reference = final(1024)
    errors = [np.abs(final(n) - reference).max() for n in (16, 32)]
    assert 12.0 < errors[0] / errors[1] < 20.0


def test_no_load_is_exactly_rk4_step():
    x0 = np.array([0.01, 0.05, -0.03, 0.0, 0.2, -0.1])
    p = PlantParameters()
    outside = (ExternalLoad(1.0, 2.0, force=3.0),)  # acts after the interval
    for loads in ((), outside):
        assert np.array_equal(integrate_sample(x0, 0.7, 0.0, 0.005, p, 3, loads),
                              rk4_step(x0, 0.7, 0.005, p, 3))
    batch = np.tile(x0, (4, 1))
    assert np.array_equal(integrate_sample(batch, 0.7, 0.0, 0.005, p, 3, outside),
                          rk4_step(batch, 0.7, 0.005, p, 3))


def test_overlapping_loads_add():
    x0 = np.array([0.0, 0.1, 0.0, 0.0, 0.0, 0.0])
    two = (ExternalLoad(0.0, 0.02, force=1.0), ExternalLoad(0.0, 0.02, force=2.0, torque1=0.1))
    one = (ExternalLoad(0.0, 0.02, force=3.0, torque1=0.1),)
    np.testing.assert_allclose(integrate_sample(x0, 0.0, 0.0, 0.02, FREE, 2, two),
                               integrate_sample(x0, 0.0, 0.0, 0.02, FREE, 2, one),
                               rtol=1e-13, atol=1e-15)


def test_invalid_load_is_refused():
    with pytest.raises(ValueError, match="end"):
        ExternalLoad(0.5, 0.5, force=1.0)
    with pytest.raises(ValueError, match="finite"):
        ExternalLoad(0.0, 1.0, force=float("nan"))


# --------------------------------------------------------------------------------------------
# In the closed loop


def scenario(disturbances: str, extra: str = ""):
    text = textwrap.dedent("""
        name: push
        plant: {cart_friction: 0.0}
        simulation:
          duration: 0.35
          substeps: 4
          disturbances:
        """) + textwrap.indent(textwrap.dedent(disturbances), "    ") + textwrap.dedent(extra)
    return parse_scenario(text, source="push.yaml")


class Zero:
    def evaluate(self, x):
        return np.zeros(1)


def test_closed_loop_push_gives_the_impulse_and_opens_the_metric_window():
    sc = scenario("""
        - {time: 0.2013, force: 5.0, duration: 0.0977}
        """)
    r = dipctl.simulate(sc, Zero())
    assert np.all(r.x[:41] == 0.0)  # at rest until the push (sample 40 is t = 0.2 s)
    p = sc.plant_parameters()
    assert momentum(r.x[-1], p) == pytest.approx(5.0 * 0.0977, rel=1e-9)
    # The metrics' window starts at the push: the peaks are the trajectory's after 0.2013 s.
    w = r.t >= 0.2013 - 1e-12
    assert r.metrics["theta1_peak_deg"] == pytest.approx(np.degrees(np.abs(r.x[w, 1]).max()))
    # The LQR catches the push.
    lqr = dipctl.simulate(sc.model_copy(update={"simulation": sc.simulation.model_copy(
        update={"duration": 6.0})}), "lqr")
    assert lqr.metrics["stabilized"] and lqr.metrics["cart_peak_m"] > 0.01


def test_torque_entry_in_a_scenario():
    sc = scenario("""
        - {time: 0.1, torque: {theta2: -0.05}, duration: 0.05}
        """)
    (load,) = sc.disturbance_loads()
    assert (load.start, load.end, load.force, load.torque1, load.torque2) == (
        0.1, pytest.approx(0.15), 0.0, 0.0, -0.05)
    r = dipctl.simulate(sc, Zero())
    assert r.x[-1, 2] < -0.01  # the upper link tipped backwards
    assert momentum(r.x[-1], sc.plant_parameters()) == pytest.approx(0.0, abs=1e-10)


@pytest.mark.parametrize("entry, path, fragment", [
    ("{time: 0.1, force: 5}", "simulation.disturbances.0.duration", "required with force"),
    ("{time: 0.1, force: 5, duration: 0}", "simulation.disturbances.0.duration",
     "greater than 0"),
    ("{time: 0.1, force: 5, duration: -1}", "simulation.disturbances.0.duration",
     "greater than 0"),
    ("{time: 0.1, force: 2.0e6, duration: 0.1}", "simulation.disturbances.0.force",
     "between -1e+06 and 1e+06"),
    ("{time: 0.1, force: .nan, duration: 0.1}", "simulation.disturbances.0.force", "finite"),
    ("{time: 0.1, force: '5', duration: 0.1}", "simulation.disturbances.0.force",
     "without quotes"),
    ("{time: 0.1, set: {cart: 0.1}, force: 5, duration: 0.1}",
     "simulation.disturbances.0.force", "either sets states"),
    ("{time: 0.1, set: {cart: 0.1}, duration: 0.1}", "simulation.disturbances.0.duration",
     "either sets states"),
    ("{time: 0.1}", "simulation.disturbances.0", "give set"),
    ("{time: 0.1, torque: {}, duration: 0.1}", "simulation.disturbances.0.torque",
     "theta1 and/or theta2"),
    ("{time: 0.1, torque: {theta3: 1}, duration: 0.1}",
     "simulation.disturbances.0.torque.theta3", "unknown key"),
    ("{time: 2.0, force: 1, duration: 0.1}", "simulation.disturbances.0.time",
     "must be <= simulation.duration"),
    ("{time: 0.1, force: 1.0e5, duration: 0.1}", "simulation.disturbances",
     "the input and the pushes together"),
    ("{time: 0.1, torque: {theta1: 1.0e4}, duration: 0.1}", "simulation.disturbances",
     "the input and the pushes together"),
])
def test_bad_disturbances_are_refused_by_line(entry, path, fragment):
    text = f"name: bad\nsimulation:\n  duration: 1.0\n  disturbances:\n    - {entry}\n"
    with pytest.raises(ScenarioError) as info:
        parse_scenario(text, source="bad.yaml")
    problems = info.value.problems
    assert len(problems) == 1, problems
    assert problems[0].startswith("bad.yaml:") and f": {path}: " in problems[0]
    assert fragment in problems[0]
    line = int(problems[0].split(":")[1])
    assert line in (4, 5)
