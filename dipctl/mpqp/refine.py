"""The coverage refinement (``solve_mpqp(coverage=...)``): seeded batches of uniform parameters
measure the partition's coverage of the feasible ones, and each sampled feasible parameter that
no region holds seeds the region of its optimal active set, kept however thin, until the
measured coverage meets the target (or the time or region limit stops it).

Why from samples: after the walk at ``tol`` the states in no region lie in genuine slivers
(thinner than ``tol``; ~100,000 of them on the full both-constraints problem, most far thinner
than the few that hold the missing states). Lowering ``tol`` pays for all of them; a uniform
sample finds the slivers in proportion to the feasible states they hold, so each region it
adds is one that the coverage needed, and the kept regions of the walk are untouched.
"""

from __future__ import annotations

import functools
import math
import time

import numpy as np

from dipctl.mpqp.candidate import _KEPT
from dipctl.mpqp.cover import _COVER_MIN_RADIUS
from dipctl.mpqp.walk import _step_active_set, _task

#: Uniform parameters per batch (each costs one QP, ~20-50 µs; a batch is measured, then seeds).
_BATCH = 8192
#: The coverage estimate rests on at least this many sampled feasible parameters that were
#: measured before any region was seeded from them (or 3 / (1 - target), whichever is larger,
#: capped at _WINDOW_MAX): 3 misses in 30,000 for a target of 99.99 %.
_WINDOW_MIN = 2000
_WINDOW_MAX = 200_000


def _window(target):
    """Feasible samples the estimate needs for ``target`` (see _WINDOW_MIN)."""
    if target >= 1.0:
        return _WINDOW_MAX
    return int(min(_WINDOW_MAX, max(_WINDOW_MIN, math.ceil(3.0 / (1.0 - target)))))


