"""The explicit MPC of a scenario: build (or load from the cache) its partition, evaluate the law.

The partition is computed by our engine (:func:`dipctl.mpqp.solve_mpqp`) from the same
:class:`~dipctl.design.MPCProblem` the online MPC solves, and cached in HDF5 under a key made of
the numbers that define the mpQP (:func:`dipctl.cache.cache_key`).
"""

from __future__ import annotations

import functools
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dipctl import cache, fastlaw
from dipctl.design import MPCProblem, mpc_problem, soft_problem, soft_scenario
from dipctl.fastlaw import FastLaw
from dipctl.mpqp import BuildLimitError, Partition, solve_mpqp
from dipctl.mpqp.partition import _time_check


def problem_arrays(problem: MPCProblem) -> dict:
    """The numbers that define the mpQP (what the cache key is made of)."""
    return {"H": problem.H, "F": problem.F, "G": problem.G, "W": problem.W, "S": problem.S,
            "c": problem.c}


def partition_settings(problem: MPCProblem, tol: float, cover: dict | None = None,
                       coverage: float | None = None) -> dict:
    """Everything besides the matrices that changes the partition: box, tolerance, what
    defines the closed loop whose states it must hold (``cover``, see :func:`closed_loop_cover`)
    and the coverage target (``regions.coverage``; in the key only when given).

    (:func:`dipctl.cache.cache_key` adds the engine version itself.)
    """
    out = {"lower": problem.lower.tolist(), "upper": problem.upper.tolist(), "tol": float(tol)}
    if cover is not None:
        out["cover"] = cover
    if coverage is not None:
        out["coverage"] = float(coverage)
    return out


def closed_loop_definition(scenario) -> dict:
    """The numbers that fix a scenario's closed loop besides its QP (for the cache key): plant,
    sample time, initial state, disturbances, duration, sub-steps, the soft penalty; and, only
    where a scenario gives them (so the keys of the others do not change), the pushes, the true
    plant and the measurement (noise, seed, estimator)."""
    import dataclasses

    out = {
        "plant": {k: (v if isinstance(v, str) else float(v))
                  for k, v in dataclasses.asdict(scenario.plant_parameters()).items()},
        "sample_time": float(scenario.sample_time),
        "x0": [float(v) for v in scenario.initial_state()],
        "events": [[float(t), {str(i): float(v) for i, v in sets.items()}]
                   for t, sets in scenario.disturbance_events()],
        "duration": float(scenario.simulation.duration),
        "substeps": int(scenario.simulation.substeps),
        "soft_penalty": float(scenario.mpc.soft_penalty),
    }
    loads = scenario.disturbance_loads()
    if loads:
        out["loads"] = [dataclasses.asdict(load) for load in loads]
    if scenario.true_plant_parameters() != scenario.plant_parameters():
        out["true_plant"] = {k: (v if isinstance(v, str) else float(v)) for k, v in
                             dataclasses.asdict(scenario.true_plant_parameters()).items()}
    meas = scenario.measurement
    if meas.estimator != "true_state":
        out["measurement"] = {"states": list(meas.states), "noise": meas.noise_std().tolist(),
                              "seed": int(meas.seed), "estimator": meas.estimator,
                              "process_noise": float(meas.process_noise)}
    # (only when set: a scenario without a schedule keeps the key it always had)
    if scenario.simulation.setpoints:
        out["setpoints"] = [[float(sp.time), float(sp.cart)]
                            for sp in scenario.simulation.setpoints]
    return out


