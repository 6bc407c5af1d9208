"""The closed loop: a controller object on the nonlinear plant, sampled with a zero-order hold.

:func:`run` knows nothing of how controllers are made (:func:`dipctl.simulation.simulate`
makes them from names), so any module, the explicit law's included, can run a closed loop.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from dipctl import plant
from dipctl.metrics import compute_metrics


@dataclass(frozen=True)
class SimulationResult:
    """One closed-loop run.

    Attributes
    ----------
    controller : str
    t : ndarray (n+1,)
        Sample times, s.
    x : ndarray (n+1, 6)
        State at each sample (after any disturbance applied at that sample).
    u : ndarray (n,)
        Input applied over each sample, N (after the actuator's saturation).
    step_times : ndarray (n,)
        Wall time of each controller call, s.
    fallback : ndarray (n,) of bool
        Steps where the explicit law's state was in no region and its fallback acted.
    infeasible : ndarray (n,) of bool
        Steps where the hard QP was infeasible and the soft QP's input was applied.
    setpoint : ndarray (n+1,)
        The cart setpoint at each sample, m (``simulation.setpoints``; 0 without one).
    metrics : dict
        See :func:`dipctl.metrics.compute_metrics`; extra controller counters are merged in.
    """

    controller: str
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    step_times: np.ndarray
    metrics: dict = field(default_factory=dict)
    fallback: np.ndarray | None = None
    infeasible: np.ndarray | None = None
    setpoint: np.ndarray | None = None


def run(scenario, ctrl) -> SimulationResult:
    """Run the scenario's closed loop on the nonlinear plant with a controller object.

    At each sample k (time k*Ts): apply the disturbances due by then (set the listed state
    components), call the controller on the current state and time the call, saturate its output
    to the input bounds (the actuator), and integrate the plant over one sample with RK4
    (``simulation.substeps`` sub-steps) holding the input constant.

    Parameters
    ----------
    scenario : Scenario
    ctrl : object with ``evaluate(x, reference=r, u_prev=u) -> (1,)`` (and optionally
        ``reset()``, ``name`` and the counters ``unsolved``, ``outside_partition_steps``,
        ``infeasible_steps``); ``reference`` is the cart setpoint due at the sample (m),
        ``u_prev`` the input applied over the previous sample (N; 0 at the first)
    """
    if hasattr(ctrl, "reset"):
        ctrl.reset()
    name = getattr(ctrl, "name", type(ctrl).__name__)
    params = scenario.plant_parameters()
    Ts = float(scenario.sample_time)
    n = int(round(scenario.simulation.duration / Ts))
    substeps = scenario.simulation.substeps
    u_lo, u_hi = scenario.input_bounds()
    events = scenario.disturbance_events()

    t = np.arange(n + 1) * Ts
    setpoint = scenario.setpoint_schedule(t)
    x = np.zeros((n + 1, 6))
    u = np.zeros(n)
    step_times = np.zeros(n)
    fallback = np.zeros(n, dtype=bool)
    infeasible = np.zeros(n, dtype=bool)
    # Per-step flags from the controllers' counters (read before and after each call).
    def counters():
        return (getattr(ctrl, "outside_partition_steps", 0), getattr(ctrl, "infeasible_steps", 0))

    x[0] = scenario.initial_state()
    next_event = 0
    for k in range(n + 1):
        while next_event < len(events) and events[next_event][0] <= t[k] + 1e-9:
            for index, value in events[next_event][1].items():
                x[k, index] = value
            next_event += 1
        if k == n:
            break
        before = counters()
        start = time.perf_counter()
        uk = ctrl.evaluate(x[k], reference=setpoint[k], u_prev=u[k - 1] if k else 0.0)
        step_times[k] = time.perf_counter() - start
        after = counters()
        fallback[k], infeasible[k] = after[0] > before[0], after[1] > before[1]
        u[k] = min(max(float(np.asarray(uk).reshape(-1)[0]), u_lo), u_hi)
        x[k + 1] = plant.rk4_step(x[k], u[k], Ts, params, substeps)

    window_start = events[-1][0] if events else 0.0
    cart_limits = scenario.mpc.cart_bounds or (-0.5, 0.5)
    metrics = compute_metrics(t, x, u, step_times, window_start=window_start,
                              cart_limits=tuple(cart_limits), setpoint=setpoint)
    # Counters of the online and explicit MPC (QP steps not solved, fallback steps, steps
    # where the hard QP was infeasible and the soft one answered).
    if hasattr(ctrl, "unsolved"):
        metrics["unsolved_steps"] = int(ctrl.unsolved)
    if hasattr(ctrl, "outside_partition_steps"):
        metrics["outside_partition_steps"] = int(ctrl.outside_partition_steps)
    if hasattr(ctrl, "infeasible_steps"):
        metrics["infeasible_steps"] = int(ctrl.infeasible_steps)
    if getattr(ctrl, "terminal_facets", None) is not None:  # (mpc.terminal_set)
        metrics["terminal_facets"] = int(ctrl.terminal_facets)
    return SimulationResult(controller=name, t=t, x=x, u=u, step_times=step_times,
                            metrics=metrics, fallback=fallback, infeasible=infeasible,
                            setpoint=setpoint)
