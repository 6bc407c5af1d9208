"""The refinement's point test (:mod:`dipctl.mpqp.refine`): which region of the growing
partition holds each sampled parameter, tried among the regions of its nearest reference
points (:func:`_near_held`, before any QP), in the region of its optimal active set
(:func:`_held_by`, after its QP), or among those whose bounding box holds it (:func:`_held`).

Every test is strict (a region's own rows, within ``eps``), so a parameter given a region here
is covered and feasible with no QP; one given none gets its QP.
"""

from __future__ import annotations

import numpy as np

#: Reference points kept for :func:`_near_held` (the newest), and how many nearest are tried.
#: Nearly every sample that needs a QP lies in a region already (528,652 of 529,266 in a
#: profiled run): the reference points are sparse against the thin regions in 6 dimensions.
#: More nearest ones find more (on both-constraints-case1 at 8,000 regions: 48 % of a batch
#: with 12, 69 % with 32, 75 % with 48, 79 % with 64), but the k-d tree's query then costs
#: more than the QPs it saves (next).
_REF_MAX = 100_000
_NEAREST = 12
#: The refinement stops using :func:`_near_held` after a batch in which it found fewer than
#: this share of the samples it was given. Its cost per sample (the k-d tree's build and query
#: in the build's own process, ~30 µs at 8,000 regions) is about a QP's (~50 µs, spread over
#: the workers, which wait meanwhile), so it pays only while it finds most of them. On
#: both-constraints-case1 with a 99.99 % target stopped at 120 s, QPs for every sample drew
#: 2.16 million samples (16,103 regions, 99.980 % covered) against 1.35 million with 12
#: nearest references (15,233, 99.974 %) and 1.47 million with 48 (15,365, 99.980 %).
_NEAR_MIN_HITS = 0.75
#: From this many regions on, :func:`_near_held` tests the rows with a compiled loop
#: (:func:`dipctl.mpqp.kernels._held_among`) instead of one numpy product per region and
#: round: 4,208 of those a batch took 157 ms of its 287 on both-constraints-case1 at 8,000
#: regions. Below it, the ~0.3 s start of numba would cost more than it saves.
_COMPILED_MIN = 1000


def _near_held(fin, th, ref_x, ref_k, eps, k=_NEAREST, compiled=False):
    """For each scaled parameter of ``th`` (q, n), the region of ``fin`` that holds it among
    the regions of its ``k`` nearest reference points (``ref_x`` (p, n), held by regions
    ``ref_k`` (p,)), the nearest first, or -1: a strict test of that region's rows, the same as
    :func:`_holds`'s, so a parameter found here is covered (and feasible) with no QP. The regions
    are large against the samples' spacing: with the cart bound on 20 steps and a 99.99 %
    target, 9,242 of the 49,152 sampled parameters needed a QP (scipy's k-d tree; rebuilt each
    batch). With ``compiled`` and at least ``_COMPILED_MIN`` regions the rows (``fin``'s
    :meth:`~dipctl.mpqp.finalise._Finalised.stacked`) are tested by the compiled loop, with
    the same answers (the products' last bits aside, at a parameter within rounding of
    ``eps`` outside a row)."""
    from scipy.spatial import cKDTree

    out = np.full(len(th), -1, dtype=np.int64)
    if not len(ref_x) or not len(th):
        return out
    k = min(k, len(ref_x))
    _, nn = cKDTree(ref_x).query(th, k=k)
    nn = np.asarray(nn, dtype=np.int64).reshape(len(th), k)
    if compiled and len(fin.r) >= _COMPILED_MIN:
        from dipctl.mpqp.kernels import _held_among

        A, b, offs = fin.stacked()
        _held_among(np.ascontiguousarray(th), nn, np.asarray(ref_k, dtype=np.int64), A, b,
                    offs, float(eps), out)
        return out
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


def _held_by(fin, xs, ks, eps, compiled=False):
    """For each scaled parameter of ``xs`` (q, n), ``ks[i]`` if region ``ks[i]`` of ``fin``
    holds it (:func:`_holds`), else -1 (also where ``ks[i]`` is -1): the region of
    a sampled parameter's optimal active set, tested for all the batch's parameters at once
    (compiled as in :func:`_near_held`)."""
    out = np.full(len(xs), -1, dtype=np.int64)
    which = np.flatnonzero(ks >= 0)
    if not len(which):
        return out
    if compiled and len(fin.r) >= _COMPILED_MIN:
        from dipctl.mpqp.kernels import _held_among

        A, b, offs = fin.stacked()
        got = np.full(len(which), -1, dtype=np.int64)
        _held_among(np.ascontiguousarray(xs[which]), np.arange(len(which), dtype=np.int64)
                    .reshape(-1, 1), np.ascontiguousarray(ks[which]), A, b, offs, float(eps),
                    got)
        out[which] = got
        return out
    for i in which:
        if _holds(fin, int(ks[i]), xs[i], eps):
            out[i] = ks[i]
    return out


def _held(fin, bb, xs, eps, compiled=False):
    """For each scaled parameter of ``xs`` (q, n), the lowest region of ``fin`` that holds it
    among those whose bounding box (``bb``, shape (regions, 2, n)) holds it; -1 if none
    (compiled as in :func:`_near_held`: on the sliver partitions a parameter lies in the
    bounding boxes of a third of the regions, ~1,700 rows' tests a parameter, which in numpy
    took 4.4 s of an 80 s build)."""
    out = np.full(len(xs), -1, dtype=np.int64)
    if compiled and len(fin.r) >= _COMPILED_MIN:
        from dipctl.mpqp.kernels import _held_in_boxes

        A, b, offs = fin.stacked()
        _held_in_boxes(np.ascontiguousarray(xs), np.ascontiguousarray(bb), A, b, offs,
                       float(eps), out)
        return out
    for i, x in enumerate(xs):
        for j in np.flatnonzero(np.all((bb[:, 0] <= x) & (x <= bb[:, 1]), axis=1)):
            if _holds(fin, j, x, eps):
                out[i] = j
                break
    return out


def _holds(fin, k, x, eps):
    """Whether region ``k`` of ``fin`` holds the scaled parameter ``x`` (n,), within ``eps``."""
    return bool(np.all(fin.R[k] @ x <= fin.r[k] + eps))