def box_warnings(scenario) -> list[str]:
    """One line for each initial state or disturbance of the scenario outside its partition's
    box (the explicit law then starts on its fallback, and the partition cannot hold those
    states however it is built)."""
    from dipctl.plant import STATE_NAMES

    lower, upper = scenario.box_bounds()

    def outside(x, what):
        bad = [f"{STATE_NAMES[j]} = {x[j]:.4g} not in [{lower[j]:.4g}, {upper[j]:.4g}]"
               for j in range(len(x)) if not lower[j] <= x[j] <= upper[j]]
        return [f"{scenario.name}: {what} lies outside regions.box ({'; '.join(bad)}): the "
                "explicit law's fallback acts there"] if bad else []

    x = scenario.initial_state()
    out = outside(x, "the initial state")
    for t, sets in scenario.disturbance_events():
        y = x.copy()
        for j, v in sets.items():
            y[j] = v
        # (components the event does not set are taken from x0: only the set ones are judged)
        out += outside(np.where([j in sets for j in range(len(y))], y, np.clip(y, lower, upper)),
                       f"the disturbance at t = {t:g} s")
    if scenario.tracks_setpoints() and scenario.mpc.cart_bounds is not None:
        lo, hi = scenario.setpoint_range()
        out += [f"{scenario.name}: the setpoint {sp.cart:g} m at t = {sp.time:g} s lies outside "
                f"regions.box.setpoint [{lo:g}, {hi:g}]: the explicit law's fallback acts there"
                for sp in scenario.simulation.setpoints if not lo <= sp.cart <= hi]
    return out


#: The closed-loop steps whose states a partition is built to hold (see closed_loop_cover).
COVER_MAX_STEPS = 20_000


@dataclass
class _Deadline:
    """A controller that raises :class:`BuildLimitError` once ``check()`` says the build's
    time is up, and otherwise answers as ``ctrl`` does (the cover's closed-loop run is part of
    the build: a time limit must stop it too)."""

    ctrl: object
    check: object

    def reset(self):
        self.ctrl.reset()

    def evaluate(self, x, **context):
        self.check()
        return self.ctrl.evaluate(x, **context)


def closed_loop_cover(scenario, check=None):
    """The parameters (states, with the setpoint and previous input where the law has them)
    of the scenario's closed loop under the online MPC, (n, n_theta): the partition
    keeps a region for each one in its box however thin (:func:`dipctl.mpqp.solve_mpqp`'s
    ``cover``), so that the explicit MPC's own closed loop never needs its fallback. With the
    exact fallback the explicit MPC's trajectory is the online MPC's, so these are its states.

    ``check()``, if given, is called before each step (it raises at the build's time limit).
    """
    from dipctl.closed_loop import run
    from dipctl.controllers import online_mpc

    # At ~0.2 ms an online step, a long run would cost more than the build: cover its first
    # COVER_MAX_STEPS steps (100 s at Ts = 5 ms); past them the exact fallback answers.
    limit = COVER_MAX_STEPS * float(scenario.sample_time)
    if scenario.simulation.duration > limit:
        scenario = scenario.model_copy(update={"simulation": scenario.simulation.model_copy(
            update={"duration": limit})})
    ctrl = online_mpc(scenario)
    result = run(scenario, ctrl if check is None else _Deadline(ctrl, check))
    return loop_parameters(ctrl.problem, result)


def loop_parameters(problem, result):
    """The QP parameter at each control step of a closed-loop run, (n, n_theta): the state the
    controller was given (the estimate, with an estimator), the setpoint then in force and the
    input applied one step before (0 before the first)."""
    n = result.u.size
    reference = (np.zeros(n) if getattr(result, "setpoint", None) is None
                 else result.setpoint[:n])
    u_prev = np.r_[0.0, result.u[:-1]] if n else np.zeros(0)
    return problem.parameter(result.controller_states[:n], reference, u_prev).reshape(n, -1)


@dataclass(frozen=True)
class BuildResult:
    """A partition with where it came from."""

    partition: Partition
    problem: MPCProblem
    key: str
    path: Path
    cache_hit: bool
    load_seconds: float
    provenance: dict
    stored: bool = True  # False: the cache folder could not be written (built in memory)


