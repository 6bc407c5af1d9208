"""Batched closed-loop sweeps: many initial states and plant variations simulated at once.

Every trajectory of a sweep runs the same loop as :func:`dipctl.simulation.simulate` (the
scenario's disturbances, the controller on the sampled state, the actuator's saturation, RK4 on
the nonlinear plant), but all trajectories advance together: :func:`dipctl.plant.rk4_step` on an
(n, 6) array, and the controllers evaluated on the whole batch -- LQR as one matrix product, the
explicit MPC through :class:`~dipctl.fastlaw.FastLaw` (with the scenario's fallback where a state
is outside the partition), the online MPC (``mpc``, on request) one QP per trajectory and step.

Plant variations (``param_spread``) scale the masses and lengths of the simulated plant (the
scenario's ``true_plant``, else its ``plant``; not the controller's model, which stays ``plant``):
``param_sets`` random draws, uniform within ±spread %, plus the simulated plant itself; every
initial state runs with every set. The scenario's pushes (force and torque disturbances) act as
in :func:`dipctl.closed_loop.run`. The controllers act on the true state: the ``measurement``
section (noise, Kalman estimate) is not simulated by a sweep.

The result holds, per controller, the per-trajectory metrics (the same definitions as
:func:`dipctl.metrics.compute_metrics`: ``stabilized``, peaks, ``cart_limit_held``), the share
stabilised, and a 2-D map of the share stabilised over two state components (the grid's axes,
or bins of the sampled states) that a report can draw as the region of attraction.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import threadpool_limits

from dipctl import plant
from dipctl.metrics import FALLEN_RAD, STABLE_TOL
from dipctl.scenario import DEGREE_KEYS, STATE_NAMES

__all__ = ["SweepResult", "parse_grid", "sweep", "SWEEP_CONTROLLERS", "VARIED_PARAMETERS"]

SWEEP_CONTROLLERS = ("lqr", "empc", "mpc")
#: Plant parameters scaled by ``param_spread``.
VARIED_PARAMETERS = ("cart_mass", "link1_mass", "link2_mass", "link1_length", "link2_length")
#: Per-trajectory metrics of a sweep (same definitions as dipctl.metrics).
SWEEP_METRICS = ("stabilized", "cart_limit_held", "cart_peak_m", "theta1_peak_deg",
                 "theta2_peak_deg", "u_peak", "outside_partition_steps")


def _component(name: str) -> tuple[int, float]:
    """State index and the factor to SI of a component name (``theta1_deg`` -> (1, pi/180))."""
    if name in DEGREE_KEYS:
        return STATE_NAMES.index(DEGREE_KEYS[name]), math.pi / 180.0
    if name in STATE_NAMES:
        return STATE_NAMES.index(name), 1.0
    known = ", ".join(list(STATE_NAMES) + list(DEGREE_KEYS))
    raise ValueError(f"unknown state component {name!r} (expected one of {known})")


def parse_grid(text: str) -> list[tuple[str, float, float, int]]:
    """Parse ``"cart:-0.4:0.4:21,theta1_deg:-20:20:21"`` into ``[(name, lo, hi, count), ...]``.

    One or two axes; each ``name:lo:hi:count`` with ``lo <= hi`` and ``count >= 1``.
    """
    axes = []
    for part in text.split(","):
        bits = part.strip().split(":")
        if len(bits) != 4:
            raise ValueError(f"grid axis {part!r}: expected name:lo:hi:count")
        name = bits[0].strip()
        _component(name)
        try:
            lo, hi, count = float(bits[1]), float(bits[2]), int(bits[3])
        except ValueError as exc:
            raise ValueError(f"grid axis {part!r}: lo, hi must be numbers, count an integer") \
                from exc
        if not (lo <= hi) or count < 1:
            raise ValueError(f"grid axis {part!r}: need lo <= hi and count >= 1")
        axes.append((name, lo, hi, count))
    if not 1 <= len(axes) <= 2:
        raise ValueError(f"grid: give one or two axes, got {len(axes)}")
    if len(axes) == 2 and _component(axes[0][0])[0] == _component(axes[1][0])[0]:
        raise ValueError("grid: the two axes must be different state components")
    return axes


@dataclass
class SweepResult:
    """Outcome of a sweep.

    Attributes
    ----------
    scenario : str
    controllers : tuple of str
    initial_states : ndarray, shape (n, 6)
        SI units / radians.
    param_sets : list of dict
        Plant parameters of each set (set 0 is the scenario's simulated plant: ``true_plant``,
        else ``plant``).
    metrics : dict
        ``metrics[controller][key]`` is an ndarray of shape (n_sets, n) for every key of
        ``SWEEP_METRICS`` (peaks in m, deg, N over the window after the last disturbance, as in
        :func:`dipctl.metrics.compute_metrics`).
    share_stabilized : dict
        ``share_stabilized[controller]``: the share of all (set, state) trajectories stabilised.
    map : dict
        The region of attraction: ``map["x"]``, ``map["y"]`` (axis names as given),
        ``map["x_values"]`` (nx,), ``map["y_values"]`` (ny,) (grid values or bin centres, in
        the given units) and ``map["share"][controller]`` of shape (ny, nx): the share
        stabilised of the trajectories at (or binned into) each cell (over every parameter
        set; NaN for an empty bin).
    seconds : dict
        Wall time per controller.
    duration, sample_time : float
    trajectories : dict or None
        With ``keep_trajectories``: ``{controller: (x, u)}``, x of shape (n_sets, n, steps+1, 6),
        u of shape (n_sets, n, steps).
    """

    scenario: str
    controllers: tuple
    initial_states: np.ndarray
    param_sets: list
    metrics: dict
    share_stabilized: dict
    map: dict
    seconds: dict
    duration: float
    sample_time: float
    trajectories: dict | None = None
    settings: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """Per controller: share stabilised and peak statistics (median, 95th percentile, max)
        over the stabilised trajectories."""
        out = {}
        for name in self.controllers:
            m = self.metrics[name]
            ok = m["stabilized"]
            row = {"trajectories": int(ok.size), "stabilized": int(ok.sum()),
                   "share_stabilized": float(self.share_stabilized[name]),
                   "cart_limit_held_share": float(m["cart_limit_held"].mean()) if ok.size
                   else float("nan"),
                   "outside_partition_steps": int(m["outside_partition_steps"].sum()),
                   "seconds": float(self.seconds[name])}
            for key in ("cart_peak_m", "theta1_peak_deg", "theta2_peak_deg", "u_peak"):
                v = m[key][ok]
                row[key] = ({"median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
                             "max": float(v.max())} if v.size else None)
            out[name] = row
        return out

    def to_dict(self) -> dict:
        """A JSON-ready document (NaN left in; pass through dipctl.metrics.json_safe)."""
        return {
            "scenario": self.scenario,
            "duration_s": self.duration,
            "sample_time_s": self.sample_time,
            "trajectories_per_controller": int(self.initial_states.shape[0] * len(self.param_sets)),
            "initial_states": int(self.initial_states.shape[0]),
            "param_sets": self.param_sets,
            "settings": self.settings,
            "controllers": self.summary(),
            "map": {"x": self.map["x"], "y": self.map["y"],
                    "x_values": np.asarray(self.map["x_values"]).tolist(),
                    "y_values": np.asarray(self.map["y_values"]).tolist(),
                    "share": {k: np.asarray(v).tolist() for k, v in self.map["share"].items()}},
        }


# --------------------------------------------------------------------------------------------
# Initial states and plant variations
# --------------------------------------------------------------------------------------------


def _grid_states(axes, base):
    """States on a 1- or 2-axis grid (the other components from ``base``).

    Returns (X (n, 6), map spec) with the y axis varying slowest (X reshapes to (ny, nx)).
    """
    (xname, xlo, xhi, nx), *rest = axes
    xv = np.linspace(xlo, xhi, nx)
    if rest:
        yname, ylo, yhi, ny = rest[0]
        yv = np.linspace(ylo, yhi, ny)
    else:
        yname, yv = None, np.zeros(1)
    X = np.tile(base, (len(yv) * len(xv), 1))
    ix, fx = _component(xname)
    X[:, ix] = np.tile(xv, len(yv)) * fx
    if yname is not None:
        iy, fy = _component(yname)
        X[:, iy] = np.repeat(yv, len(xv)) * fy
    return X, {"kind": "grid", "x": xname, "y": yname, "x_values": xv, "y_values": yv}


def _sample_states(samples, ranges, seed, base, map_axes, bins):
    rng = np.random.default_rng(seed)
    X = np.tile(base, (samples, 1))
    for name, (lo, hi) in ranges.items():
        i, f = _component(name)
        X[:, i] = rng.uniform(lo, hi, samples) * f
    (xname, yname) = map_axes
    edges = {}
    for name in map_axes:
        i, f = _component(name)
        lo, hi = ranges.get(name, (X[:, i].min() / f, X[:, i].max() / f))
        if hi <= lo:
            hi = lo + 1e-9
        edges[name] = np.linspace(lo, hi, bins + 1)
    centre = {k: 0.5 * (e[1:] + e[:-1]) for k, e in edges.items()}
    return X, {"kind": "bins", "x": xname, "y": yname, "x_values": centre[xname],
               "y_values": centre[yname], "edges": edges}


def _param_sets(nominal: plant.PlantParameters, spread_pct, count, seed):
    """The nominal parameters plus ``count`` random draws within ±spread % (masses, lengths)."""
    sets = [nominal]
    if spread_pct:
        rng = np.random.default_rng(seed + 1)  # independent of the state sampling
        for _ in range(count):
            f = 1.0 + rng.uniform(-1.0, 1.0, len(VARIED_PARAMETERS)) * spread_pct / 100.0
            changes = {k: getattr(nominal, k) * float(v)
                       for k, v in zip(VARIED_PARAMETERS, f, strict=True)}
            sets.append(dataclasses.replace(nominal, **changes))
    return sets


# --------------------------------------------------------------------------------------------
# Batched controllers
# --------------------------------------------------------------------------------------------


class _BatchLQR:
    def __init__(self, K):
        from dipctl.design import parameters  # (python-control: imported only when used)

        self.KT = np.asarray(K, float).reshape(1, -1).T  # (6, 1)
        self.shift = parameters
        self.outside = 0

    def __call__(self, X, reference=0.0, u_prev=0.0):
        # u = -K (x - r e_cart): the LQR tracks the cart setpoint by shifting its state
        return -(self.shift(X, reference) @ self.KT)[:, 0]


class _BatchEMPC:
    """u0 of the explicit law via FastLaw; the scenario's fallback where it is NaN."""

    def __init__(self, scenario, cache_dir, progress_build=None, build=None):
        from dipctl.explicit import controller_from_build, explicit_controller
        from dipctl.fastlaw import FastLaw

        kwargs = {"progress": progress_build} if progress_build else {}
        if build is not None:  # on a dask worker: the partition the client sent
            self.ctrl = controller_from_build(scenario, build, cache_dir)
        else:
            self.ctrl = explicit_controller(scenario, cache_dir, **kwargs)
        self.law = FastLaw.from_partition(self.ctrl.law.partition)
        self.KT = self.ctrl.law.problem.lqr.K.reshape(1, -1).T
        self.outside = None  # (n,) counts, set by reset

    def reset(self, n):
        self.outside = np.zeros(n, dtype=np.int64)

    def __call__(self, X, reference=0.0, u_prev=0.0):
        X = self.ctrl.law.problem.parameter(X, reference, u_prev)  # (the law's theta)
        u = self.law.u0_batch(np.ascontiguousarray(X))
        bad = np.isnan(u)
        if bad.any():
            self.outside += bad
            if self.ctrl.fallback == "lqr":
                u[bad] = -(X[bad, :6] @ self.KT)[:, 0]
            else:  # soft / nearest / mpc: the controller's own fallback, one state at a time
                for i in np.flatnonzero(bad):
                    u[i] = float(np.asarray(self.ctrl._fallback(X[i])).reshape(-1)[0])
        return u


