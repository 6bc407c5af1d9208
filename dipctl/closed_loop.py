"""The closed loop: a controller object on the nonlinear plant, sampled with a zero-order hold.

:func:`run` knows nothing of how controllers are made (:func:`dipctl.simulation.simulate`
makes them from names), so any module, the explicit law's included, can run a closed loop.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from dipctl import plant
from dipctl.errors import Diverged
from dipctl.metrics import compute_metrics, estimate_metrics


@dataclass(frozen=True)
class SimulationResult:
    """One closed-loop run.

    Attributes
    ----------
    controller : str
    t : ndarray (n+1,)
        Sample times, s.
    x : ndarray (n+1, 6)
        True state at each sample (after any reset applied at that sample).
    u : ndarray (n,)
        Input applied over each sample, N (after the actuator's saturation).
    step_times : ndarray (n,)
        Wall time of each controller call, s.
    fallback : ndarray (n,) of bool
        Steps where the explicit law's state was in no region and its fallback acted.
    infeasible : ndarray (n,) of bool
        Steps where the hard QP was infeasible and the soft QP's input was applied.
    x_est : ndarray (n, 6) or None
        The state estimate the controller was given at each sample (``None`` with the
        ``true_state`` estimator: it was given ``x[:-1]``).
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
    x_est: np.ndarray | None = None
    setpoint: np.ndarray | None = None

    @property
    def controller_states(self) -> np.ndarray:
        """The states the controller was evaluated at, shape (n, 6): the estimates, or the
        true states when it was given those."""
        return self.x[:-1] if self.x_est is None else self.x_est


def _evaluator(ctrl, scenario):
    """``f(x, reference, u_prev) -> u`` calling ``ctrl.evaluate`` with the context it takes.

    A controller written against the older ``evaluate(x)`` still runs a regulation scenario;
    one that needs the setpoint or the previous input and cannot take them is refused.
    """
    import inspect

    try:
        params = inspect.signature(ctrl.evaluate).parameters.values()
    except (TypeError, ValueError):  # (a builtin: assume the full form)
        params = ()
    takes = any(p.kind is p.VAR_KEYWORD or p.name in ("reference", "u_prev") for p in params)
    if takes or not params:
        return lambda x, r, up: ctrl.evaluate(x, reference=r, u_prev=up)
    if scenario.simulation.setpoints or scenario.mpc.input_rate_bound is not None:
        raise TypeError(f"{type(ctrl).__name__}.evaluate takes no reference/u_prev keywords: "
                        "it cannot follow this scenario's setpoints or rate limit")
    return lambda x, r, up: ctrl.evaluate(x)


def run(scenario, ctrl) -> SimulationResult:
    """Run the scenario's closed loop on the nonlinear plant with a controller object.

    At each sample k (time k*Ts): apply the state resets due by then (set the listed state
    components); form the controller's state (the true state, or the Kalman estimate from the
    noisy measurements of this sample and the input of the last, see :mod:`dipctl.estimator`);
    call the controller on it and time the call; saturate its output to the input bounds (the
    actuator); and integrate the simulated plant (``true_plant``, else ``plant``) over one sample
    with RK4 (``simulation.substeps`` sub-steps) holding the input constant, with the force and
    torque disturbances switched on and off at their exact instants
    (:func:`dipctl.plant.integrate_sample`). Metrics are taken on the true state.

    Parameters
    ----------
    scenario : Scenario
    ctrl : object with ``evaluate(x, reference=r, u_prev=u) -> (1,)`` (and optionally
        ``reset()``, ``name`` and the counters ``unsolved``, ``outside_partition_steps``,
        ``infeasible_steps``); ``reference`` is the cart setpoint due at the sample (m),
        ``u_prev`` the input applied over the previous sample (N; 0 at the first). A
        controller whose ``evaluate`` takes the state alone runs scenarios without setpoints
        and rate limits (where those two are 0 and unused).
    """
    # (imported here: the estimator's design pulls in python-control, which a loop on the true
    # state does not need)
    from dipctl.estimator import measurement_noise, scenario_kalman

    if hasattr(ctrl, "reset"):
        ctrl.reset()
    evaluate = _evaluator(ctrl, scenario)
    name = getattr(ctrl, "name", type(ctrl).__name__)

    params = scenario.true_plant_parameters()
    Ts = float(scenario.sample_time)
    n = int(round(scenario.simulation.duration / Ts))
    substeps = scenario.simulation.substeps
    u_lo, u_hi = scenario.input_bounds()
    events = scenario.disturbance_events()
    loads = scenario.disturbance_loads()
    kalman = scenario_kalman(scenario)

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
    if kalman is not None:
        x_est = np.zeros((n, 6))
        noise = measurement_noise(scenario, n)
        measured = list(kalman.measured)
        # The filter starts from the scenario's initial state as its prior (it is known).
        prior = x[0].copy()
    next_event = 0
    for k in range(n + 1):
        while next_event < len(events) and events[next_event][0] <= t[k] + 1e-9:
            for index, value in events[next_event][1].items():
                x[k, index] = value
            next_event += 1
        if k == n:
            break
        # What the controller sees: the true state, or the estimate from this sample's noisy
        # measurement and the input applied over the last sample.
        if kalman is None:
            x_seen = x[k]
        else:
            if k > 0:
                prior = kalman.predict(x_est[k - 1], u[k - 1])
            x_est[k] = x_seen = kalman.correct(prior, x[k, measured] + noise[k])
        before = counters()
        start = time.perf_counter()
        uk = evaluate(x_seen, setpoint[k], u[k - 1] if k else 0.0)
        step_times[k] = time.perf_counter() - start
        after = counters()
        fallback[k], infeasible[k] = after[0] > before[0], after[1] > before[1]
        u[k] = min(max(float(np.asarray(uk).reshape(-1)[0]), u_lo), u_hi)
        x[k + 1] = plant.integrate_sample(x[k], u[k], t[k], Ts, params, substeps, loads)
        # (one test for both: a NaN input passes the clamp and makes the next state NaN)
        if not np.isfinite(x[k + 1]).all():
            what = ("returned a non-finite input" if not np.isfinite(u[k])
                    else "drove the plant's state to a non-finite value")
            raise Diverged(f"simulation of {name} stopped at t = {t[k]:.4g} s: the controller "
                           f"{what} (a broken law, or a run the integration cannot follow: "
                           "raise simulation.substeps)")

    window_start = scenario.last_disturbance_time()
    cart_limits = scenario.mpc.cart_bounds or (-0.5, 0.5)
    metrics = compute_metrics(t, x, u, step_times, window_start=window_start,
                              cart_limits=tuple(cart_limits), setpoint=setpoint)
    if kalman is not None:
        metrics.update(estimate_metrics(x[:-1], x_est))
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
                            x_est=x_est if kalman is not None else None, setpoint=setpoint)