def _refine(nrm, counter, limits, t0, state, fin, pool, target, seed):
    """Seed regions from uncovered sampled parameters until the coverage ``target`` is met.

    Each batch of ``_BATCH`` uniform parameters of the scaled box (seeded by ``seed``; a stream
    of its own, independent of the repair samples and of :func:`~dipctl.mpqp.check.check_partition`)
    gets one QP per parameter (in ``pool``'s workers) unless it lies beyond the walk's border
    facets (:func:`_outer`; ~73 % of the box on both-constraints-case1) or in the region of a
    nearby reference point (:func:`_near_held`): infeasible ones do not count; a feasible
    one is covered when the region of its optimal active set (or, failing that, any region)
    holds it. The batch's misses, counted before anything is added, are its measurement; then
    each distinct active set among them is evaluated with the thinness threshold of the cover
    pass (:data:`~dipctl.mpqp.cover._COVER_MIN_RADIUS`) and kept. The estimate is the share
    covered over the most recent batches holding at least :func:`_window` feasible
    parameters: conservative, since the earlier of them were measured before later regions were
    added. It stops when the target is met with confidence (:func:`_met`), when a window's
    misses could not be given a region (lower-dimensional slivers, or rounding on a shared
    facet), or at the
    ``limits`` (time, regions; it stops there and says so, it does not raise).

    Returns a dict for the stats: ``coverage_target``, ``coverage_estimate``,
    ``coverage_estimate_samples`` (feasible parameters behind it), ``coverage_met``,
    ``refine_added`` (regions added), ``refine_samples`` (parameters drawn),
    ``refine_stopped`` ("met", "stalled", "time_limit" or "max_regions"), ``refine_trace``
    (per batch: seconds since the build began, the estimate then, its feasible samples, regions).
    """
    from dipctl.regions import LOCATE_EPS

    max_regions, time_limit, _progress = limits
    n = nrm.E.shape[1]
    rng = np.random.default_rng([int(seed), 14])
    need = _window(target)
    visited = state["visited"]
    region_of = {sum(1 << i for i in act): k for k, act in enumerate(fin.acts)}
    history = []  # (feasible, misses, added) per batch, in order
    added = drawn = 0
    trace = []  # (seconds since the build began, estimate, its feasible samples, regions)
    stopped = None
    seeded = functools.partial(_task, tol=_COVER_MIN_RADIUS)
    B, b = _outer(state.get("boundary", ()), counter, n)
    # Reference points with the region that holds them, for _near_held: every region's
    # Chebyshev centre to begin with, then the samples that needed a QP, and the seeds.
    ref_x = np.array([cc for cc, _ in fin.cheb], dtype=float).reshape(-1, n)
    ref_k = np.arange(len(ref_x), dtype=np.int64)
    qp_samples = 0
    while stopped is None:
        th = rng.uniform(-1.0, 1.0, size=(_BATCH, n))
        drawn += _BATCH
        if len(nrm.t):
            th = th[np.all(th @ nrm.T.T <= nrm.t, axis=1)]  # parameter-only rows fail: infeasible
        th = th[np.all(th @ B.T <= b + _OUTER_EPS, axis=1)]  # beyond the border: infeasible
        # Most samples lie in the region of a sample seen before nearby: tested first (no QP).
        where = _near_held(fin, th, ref_x, ref_k, LOCATE_EPS)
        ask = th[where < 0]
        qp_samples += len(ask)
        masks = []
        for mask, lps, qps in pool.map(_step_active_set, ask):
            counter.lps += lps
            counter.qps += qps
            masks.append(mask)
        feasible, misses = int(np.sum(where >= 0)), 0
        missed = {}  # mask -> the first sample it was the active set of
        new_x, new_k = [], []
        bb = np.asarray(fin.bbox).reshape(-1, 2, n)
        for x, mask in zip(ask, masks, strict=True):
            if mask is None:
                continue
            feasible += 1
            k = _held(fin, bb, region_of.get(mask), x, LOCATE_EPS)
            if k < 0:
                misses += 1
                missed.setdefault(mask, x)
            else:
                new_x.append(x)
                new_k.append(k)
        batch_added = 0
        todo = [(mk, x) for mk, x in missed.items() if visited.get(mk) != _KEPT]
        for (mask, _status, region, lps, qps), (_mk, x) in zip(pool.map(seeded, todo), todo,
                                                                strict=True):
            counter.lps += lps
            counter.qps += qps
            state["candidates"] += 1
            if region is None:
                continue
            act_r, Rm, rm, cc, rad, bbox, law, _facets = region
            fin.add(Rm, rm, act_r, bbox, cc, rad, law)
            region_of[mask] = len(fin.acts) - 1
            visited[mask] = _KEPT
            batch_added += 1
            new_x += [x, cc]
            new_k += [len(fin.acts) - 1] * 2
        if new_x:
            ref_x = np.concatenate([ref_x, new_x])[-_REF_MAX:]
            ref_k = np.concatenate([ref_k, new_k])[-_REF_MAX:]
        added += batch_added
        history.append((feasible, misses, batch_added))
        win_f = win_m = win_a = 0
        for f, m_, a in reversed(history):  # the estimate: the last window of `need`
            win_f, win_m, win_a = win_f + f, win_m + m_, win_a + a
            if win_f >= need:
                break
        met = _met(history, target)
        now = time.perf_counter()
        trace.append((now - t0, 1.0 - win_m / win_f if win_f else None, int(win_f), len(fin.r)))
        if met:
            stopped = "met"
        elif win_f >= need and win_m and not win_a:
            stopped = "stalled"
        elif time_limit is not None and now - t0 > time_limit:
            stopped = "time_limit"
        elif max_regions is not None and len(fin.r) > max_regions:
            stopped = "max_regions"
    estimate = 1.0 - win_m / win_f if win_f else None
    state["refine_added"] = added
    return {
        "coverage_target": float(target),
        "coverage_estimate": estimate,
        "coverage_estimate_samples": int(win_f),
        "coverage_met": stopped == "met",
        "refine_added": int(added),
        "refine_samples": int(drawn),
        "refine_qp_samples": int(qp_samples),
        "refine_stopped": stopped,
        "refine_trace": trace,
    }


#: Reference points kept for :func:`_near_held` (the newest), and how many nearest are tried.
_REF_MAX = 100_000
_NEAREST = 4
#: A parameter beyond a border facet by more than this (scaled units) is infeasible with no QP;
#: those closer get their QP (the facet rows are exact to rounding, ~1e-12).
_OUTER_EPS = 1e-7
#: How far beyond a border facet the one QP that confirms it is solved (scaled units).
_OUTER_STEP = 1e-6