class _BatchMPC:
    def __init__(self, scenario):
        from dipctl.controllers import online_mpc

        self.ctrl = online_mpc(scenario)

    def __call__(self, X, reference=0.0, u_prev=0.0):
        return self.ctrl.evaluate(X, reference, u_prev)[:, 0]


# --------------------------------------------------------------------------------------------
# The sweep
# --------------------------------------------------------------------------------------------


def _run_batch(ctrl, X0, params, scenario, n_steps, keep, progress, tick):
    """Simulate every row of X0 under one plant; running metrics (no trajectory kept unless
    ``keep``). Mirrors dipctl.simulation.simulate step for step."""
    n = X0.shape[0]
    Ts = float(scenario.sample_time)
    substeps = scenario.simulation.substeps
    u_lo, u_hi = scenario.input_bounds()
    events = scenario.disturbance_events()
    loads = scenario.disturbance_loads()
    window_start = scenario.last_disturbance_time()
    lo, hi = scenario.mpc.cart_bounds or (-0.5, 0.5)
    t = np.arange(n_steps + 1) * Ts
    setpoint = scenario.setpoint_schedule(t)
    u_prev = np.zeros(n)
    x = np.array(X0, float)
    peaks = {k: np.zeros(n) for k in ("cart", "th1", "th2", "u")}
    fallen = np.zeros(n, dtype=bool)
    held = np.ones(n, dtype=bool)
    xs = np.zeros((n_steps + 1, n, 6)) if keep else None
    us = np.zeros((n_steps, n)) if keep else None
    next_event = 0
    with np.errstate(all="ignore"):
        for k in range(n_steps + 1):
            while next_event < len(events) and events[next_event][0] <= t[k] + 1e-9:
                for index, value in events[next_event][1].items():
                    x[:, index] = value
                next_event += 1
            if keep:
                xs[k] = x
            in_window = t[k] >= window_start - 1e-12
            if in_window:
                np.maximum(peaks["cart"], np.abs(x[:, 0]), out=peaks["cart"])
                np.maximum(peaks["th1"], np.abs(x[:, 1]), out=peaks["th1"])
                np.maximum(peaks["th2"], np.abs(x[:, 2]), out=peaks["th2"])
            ang = x[:, 1:3]
            fallen |= ~np.isfinite(ang).all(axis=1) | (np.abs(ang) > FALLEN_RAD).any(axis=1)
            held &= (x[:, 0] >= lo) & (x[:, 0] <= hi)
            if k == n_steps:
                break
            u = np.clip(ctrl(x, setpoint[k], u_prev), u_lo, u_hi)
            u_prev = u
            if keep:
                us[k] = u
            if in_window:
                np.maximum(peaks["u"], np.abs(u), out=peaks["u"])
            x = plant.integrate_sample(x, u, t[k], Ts, params, substeps, loads)
            if progress is not None and k % 50 == 0:
                tick(50 * n)
    finite_end = np.isfinite(x).all(axis=1)
    stabilized = finite_end & ~fallen & (np.abs(x) < STABLE_TOL).all(axis=1)
    metrics = {
        "stabilized": stabilized,
        "cart_limit_held": held,
        "cart_peak_m": peaks["cart"],
        "theta1_peak_deg": np.degrees(peaks["th1"]),
        "theta2_peak_deg": np.degrees(peaks["th2"]),
        "u_peak": peaks["u"],
    }
    traj = (np.swapaxes(xs, 0, 1), np.swapaxes(us, 0, 1)) if keep else None
    return metrics, traj


