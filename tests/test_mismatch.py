"""Model mismatch (true_plant), and the new sections left at their defaults changing nothing."""

import dataclasses

import numpy as np
import pytest
from cases import scenario_text

import dipctl
from dipctl import plant
from dipctl.design import linear_model, mpc_problem
from dipctl.explicit import closed_loop_definition
from dipctl.scenario import ScenarioError, load_scenario, parse_scenario
from dipctl.sweep import VARIED_PARAMETERS, sweep


def variant(base: str, changes: dict):
    return parse_scenario(scenario_text(changes, base), source=f"{base}-variant.yaml")


def todays_loop(sc, ctrl):
    """The closed loop as it was before pushes, noise and true_plant (an independent copy):
    resets, the controller on the true state, saturation, RK4 on ``plant``."""
    params = sc.plant_parameters()
    Ts = float(sc.sample_time)
    n = int(round(sc.simulation.duration / Ts))
    u_lo, u_hi = sc.input_bounds()
    events = sc.disturbance_events()
    t = np.arange(n + 1) * Ts
    x = np.zeros((n + 1, 6))
    u = np.zeros(n)
    x[0] = sc.initial_state()
    nxt = 0
    if hasattr(ctrl, "reset"):
        ctrl.reset()
    for k in range(n + 1):
        while nxt < len(events) and events[nxt][0] <= t[k] + 1e-9:
            for i, v in events[nxt][1].items():
                x[k, i] = v
            nxt += 1
        if k == n:
            break
        u[k] = min(max(float(np.asarray(ctrl.evaluate(x[k])).reshape(-1)[0]), u_lo), u_hi)
        x[k + 1] = plant.rk4_step(x[k], u[k], Ts, params, sc.simulation.substeps)
    return x, u


#: The new sections written out with values that must change nothing: noise that the
#: true_state estimator does not use, and a true plant equal to the model.
NEUTRAL = {
    "true_plant": {"link2_mass": 0.2, "cart_mass": 0.4},
    "measurement": {"states": ["cart", "theta1", "theta2"],
                    "noise": {"cart": 0.001, "theta1_deg": 0.1, "theta2_deg": 0.1},
                    "seed": 3, "estimator": "true_state"},
}


@pytest.mark.parametrize("base, duration", [("paper-case4", 2.0), ("cart-push", 1.5),
                                            ("paper-case2", 1.0)])
@pytest.mark.parametrize("neutral", [False, True])
def test_defaults_give_exactly_todays_trajectories(base, duration, neutral):
    changes = {"simulation.duration": duration, **(NEUTRAL if neutral else {})}
    sc = variant(base, changes)
    from dipctl.controllers import lqr_controller, online_mpc

    for make in (lqr_controller, online_mpc):
        x_ref, u_ref = todays_loop(sc, make(sc))
        r = dipctl.simulate(sc, make(sc))
        assert r.x.tobytes() == x_ref.tobytes() and r.u.tobytes() == u_ref.tobytes()
        assert r.x_est is None


def test_defaults_keep_the_partition_cache_key():
    sc = load_scenario("paper-case4")
    assert set(closed_loop_definition(sc)) == {"plant", "sample_time", "x0", "events",
                                               "duration", "substeps", "soft_penalty"}
    assert closed_loop_definition(variant("paper-case4", NEUTRAL)) == closed_loop_definition(sc)
    heavier = variant("paper-case4", {"true_plant": {"link2_mass": 0.22}})
    assert closed_loop_definition(heavier)["true_plant"]["link2_mass"] == 0.22
    pushed = variant("paper-case4", {"simulation.disturbances": [
        {"time": 0.5, "force": 5.0, "duration": 0.1}]})
    assert closed_loop_definition(pushed)["loads"][0]["force"] == 5.0


