"""Step 6 (see :mod:`dipctl.mpqp`): a kept region cleaned up: redundant rows removed, facets
certified by rays (with a point on each and a way out through it), the bounding box."""

from __future__ import annotations

import daqp
import numpy as np

from dipctl.mpqp.lp import _EYE2, _ZEROS2, _lp_bounds, _refine_radius, _RowsLP
from dipctl.mpqp.tolerances import _DAQP_PRIMAL_TOL, _LP_FUZZ, _REDUNDANCY_SLOP

#: Rays per parameter dimension shot from each kept region's Chebyshev centre (facet certificates;
#: 64 per dimension certified almost no more facets than 16 on the shipped problems).
_RAYS_PER_DIM = 16
#: The box's rows [I; -I], and constant vectors, by dimension (no per-region allocation).
_BOX_ROWS = {n: np.vstack([np.eye(n), -np.eye(n)]) for n in range(1, 64)}
_ONES = {m: np.ones(m) for m in range(2, 128, 2)}
#: Up to this many undecided rows a region's clean-up gives each one LP (see _minimal_rows).
_FEW_UNDECIDED = 16
#: Pairs of rows tried by _pair_redundant: those with a cosine above this.
_PAIR_COS = 0.8
_MINUS_ONES = {m: np.full(m, -1, dtype=np.int64) for m in range(2, 128, 2)}