def _sweep_local(scenario, controllers, X0, psets, n_steps, keep_trajectories, cache_dir,
                 progress, tick):
    """Every controller and parameter set in this process, each as one batch of all of X0.

    Returns (metrics, seconds, trajectories) as in :class:`SweepResult`.
    """
    n = X0.shape[0]
    metrics, seconds, trajectories = {}, {}, {} if keep_trajectories else None
    with threadpool_limits(1):  # small matrices: multi-threaded BLAS only slows them down
        for name in controllers:
            start = time.perf_counter()
            if name == "lqr":
                from dipctl.design import lqr_gain

                ctrl = _BatchLQR(lqr_gain(scenario))
            elif name == "empc":
                ctrl = _BatchEMPC(scenario, cache_dir)
            else:
                ctrl = _BatchMPC(scenario)
            per_set, traj_sets = [], []
            for params in psets:
                if hasattr(ctrl, "reset"):
                    ctrl.reset(n)
                m, traj = _run_batch(ctrl, X0, params, scenario, n_steps, keep_trajectories,
                                     progress, tick)
                m["outside_partition_steps"] = (ctrl.outside.copy() if name == "empc"
                                                else np.zeros(n, dtype=np.int64))
                per_set.append(m)
                traj_sets.append(traj)
            metrics[name] = {k: np.stack([m[k] for m in per_set]) for k in SWEEP_METRICS}
            if keep_trajectories:
                trajectories[name] = (np.stack([t[0] for t in traj_sets]),
                                      np.stack([t[1] for t in traj_sets]))
            seconds[name] = time.perf_counter() - start
    return metrics, seconds, trajectories


