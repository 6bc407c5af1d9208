"""One candidate active set of the walk decided: kept, thin, empty, rejected by the
lexicographic rule or failing LICQ (:func:`_candidate`); and the candidates across each
facet of a kept region (:func:`_neighbours`)."""

from __future__ import annotations

import daqp
import numpy as np

from dipctl.mpqp.critical_region import _kernels, _lex_row, _region_rows
from dipctl.mpqp.licq import _licq_extends, _licq_factor
from dipctl.mpqp.lp import _EYE2, _refine_radius, _region_radius
from dipctl.mpqp.tolerances import _INF, _LP_FUZZ, _TOUCH

#: Candidate status in the visited map (see _candidate).
_EMPTY, _THIN, _KEPT, _LICQ, _LEX = 0, 1, 2, 3, 4
_STATUS_NAME = {_EMPTY: "empty", _THIN: "thin", _KEPT: "kept", _LICQ: "licq_failures",
                _LEX: "lex"}


def _bits(x):
    """Indices of the set bits of a Python int."""
    out = []
    while x:
        low = x & -x
        out.append(low.bit_length() - 1)
        x ^= low
    return out


#: A point proves a candidate non-empty (see _candidate) only where the rows' smallest slack at
#: it is at least this: a tenth of the _TOUCH an LP radius must reach, so that the LP, which
#: stops up to ~2.2e-6 short of the optimum on thin slabs, would have called it non-empty too.
_POINT_FLOOR = -0.1 * _TOUCH
#: The least-distance point is of the rows relaxed by this (below -_POINT_FLOOR, so that the
#: point passes the floor; a sliver with no room for it goes to the LP).
_POINT_RELAX = 0.5e-6
#: The thin test is tried only at thresholds of at least this (the tolerance of the walk and of
#: the refinement's step; not the 1e-9 of regions kept however thin, where it cannot decide).
_THIN_TEST_MIN_TOL = -10.0 * _POINT_FLOOR
#: daqp's primal tolerance for the least-distance point (its default, 1e-6, lets the point
#: miss the floor: 76 % of the thin candidates proved instead of 87 %).
_DAQP_PRIMAL_TOL_LDP = 1e-9
_ZEROS = {n: np.zeros(n) for n in range(1, 64)}


def _candidate(nrm, mask, tol, counter):
    """Status of the active set ``mask`` and, when kept, its region: (status, data).

    _LICQ: more rows than variables, or LICQ fails; _EMPTY: no parameter satisfies its region's
    inequalities, even relaxed by _TOUCH; _LEX: rejected by the lexicographic rule (another active
    set describes the same region); _THIN: non-empty but thinner than tol (dropped); _KEPT: data =
    (act, K⁻¹, R, r, ids) from :func:`~dipctl.mpqp.critical_region._region_rows` and the Chebyshev
    ball (centre, radius) of the region.

    One Chebyshev-ball LP over all the rows decides. (A first LP over the 24 rows tightest at a
    point of the candidate's closure, whose radius bounds the true one from above, decided 14 %
    of the candidates on both-constraints-case1, for ~55 µs each against ~150 µs for the whole
    LP: a loss, and it was dropped; the build to 99.99 % took 60.0 s against 63.3 s with it.)

    Most candidates are slivers between two nearly opposite rows: those are proved thin with
    no LP (:func:`_thin_without_lp`), for about a third of the LP's cost, and exactly where the
    LP would call them thin.
    """
    act = _bits(mask)
    nz = nrm.M.shape[1]
    Kinv = None
    if len(act) > nz or (act and (Kinv := _licq_factor(nrm, act)) is None):
        return _LICQ, None
    R, r, status, ids = _region_rows(nrm, act, Kinv, with_ids=True)
    if status == "empty":
        return _EMPTY, None
    if status == "lex":
        return _LEX, None
    n = nrm.E.shape[1]
    if tol >= _THIN_TEST_MIN_TOL and _thin_without_lp(R, r, n, tol, counter):
        return _THIN, None
    x, rad = _region_radius(R, r, n, counter)
    if tol - _LP_FUZZ <= rad < tol:
        x, rad = _refine_radius(R, r, n, counter, x, rad)
    if rad >= tol:
        return _KEPT, (act, Kinv, R, r, ids, (x, rad))
    return (_THIN if rad >= -_TOUCH else _EMPTY), None


