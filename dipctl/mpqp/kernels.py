"""Compiled (numba) kernels for the per-candidate work of the walk: LICQ of an active set with
the inverse of M_A M_Aᵀ (:func:`_licq_inverse`), its critical region's rows
(:func:`_region_values`, then :func:`_scaled_rows`) and the LICQ test of one more row
(:func:`_extension_pivot`); and the refinement's point tests (:func:`_held_each`,
:func:`_held_in_boxes`) and its index's row order (:func:`_row_order`).

Why: formed with numpy, a candidate's rows cost ~100-175 µs on the 304-row both-constraints
problem, almost all of it the overhead of ~25 numpy calls on small arrays (~27 µs here); the
LICQ factor in Python floats cost ~3 µs for 2 rows but ~100 µs for 5 (~1.5 µs here). The
first call in a process loads them from numba's cache (``cache=True``; compiled once per
machine): numba's import and that load take ~0.5 s once.

**The same bits as the numpy formulation** (:func:`dipctl.mpqp.critical_region._rows_numpy`,
and the loops of :func:`dipctl.mpqp.licq._licq_factor`), so that the partitions do not change:

- The Cholesky factor and its inverse are plain loops in the order of ``_licq_factor``'s, with
  every sum started at 0.0 as Python's ``sum`` starts at 0 (so a -0.0 first term gives the same
  +0.0). No fast-math flag is set in these kernels: LLVM neither reorders nor fuses them.
- The two products of the rows, K⁻¹ [E_A | d_A] and M_I M_Aᵀ (K⁻¹ [E_A | d_A]), are matmuls in
  numpy, which OpenBLAS's dgemm forms as a chain of fused multiply-adds over the inner index in
  order, the first term a plain product (checked bit for bit on this machine's OpenBLAS 0.3.31,
  Haswell kernels). :func:`_fma` is that fused step (the only function with LLVM's ``contract``
  flag: a * b + c rounded once where the CPU has FMA; elsewhere BLAS does not fuse either).
  With another BLAS the rows agree to rounding, not necessarily to the bit. From 8 inner terms
  on, OpenBLAS switches kernels for some row counts, so larger active sets keep the numpy path
  (``critical_region._KERNEL_MAX_ACTIVE``).
- The rows' squared norms are left to numpy's ``einsum``, as before (its summation order is
  its own: SIMD lanes), between the two kernels.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, fastmath={"contract"})
def _fma(a, b, c):
    """a * b + c, fused into one rounding (an FMA instruction) where the CPU has one."""
    return a * b + c


@numba.njit(cache=True)
def _licq_inverse(MM, act, tol2):
    """(ok, K⁻¹) for K = MM[act][:, act], shape (k, k); ok False when a Cholesky diagonal
    squared is at most ``tol2`` (LICQ fails; K⁻¹ is then not formed)."""
    k = act.shape[0]
    L = np.zeros((k, k))
    Kinv = np.empty((k, k))
    for i in range(k):
        for j in range(i + 1):
            s = 0.0
            for t in range(j):
                s += L[i, t] * L[j, t]
            acc = MM[act[i], act[j]] - s
            if i == j:
                if acc <= tol2:
                    return False, Kinv
                L[i, i] = math.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
    # Inverse of the lower-triangular factor, then K⁻¹ = L⁻ᵀ L⁻¹.
    Linv = np.zeros((k, k))
    for i in range(k):
        Linv[i, i] = 1.0 / L[i, i]
        for j in range(i):
            s = 0.0
            for t in range(j, i):
                s += L[i, t] * Linv[t, j]
            Linv[i, j] = -s / L[i, i]
    for i in range(k):
        for j in range(k):
            s = 0.0
            for t in range(max(i, j), k):
                s += Linv[t, i] * Linv[t, j]
            Kinv[i, j] = s
    return True, Kinv


@numba.njit(cache=True)
def _region_values(ED, MM, TD, act, Kinv):
    """The affine values of the critical region of ``act`` that must be ≥ 0, as rows
    R θ̃ ≤ r (not yet scaled; see :func:`dipctl.mpqp.critical_region._region_rows`).

    ``ED`` (m, n+1) = [E | d], ``MM`` (m, m), ``TD`` (p, n+1) = [-T | t], ``act`` (na,) int64,
    ``Kinv`` (na, na). Row q is value_q(θ̃) = X_q · [θ̃; 1] with X = [-K⁻¹ ED_A;
    ED_I - MM[I, A] K⁻¹ ED_A; TD] (I the inactive rows in order): R = -X[:, :n], r = X[:, n].

    Returns (R (m+p, n), r (m+p,), ids (m+p,)): ids are the rows' origins, i for λ_i, m + j for
    slack_j, -1 for parameter-only rows.
    """
    m, n1 = ED.shape
    n = n1 - 1
    na = act.shape[0]
    p = TD.shape[0]
    total = m + p
    R = np.empty((total, n))
    r = np.empty(total)
    ids = np.empty(total, np.int64)
    # λ_A = -K⁻¹ (d_A + E_A θ̃): X = -K⁻¹ ED_A, so R = K⁻¹ E_A and r = -K⁻¹ d_A.
    KiED = np.empty((na, n1))
    for i in range(na):
        for j in range(n1):
            s = Kinv[i, 0] * ED[act[0], j]
            for t in range(1, na):
                s = _fma(Kinv[i, t], ED[act[t], j], s)
            KiED[i, j] = s
        for j in range(n):
            R[i, j] = KiED[i, j]
        r[i] = -KiED[i, n]
        ids[i] = act[i]
    # The inactive slacks ED_j - MM[j, A] K⁻¹ ED_A, in row order.
    is_act = np.zeros(m, np.bool_)
    for i in range(na):
        is_act[act[i]] = True
    q = na
    for row in range(m):
        if is_act[row]:
            continue
        for j in range(n1):
            x = ED[row, j]
            if na:
                s = MM[row, act[0]] * KiED[0, j]
                for t in range(1, na):
                    s = _fma(MM[row, act[t]], KiED[t, j], s)
                x = x - s
            if j < n:
                R[q, j] = -x
            else:
                r[q] = x
        ids[q] = m + row
        q += 1
    for i in range(p):
        for j in range(n):
            R[q, j] = -TD[i, j]
        r[q] = TD[i, n]
        ids[q] = -1
        q += 1
    return R, r, ids


@numba.njit(cache=True)
def _scaled_rows(R, r, ids, sumsq, m, zero_row, zero_const):
    """The rows of :func:`_region_values` that depend on θ̃, scaled to unit norm, and the
    constant ones decided.

    ``sumsq`` (k,): the squared norms of R's rows (numpy's ``einsum``, computed by the caller:
    its summation order is numpy's own). Returns (R (k', n), r (k',), ids (k',), empty,
    vanish): ``empty`` when a constant row is negative (beyond ``zero_const``), ``vanish`` the
    positions q < m of the rows that vanish identically (for the lexicographic rule).
    """
    total, n = R.shape
    Rs = np.empty((total, n))
    rs = np.empty(total)
    out_ids = np.empty(total, np.int64)
    vanish = np.empty(total, np.int64)
    k = 0
    nv = 0
    empty = False
    for q in range(total):
        norm = math.sqrt(sumsq[q])
        rq = r[q]
        if norm <= zero_row * max(1.0, abs(rq)):
            if rq < -zero_const:
                empty = True
            elif abs(rq) <= zero_const and q < m:
                vanish[nv] = q
                nv += 1
            continue
        inv = 1.0 / norm
        for j in range(n):
            Rs[k, j] = R[q, j] * inv
        rs[k] = rq * inv
        out_ids[k] = ids[q]
        k += 1
    return Rs[:k], rs[:k], out_ids[:k], empty, vanish[:nv]


@numba.njit(cache=True)
def _extension_pivot(MM, act, j, Kinv):
    """1 - v K⁻¹ vᵀ with v = MM[j, act] (k,), ``Kinv`` (k, k): the squared Cholesky diagonal
    that row j would add to the active rows ``act`` (unit rows).

    Plain sums in index order (w = v K⁻¹, then v · w): numpy's gemv and dot (OpenBLAS) sum in
    this order for k ≤ 3, the only sizes this is used for (checked bit for bit; longer ones use
    SIMD lanes)."""
    k = act.shape[0]
    s = 0.0
    for c in range(k):
        w = 0.0
        for i in range(k):
            w += MM[act[i], j] * Kinv[i, c]
        s += MM[act[c], j] * w
    return 1.0 - s


@numba.njit(cache=True)
def _held_each(th, ks, A, b, offs, eps, out):
    """The refinement's test of each sample in the region of its optimal active set
    (:func:`dipctl.mpqp.held._held_by`): ``out[i]`` = ``ks[i]`` where region ``ks[i]``'s rows
    ``A[offs[k]:offs[k + 1]] θ̃ ≤ b[...] + eps`` hold at ``th[i]``, left as it is (-1) where they
    do not. Shapes: th (q, n), ks (q,) (each a region), A (rows, n), b (rows,), offs
    (regions + 1,), out (q,) int64. (Plain sums, not numpy's products: the answers are the
    same but at a parameter within rounding of ``eps``.)"""
    for i in range(th.shape[0]):
        k = ks[i]
        if _rows_hold(A, b, offs[k], offs[k + 1], th[i], eps):
            out[i] = k


@numba.njit(cache=True)
def _held_in_boxes(xs, bb, A, b, offs, eps, out):
    """The refinement's last point test (:func:`dipctl.mpqp.held._held`): ``out[i]`` = the
    lowest region k whose bounding box ``bb[k]`` ((2, n): lower, upper) holds ``xs[i]`` and
    whose rows ``A[offs[k]:offs[k + 1]] θ̃ ≤ b[...] + eps`` hold there, left as it is (-1)
    where none does. Shapes: xs (q, n), bb (regions, 2, n), A (rows, n), b (rows,), offs
    (regions + 1,), out (q,) int64."""
    q, n = xs.shape
    for i in range(q):
        for k in range(bb.shape[0]):
            boxed = True
            for c in range(n):
                if xs[i, c] < bb[k, 0, c] or xs[i, c] > bb[k, 1, c]:
                    boxed = False
                    break
            if boxed and _rows_hold(A, b, offs[k], offs[k + 1], xs[i], eps):
                out[i] = k
                break


@numba.njit(cache=True)
def _rows_hold(A, b, start, stop, x, eps):
    """Whether rows ``start:stop`` of ``A θ̃ ≤ b + eps`` hold at ``x`` (n,). (Plain sums, not
    numpy's products: the answers are the same but at a parameter within rounding of
    ``eps``.)"""
    n = x.shape[0]
    for row in range(start, stop):
        s = 0.0
        for c in range(n):
            s += A[row, c] * x[c]
        if s > b[row] + eps:
            return False
    return True


@numba.njit(cache=True)
def _row_order(T, bb, A, b, offs, picks, cap, perm):
    """The order in which :func:`_held_in_boxes` tests each region's rows, for the refinement's
    index (:func:`dipctl.mpqp.held._index`): of the points of ``T`` (q, n) inside region k's
    bounding box ``bb[k]`` (the first ``cap``), those outside the region should fail at the
    first rows. So the first ``picks`` rows are picked greedily (the row that rejects most of
    the points no row picked yet rejects), then the rest follow by how many of the points they
    reject, ties in index order. ``perm`` (rows,) int64 receives, for each position of region
    k's rows ``offs[k]:offs[k + 1]``, the index in ``A`` of the row tested there. (A region's
    rows hold at a point or not whatever their order: only the cost changes.)"""
    q, n = T.shape
    idx = np.empty(cap, np.int64)
    for k in range(offs.shape[0] - 1):
        a, e = offs[k], offs[k + 1]
        m = e - a
        p = 0
        for i in range(q):
            if p == cap:
                break
            inside = True
            for c in range(n):
                if T[i, c] < bb[k, 0, c] or T[i, c] > bb[k, 1, c]:
                    inside = False
                    break
            if inside:
                idx[p] = i
                p += 1
        V = np.zeros((p, m), np.bool_)
        cnt = np.zeros(m, np.int64)
        left = np.zeros(p, np.bool_)  # (rejected by some row, by no row picked yet)
        for s in range(p):
            for j in range(m):
                acc = 0.0
                for c in range(n):
                    acc += A[a + j, c] * T[idx[s], c]
                if acc > b[a + j]:
                    V[s, j] = True
                    cnt[j] += 1
                    left[s] = True
        used = np.zeros(m, np.bool_)
        pos = a
        for _ in range(picks):
            best, most = -1, 0
            for j in range(m):
                if used[j]:
                    continue
                c_ = 0
                for s in range(p):
                    if left[s] and V[s, j]:
                        c_ += 1
                if c_ > most:
                    best, most = j, c_
            if best < 0:
                break
            used[best] = True
            perm[pos] = a + best
            pos += 1
            for s in range(p):
                if V[s, best]:
                    left[s] = False
        for j in np.argsort(-cnt, kind="mergesort"):
            if not used[j]:
                perm[pos] = a + j
                pos += 1


@numba.njit(cache=True)
def _thin_at(R, r, p, tol, floor):
    """Whether the Chebyshev radius ρ* of {R θ̃ ≤ r} ∩ [-1, 1]ⁿ (unit rows: R (k, n), r (k,))
    is proved to lie in [``floor``, ``tol``) with no LP, from a point ``p`` (n,) near the set
    (see :func:`dipctl.mpqp.candidate._thin_without_lp`).

    - From below: ρ* ≥ the smallest slack at p, of the rows and of the box (the ball about p
      of that radius, negative if p is outside, is feasible in the radius LP).
    - From above, by weak duality with two rows i, j (the box's faces among them): summing
      R_i x + ρ ≤ r_i and R_j x + ρ ≤ r_j and bounding (R_i + R_j)·x by s (1 - ρ), with
      s = ‖R_i + R_j‖₁ and |x| ≤ 1 - ρ, gives ρ ≤ (r_i + r_j + s) / (2 + s): below tol only for
      two nearly opposite rows close together, the two faces of a sliver.

    Only the pairs of rows whose slack at p is below (2 + S) tol - (1 + S) floor, S = 2√n,
    are tried, and that is as complete as all pairs: for a pair whose bound is below tol,
    r_i + r_j + s < tol (2 + s), with s ≤ S (unit rows), while r_i + r_j ≥ slack_i + slack_j -
    s (1 - floor) (as |p| ≤ 1 - floor once the first test passed) and each slack is at least
    ``floor``. A pair's bound must be below tol by 1e-9 (the LP's own feasibility tolerance is
    1e-12): a set this proves thin, the LP would have found thin too."""
    k, n = R.shape
    lower = np.inf
    for t in range(n):
        lower = min(lower, 1.0 - abs(p[t]))
    slack = np.empty(k)
    for i in range(k):
        s = 0.0
        for t in range(n):
            s += R[i, t] * p[t]
        slack[i] = r[i] - s
        lower = min(lower, slack[i])
    if not lower >= floor:  # (NaN too)
        return False
    smax = 2.0 * math.sqrt(n)
    cut = (2.0 + smax) * tol - (1.0 + smax) * floor
    # The rows near p, the box's faces as rows k + t (θ̃_t ≤ 1) and k + n + t (-θ̃_t ≤ 1).
    near = np.empty(k + 2 * n, np.int64)
    q = 0
    for i in range(k):
        if slack[i] < cut:
            near[q] = i
            q += 1
    for t in range(n):
        if 1.0 - p[t] < cut:
            near[q] = k + t
            q += 1
        if 1.0 + p[t] < cut:
            near[q] = k + n + t
            q += 1
    top = tol - 1e-9
    for a in range(q):
        i = near[a]
        for c in range(a + 1, q):
            j = near[c]
            if j >= k:  # (two box faces: ρ ≤ 1, no use)
                if i >= k:
                    continue
                t = (j - k) % n
                sign = 1.0 if j < k + n else -1.0
                s = 0.0
                for u in range(n):
                    s += abs(R[i, u] + (sign if u == t else 0.0))
                rb = r[i] + 1.0
            else:
                s = 0.0
                for u in range(n):
                    s += abs(R[i, u] + R[j, u])
                rb = r[i] + r[j]
            if rb + s < top * (2.0 + s):
                return True
    return False