#: On a dask worker: the controllers of the sweep it last ran a chunk of, ``(token, {name:
#: controller})``, so that each worker sets a controller up once per sweep (the explicit law's
#: point location takes seconds on a large partition), not once per chunk.
_WORKER_CONTROLLERS: list = [None, {}]


def _worker_controller(shared, name):
    if _WORKER_CONTROLLERS[0] != shared["token"]:
        _WORKER_CONTROLLERS[:] = [shared["token"], {}]  # the previous sweep's are dropped
    ctrls = _WORKER_CONTROLLERS[1]
    if name not in ctrls:
        sc = shared["scenario"]
        if name == "lqr":
            ctrls[name] = _BatchLQR(shared["lqr_gain"])
        elif name == "empc":
            ctrls[name] = _BatchEMPC(sc, shared["cache_dir"], build=shared["build"])
        else:
            ctrls[name] = _BatchMPC(sc)
    return ctrls[name]


def _sweep_chunk(shared, name, set_index, lo, hi):
    """A dask task: initial states ``lo:hi`` under parameter set ``set_index`` with controller
    ``name``, as :func:`_sweep_local` runs them (one batch, the same steps).

    Returns (metrics, trajectories or None, seconds).
    """
    start = time.perf_counter()
    with threadpool_limits(1):
        ctrl = _worker_controller(shared, name)
        X0 = shared["X0"][lo:hi]
        if hasattr(ctrl, "reset"):
            ctrl.reset(hi - lo)
        m, traj = _run_batch(ctrl, X0, shared["psets"][set_index], shared["scenario"],
                             shared["n_steps"], shared["keep"], None, None)
        m["outside_partition_steps"] = (ctrl.outside.copy() if name == "empc"
                                        else np.zeros(hi - lo, dtype=np.int64))
    return m, traj, time.perf_counter() - start


