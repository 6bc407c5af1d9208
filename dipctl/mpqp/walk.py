"""Step 4 (see :mod:`dipctl.mpqp`): the walk of the partition by adjacency, in rounds, and
the two tasks it hands to the workers: evaluate a candidate (:func:`_task`) and find the
active set beyond a facet (:func:`_step_active_set`). Both read the problem from
``_TASK``, the one dict that :func:`dipctl.mpqp.solve._solve` fills before the workers
fork (update and clear it in place: every module must see the same object)."""

from __future__ import annotations

import time

import numpy as np

from dipctl.mpqp.candidate import (
    _KEPT,
    _LEX,
    _STATUS_NAME,
    _THIN,
    _candidate,
    _lex_alternatives,
    _neighbours,
)
from dipctl.mpqp.cleanup import _minimal_rows
from dipctl.mpqp.critical_region import _NUMPY_FIRST, _start_kernels
from dipctl.mpqp.law import _affine_law
from dipctl.mpqp.lp import _Counter
from dipctl.mpqp.partition import BuildLimitError
from dipctl.mpqp.start import _qp_active_masks
from dipctl.mpqp.symmetry import _one_of_each_pair


def _step_active_set(point):
    """Optimal active set (bit mask) at ``point`` (θ̃), or None where the QP is infeasible:
    the task that crosses a facet (see :func:`_explore`)."""
    nrm = _TASK["nrm"]
    if len(nrm.t) and np.any(nrm.T @ point > nrm.t):
        return None, 0, 0  # a parameter-only constraint fails
    return _qp_active_masks(nrm, [point])[0], 0, 1  # (one QP, no LP)


def _step_active_masks(points):
    """The optimal active set (bit mask) at each of ``points`` (a list or (q, n) array of θ̃
    that meet the parameter-only rows), None where the QP is infeasible: the refinement's
    samples, many at a call (``_Pool.map(..., batched=True)``)."""
    return _qp_active_masks(_TASK["nrm"], points)


#: The problem, set in each worker process (and in this one) before :func:`_task` runs.
_TASK = {}


def _task(mask, tol=None, facets=True):
    """Evaluate one candidate; a kept one is also cleaned up, given its law, and (unless not
    ``facets``) its facets' candidate neighbours. Pure given ``_TASK`` (so it runs the same in
    any worker).

    ``mask``: the candidate active set (a bit mask), see :func:`~dipctl.mpqp.candidate._candidate`.

    Returns (mask, status, region or None, lps, qps); region = (act, Rm, rm, centre, radius,
    bbox, law, facets) with facets = [(candidate masks, exit point, exit direction, reach,
    row of Rm), ...] (see :func:`~dipctl.mpqp.cleanup._minimal_rows`); no candidate: the facet
    bounds the feasible set (:func:`~dipctl.mpqp.candidate._neighbours`).
    """
    nrm, rays = _TASK["nrm"], _TASK["rays"]
    tol = _TASK["tol"] if tol is None else tol
    counter = _Counter()
    status, data = _candidate(nrm, mask, tol, counter)
    region = None
    if status == _KEPT:
        act, Kinv, R, r, ids, ball = data
        n = nrm.E.shape[1]
        Rm, rm, src, cc, rad, bbox, exits = _minimal_rows(R, r, n, counter, rays, ball,
                                                         exits=facets)
        law = _affine_law(*_TASK["qp"], nrm.rows[act])
        out = []
        if facets:
            pt, dr, reach = exits
            out = [(_neighbours(nrm, act, mask, int(ids[src[q]]), Kinv), pt[q], dr[q], reach[q],
                    q) for q in np.flatnonzero(src >= 0) if ids[src[q]] >= 0]
        region = (act, Rm, rm, cc, rad, bbox, law, out)
    return mask, status, region, counter.lps, counter.qps