def test_sweep_with_defaults_is_todays_batched_loop():
    """The batched loop: today's (rk4_step on the batch, resets) by hand, LQR, and the sweep of
    the scenario with the neutral sections, bit for bit."""
    base = variant("paper-case4", {"simulation.duration": 1.0})
    sc = variant("paper-case4", {"simulation.duration": 1.0, **NEUTRAL})
    res = sweep(sc, ("lqr",), grid="cart:-0.1:0.1:3,theta1_deg:-3:3:2", param_spread=10,
                param_sets=2, keep_trajectories=True)
    xs, us = res.trajectories["lqr"]
    K = dipctl.lqr_gain(base)
    psets = [dataclasses.replace(base.plant_parameters(), **s) for s in res.param_sets]
    Ts, n = base.sample_time, 200
    events = base.disturbance_events()
    for j, params in enumerate(psets):
        x = res.initial_states.copy()
        nxt = 0
        for k in range(n + 1):
            while nxt < len(events) and events[nxt][0] <= k * Ts + 1e-9:
                for i, v in events[nxt][1].items():
                    x[:, i] = v
                nxt += 1
            assert xs[j, :, k].tobytes() == x.tobytes()
            if k == n:
                break
            u = np.clip(-(x @ K.reshape(1, -1).T)[:, 0], -12, 12)
            assert us[j, :, k].tobytes() == u.tobytes()
            x = plant.rk4_step(x, u, Ts, params, 1)


# --------------------------------------------------------------------------------------------
# Mismatch


class Gain:
    def __init__(self, K):
        self.K = np.asarray(K)

    def evaluate(self, x):
        return -(self.K @ x)


def test_true_plant_is_simulated_and_only_simulated():
    nominal = variant("paper-case1", {"simulation.duration": 3.0})
    mismatched = variant("paper-case1", {"simulation.duration": 3.0,
                                         "true_plant": {"link2_mass": 0.22}})
    true_as_model = variant("paper-case1", {"simulation.duration": 3.0,
                                            "plant.link2_mass": 0.22})
    # The design is the nominal one: linear model, LQR, the MPC's QP.
    assert np.array_equal(linear_model(mismatched).A, linear_model(nominal).A)
    assert np.array_equal(dipctl.lqr_gain(mismatched), dipctl.lqr_gain(nominal))
    assert np.array_equal(mpc_problem(mismatched).H, mpc_problem(nominal).H)
    assert not np.allclose(dipctl.lqr_gain(true_as_model), dipctl.lqr_gain(nominal))
    # The simulation is of the true plant: the nominal gain on the mismatched scenario is the
    # nominal gain on a scenario whose plant is the true one, bit for bit.
    K = dipctl.lqr_gain(nominal)
    a = dipctl.simulate(mismatched, Gain(K))
    b = dipctl.simulate(true_as_model, Gain(K))
    c = dipctl.simulate(nominal, Gain(K))
    assert a.x.tobytes() == b.x.tobytes()
    assert np.abs(a.x - c.x).max() > 1e-4
    # And "lqr" on the mismatched scenario is that nominal gain.
    np.testing.assert_array_equal(dipctl.simulate(mismatched, "lqr").x, a.x)
    assert mismatched.true_plant_parameters() == dataclasses.replace(
        nominal.plant_parameters(), link2_mass=0.22)


def test_sweep_spreads_around_the_true_plant():
    sc = variant("paper-case1", {"simulation.duration": 0.2, "true_plant": {"link2_mass": 0.3}})
    res = sweep(sc, ("lqr",), grid="cart:0:0:1", param_spread=10, param_sets=5)
    true = sc.true_plant_parameters()
    assert res.param_sets[0] == {k: getattr(true, k) for k in VARIED_PARAMETERS}
    for s in res.param_sets[1:]:
        for k in VARIED_PARAMETERS:
            assert 0.9 * getattr(true, k) <= s[k] <= 1.1 * getattr(true, k)


@pytest.mark.parametrize("section, path, fragment", [
    ("true_plant: {link2_mass: -0.2}", "true_plant.link2_mass", "greater than 0"),
    ("true_plant: {link2_mass: 5000}", "true_plant.link2_mass", "between 0.001 and 1000"),
    ("true_plant: {link3_mass: 0.2}", "true_plant.link3_mass", "unknown key"),
    ("true_plant: {damping: viscous}", "true_plant.damping", "'absolute' or 'relative'"),
    ("true_plant: {gravity: '9.81'}", "true_plant.gravity", "without quotes"),
    ("true_plant: {cart_mass: 0.001, link1_mass: 0.001, link2_mass: 0.001, link1_length: 0.01, "
     "link2_length: 0.01}", "true_plant", "turns a link of the true plant"),
    ("true_plant: 3", "true_plant", "must be a mapping"),
])
def test_bad_true_plant_is_refused_by_line(section, path, fragment):
    with pytest.raises(ScenarioError) as info:
        parse_scenario(f"name: bad\n{section}\n", source="bad.yaml")
    problems = info.value.problems
    assert len(problems) == 1, problems
    assert f": {path}: " in problems[0] and fragment in problems[0], problems