def _sweep_on_dask(session, scenario, controllers, X0, psets, n_steps, keep_trajectories,
                   cache_dir, chunk_size, tick):
    """The sweep on Dask workers: the problem scattered once, then per controller one task per
    (parameter set, chunk of initial states), results written in place as they come back.

    Every trajectory's arithmetic is row by row (the plant, LQR, the explicit law), so a chunk
    gives its rows the same bits as the whole batch does (tests/test_dask.py checks it).
    Controllers run one after the other, so ``seconds`` is each one's wall time, as locally.

    Returns (metrics, seconds, trajectories) as in :class:`SweepResult`.
    """
    import uuid

    from dipctl.executor import chunk_size as default_chunk
    from dipctl.executor import chunks

    n = X0.shape[0]
    build = None
    if "empc" in controllers:
        from dipctl.explicit import build_partition

        build = build_partition(scenario, cache_dir, executor=session)
    from dipctl.design import lqr_gain

    shared = session.scatter({
        "token": uuid.uuid4().hex, "scenario": scenario, "X0": X0, "psets": psets,
        "n_steps": n_steps, "keep": keep_trajectories, "build": build, "cache_dir": cache_dir,
        "lqr_gain": lqr_gain(scenario) if "lqr" in controllers else None})
    # About four tasks per worker thread over all parameter sets: fewer leave a worker idle at
    # the end, more pay the per-task cost (a few ms) for nothing. Chunks of at most 2000 states
    # keep a task's memory small (and its loss, with a killed worker, cheap to redo).
    size = min(n, chunk_size or default_chunk(n * len(psets), session.threads, cap=2000))
    pieces = chunks(n, size)
    metrics, seconds, trajectories = {}, {}, {} if keep_trajectories else None
    for name in controllers:
        start = time.perf_counter()
        out = {k: None for k in SWEEP_METRICS}
        traj = ((np.zeros((len(psets), n, n_steps + 1, 6)), np.zeros((len(psets), n, n_steps)))
                if keep_trajectories else None)
        tasks = [(shared, name, j, lo, hi) for j in range(len(psets)) for lo, hi in pieces]

        def on_result(i, result, out=out, traj=traj, tasks=tasks):
            m, tr, _ = result
            _, _, j, lo, hi = tasks[i]
            for k in SWEEP_METRICS:
                if out[k] is None:  # dtypes as the worker made them (bool, float, int64)
                    out[k] = np.zeros((len(psets), n), dtype=np.asarray(m[k]).dtype)
                out[k][j, lo:hi] = m[k]
            if tr is not None:
                traj[0][j, lo:hi], traj[1][j, lo:hi] = tr
            if tick is not None:
                tick((hi - lo) * n_steps)

        def describe(i, tasks=tasks, name=name):
            _, _, j, lo, hi = tasks[i]
            x0 = ", ".join(f"{v:.6g}" for v in X0[lo])
            return (f"sweep of {scenario.name}: {name}, parameter set {j}, initial states "
                    f"{lo}..{hi - 1} (the first [{x0}])")

        session.stream(_sweep_chunk, tasks, on_result, describe)
        metrics[name] = out
        if keep_trajectories:
            trajectories[name] = traj
        seconds[name] = time.perf_counter() - start
    return metrics, seconds, trajectories


