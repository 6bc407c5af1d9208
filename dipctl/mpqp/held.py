"""The refinement's point test (:mod:`dipctl.mpqp.refine`): which region of the growing
partition holds each sampled parameter, tried first in an index of the regions (:func:`_index`,
:func:`_indexed`, before any QP), then in the region of its optimal active set
(:func:`_held_by`, after its QP), or among those whose bounding box holds it (:func:`_held`).

Every test is strict (a region's own rows, within ``eps``), so a parameter given a region here
is covered and feasible with no QP; one given none gets its QP.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: From this many regions on, the point tests run compiled loops (:mod:`dipctl.mpqp.kernels`)
#: instead of one numpy product per region and round: 4,208 of those a batch took 157 ms of
#: its 287 on both-constraints-case1 at 8,000 regions. Below it, the ~0.3 s start of numba
#: would cost more than it saves.
_COMPILED_MIN = 1000
#: The index's rows tested first in each region are picked greedily (see
#: :func:`~dipctl.mpqp.kernels._row_order`) on at most this many sample points in its
#: bounding box.
_INDEX_PICKS = 4
_INDEX_CAP = 512
#: Regions whose rows are ordered at a call of the kernel: between calls the caller's
#: ``check`` runs (a time limit, Ctrl-C), ~0.3 s of work on both-constraints-case1.
_INDEX_CHUNK = 512


@dataclass(frozen=True)
class _Index:
    """Regions of the partition in the order the index tries them, with the order of their
    rows (:func:`_index`): region j of the index is ``regions[j]`` of the partition, its rows
    ``A[offs[j]:offs[j + 1]] θ̃ ≤ b[...]`` (the same rows, reordered), its bounding box
    ``bb[j]``. ``perm``: the order of every region's rows in the partition's own numbering
    (kept so that a remade index orders only the regions added since), None unless
    ``compiled``. Shapes: A (rows, n), b (rows,), offs (k + 1,), bb (k, 2, n), regions (k,),
    perm (rows,)."""

    A: np.ndarray
    b: np.ndarray
    offs: np.ndarray
    bb: np.ndarray
    regions: np.ndarray
    compiled: bool
    perm: np.ndarray | None = None


def _index(fin, train, eps, compiled=False, previous=None, check=None):
    """An index of every region of ``fin`` for :func:`_indexed`: the regions ordered by how
    many of the scaled parameters ``train`` (q, n) they hold (most first), so that a parameter
    is usually held by one of the first it tries; with ``compiled`` (and at least
    _COMPILED_MIN regions) each region's rows ordered so that a parameter in its bounding box
    but not in it fails at the first rows (:func:`~dipctl.mpqp.kernels._row_order`): only
    for the regions added since ``previous`` (an index of the same ``fin`` and ``train``), if
    given, and _INDEX_CHUNK regions at a time, ``check()`` between.

    Why: on both-constraints-case1 the walk's 1,627 regions hold 99.8 % of the feasible
    parameters, and the refinement asked a QP (~21 µs, in the workers) of every sample that
    passed the outer bound, 1.18 million of them on the way to 99.99 %, to learn its region.
    The index finds the region of 99.7 % of them in ~3.6 µs each: the same answers (a
    region's own rows decide), 30 s of CPU less."""
    # (views of fin's buffers, only read: the index's own arrays are the reordered copies below)
    A, b, offs = fin.stacked()
    bb = np.ascontiguousarray(fin.bboxes())
    train = np.ascontiguousarray(train)
    compiled = bool(compiled and len(offs) - 1 >= _COMPILED_MIN)
    perm = None
    if compiled:
        from dipctl.mpqp.kernels import _row_order

        perm = np.empty(len(b), dtype=np.int64)
        done = 0
        if previous is not None and previous.perm is not None:
            done = len(previous.regions)
            perm[: offs[done]] = previous.perm[: offs[done]]
        for k in range(done, len(offs) - 1, _INDEX_CHUNK):
            if check is not None:
                check()
            _row_order(train, bb[k : k + _INDEX_CHUNK], A, b, offs[k : k + _INDEX_CHUNK + 1],
                       _INDEX_PICKS, _INDEX_CAP, perm)
        A, b = np.ascontiguousarray(A[perm]), b[perm]
    ident = _Index(A, b, offs, bb, np.arange(len(offs) - 1, dtype=np.int64), compiled)
    got = _indexed(ident, train, eps)
    order = np.argsort(-np.bincount(got[got >= 0], minlength=len(offs) - 1), kind="stable")
    sizes = np.diff(offs)[order]
    rows = np.repeat(offs[order] - np.concatenate([[0], np.cumsum(sizes)[:-1]]), sizes)
    rows += np.arange(len(rows))
    return _Index(np.ascontiguousarray(A[rows]), b[rows],
                  np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
                  np.ascontiguousarray(bb[order]), order.astype(np.int64), compiled, perm)


def _indexed(index, th, eps):
    """For each scaled parameter of ``th`` (q, n), a region that holds it (its rows, within
    ``eps``; the first of ``index`` that does), or -1 (none of the index's regions does)."""
    out = np.full(len(th), -1, dtype=np.int64)
    if not len(th) or not len(index.regions):
        return out
    if index.compiled:
        from dipctl.mpqp.kernels import _held_in_boxes

        _held_in_boxes(np.ascontiguousarray(th), index.bb, index.A, index.b, index.offs,
                       float(eps), out)
    else:
        left = np.arange(len(th))
        for j in range(len(index.regions)):
            x = th[left]
            sel = np.flatnonzero(np.all((index.bb[j, 0] <= x) & (x <= index.bb[j, 1]), axis=1))
            a, e = index.offs[j], index.offs[j + 1]
            inside = sel[np.all(x[sel] @ index.A[a:e].T <= index.b[a:e] + eps, axis=1)]
            out[left[inside]] = j
            left = np.delete(left, inside)
            if not len(left):
                break
    found = out >= 0
    out[found] = index.regions[out[found]]
    return out


def _held_by(fin, xs, ks, eps, compiled=False):
    """For each scaled parameter of ``xs`` (q, n), ``ks[i]`` if region ``ks[i]`` of ``fin``
    holds it (:func:`_holds`), else -1 (also where ``ks[i]`` is -1): the region of
    a sampled parameter's optimal active set, tested for all the batch's parameters at once
    (compiled from _COMPILED_MIN regions on)."""
    out = np.full(len(xs), -1, dtype=np.int64)
    which = np.flatnonzero(ks >= 0)
    if not len(which):
        return out
    if compiled and len(fin.r) >= _COMPILED_MIN:
        from dipctl.mpqp.kernels import _held_each

        A, b, offs = fin.stacked()
        got = np.full(len(which), -1, dtype=np.int64)
        _held_each(np.ascontiguousarray(xs[which]), np.ascontiguousarray(ks[which]), A, b, offs,
                   float(eps), got)
        out[which] = got
        return out
    for i in which:
        if _holds(fin, int(ks[i]), xs[i], eps):
            out[i] = ks[i]
    return out


def _held(fin, bb, xs, eps, compiled=False):
    """For each scaled parameter of ``xs`` (q, n), the lowest region of ``fin`` that holds it
    among those whose bounding box (``bb``, shape (regions, 2, n)) holds it; -1 if none
    (compiled from _COMPILED_MIN regions on: on the sliver partitions a parameter lies in the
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
