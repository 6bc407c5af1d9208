"""LICQ of an active set: the inverse of M_A M_Aᵀ from its Cholesky factor, or None when
the active rows are (nearly) dependent; and whether one more row keeps LICQ."""

from __future__ import annotations

import math

import numpy as np

from dipctl.mpqp.critical_region import _kernels
from dipctl.mpqp.tolerances import _LICQ_TOL


def _licq_factor(nrm, act):
    """(M_A M_Aᵀ)⁻¹, shape (k, k) for the k = len(act) ≥ 1 rows ``act``, or None when LICQ fails
    (a Cholesky diagonal below ``_LICQ_TOL``).

    Active sets have at most nz (a handful of) rows, so the Cholesky factor and its inverse
    are plain loops: in a compiled kernel once the process runs them
    (:func:`dipctl.mpqp.kernels._licq_inverse`, ~1.5 µs; see
    :func:`dipctl.mpqp.critical_region._kernels`), else with plain floats (numpy's per-call
    overhead would cost ~100 µs here; Python floats cost ~3 µs for 2 rows, ~100 µs for 5). The
    same loops in the same order: the same bits (tested).
    """
    kernels = _kernels(count=False)
    if kernels is not None:
        ok, Kinv = kernels._licq_inverse(nrm.MM, np.asarray(act, dtype=np.int64),
                                         _LICQ_TOL * _LICQ_TOL)
        return Kinv if ok else None
    k = len(act)
    MM = nrm.MM
    if k <= 3:
        return _licq_small(MM, act)
    K = MM[act][:, act].tolist()
    L = [[0.0] * k for _ in range(k)]
    for i in range(k):
        Li = L[i]
        for j in range(i + 1):
            Lj = L[j]
            acc = K[i][j] - sum(Li[t] * Lj[t] for t in range(j))
            if i == j:
                if acc <= _LICQ_TOL * _LICQ_TOL:
                    return None
                Li[i] = math.sqrt(acc)
            else:
                Li[j] = acc / Lj[j]
    # Inverse of the lower-triangular factor, then K⁻¹ = L⁻ᵀ L⁻¹.
    Linv = [[0.0] * k for _ in range(k)]
    for i in range(k):
        Linv[i][i] = 1.0 / L[i][i]
        for j in range(i):
            Linv[i][j] = -sum(L[i][t] * Linv[t][j] for t in range(j, i)) / L[i][i]
    return np.array(
        [[sum(Linv[t][i] * Linv[t][j] for t in range(max(i, j), k)) for j in range(k)]
         for i in range(k)]
    )


def _licq_small(MM, act):
    """:func:`_licq_factor` for 1 to 3 active rows, unrolled (the same operations in the same
    order as its loops, so the same bits, in a fifth of the time: most candidates of the
    study's problem have 3 active rows)."""
    tol2 = _LICQ_TOL * _LICQ_TOL
    a = act[0]
    k00 = float(MM[a, a])
    if k00 <= tol2:
        return None
    L00 = math.sqrt(k00)
    i00 = 1.0 / L00
    if len(act) == 1:
        return np.array([[i00 * i00]])
    b = act[1]
    L10 = float(MM[b, a]) / L00
    d1 = float(MM[b, b]) - L10 * L10
    if d1 <= tol2:
        return None
    L11 = math.sqrt(d1)
    i11 = 1.0 / L11
    i10 = -(L10 * i00) / L11
    if len(act) == 2:
        k01 = i10 * i11
        return np.array([[i00 * i00 + i10 * i10, k01], [k01, i11 * i11]])
    c = act[2]
    L20 = float(MM[c, a]) / L00
    L21 = (float(MM[c, b]) - L20 * L10) / L11
    d2 = float(MM[c, c]) - (L20 * L20 + L21 * L21)
    if d2 <= tol2:
        return None
    L22 = math.sqrt(d2)
    i22 = 1.0 / L22
    i21 = -(L21 * i11) / L22
    i20 = -(L20 * i00 + L21 * i10) / L22
    k01, k02, k12 = i10 * i11 + i20 * i21, i20 * i22, i21 * i22
    return np.array([[i00 * i00 + i10 * i10 + i20 * i20, k01, k02],
                     [k01, i11 * i11 + i21 * i21, k12],
                     [k02, k12, i22 * i22]])


def _licq_extends(nrm, act, j, Kinv):
    """Whether A ∪ {j} still satisfies LICQ, from A's K⁻¹ (``act`` (k,), ``Kinv`` (k, k)): the
    new Cholesky diagonal is sqrt(1 - M_j M_Aᵀ K⁻¹ M_A M_jᵀ) (unit rows).

    Asked for every facet of every kept region (~100,000 times on the both-constraints
    problem): up to 3 active rows by a compiled kernel once the process runs them (~1 µs
    instead of ~8 µs; the same sums in the same order, see
    :func:`dipctl.mpqp.kernels._extension_pivot`), else by numpy."""
    kernels = _kernels(count=False)
    if kernels is not None and len(act) <= 3:
        pivot = kernels._extension_pivot(nrm.MM, np.asarray(act, dtype=np.int64), j, Kinv)
    else:
        v = nrm.MM[act, j]
        pivot = 1.0 - v @ Kinv @ v
    return pivot > _LICQ_TOL * _LICQ_TOL