def build_partition(scenario, cache_dir=None, *, force: bool = False, progress=None,
                    on_wait=None, max_regions=None, time_limit=None,
                    cover_closed_loop: bool = True, executor=None) -> BuildResult:
    """Build the scenario's partition, or load it from the cache when it is there.

    Parameters
    ----------
    scenario : Scenario
    cache_dir : path, optional
        Default :func:`dipctl.cache.default_cache_dir` (``./regions_cache``).
    force : bool
        Rebuild even when the cache has the partition (the old file stays until the new one is
        complete).
    progress : callable, optional
        ``progress(regions, queue, elapsed_s)`` while building.
    on_wait : callable, optional
        Called once if another process is building the same partition (we then wait for it).
    max_regions, time_limit : optional
        Override the scenario's ``regions.max_regions`` and ``regions.time_limit``.
    cover_closed_loop : bool
        Keep a region for every state of the scenario's own closed loop (under the online MPC)
        that lies in the box, however thin (:func:`closed_loop_cover`); the cache key then
        includes what defines that loop (:func:`closed_loop_definition`).
    executor : optional
        Where the build's rounds run (:func:`dipctl.mpqp.solve_mpqp`); the same partition.

    A cached file is used only after :func:`dipctl.cache_check.check_entry` (structure, the
    scenario's problem, the law at sampled regions); a cache folder that cannot be written
    gives a partition built in memory (one warning line says it could not be cached).
    """
    from dipctl.cache_check import check_entry

    problem = mpc_problem(scenario)
    reg = scenario.regions
    tol = float(reg.tolerance)
    cover_def = closed_loop_definition(scenario) if cover_closed_loop else None
    key = cache.cache_key(problem_arrays(problem), partition_settings(problem, tol, cover_def,
                                                                   reg.coverage))
    cache_dir = Path(cache_dir) if cache_dir is not None else cache.default_cache_dir()

    def build():
        # The time limit holds for the whole build: the closed-loop run for the cover included.
        limit = float(time_limit or reg.time_limit)
        start = time.perf_counter()
        check = _time_check(start, limit, "in the closed-loop run for the cover (no region yet)")
        cover = closed_loop_cover(scenario, check) if cover_closed_loop else None
        spent = time.perf_counter() - start
        try:
            part = solve_mpqp(problem.H, problem.F, problem.G, problem.W, problem.S,
                              problem.lower, problem.upper, problem.c, tol=tol,
                              max_regions=max_regions or reg.max_regions,
                              time_limit=limit, started=start, progress=progress, cover=cover,
                              coverage=reg.coverage, executor=executor)
        except BuildLimitError as exc:
            if not spent or "time limit" not in str(exc):
                raise
            raise BuildLimitError(f"{exc} (the closed-loop run for the cover took "
                                  f"{spent:.1f} s of it)") from None
        stats = {k: v for k, v in part.stats.items() if isinstance(v, (int, float, str, bool))}
        provenance = {
            "scenario": scenario.name,
            "regions": int(part.n_regions),
            "constraints": int(problem.n_constraints),
            "tolerance": tol,
            "box_lower": problem.lower.tolist(),
            "box_upper": problem.upper.tolist(),
            "row_labels": "\n".join(problem.row_labels),
            "stats": stats,
            # (in the key: a reader recomputing the key from the file needs it)
            "cover": "" if cover_def is None else json.dumps(cover_def, sort_keys=True),
        }
        return part.to_arrays(), problem_arrays(problem), provenance

    def check(entry):
        # A file is an input: its structure, its problem (the scenario's, number for number)
        # and its law at sampled regions are checked before use; one that fails is moved aside
        # and rebuilt like a corrupt one. verify, simulate and compare all load through here.
        check_entry(entry, problem_arrays(problem))

    entry = cache.get_or_build(cache_dir, key, build, force=force, on_wait=on_wait, check=check)
    part = Partition.from_arrays(entry.arrays)
    return BuildResult(partition=part, problem=problem, key=key, path=Path(entry.path),
                       cache_hit=entry.hit, load_seconds=entry.load_seconds,
                       provenance=entry.provenance, stored=bool(getattr(entry, "stored", True)))