def _minimal_rows(R, r, n, counter, rays, ball, exits=True):
    """Rows of {θ̃ : R θ̃ ≤ r, -1 ≤ θ̃ ≤ 1} (unit rows) without the redundant ones, Chebyshev
    ball and bounding box.

    1. Rows that hold on the whole box (r - ‖R‖₁ ≥ 0) are dropped (vectorised).
    2. The Chebyshev ball ``ball`` = (centre, radius) of the region, from
       :func:`~dipctl.mpqp.candidate._candidate` (redundant rows do not change it).
    3. Rays from its centre in random directions certify the rows they hit first as facets
       (vectorised, no solve).
    4. The bounding box (at most 2·nθ small LPs). A row that holds on the whole bounding box is
       redundant (no LP), and the box's own rows are decided with no LP of their own: the face
       θ̃_j ≤ 1 is redundant iff max θ̃_j over the polytope is below 1 (the polytope is
       convex, so if leaving the face out let θ̃_j exceed 1, the polytope itself would reach
       θ̃_j = 1); likewise for -1 and for several faces at once.
    5. Rows proved redundant by one nearly parallel certified facet and the bounding box
       (:func:`_pair_redundant`) leave; then daqp's ``minrep`` (one least-distance solve per
       row, in C) over the rows left: a row whose plane it finds meeting the polytope is kept
       with no LP.
    6. Each row minrep calls redundant (its tolerances are loose: it can be a shallow facet)
       is dropped only when proved redundant: by one nearly parallel kept row and the bounding
       box (:func:`_pair_redundant`, vectorised), or by an LP: max R_i θ̃ over the rows minrep
       keeps (a superset of the polytope, so its maximum bounds the true one) below r_i minus
       _REDUNDANCY_SLOP. Otherwise it stays: whatever minrep answers, no facet is dropped.

    ``rays``: the directions, shape (k, n), the same for every region (so that the result does
    not depend on the order in which regions are processed).

    Returns (R_min, r_min, src, centre (n,), radius, bbox (2, n), exits), all in scaled units;
    ``src`` (int64) gives each kept row's index in R, -1 for the box's own rows. ``exits`` =
    (point, direction, reach) with shapes (k, n), (k, n), (k,) for the k kept rows: a point
    on the facet, a direction that leaves through it (R_i · direction = 1: one unit of distance
    to the facet per unit of step) and how far (in that distance) the step stays inside all the
    other rows (0 when unknown: then the point is the centre's projection on the plane). They
    come free with the certificates, the ray that hit the facet first or the segment from the
    centre towards an LP's maximiser, and are checked against the kept rows
    (:func:`_checked_exits`); None if not ``exits`` (a region whose facets are not crossed:
    the check is ~10 % of the clean-up).
    """
    need = r - np.abs(R).sum(axis=1) < 0
    Rn = np.concatenate([R[need], _BOX_ROWS[n]])
    rn = np.concatenate([r[need], _ONES[2 * n]])
    src = np.concatenate([np.flatnonzero(need), _MINUS_ONES[2 * n]])
    k = len(rn)
    cc, rad = ball
    slack = np.maximum(rn - Rn @ cc, 0.0)
    # Distance along each ray (rows of ``rays``) to each row's plane: (rays, rows).
    speed = rays @ Rn.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = slack / speed
    t[speed <= 1e-12] = np.inf
    # The first and second row each ray hits (argmin twice: cheaper than argpartition here).
    ray_ids = np.arange(len(t))
    first = t.argmin(axis=1)
    tmin = t[ray_ids, first]
    t[ray_ids, first] = np.inf
    tnext = t.min(axis=1)
    clear = (tnext - tmin > 1e-9 * (1.0 + tmin)) & np.isfinite(tmin)
    alive = np.ones(k, dtype=bool)
    facet = np.zeros(k, dtype=bool)
    facet[first[clear]] = True
    # The box's rows are decided by the bounding box (step 4); a box face a ray hit first is
    # a facet, so the bounding box reaches it with no LP.
    face_hit = facet[k - 2 * n :].copy()
    facet[k - 2 * n :] = True
    # Exits (checked at the end): by default the centre's projection on the row's plane, along
    # the normal; for the rows a ray hit first, that ray.
    ex_pt = cc + slack[:, None] * Rn
    ex_dir = Rn.copy()
    hit_rays = np.flatnonzero(clear)
    rows_hit = first[hit_rays]
    sp = speed[hit_rays, rows_hit][:, None]
    ex_pt[rows_hit] = cc + tmin[hit_rays][:, None] * rays[hit_rays]
    ex_dir[rows_hit] = rays[hit_rays] / sp
    moved = np.zeros(k, dtype=bool)  # rows whose exit is no longer the projection
    moved[rows_hit] = True
    # A reach known now holds for the kept rows too (they are a subset of these): the ray's
    # first hit, and (few rows, below) a segment to an LP maximiser over the rows alive then.
    ex_reach = np.zeros(k)
    ex_reach[rows_hit] = (tnext[hit_rays] - tmin[hit_rays]) * sp[:, 0]
    # The bounding box first (it does not depend on which rows are redundant): a row that
    # holds on the whole bounding box is redundant with no LP of its own.
    bbox = _bbox(Rn, rn, n, counter, face_hit)
    bb_c, bb_h = 0.5 * (bbox[1] + bbox[0]), 0.5 * (bbox[1] - bbox[0])
    loose = Rn @ bb_c + np.abs(Rn) @ bb_h <= rn - _REDUNDANCY_SLOP
    alive &= facet | ~loose

    def keeps(i, lp, exact):
        """Whether row i stays: max R_i θ̃ over the rows of ``lp`` (a :class:`_RowsLP`; a
        superset of the polytope: the other rows, or fewer) by one LP. The LP can be off by a
        few 1e-7 on thin slabs, so a row is dropped only when the maximum is below
        r_i - _REDUNDANCY_SLOP: a slightly redundant row may stay (harmless), a facet is never
        dropped. A kept row's exit heads for the maximiser; its reach is known now when the
        LP's rows are every row alive (``exact``), else it is checked at the end."""
        x, ok = lp.minimise(-Rn[i])
        if ok and Rn[i] @ x <= rn[i] - _REDUNDANCY_SLOP:
            # daqp's maximum can fall short of the true one by ~2e-6 on thin slabs (measured
            # against HiGHS), more than the slop: within _LP_FUZZ of the threshold the row is
            # dropped only when proved, by the LP's multipliers (weak duality) or else by
            # HiGHS (~1 row a region on both-constraints-case1; the multipliers prove 99 %
            # of them, at ~5 µs against ~0.7 ms a HiGHS solve).
            if Rn[i] @ x <= rn[i] - _REDUNDANCY_SLOP - _LP_FUZZ:
                return False
            low = lp.dual_bound(-Rn[i])  # (a proof from daqp's multipliers, if they give one)
            if low is not None and -low <= rn[i] - _REDUNDANCY_SLOP:
                return False
            top = lp.accurate_min(-Rn[i])
            if top is not None and -top <= rn[i] - _REDUNDANCY_SLOP:
                return False
        rise = Rn[i] @ (x - cc)
        if ok and rise > slack[i] > 0:
            ex_dir[i] = (x - cc) / rise
            ex_pt[i] = cc + slack[i] * ex_dir[i]
            moved[i] = True
            if exact:
                ex_reach[i] = rise - slack[i]
        return True

    undecided = ~facet & alive
    if 0 < undecided.sum() <= _FEW_UNDECIDED:
        # A few rows (small problems): one LP each over the other remaining rows; a dropped
        # row leaves the later tests too. minrep and the pair test would cost more than this.
        for i in np.flatnonzero(undecided):
            alive[i] = False
            alive[i] = keeps(i, _RowsLP(Rn[alive], rn[alive], n, counter), True)
    elif undecided.any():
        # daqp's minrep (one least-distance solve per row, in C: ~10 µs a row against ~90 µs
        # for an LP through Python) names the rows whose plane meets the polytope: those are
        # kept with no LP of their own (a redundant row it keeps by its loose tolerances is
        # harmless). A row it calls redundant may be a shallow facet, so each of those is
        # proved redundant (by a nearly parallel row, else by an LP over the rows minrep keeps
        # and the certified facets, a superset of the polytope), or kept.
        # Rows proved redundant by one nearly parallel certified facet and the bounding box
        # go first: minrep's cost grows with its rows (one least-distance solve per row).
        und = np.flatnonzero(undecided)
        pre = _pair_redundant(Rn[und], rn[und], Rn[facet], rn[facet], bb_c, bb_h)
        alive[und[pre]] = False
        undecided[und[pre]] = False
        sub = np.flatnonzero(alive)
        red = daqp.minrep(np.ascontiguousarray(Rn[sub]), rn[sub])
        undecided[sub[red == 0]] = False
        ref = alive & ~undecided
        alive[undecided] = False
        # (each of these failed the pair test against every certified facet above: only the
        # rows minrep kept besides can prove them now)
        new = ref & ~facet
        undecided[undecided] = ~_pair_redundant(Rn[undecided], rn[undecided], Rn[new], rn[new],
                                                bb_c, bb_h)
        # (one LP workspace for all of them: its rows are the same, and each solve starts
        # from the last one's active set: ~45 µs an LP instead of ~160 µs)
        lp = _RowsLP(Rn[ref], rn[ref], n, counter, warm=True)
        for i in np.flatnonzero(undecided):
            alive[i] = keeps(i, lp, False)
    alive[k - 2 * n : k - n] = bbox[1] >= 1.0 - _REDUNDANCY_SLOP
    alive[k - n :] = bbox[0] <= -1.0 + _REDUNDANCY_SLOP
    Rm, rm = Rn[alive], rn[alive]
    # (the box's own rows have no neighbour to step to: their exits are never used)
    checked = None
    if exits:
        checked = _checked_exits(Rm, rm, ex_pt[alive], ex_dir[alive], ex_reach[alive], cc,
                                 slack[alive], src[alive] >= 0, moved[alive])
    if rad < 1e-5:
        # daqp's LP can be off by a few 1e-7 on thin slabs: re-solve accurately (a tight
        # proximal stopping rule, HiGHS if that fails), keep the larger (both are lower bounds
        # up to their feasibility tolerances).
        cc, rad = _refine_radius(Rm, rm, n, counter, cc, rad)
    return Rm, rm, src[alive], cc, rad, np.clip(bbox, -1.0, 1.0), checked


