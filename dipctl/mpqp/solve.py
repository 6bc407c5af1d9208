"""The entry point, :func:`solve_mpqp`: the input checked, then the stages in order
(normalise, prune, start, walk, repair, cover, finalise, check; see :mod:`dipctl.mpqp`)."""

from __future__ import annotations

import functools
import time

import numpy as np
from threadpoolctl import ThreadpoolController

from dipctl.mpqp.check import COVERAGE_WARN, check_partition
from dipctl.mpqp.cleanup import _RAYS_PER_DIM
from dipctl.mpqp.cover import _cover
from dipctl.mpqp.finalise import _Finalised
from dipctl.mpqp.lp import _Counter
from dipctl.mpqp.normalise import _normalise
from dipctl.mpqp.partition import AccuracyWarning, Partition, _time_check
from dipctl.mpqp.pool import _Pool
from dipctl.mpqp.prune import _possible_rows, _restrict
from dipctl.mpqp.refine import _refine
from dipctl.mpqp.repair import _repair
from dipctl.mpqp.start import _initial_active_set
from dipctl.mpqp.symmetry import _mirror_of
from dipctl.mpqp.walk import _TASK, _explore


def solve_mpqp(
    H,
    F,
    G,
    W,
    S,
    lower,
    upper,
    c=None,
    *,
    tol=1e-6,
    max_regions=None,
    time_limit=None,
    started=None,
    progress=None,
    repair_samples=2000,
    seed=0,
    workers=None,
    cover=None,
    check_samples=1000,
    coverage=None,
    executor=None,
    symmetry=True,
):
    r"""Explicit solution of a strictly convex multi-parametric QP over a parameter box.

    .. math::

        \min_z \tfrac12 z^T H z + (F\theta + c)^T z \quad\text{s.t.}\quad
        G z \le W + S\theta, \quad \text{lower} \le \theta \le \text{upper}

    Parameters
    ----------
    H : array_like, shape (nz, nz)
        Symmetric positive definite.
    F : array_like, shape (nz, ntheta)
    G : array_like, shape (m, nz)
    W : array_like, shape (m,)
    S : array_like, shape (m, ntheta)
    lower, upper : array_like, shape (ntheta,)
        The parameter box; ``upper > lower`` in every coordinate.
    c : array_like, shape (nz,), optional
        Constant linear cost term (default 0).
    tol : float
        The thinness tolerance, in the box scaled to [-1, 1]: regions with a Chebyshev radius
        below it are not kept (a point in one lies in no region; a point is inside a region
        when its scaled slacks are ≥ -1e-9, :data:`dipctl.regions.LOCATE_EPS`).
    max_regions : int, optional
        Raise :class:`BuildLimitError` once more regions than this are found.
    time_limit : float, optional
        Seconds; raise :class:`BuildLimitError` when exceeded.
    started : float, optional
        The ``time.perf_counter()`` from which ``time_limit`` counts (default: this call), for
        a caller whose build began with work of its own.
    progress : callable, optional
        ``progress(regions_found, queue_length, elapsed_s)``, called about every 0.2 s.
    repair_samples : int
        Random parameters checked after the exploration (see module docstring); 0 disables.
    seed : int
        Seed of those samples.
    workers : int, optional
        Processes for the exploration (default: the CPUs this process may use, at most 8).
        The result does not depend on it; small problems always run in-process.
    cover : array_like, shape (k, ntheta), optional
        Parameters the partition must hold (e.g. the states of a closed loop): after the
        exploration, each one in the box that no region holds gets the region of its optimal
        active set, kept however thin (down to a Chebyshev radius of 1e-9 in the scaled box;
        lower-dimensional regions cannot be kept). ``stats["cover_added"]`` counts them,
        ``stats["cover_missed"]`` the points still in no region.
    coverage : float, optional
        A coverage target in (0, 1]: after the walk, seeded uniform parameters of the box
        measure the share of the feasible ones that the partition holds, and each feasible
        one in no region gets the region of its optimal active set, kept however thin (as for
        ``cover``), until a confirmation on a fresh sample, the partition frozen, shows the
        target met at 95 % confidence (one-sided Clopper-Pearson), or the time or region limit
        stops the refinement (then an :class:`AccuracyWarning` says what it reached; no
        error). ``stats["coverage_estimate"]`` is the share measured (on
        ``stats["coverage_estimate_samples"]`` feasible parameters; the last confirmation's
        if ``stats["coverage_confirmed"]``), ``stats["coverage_lower"]`` its 95 % lower bound,
        ``stats["coverage_met"]`` whether that bound meets the target,
        ``stats["refine_added"]`` the regions added (see :mod:`dipctl.mpqp.refine`).
    executor : None, "local", "dask", DaskExecutor, DaskSession or distributed.Client
        Where the exploration's large rounds run (:mod:`dipctl.executor`): the forked pool of
        ``workers`` (default), or Dask workers (``workers`` unused). The same partition.
    symmetry : bool
        Use the central symmetry z*(-θ) = -z*(θ) when the data have it exactly (c = 0,
        lower = -upper, the rows of (G, W, S) a permutation of those of (-G, W, -S)): one
        candidate of each mirror pair is evaluated and the other region is its exact mirror
        image (:mod:`dipctl.mpqp.symmetry`). ``stats["mirrored"]`` counts the candidates so
        decided (0 when the data are not symmetric); ``False`` evaluates every one.

    Returns
    -------
    Partition
        With 0 regions if no parameter in the box makes the QP feasible.

    Raises
    ------
    BuildLimitError
        When ``max_regions`` or ``time_limit`` is exceeded.
    ValueError
        On inconsistent shapes, a non-positive-definite H or an empty box.
    """
    with _blas_controller().limit(limits=1):
        return _solve(
            H,
            F,
            G,
            W,
            S,
            lower,
            upper,
            c,
            tol,
            max_regions,
            time_limit,
            progress,
            repair_samples,
            seed,
            _default_workers() if workers is None else workers,
            cover,
            check_samples,
            coverage,
            executor,
            started,
            symmetry,
        )


