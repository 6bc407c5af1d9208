"""Performance metrics of one closed-loop run.

Every metric is a plain float, bool, int or None (never NaN), so it goes to JSON unchanged.
"""

from __future__ import annotations

import math

import numpy as np

#: A link past this angle from upright (rad) has fallen.
FALLEN_RAD = math.pi / 2
#: Every state component below this at the end (SI units) counts as stabilised.
STABLE_TOL = 1e-3
#: Settling band: a fraction of the signal's own peak.
SETTLING_FRACTION = 0.02

METRIC_KEYS = (
    "cart_peak_m", "cart_overshoot_m", "theta1_peak_deg", "theta2_peak_deg",
    "cart_settling_s", "theta1_settling_s", "theta2_settling_s", "u_peak",
    "cart_limit_held", "stabilized", "step_time_mean_us", "step_time_max_us",
    "cart_final_error_m", "cart_rms_error_m", "du_peak",
)
#: Metrics that depend on the machine's speed, not on the numbers (they vary run to run).
TIMING_METRICS = ("step_time_mean_us", "step_time_max_us")
#: With a state estimator (``measurement.estimator: kalman``): the RMS over the run of the
#: estimate's error per state component, in the units of the other metrics (m, deg, m/s, deg/s).
ESTIMATE_METRICS = (
    "estimate_rms_error_cart_m", "estimate_rms_error_theta1_deg",
    "estimate_rms_error_theta2_deg", "estimate_rms_error_cart_velocity_mps",
    "estimate_rms_error_theta1_rate_degps", "estimate_rms_error_theta2_rate_degps",
)
#: Factor from SI/radians to the unit of each ESTIMATE_METRICS entry.
_ESTIMATE_SCALE = (1.0, 180.0 / math.pi, 180.0 / math.pi, 1.0, 180.0 / math.pi, 180.0 / math.pi)


def settling_time(t, y, fraction: float = SETTLING_FRACTION):
    """Last time |y| is above ``fraction`` of its own peak |y|, measured from t[0].

    Parameters
    ----------
    t : ndarray (n,)
        Sample times in s.
    y : ndarray (n,)
        The signal.

    Returns
    -------
    float or None
        Seconds from ``t[0]`` to the last sample outside the band (0.0 when the signal is
        identically zero, or when only the first sample is outside); None when the signal is
        still outside the band at the last sample.
    """
    a = np.abs(np.asarray(y, float))
    peak = a.max(initial=0.0)
    if peak == 0.0:
        return 0.0
    outside = np.flatnonzero(a > fraction * peak)
    last = outside[-1]
    if last == a.size - 1:
        return None
    return float(t[last] - t[0])


def cart_peak_and_overshoot(cart):
    """(max |cart|, largest excursion on the side of zero opposite to that peak; 0 if none)."""
    c = np.asarray(cart, float)
    i = int(np.argmax(np.abs(c)))
    peak = float(abs(c[i]))
    if peak == 0.0:
        return 0.0, 0.0
    opposite = -np.sign(c[i]) * c
    return peak, float(max(opposite.max(), 0.0))


def compute_metrics(t, x, u, step_times, *, window_start: float = 0.0,
                    cart_limits=(-0.5, 0.5), setpoint=None) -> dict:
    """The metrics of a run (see the README for each key's definition).

    Parameters
    ----------
    t : ndarray (n+1,)
        Sample times in s.
    x : ndarray (n+1, 6)
        States at those times (SI units, radians).
    u : ndarray (n,)
        Inputs applied over each sample (after saturation), N.
    step_times : ndarray (n,)
        Wall time of each controller call, s.
    window_start : float
        Peaks, overshoot and settling are taken over t >= window_start (the last disturbance).
    cart_limits : (float, float)
        The track, m; ``cart_limit_held`` checks it over the whole run.
    setpoint : ndarray (n+1,), optional
        The cart setpoint at each sample, m (default 0): ``cart_final_error_m`` is
        |cart - setpoint| at the last sample, ``cart_rms_error_m`` its RMS over every sample.
        ``du_peak`` is the largest |u_k - u_(k-1)| applied, N per step, with u_(-1) = 0 (the
        plant at rest before the run).
    """
    t = np.asarray(t, float)
    x = np.asarray(x, float)
    u = np.asarray(u, float).reshape(-1)
    w = t >= window_start - 1e-12
    tw, xw = t[w], x[w]
    uw = u[w[:-1]] if u.size else u
    peak, overshoot = cart_peak_and_overshoot(xw[:, 0])
    st = np.asarray(step_times, float) * 1e6
    finite_end = bool(np.all(np.isfinite(x[-1])))
    fallen = bool(np.any(~np.isfinite(x[:, 1:3])) or np.any(np.abs(x[:, 1:3]) > FALLEN_RAD))
    lo, hi = cart_limits
    r = np.zeros(t.size) if setpoint is None else np.asarray(setpoint, float).reshape(-1)
    cart_error = x[:, 0] - r
    du = input_steps(u)
    return {
        "cart_peak_m": peak,
        "cart_overshoot_m": overshoot,
        "theta1_peak_deg": float(np.degrees(np.abs(xw[:, 1]).max())),
        "theta2_peak_deg": float(np.degrees(np.abs(xw[:, 2]).max())),
        "cart_settling_s": settling_time(tw, xw[:, 0]),
        "theta1_settling_s": settling_time(tw, xw[:, 1]),
        "theta2_settling_s": settling_time(tw, xw[:, 2]),
        "u_peak": float(np.abs(uw).max(initial=0.0)),
        "cart_limit_held": bool(np.all((x[:, 0] >= lo) & (x[:, 0] <= hi))),
        "stabilized": bool(finite_end and not fallen and np.all(np.abs(x[-1]) < STABLE_TOL)),
        "step_time_mean_us": float(st.mean()) if st.size else None,
        "step_time_max_us": float(st.max()) if st.size else None,
        "cart_final_error_m": float(abs(cart_error[-1])),
        "cart_rms_error_m": float(np.sqrt(np.mean(cart_error ** 2))),
        "du_peak": float(du.max(initial=0.0)),
    }


def input_steps(u) -> np.ndarray:
    """|u_k - u_(k-1)| per sample, N, shape (n,), with u_(-1) = 0 (the plant at rest before the
    run, as the QP's previous input at the first sample)."""
    return np.abs(np.diff(np.r_[0.0, np.asarray(u, float)]))


def estimate_metrics(x, x_est) -> dict:
    """RMS error of the state estimate per component (:data:`ESTIMATE_METRICS`).

    Parameters
    ----------
    x : ndarray (n, 6)
        True states at the samples where the controller was called (SI units, radians).
    x_est : ndarray (n, 6)
        The estimates it was given there.

    Returns
    -------
    dict
        ``sqrt(mean_k (x_est - x)^2)`` per component in m, deg, m/s, deg/s (None for no samples
        or a non-finite error).
    """
    err = np.asarray(x_est, float) - np.asarray(x, float)
    out = {}
    for j, (key, scale) in enumerate(zip(ESTIMATE_METRICS, _ESTIMATE_SCALE, strict=True)):
        value = float(np.sqrt(np.mean(err[:, j] ** 2))) * scale if err.shape[0] else None
        out[key] = value if value is not None and math.isfinite(value) else None
    return out


def json_safe(value):
    """Replace NaN/inf floats by None, recursively (JSON has no NaN)."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    return value
