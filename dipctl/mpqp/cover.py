"""The cover pass (``solve_mpqp(cover=...)``): each given parameter that no region holds
gets the region of its optimal active set, however thin."""

from __future__ import annotations

import numpy as np

from dipctl.mpqp.candidate import _KEPT, _LEX, _lex_alternatives
from dipctl.mpqp.start import _qp_active_set
from dipctl.mpqp.walk import _task

#: The thinnest region :func:`_cover` keeps (scaled box): thinner is rounding.
_COVER_MIN_RADIUS = 1e-9


def _cover(nrm, counter, state, fin, points, check=None):
    """Give every parameter of ``points`` (original units, (k, n)) that no region holds the
    region of its optimal active set, however thin (a closed loop may run along a sliver the
    tolerance dropped: cart-push's did for 12 steps). Points outside the box, or where the QP
    is infeasible, are left alone: the caller's fallback answers there. ``check()``, if given,
    is called before each point's QP (it raises at the build's time limit)."""
    from dipctl.regions import LOCATE_EPS

    pts = (np.asarray(points, float).reshape(-1, nrm.centre.size) - nrm.centre) / nrm.halfwidth
    pts = pts[np.all(np.abs(pts) <= 1.0, axis=1)]
    added = []  # (R, r) of the regions added here: later points are checked against them too
    for k in fin.uncovered(pts, LOCATE_EPS):
        if check is not None:
            check()
        th = pts[k]
        if any(np.all(R @ th <= r + LOCATE_EPS) for R, r in added):
            continue
        if len(nrm.t) and np.any(nrm.T @ th > nrm.t):
            continue
        act = _qp_active_set(nrm, th, counter)
        if act is None:
            continue
        mask = sum(1 << i for i in act)
        if state["visited"].get(mask) == _KEPT:
            state["cover_missed"] += 1  # (its kept region misses the point by rounding)
            continue
        _, status, region, lps, qps = _task(mask, tol=_COVER_MIN_RADIUS)
        counter.lps += lps
        counter.qps += qps
        if status == _LEX:
            # (a degenerate vertex: the basis the lexicographic rule keeps is a pivot away)
            for alt in _lex_alternatives(nrm, mask):
                if state["visited"].get(alt) == _KEPT:
                    continue
                _, _, region, lps, qps = _task(alt, tol=_COVER_MIN_RADIUS)
                counter.lps += lps
                counter.qps += qps
                if region is not None and np.all(region[1] @ th <= region[2] + LOCATE_EPS):
                    mask = alt
                    break
        if region is None or not np.all(region[1] @ th <= region[2] + LOCATE_EPS):
            state["cover_missed"] += 1  # lower-dimensional, or a degenerate vertex
            continue
        act_r, Rm, rm, cc, rad, bbox, law, _facets = region
        fin.add(Rm, rm, act_r, bbox, cc, rad, law)
        state["visited"][mask] = _KEPT
        state["cover_added"] += 1
        added.append((Rm, rm))
        mirror = state["mirror"]
        if mirror is not None and state["visited"].get(twin := mirror.mask(mask)) != _KEPT:
            # (the mirror image too, so that the visited map stays symmetric)
            act_r, Rm, rm, cc, rad, bbox, law, _facets = mirror.region(region)
            fin.add(Rm, rm, act_r, bbox, cc, rad, law)
            state["visited"][twin] = _KEPT
            state["mirrored"] += 1
            added.append((Rm, rm))