@functools.cache
def _blas_controller():
    """threadpoolctl's view of the loaded BLAS libraries, found once (finding them costs
    ~2 ms, as much as building a small partition)."""
    return ThreadpoolController()


def _default_workers():
    import os

    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(8, cpus))


def _check(H, F, G, W, S, lower, upper, c):
    H = np.array(H, dtype=float)
    F = np.array(F, dtype=float)
    G = np.array(G, dtype=float)
    W = np.array(W, dtype=float).reshape(-1)
    S = np.array(S, dtype=float)
    lower = np.array(lower, dtype=float).reshape(-1)
    upper = np.array(upper, dtype=float).reshape(-1)
    nz = H.shape[0]
    if H.shape != (nz, nz):
        raise ValueError(f"H must be square, got {H.shape}")
    ntheta = lower.shape[0]
    if F.ndim == 1:
        F = F.reshape(nz, -1)
    if G.ndim == 1:
        G = G.reshape(-1, nz)
    m = G.shape[0]
    if S.ndim == 1:
        S = S.reshape(m, -1)
    c = np.zeros(nz) if c is None else np.array(c, dtype=float).reshape(-1)
    shapes = {
        "F": (F.shape, (nz, ntheta)),
        "G": (G.shape, (m, nz)),
        "W": (W.shape, (m,)),
        "S": (S.shape, (m, ntheta)),
        "upper": (upper.shape, (ntheta,)),
        "c": (c.shape, (nz,)),
    }
    for name, (got, want) in shapes.items():
        if got != want:
            raise ValueError(f"{name} must have shape {want}, got {got}")
    if not np.all(upper > lower):
        raise ValueError("the parameter box must have upper > lower in every coordinate")
    for name, a in (
        ("H", H),
        ("F", F),
        ("G", G),
        ("W", W),
        ("S", S),
        ("c", c),
        ("lower", lower),
        ("upper", upper),
    ):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} has non-finite entries")
    if np.max(np.abs(H - H.T)) > 1e-9 * max(1.0, np.max(np.abs(H))):
        raise ValueError("H must be symmetric")
    H = 0.5 * (H + H.T)
    if not np.any(H):
        raise ValueError(
            "H = 0: this is a multi-parametric LP, which dipctl's engine does not solve (it "
            "needs a strictly convex QP, whose optimiser is unique and affine in each region)")
    try:
        np.linalg.cholesky(H)
    except np.linalg.LinAlgError as exc:
        low = float(np.linalg.eigvalsh(H).min())
        if low >= -1e-12 * float(np.abs(H).max()):
            raise ValueError(
                f"H is positive semi-definite but singular (smallest eigenvalue {low:.3g}): "
                "the optimiser is then not unique and the engine, which needs a strictly "
                "convex QP, does not solve it; add a small multiple of the identity to H "
                "(the returned partition checks itself: see stats['check_failed'] and "
                "stats['coverage']) or remove the decision variables H does not weigh"
            ) from exc
        raise ValueError(f"H must be positive definite (smallest eigenvalue {low:.3g}: the "
                         "QP is not convex)") from exc
    return H, F, G, W, S, lower, upper, c