def _thin_without_lp(R, r, n, tol, counter):
    """Whether the Chebyshev radius of {R θ̃ ≤ r} ∩ [-1, 1]ⁿ (unit rows, R (k, n)) is proved
    to lie in [_POINT_FLOOR, tol) with no LP: at the point nearest the origin of the rows and
    the box relaxed by _POINT_RELAX (daqp's least-distance solve, ~25 µs on
    both-constraints-case1), the compiled :func:`~dipctl.mpqp.kernels._thin_at` bounds the
    radius from below by the smallest slack and from above by two nearly opposite rows (~10 µs),
    against ~110 µs for the radius LP. On both-constraints-case1 it proves 87 % of the thin
    candidates; the others, and the kept ones, then get the LP (False: not proved).
    False too before the compiled kernels start (small problems)."""
    kernels = _kernels(count=False)
    if kernels is None:
        return False
    counter.qps += 1
    k = len(r)
    bu = np.empty(n + k)
    bl = np.empty(n + k)
    bu[:n], bl[:n] = 1.0 + _POINT_RELAX, -1.0 - _POINT_RELAX  # (daqp's simple bounds first)
    bu[n:], bl[n:] = r + _POINT_RELAX, -_INF
    x, _, flag, _ = daqp.solve(_EYE2[n], _ZEROS[n], R, bu, bl, primal_tol=_DAQP_PRIMAL_TOL_LDP)
    return flag == 1 and kernels._thin_at(R, r, np.asarray(x), tol, _POINT_FLOOR)


def _lex_alternatives(nrm, mask):
    """The active sets one degenerate pivot away from ``mask``, which the lexicographic rule
    rejected (:data:`_LEX`): across the row that decided it, as across a facet
    (:func:`_neighbours`): A minus {i} for a multiplier λ_i that vanishes identically, for a
    vanishing slack_j A ∪ {j}, or a swap (A ∪ {j}) minus {k} by the ratio test, the pivot of
    the lexicographic simplex method. At a degenerate vertex the QP's own active set may be
    one the rule rejects, while the basis it keeps is no facet away from any region: on
    min ½‖z‖² - θ(z₁ + z₂/10) s.t. z₁ ≤ 0, z₂ ≤ 0, z₁ + z₂ ≤ 0, θ in [1, 2], daqp answers
    {0, 1} everywhere, the rule keeps {0, 2}, and without the pivot the partition was empty.
    [] where ``mask`` is not rejected by the rule."""
    act = _bits(mask)
    Kinv = _licq_factor(nrm, act) if act else None
    code = _lex_row(nrm, act, Kinv) if (Kinv is not None or not act) else None
    return [] if code is None else _neighbours(nrm, act, mask, code, Kinv)


def _neighbours(nrm, act, mask, code, Kinv):
    """Active sets of the region across the facet ``code`` of region ``act``.

    ``code`` is a row origin from :func:`~dipctl.mpqp.critical_region._region_rows`: i < m for the
    facet λ_i = 0, whose neighbour is A minus {i}; m + j for the facet slack_j = 0, whose neighbour
    is A ∪ {j} when that satisfies LICQ, and otherwise (M_j = Σ α_k M_k over A) a swap (A ∪ {j})
    minus {k} with α_k > 0, the ratio test of the multiplier segment. No such k: the facet bounds
    the feasible set (for α ≤ 0 the constraints of A ∪ {j} are inconsistent beyond it), and [] is
    returned. These are the neighbours of the non-degenerate case; the walk falls back to QPs beyond
    the facet when none of them is kept or thin (:func:`~dipctl.mpqp.walk._explore`).
    """
    m, nz = nrm.M.shape
    if code < m:
        return [mask & ~(1 << code)]
    j = code - m
    sup = mask | (1 << j)
    if not act or (len(act) < nz and _licq_extends(nrm, act, j, Kinv)):
        return [sup]
    alpha = Kinv @ nrm.MM[np.asarray(act), j]
    return [sup & ~(1 << act[k]) for k in np.flatnonzero(alpha > 1e-12)]