def _explore(nrm, tol, counter, limits, t0, seeds, state, fin, pool):
    """Walk the partition by adjacency, in rounds, from the ``seeds`` (lists of active rows).

    Each round evaluates a batch of new candidates (in ``pool``'s worker processes if given: every
    task is independent); a kept region is cleaned up at once and its facets name the next round's
    candidates (:func:`~dipctl.mpqp.candidate._neighbours`), so the work follows the number of
    regions and their facets, not the number of active-set combinations, and thin candidates are
    never explored from. A facet whose candidates come back without a kept region is crossed by QPs
    at points just beyond it, from the facet's exit (:func:`~dipctl.mpqp.cleanup._minimal_rows`):
    4·tol beyond it when the neighbour is thin (the thin region is stepped over: on the full
    both-constraints problem that found 58 regions of 1681 with engine version 2 that no facet of a
    kept region leads to directly; 32·tol as well found none more), and min(tol, reach/2) first when
    the candidates were empty, rejected or failed LICQ (a degenerate facet).
    """
    max_regions, time_limit, progress = limits
    visited = state["visited"]
    boundary = state.setdefault("boundary", [])  # (row, rhs, point) of facets on the border
    frontier = [mk for mk in sorted({sum(1 << i for i in s) for s in seeds}) if mk not in visited]
    deferred = []  # facets waiting for their candidates' statuses
    last = time.perf_counter()

    def check_limits(queued):
        nonlocal last
        now = time.perf_counter()
        if progress is not None and now - last >= 0.2:
            progress(len(fin.r), queued, now - t0)
            last = now
        if time_limit is not None and now - t0 > time_limit:
            raise BuildLimitError(
                f"mpQP build stopped at the time limit of {time_limit:g} s with "
                f"{len(fin.r)} regions found and {queued} candidates queued"
            )
        if max_regions is not None and len(fin.r) > max_regions:
            raise BuildLimitError(
                f"mpQP build stopped: more than max_regions={max_regions} regions "
                f"({len(fin.r)} found, {queued} candidates queued)"
            )

    mirror = state.get("mirror")
    while frontier:
        if state["candidates"] + len(frontier) > _NUMPY_FIRST:
            # (the build's count, not this process's: started here, before the workers fork,
            # they inherit the kernels; each worker counting its own candidates ran its first
            # 5,000 through numpy and the radius LP, ~1 s of each worker's CPU on
            # both-constraints-case1)
            _start_kernels()
        nxt = set()  # the candidates of the next round
        for mask, status, region, lps, qps in pool.map(_task, frontier,
                                                        lambda nxt=nxt: check_limits(len(nxt))):
            counter.lps += lps
            counter.qps += qps
            if mask in visited:
                continue  # (two seeds that mirror each other: the first decided both)
            for image, (mk, reg) in enumerate(_with_mirror(mirror, mask, region, visited)):
                state["candidates"] += 1
                state["mirrored"] += image
                visited[mk] = status
                state[_STATUS_NAME[status]] += 1
                if status == _LEX:
                    # (a degenerate vertex: the basis the rule keeps is one pivot away)
                    nxt.update(cm for cm in _lex_alternatives(nrm, mk) if cm not in visited)
                if reg is None:
                    continue
                act, Rm, rm, cc, rad, bbox, law, facets = reg
                fin.add(Rm, rm, act, bbox, cc, rad, law)
                for cands, pt, dr, reach, q in facets:
                    if not cands:
                        # (the refinement's outer bound of the feasible set, refine._outer)
                        boundary.append((Rm[q], rm[q], pt))
                        continue
                    if any(visited.get(cm) == _KEPT for cm in cands):
                        continue
                    for cm in cands:
                        if cm not in visited:
                            nxt.add(cm)
                    if not image:  # (the mirror's facet is crossed as the mirror of this one)
                        deferred.append((cands, pt, dr, reach))
            check_limits(len(nxt))
        # Facets whose candidates are all decided now: cross those without a kept neighbour.
        points, waiting = [], []
        for cands, pt, dr, reach in deferred:
            sts = [visited.get(cm) for cm in cands]
            if None in sts:
                waiting.append((cands, pt, dr, reach))
                continue
            if _KEPT in sts:
                continue
            steps = (4.0 * tol,)
            if _THIN not in sts:
                steps = (min(tol, 0.5 * reach) if reach > 0 else tol,) + steps
            state["steps"] += 1
            points.extend(np.clip(pt + delta * dr, -1.0, 1.0) for delta in steps)
        deferred = waiting
        stepped = pool.map(_step_active_set, points, lambda nxt=nxt: check_limits(len(nxt)),
                           cheap=True)
        for mask, lps, qps in stepped:
            counter.lps += lps
            counter.qps += qps
            if mask is not None and mask not in visited:
                nxt.add(mask)
                if mirror is not None:
                    nxt.add(mirror.mask(mask))
            check_limits(len(nxt))
        # (of two candidates that mirror each other, the smaller mask is evaluated)
        frontier = _one_of_each_pair(mirror, [mk for mk in sorted(nxt) if mk not in visited])


def _with_mirror(mirror, mask, region, visited):
    """The decided candidate (mask, region or None) and, when the problem is symmetric
    (``mirror``, :class:`~dipctl.mpqp.symmetry._Mirror`), its mirror image if that is another
    active set not decided yet: it has the same status, and its region is the mirror image."""
    out = [(mask, region)]
    if mirror is not None:
        twin = mirror.mask(mask)
        if twin != mask and twin not in visited:
            out.append((twin, None if region is None else mirror.region(region)))
    return out