@dataclass(frozen=True)
class ExplicitLaw:
    """The first move of the explicit MPC law, ``u0(x)``, over the cached partition.

    ``evaluate`` and ``locate`` accept one state (6,) or a batch (n, 6).
    """

    partition: Partition
    problem: MPCProblem
    build: BuildResult | None = None

    @property
    def n_regions(self) -> int:
        return self.partition.n_regions

    def locate(self, x):
        """Region index of each state; -1 outside the partition (lowest index on shared facets)."""
        return self.partition.locate(x)

    @functools.cached_property
    def fast(self) -> FastLaw:
        """The precomputed point location for u0 (see :mod:`dipctl.fastlaw`; thread-safe).

        Its search tree and row order (large partitions: ~2 ms a region to make, 2.8 s for
        the 1,627 of both-constraints-case1) are kept beside the cache entry the first time
        and read back from there afterwards (:func:`dipctl.fastlaw.load_tree`: 0.28 s)."""
        b = self.build
        entry = b.path if b is not None and b.stored and b.path.exists() else None
        loaded = entry is not None and fastlaw.load_tree(self.partition, entry)
        fast = FastLaw.from_partition(self.partition)
        if entry is not None and fast.uses_tree and not loaded:
            fastlaw.store_tree(self.partition, entry)
        return fast

    def evaluate(self, x):
        """u0: shape (1,) for a state (6,), (n, 1) for (n, 6); NaN rows outside the partition."""
        x = np.asarray(x, float)
        if x.ndim == 1:
            return np.array((self.fast.u0(np.ascontiguousarray(x)),))
        return self.fast.u0_batch(x)[:, None]


def explicit_law(scenario, cache_dir=None, **kwargs) -> ExplicitLaw:
    """The scenario's explicit law (built, or loaded from the cache)."""
    res = build_partition(scenario, cache_dir, **kwargs)
    return ExplicitLaw(partition=res.partition, problem=res.problem, build=res)