def _solve(
    H, F, G, W, S, lower, upper, c, tol, max_regions, time_limit, progress, repair_samples, seed,
    workers, cover=None, check_samples=1000, coverage=None, executor=None, started=None,
    symmetry=True,
):
    t0 = time.perf_counter()
    t_limit = t0 if started is None else started  # (time_limit counts from here)
    H, F, G, W, S, lower, upper, c = _check(H, F, G, W, S, lower, upper, c)
    if coverage is not None and not 0.0 < coverage <= 1.0:
        raise ValueError(f"coverage must be in (0, 1], got {coverage!r}")
    n = lower.shape[0]
    counter = _Counter()
    nrm = _normalise(H, F, G, W, S, c, lower, upper)
    state = {
        "visited": {},
        "candidates": 0,
        "kept": 0,
        "empty": 0,
        "licq_failures": 0,
        "thin": 0,
        "steps": 0,
        "repairs": 0,
        "lex": 0,
        "unresolved": 0,
        "cover_added": 0,
        "cover_missed": 0,
        "mirrored": 0,
        "mirror": None,
    }
    stats_extra = {"constraints": int(nrm.M.shape[0])}
    fin = _Finalised(n)
    limits = (max_regions, time_limit, progress)
    seeds = []
    if not nrm.infeasible:
        t_rows = time.perf_counter()
        keep = _possible_rows(nrm, counter, _time_check(
            t_limit, time_limit, "while finding the rows that can be active (no region found yet)"))
        stats_extra["rows_seconds"] = time.perf_counter() - t_rows
        if keep is not None:
            nrm = _restrict(nrm, keep)
            if symmetry:
                state["mirror"] = _mirror_of(nrm, G, W, S, c, lower, upper)
            act0, _ = _initial_active_set(nrm, counter)
            seeds = [] if act0 is None else [act0]
    t_explore = time.perf_counter()
    workers_used = 1
    refine_stopped = "no exploration"
    if seeds:
        # The problem's affine data as [linear | constant] blocks, for _affine_law.
        _TASK.update(nrm=nrm, tol=tol, qp=(H, np.hstack([F, c[:, None]]), G,
                                           np.hstack([S, W[:, None]])),
                     rays=np.random.default_rng(12345).standard_normal((_RAYS_PER_DIM * n, n)))
        try:
            with _Pool(workers, executor) as pool:
                _explore(nrm, tol, counter, limits, t_limit, seeds, state, fin, pool)
                _repair(nrm, tol, counter, limits, t_limit, state, fin, pool, repair_samples,
                        seed)
                if cover is not None and len(cover):
                    _cover(nrm, counter, state, fin, cover, _time_check(
                        t_limit, time_limit, "while covering the closed loop's states"))
                # Last: it is the one stage that stops at the limits instead of raising.
                if coverage is not None:
                    refined = _refine(nrm, counter, limits, t_limit, state, fin, pool,
                                      float(coverage), seed, tol)
                    # (stats hold finite numbers only: the cache stores and checks them)
                    refine_stopped = refined.pop("refine_stopped")
                    refined.pop("refine_trace")
                    stats_extra.update({k: v for k, v in refined.items() if v is not None})
                workers_used = pool.used
        finally:
            _TASK.clear()
    stats_extra["explore_seconds"] = time.perf_counter() - t_explore
    part = fin.partition(nrm, H, F, G, W, S, c, lower, upper, tol)
    check = check_partition(Partition(**{**part, "stats": {}}), check_samples, seed) \
        if check_samples else {}
    stats = {
        "lps": counter.lps,
        "qps": counter.qps,
        "candidates": state["candidates"],
        "constraints_used": int(nrm.M.shape[0]),
        "licq_failures": state["licq_failures"],
        "thin": state["thin"],
        "empty": state["empty"],
        "facet_steps": state["steps"],
        "lex_rejected": state["lex"],
        "repairs": state["repairs"],
        "unresolved": state["unresolved"],
        "cover_added": state["cover_added"],
        "cover_missed": state["cover_missed"],
        "mirrored": state["mirrored"],
        "workers": workers_used,
        **stats_extra,
        **{k: v for k, v in check.items() if k != "check_worst"},
        "build_seconds": time.perf_counter() - t0,
    }
    if check.get("check_failed"):
        import warnings

        hs = np.sqrt(np.diag(H))
        warnings.warn(AccuracyWarning(
            f"solve_mpqp: the law fails its KKT check at {check['check_failed']} of "
            f"{check['check_points']} checked parameters (e.g. θ = {check['check_worst']}): "
            f"the QP is too badly conditioned for double precision here (cond(H) = "
            f"{np.linalg.cond(H):.1e}, {np.linalg.cond(H / hs[:, None] / hs[None, :]):.1e} "
            "after diagonal scaling). Rescale the decision variables so that H's eigenvalues "
            "are of one order, or regularise H less weakly; do not use this partition's law "
            "where stats['check_failed'] > 0 without checking it."), stacklevel=3)
    if check.get("check_duplicates"):
        import warnings

        warnings.warn(AccuracyWarning(
            f"solve_mpqp: {check['check_duplicates']} regions repeat another region's active "
            "set (stats['check_duplicates']): an engine bug; the laws are the same, so the "
            "partition is not wrong, only larger. Please report it with the problem."),
            stacklevel=3)
    cov = check.get("coverage")
    if cov is not None and cov < COVERAGE_WARN:
        import warnings

        warnings.warn(AccuracyWarning(
            f"solve_mpqp: the partition holds only {100 * cov:.1f} % of the "
            f"{check['coverage_samples']} sampled parameters' feasible ones "
            f"(stats['coverage']; {stats['thin']} candidates thinner than tol={tol:g} were "
            f"dropped, {stats['unresolved']} sampled parameters unresolved; cond(H) = "
            f"{np.linalg.cond(H):.1e}): lower tol, or rescale the problem if it is badly "
            "conditioned; parameters in no region need another solver."), stacklevel=3)
    if coverage is not None and not stats.get("coverage_met"):
        import warnings

        est = stats.get("coverage_estimate")
        reached = "no feasible parameter was sampled" if est is None else (
            f"reached {100 * est:.3f} % (95 % lower bound "
            f"{100 * stats.get('coverage_lower', 0.0):.3f} %) of "
            f"{stats['coverage_estimate_samples']} sampled feasible parameters with "
            f"{part['n_regions']} regions")
        warnings.warn(AccuracyWarning(
            f"solve_mpqp: the coverage target {100 * coverage:g} % was not met: {reached} "
            f"(stopped: {refine_stopped}); raise the time "
            "limit or max_regions, or lower the target."), stacklevel=3)
    if progress is not None:
        progress(part["n_regions"], 0, stats["build_seconds"])
    return Partition(**{**part, "stats": stats})