def _outer(boundary, counter, n):
    """An outer bound ``B θ̃ ≤ b`` (shapes (k, n), (k,)) of the QP's feasible parameters, from the
    facets of kept regions that bound the feasible set (``boundary``: (row, rhs, point) from the
    walk; :func:`~dipctl.mpqp.candidate._neighbours` names no region beyond them).

    The feasible set is convex, so the hyperplane of such a facet supports it. Each distinct
    row (to 1e-9) is still confirmed by one QP just beyond its facet's point, and dropped if
    that is feasible (a degenerate facet): the bound then rests on a QP, not on theory alone.
    """
    rows, seen = [], set()
    for row, rhs, pt in boundary:
        key = tuple(np.round(np.append(row, rhs), 9))
        if key in seen:
            continue
        seen.add(key)
        x = pt + (rhs - row @ pt + _OUTER_STEP) * row
        if np.any(np.abs(x) > 1.0):
            continue  # (beyond the box: nothing to confirm it with, and no sample goes there)
        mask, lps, qps = _step_active_set(x)
        counter.lps += lps
        counter.qps += qps
        if mask is None:
            rows.append(np.append(row, rhs))
    if not rows:
        return np.zeros((0, n)), np.zeros(0)
    A = np.asarray(rows)
    return A[:, :n], A[:, n]


def _met(history, target):
    """Whether the most recent batches of ``history`` ((feasible, misses, added) each) show
    the target met with confidence: some window of them, newest first, in which
    misses + 3 <= (1 - target) x feasible (the rule of three: no miss among 3 / (1 - target)
    states bounds the miss rate by 1 - target at about 95 % confidence; each miss asks for
    1 / (1 - target) states more). A plain "estimate >= target" would stop on the first lucky
    window: on cart-push it stopped at 2 misses in 32,768 states where an independent sample
    then found 17 in 40,000."""
    f_sum = m_sum = 0
    for f, m_, _a in reversed(history):
        f_sum, m_sum = f_sum + f, m_sum + m_
        if m_sum + 3 <= (1.0 - target) * f_sum * (1.0 + 1e-9):  # (1 - 0.9999 < 1e-4 in floats)
            return True
        if f_sum >= _WINDOW_MAX:
            return False
    return False


def _held(fin, bb, k, x, eps):
    """The region of ``fin`` that holds the scaled parameter ``x``: region ``k`` if it does,
    else any region whose bounding box (``bb``, shape (regions, 2, n)) holds it; -1 if none."""
    if k is not None and np.all(fin.R[k] @ x <= fin.r[k] + eps):
        return k
    for j in np.flatnonzero(np.all((bb[:, 0] <= x) & (x <= bb[:, 1]), axis=1)):
        if j != k and np.all(fin.R[j] @ x <= fin.r[j] + eps):
            return int(j)
    return -1


def _near_held(fin, th, ref_x, ref_k, eps, k=_NEAREST):
    """For each scaled parameter of ``th`` (q, n), the region of ``fin`` that holds it among
    the regions of its ``k`` nearest reference points (``ref_x`` (p, n), held by regions
    ``ref_k`` (p,)), or -1: a strict test of that region's rows, the same as :func:`_held`'s,
    so a parameter found here is covered (and feasible) with no QP. The regions are large
    against the samples' spacing: with the cart bound on 20 steps and a 99.99 % target, 9,242
    of the 49,152 sampled parameters needed a QP (scipy's k-d tree; rebuilt each batch)."""
    from scipy.spatial import cKDTree

    out = np.full(len(th), -1, dtype=np.int64)
    if not len(ref_x) or not len(th):
        return out
    k = min(k, len(ref_x))
    _, nn = cKDTree(ref_x).query(th, k=k)
    nn = np.asarray(nn).reshape(len(th), k)
    for j in range(k):
        todo = np.flatnonzero(out < 0)
        if not len(todo):
            break
        cand = ref_k[nn[todo, j]]
        order = np.argsort(cand, kind="stable")
        regs, starts = np.unique(cand[order], return_index=True)
        for reg, at in zip(regs, np.split(todo[order], starts[1:]), strict=True):
            inside = np.all(th[at] @ fin.R[reg].T <= fin.r[reg] + eps, axis=1)
            out[at[inside]] = reg
    return out