def _pair_redundant(A, a, B, b, bb_c, bb_h):
    """Rows of ``A θ̃ ≤ a`` (k, n) proved redundant, (k,) bool, each by one row of ``B θ̃ ≤ b``
    (p, n) and the bounding box (centre ``bb_c``, half-widths ``bb_h``), with no LP.

    For y ≥ 0 and θ̃ in the box and in {B_j θ̃ ≤ b_j}: A_i θ̃ = y B_j θ̃ + (A_i - y B_j) θ̃ ≤
    y b_j + (A_i - y B_j)·bb_c + |A_i - y B_j|·bb_h, a weak-duality bound with one multiplier,
    here y = A_i·B_j. A row whose bound is below a_i - _REDUNDANCY_SLOP for some j holds
    strictly on the polytope. Only nearly parallel pairs (cosine above _PAIR_COS: the next
    step's cart bound beside this step's) are tried: on both-constraints-case1 they hold 94 %
    of the proofs that all pairs give, and those prove about half of the redundant rows."""
    cos = A @ B.T  # (k, p); unit rows
    I, J = np.nonzero(cos > _PAIR_COS)
    y = cos[I, J]
    D = A[I] - y[:, None] * B[J]  # (pairs, n)
    bound = (A @ bb_c - a + _REDUNDANCY_SLOP)[I] + y * (b - B @ bb_c)[J] + np.abs(D) @ bb_h
    out = np.zeros(len(a), dtype=bool)
    out[I[bound <= 0.0]] = True
    return out