def sweep(scenario, controllers=("lqr", "empc"), *, grid=None, samples=None, seed=0,
          ranges=None, base=None, param_spread=None, param_sets=8, duration=None,
          map_axes=("cart", "theta1_deg"), bins=20, cache_dir=None, progress=None,
          keep_trajectories=False, executor=None, chunk_size=None) -> SweepResult:
    """Simulate many initial states (and plant variations) with every controller, batched.

    Parameters
    ----------
    scenario : Scenario
    controllers : sequence of {"lqr", "empc", "mpc"}
    grid : str or list of (name, lo, hi, count), optional
        One or two grid axes, e.g. ``"cart:-0.4:0.4:21,theta1_deg:-20:20:21"`` (names as in the
        scenario's ``initial_state``; ``_deg`` in degrees). The map is the grid itself.
    samples : int, optional
        Instead of a grid: this many states drawn uniformly in ``ranges`` (default: the
        scenario's partition box, in SI units). The map bins them over ``map_axes``.
    seed : int
        Seed of the sampling and of the parameter draws.
    ranges : dict name -> (lo, hi), optional
        Sampling ranges (in the name's units).
    base : array_like, shape (6,), optional
        The components a grid or ``ranges`` do not set (default 0: the upright equilibrium).
    param_spread : float, optional
        Percent: scale masses and lengths by a uniform factor in [1 - p/100, 1 + p/100].
    param_sets : int
        Random parameter sets (besides the nominal one) when ``param_spread`` is given.
    duration : float, optional
        Seconds simulated (default: the scenario's ``simulation.duration``).
    map_axes : (str, str)
        Components binned for the map of a sampled sweep.
    bins : int
        Bins per map axis for a sampled sweep.
    cache_dir : path, optional
        Cache of the explicit partition (``empc``).
    progress : callable, optional
        ``progress(done, total)`` in trajectory-steps, called every 50 steps.
    keep_trajectories : bool
        Keep every state and input (memory: n_sets × n × steps × 7 floats).
    executor : None, "local", "dask", DaskExecutor, DaskSession or distributed.Client
        Where the trajectories run (:mod:`dipctl.executor`): here (default), or on Dask
        workers as chunks of initial states (per controller and parameter set), streamed back
        as they complete. The result is the same to the bit; only ``seconds`` differs.
    chunk_size : int, optional
        Initial states per Dask task (default: about four tasks per worker thread and
        parameter set, at most 2000).

    Returns
    -------
    SweepResult
    """
    for name in controllers:
        if name not in SWEEP_CONTROLLERS:
            raise ValueError(f"unknown controller {name!r} (expected lqr, empc or mpc)")
    if (grid is None) == (samples is None):
        raise ValueError("give exactly one of grid and samples")
    base = np.zeros(6) if base is None else np.asarray(base, float).reshape(6)
    if grid is not None:
        axes = parse_grid(grid) if isinstance(grid, str) else list(grid)
        X0, spec = _grid_states(axes, base)
    else:
        if int(samples) < 1:
            raise ValueError("samples must be >= 1")
        if ranges is None:
            lower, upper = scenario.box_bounds()
            ranges = {n: (float(lower[i]), float(upper[i])) for i, n in enumerate(STATE_NAMES)}
        for name in map_axes:
            _component(name)
        X0, spec = _sample_states(int(samples), ranges, seed, base, map_axes, bins)
    psets = _param_sets(scenario.true_plant_parameters(), param_spread, int(param_sets), seed)
    Ts = float(scenario.sample_time)
    dur = float(duration if duration is not None else scenario.simulation.duration)
    n_steps = int(round(dur / Ts))
    n = X0.shape[0]
    total = n * n_steps * len(psets) * len(controllers)
    done = [0]

    def tick(k):
        done[0] = min(total, done[0] + k)
        progress(done[0], total)

    from dipctl.executor import dask_session, is_local

    if is_local(executor):
        metrics, seconds, trajectories = _sweep_local(
            scenario, controllers, X0, psets, n_steps, keep_trajectories, cache_dir, progress,
            tick)
    else:
        with dask_session(executor) as session:
            metrics, seconds, trajectories = _sweep_on_dask(
                session, scenario, controllers, X0, psets, n_steps, keep_trajectories,
                cache_dir, chunk_size, tick if progress is not None else None)
    if progress is not None:
        progress(total, total)

    share = {k: float(v["stabilized"].mean()) for k, v in metrics.items()}
    roa = {"x": spec["x"], "y": spec["y"], "x_values": spec["x_values"],
           "y_values": spec["y_values"], "share": {}}
    for name in controllers:
        stab = metrics[name]["stabilized"].mean(axis=0)  # (n,) share over parameter sets
        if spec["kind"] == "grid":
            roa["share"][name] = stab.reshape(len(spec["y_values"]), len(spec["x_values"]))
        else:
            ix, fx = _component(spec["x"])
            iy, fy = _component(spec["y"])
            ex, ey = spec["edges"][spec["x"]], spec["edges"][spec["y"]]
            cnt, _, _ = np.histogram2d(X0[:, iy] / fy, X0[:, ix] / fx, bins=[ey, ex])
            hit, _, _ = np.histogram2d(X0[:, iy] / fy, X0[:, ix] / fx, bins=[ey, ex],
                                       weights=stab)
            with np.errstate(invalid="ignore", divide="ignore"):
                roa["share"][name] = np.where(cnt > 0, hit / cnt, np.nan)
    settings = {"grid": grid if isinstance(grid, str) else None, "samples": samples,
                "seed": seed, "param_spread_pct": param_spread,
                "param_sets": len(psets) - 1, "base": base.tolist()}
    return SweepResult(
        scenario=scenario.name, controllers=tuple(controllers), initial_states=X0,
        param_sets=[{k: getattr(p, k) for k in VARIED_PARAMETERS} for p in psets],
        metrics=metrics, share_stabilized=share, map=roa, seconds=seconds, duration=dur,
        sample_time=Ts, trajectories=trajectories, settings=settings)