@dataclass
class ExplicitMPC:
    """Controller ``empc``: the explicit law, with the scenario's fallback outside its partition.

    A state lies in a region only when it meets the region's rows to within rounding
    (:data:`dipctl.regions.LOCATE_EPS`); elsewhere (past the box, in a sliver too thin to keep,
    where the hard QP is infeasible) the controller uses ``fallback``:

    - ``mpc`` (the default): the exact online QP (:class:`dipctl.controllers.OnlineMPC`, the
      solve ``dipctl verify`` uses), so the applied input is the MPC's wherever the QP is
      feasible; where the hard QP is infeasible, the soft-constrained QP's (counted in
      ``infeasible_steps``);
    - ``lqr``: u = -Kx (the actuator saturates it);
    - ``nearest``: the law of the nearest region (the one whose most violated facet is violated
      least, in the scaled box);
    - ``soft``: the explicit law of the same problem with the cart bound softened
      (``soft_law``); where that is undefined too, LQR.

    The last three are for targets without a QP solver; they are not exact there (measured
    errors in docs/constraints.md). Every fallback step is counted in ``outside_partition_steps``.
    """

    law: ExplicitLaw
    fallback: str = "mpc"
    name: str = "empc"
    outside_partition_steps: int = 0
    soft_law: ExplicitLaw | None = None
    online: object = field(default=None, repr=False)

    @property
    def infeasible_steps(self) -> int:
        """Fallback steps where the hard QP was infeasible (known with ``fallback="mpc"``)."""
        return 0 if self.online is None else int(self.online.infeasible)

    @property
    def terminal_facets(self) -> int | None:
        """Facets of the QP's terminal set (``mpc.terminal_set``), None without one."""
        return self.law.problem.terminal_facets

    def reset(self) -> None:
        self.outside_partition_steps = 0
        if self.online is not None:
            self.online.reset()

    def _fallback(self, x):
        """The fallback's input at one parameter x (n_theta,)."""
        if self.fallback == "mpc":
            if self.online is None:
                self.online = online_fallback(self.law.problem, None)
            return np.array((self.online.solve_u0(x),))
        if self.fallback == "soft" and self.soft_law is not None:
            u = self.soft_law.evaluate(x)
            if not np.isnan(u[0]):
                return u
        if self.fallback == "nearest" and np.isfinite(x).all():
            # The region whose most violated facet is violated least (scaled slacks).
            p = self.law.partition
            i = self.law.fast.nearest(x)
            if i >= 0:  # (-1: an empty partition)
                return (p.law_F[i] @ x + p.law_g[i])[:1]
        return -(self.law.problem.lqr.K @ x[:6])

    def evaluate(self, x, reference=0.0, u_prev=0.0):
        """u0 at state(s) x (6,) or (n, 6), cart setpoint ``reference`` (m) and previous input
        ``u_prev`` (N) (floats or one per state): the law at the QP's parameter
        (:meth:`~dipctl.design.MPCProblem.parameter`), the fallback outside the partition."""
        problem = self.law.problem
        if problem.has_setpoint or problem.has_previous_input or np.any(
                np.asarray(reference) != 0):
            x = problem.parameter(x, reference, u_prev)
        return self.evaluate_parameter(x)

    def evaluate_parameter(self, x):
        """u0 at the QP's parameter(s) theta (n_theta,) or (n, n_theta) (the state itself for
        the regulation problem)."""
        if type(x) is np.ndarray and x.ndim == 1 and x.dtype == np.float64:
            # The closed loop's path: one state, no conversions (a few µs in all).
            u = self.law.fast.u0(x if x.flags.c_contiguous else np.ascontiguousarray(x))
            if u == u:  # not NaN: inside the partition
                return np.array((u,))
            self.outside_partition_steps += 1
            return self._fallback(x)
        x = np.asarray(x, float)
        if x.ndim == 1:
            return self.evaluate_parameter(np.ascontiguousarray(x))
        u = self.law.evaluate(x)
        bad = np.isnan(u[:, 0])
        if bad.any():
            self.outside_partition_steps += int(bad.sum())
            u = u.copy()
            for i in np.flatnonzero(bad):
                u[i] = self._fallback(x[i])
        return u


def online_fallback(problem, soft):
    """The exact online QP of a problem (and of its soft version), as the fallback."""
    from dipctl.controllers import OnlineMPC
    from dipctl.qp import qp_solver

    return OnlineMPC(problem=problem, solver=qp_solver(problem),
                     soft_solver=None if soft is None else qp_solver(soft))


def explicit_controller(scenario, cache_dir=None, **kwargs) -> ExplicitMPC:
    """The ``empc`` controller of a scenario."""
    return controller_from_build(scenario, build_partition(scenario, cache_dir, **kwargs),
                                 cache_dir, **kwargs)


def controller_from_build(scenario, res: BuildResult, cache_dir=None, **kwargs) -> ExplicitMPC:
    """The ``empc`` controller of a scenario over its built partition ``res``."""
    law = ExplicitLaw(partition=res.partition, problem=res.problem, build=res)
    soft_law = None
    mpc = scenario.mpc
    if scenario.regions.outside == "soft" and mpc.cart_bounds is not None:
        if mpc.cart_constraint == "soft":
            soft_law = law  # the law itself is already the soft one
        else:
            soft_law = explicit_law(soft_scenario(scenario), cache_dir, **kwargs)
    online = None
    if scenario.regions.outside == "mpc":
        online = online_fallback(law.problem, soft_problem(scenario, law.problem.model))
    # Set up the point location now, not on the first control step: on a partition of
    # thousands of regions it takes seconds, which would otherwise count as controller time.
    _ = law.fast
    if soft_law is not None and soft_law is not law:
        _ = soft_law.fast
    return ExplicitMPC(law=law, fallback=scenario.regions.outside, soft_law=soft_law,
                       online=online)