def _checked_exits(R, r, pt, dr, reach, cc, slack, which, moved):
    """The kept rows' exits (point, direction, reach), those of ``which`` (k,) bool without a
    known ``reach`` (0) checked against the kept rows ``R θ̃ ≤ r`` (k, n): the point must lie
    on its own row's plane and inside the others (to 1e-9), else, for the rows of ``moved``
    (k,) bool (an exit from a ray or an LP; the others' already is the projection), the
    centre's projection along the normal is tried; the reach is then computed, how far along
    the direction (in distance to the facet) the step stays inside the others, 0 where neither
    point passes. (The LPs' maximisers over a superset of the rows need not satisfy the rows
    kept, so their exits are checked too.)"""
    k = len(r)
    fallback = np.zeros(k, dtype=bool)
    for attempt in range(2):
        if attempt:
            rows = np.flatnonzero(fallback)
            pt[rows] = cc + slack[rows, None] * R[rows]
            dr[rows] = R[rows]
        else:
            rows = np.flatnonzero(which & (reach <= 0.0))
        if not len(rows):
            break
        own = np.zeros((len(rows), k), dtype=bool)
        own[np.arange(len(rows)), rows] = True
        gap = r[None, :] - pt[rows] @ R.T  # (q, k): each point's slack in every row
        speed = dr[rows] @ R.T
        with np.errstate(divide="ignore", invalid="ignore"):
            t = gap / speed
        t[own | (speed <= 1e-12)] = np.inf
        inside = ~np.any((gap < -1e-9) & ~own, axis=1)
        onplane = np.abs(gap[own]) <= 1e-9
        ok = inside & onplane
        reach[rows[ok]] = np.maximum(t[ok].min(axis=1), 0.0)  # (the others stay 0)
        fallback[rows[~ok & moved[rows]]] = attempt == 0
    return pt, dr, reach


def _bbox(R, r, n, counter, face_hit=None):
    """Bounding box (2, n) of {R θ̃ ≤ r} ∩ [-1, 1]ⁿ (bounded), slightly padded outwards.

    ``face_hit`` (2n,) bool, optional: box faces known to be facets (θ̃_j ≤ 1 for the first
    n, -θ̃_j ≤ 1 for the last n); the box reaches those with no LP."""
    out = np.zeros((2, n))
    out[0], out[1] = -1.0, 1.0
    eye, zeros = _EYE2[n], _ZEROS2[n]
    low, sense = _lp_bounds(R.shape[0])
    for side, sign in ((0, 1.0), (1, -1.0)):
        for j in range(n):
            if face_hit is not None and face_hit[(1 - side) * n + j]:
                continue
            # min ±θ̃_j by daqp's proximal LP mode (as _lp_min, inlined: 2n calls a region).
            counter.lps += 1
            x, _, flag, _ = daqp.solve(zeros, sign * eye[j], R, r, low, sense, eps_prox=1e-2,
                                       primal_tol=_DAQP_PRIMAL_TOL)
            if flag == 1:
                out[side, j] = x[j]
    # Padded by the LP's known shortfall (it returns a feasible point, up to ~2e-6 short of
    # the optimum on thin slabs): an outer box is all that is needed, and the rows that hold on
    # all of it are dropped with no LP. Not clipped to the box, so that a maximum at the box's
    # face shows (see _minimal_rows).
    return out + np.array([[-_LP_FUZZ], [_LP_FUZZ]])
