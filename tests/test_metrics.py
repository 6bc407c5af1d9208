"""Metrics on hand-made trajectories whose answers are known on paper."""

import json
import math

import numpy as np
import pytest

from dipctl.metrics import (
    METRIC_KEYS,
    cart_peak_and_overshoot,
    compute_metrics,
    json_safe,
    settling_time,
)


def test_settling_time_of_a_decaying_exponential():
    t = np.linspace(0.0, 10.0, 10001)
    y = np.exp(-t)
    # |y| > 0.02 * 1 until t = ln 50 = 3.912; the last sample above is the one just before.
    st = settling_time(t, y)
    assert st == pytest.approx(math.log(50.0), abs=1e-3)


def test_settling_time_is_none_when_still_outside_at_the_end():
    t = np.linspace(0.0, 1.0, 11)
    assert settling_time(t, np.sin(t)) is None


def test_settling_time_of_zero_signal_and_relative_to_window_start():
    t = np.linspace(2.0, 3.0, 11)
    assert settling_time(t, np.zeros(11)) == 0.0
    y = np.zeros(11)
    y[:4] = [1.0, 0.5, 0.3, 0.1]
    assert settling_time(t, y) == pytest.approx(0.3)


def test_peak_and_overshoot_on_opposite_side():
    cart = np.array([0.0, 0.1, 0.25, 0.1, -0.05, -0.08, -0.02, 0.0])
    peak, over = cart_peak_and_overshoot(cart)
    assert peak == pytest.approx(0.25)
    assert over == pytest.approx(0.08)
    # A negative peak: the overshoot is the largest positive excursion.
    peak, over = cart_peak_and_overshoot(-cart)
    assert (peak, over) == (pytest.approx(0.25), pytest.approx(0.08))
    # No excursion on the other side.
    assert cart_peak_and_overshoot(np.array([0.0, 0.2, 0.1, 0.0]))[1] == 0.0


def _run(n=1000, Ts=0.01):
    t = np.arange(n + 1) * Ts
    x = np.zeros((n + 1, 6))
    x[:, 0] = 0.3 * np.exp(-t) * np.cos(3 * t)
    x[:, 1] = np.radians(10) * np.exp(-2 * t)
    x[:, 2] = -np.radians(20) * np.exp(-2 * t)
    u = 5.0 * np.exp(-t[:-1])
    u[3] = -9.0
    steps = np.full(n, 2e-6)
    steps[7] = 5e-6
    return t, x, u, steps


def test_compute_metrics_values():
    t, x, u, steps = _run()
    m = compute_metrics(t, x, u, steps)
    assert set(METRIC_KEYS) <= set(m)
    assert m["cart_peak_m"] == pytest.approx(0.3)
    assert m["theta1_peak_deg"] == pytest.approx(10.0)
    assert m["theta2_peak_deg"] == pytest.approx(20.0)
    assert m["u_peak"] == pytest.approx(9.0)
    assert m["cart_limit_held"] is True
    assert m["stabilized"] is True  # e^-10 * 0.3 < 1e-3, angles below 1e-3 rad
    assert m["step_time_mean_us"] == pytest.approx((999 * 2 + 5) / 1000)
    assert m["step_time_max_us"] == pytest.approx(5.0)
    # theta1: 10 deg e^{-2t} falls to 2 % at t = ln(50)/2.
    assert m["theta1_settling_s"] == pytest.approx(math.log(50) / 2, abs=0.011)
    # The cart's first negative lobe: d/dt e^-t cos 3t = 0 at tan 3t = -1/3.
    t_min = (math.pi - math.atan(1 / 3)) / 3
    expected = -0.3 * math.exp(-t_min) * math.cos(3 * t_min)
    assert m["cart_overshoot_m"] == pytest.approx(expected, rel=1e-4)


def test_compute_metrics_window_and_flags():
    t, x, u, steps = _run()
    x[:100, 0] += 0.6  # a large early excursion before the window
    m = compute_metrics(t, x, u, steps, window_start=1.0)
    assert m["cart_limit_held"] is False  # the track is checked over the whole run
    assert m["cart_peak_m"] < 0.3  # peaks only after window_start
    x[500, 1] = 2.0  # past 90 degrees
    assert compute_metrics(t, x, u, steps)["stabilized"] is False
    x[500, 1] = 0.0
    x[-1, 3] = 0.01
    assert compute_metrics(t, x, u, steps)["stabilized"] is False


def test_json_safe_never_emits_nan():
    doc = json_safe({"a": float("nan"), "b": [np.float64(np.inf), np.int64(3)],
                     "c": np.bool_(True), "d": np.array([1.0, np.nan])})
    text = json.dumps(doc, allow_nan=False)
    assert json.loads(text) == {"a": None, "b": [None, 3], "c": True, "d": [1.0, None]}
