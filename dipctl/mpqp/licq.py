"""LICQ of an active set: the inverse of M_A M_Aᵀ from its Cholesky factor, or None when
the active rows are (nearly) dependent; and whether one more row keeps LICQ."""

from __future__ import annotations

import numpy as np

from dipctl.mpqp.tolerances import _LICQ_TOL


def _licq_factor(nrm, act):
    """(M_A M_Aᵀ)⁻¹, shape (k, k) for the k = len(act) ≥ 1 rows ``act``, or None when LICQ fails
    (a Cholesky diagonal below ``_LICQ_TOL``).

    Active sets have at most nz (a handful of) rows: the Cholesky factor and its inverse are
    plain loops in a compiled kernel (:func:`dipctl.mpqp.kernels._licq_inverse`, ~1 µs; with
    Python floats they cost ~3 µs for 2 rows and ~100 µs for 5, with numpy ~100 µs of call
    overhead). The loops' order is that of the textbook algorithm, so the bits are those of
    the Python loops this replaced (tested).
    """
    from dipctl.mpqp.kernels import _licq_inverse

    ok, Kinv = _licq_inverse(nrm.MM, np.asarray(act, dtype=np.int64), _LICQ_TOL * _LICQ_TOL)
    return Kinv if ok else None


def _licq_extends(nrm, act, j, Kinv):
    """Whether A ∪ {j} still satisfies LICQ, from A's K⁻¹ (``act`` (k,), ``Kinv`` (k, k)): the
    new Cholesky diagonal is sqrt(1 - M_j M_Aᵀ K⁻¹ M_A M_jᵀ) (unit rows).

    Asked for every facet of every kept region (~100,000 times on the both-constraints
    problem): up to 3 active rows by a compiled kernel (~1 µs instead of ~8 µs; the same sums in
    the same order, see :func:`dipctl.mpqp.kernels._extension_pivot`), larger ones by numpy."""
    if len(act) <= 3:
        from dipctl.mpqp.kernels import _extension_pivot

        pivot = _extension_pivot(nrm.MM, np.asarray(act, dtype=np.int64), j, Kinv)
    else:
        v = nrm.MM[act, j]
        pivot = 1.0 - v @ Kinv @ v
    return pivot > _LICQ_TOL * _LICQ_TOL
