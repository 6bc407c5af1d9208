"""Step 2 (see :mod:`dipctl.mpqp`): the rows that can never be active, found by one LP per
row in (θ̃, v) space, and the normalised problem without them."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from dipctl.mpqp.lp import _max_last
from dipctl.mpqp.tolerances import _TOUCH


def _joint_rows(nrm):
    """The feasible set in y = (θ̃, v) as ``A y <= b``: every constraint, the parameter-only
    rows and the scaled box |θ̃| <= 1. Shapes (m + p + 2 n, n + nz) and (m + p + 2 n,)."""
    nz = nrm.M.shape[1]
    n = nrm.E.shape[1]
    p = len(nrm.t)
    A = np.vstack([
        np.hstack([-nrm.E, nrm.M]),
        np.hstack([nrm.T, np.zeros((p, nz))]),
        np.hstack([np.eye(n), np.zeros((n, nz))]),
        np.hstack([-np.eye(n), np.zeros((n, nz))]),
    ])
    return A, np.concatenate([nrm.d, nrm.t, np.ones(2 * n)])


def _possible_rows(nrm, counter, check=None):
    """Which constraints can be active anywhere in the box: one LP in (θ̃, v) per row.

    The LP is the least uniform relaxation of ``M v - E θ̃ ≤ d`` (with row i also ≥, i.e.
    active), the parameter rows and the box that makes them feasible; row i can be active when
    that is at most ``_TOUCH``. A row that can never be active is slack at every feasible
    (θ̃, v) of the box (the feasible set is convex and row i is never tight on it), so it is
    redundant for every parameter and is removed before the exploration.

    ``check()``, if given, is called before each LP (the build's time limit raises from it: a
    thousand-row problem spends seconds here).

    Returns a bool array, shape (m,), or None when no (θ̃, v) in the box is feasible at all (then
    the argument above does not hold, and the partition is empty).
    """
    m = nrm.M.shape[0]
    A, b = _joint_rows(nrm)
    rown = np.linalg.norm(A, axis=1)
    base = np.hstack([A, rown[:, None]])
    if _max_last(base, b, counter)[-1] < -_TOUCH:
        return None
    out = np.zeros(m, dtype=bool)
    # One LP per row: the joint rows and row i's band as one more row. The joint rows are
    # copied into the LP's arrays once; only the last row changes (daqp reads its arguments
    # only): stacking them anew per row cost ~20 µs a row.
    k = len(b)
    A_lp = np.empty((k + 1, base.shape[1]))
    A_lp[:k] = base
    b_lp = np.empty(k + 1)
    b_lp[:k] = b
    for i in range(m):
        if check is not None:
            check()
        A_lp[k, :-1] = -A[i]
        A_lp[k, -1] = rown[i]
        b_lp[k] = -b[i]
        rho = _max_last(A_lp, b_lp, counter)[-1]
        out[i] = rho >= -_TOUCH  # relaxed: never drops a row that can be active
    return out


def _restrict(nrm, keep):
    """The normalised problem with only the rows ``keep`` (bool, shape (m,)); original rows
    that map to a dropped row map to none (they are never active)."""
    new_index = np.full(len(keep) + 1, -1, dtype=np.int64)
    new_index[np.flatnonzero(keep)] = np.arange(int(keep.sum()))
    twin = np.where(nrm.twin >= 0, new_index[nrm.twin], -1)
    M, d, E = nrm.M[keep], nrm.d[keep], nrm.E[keep]
    return replace(
        nrm,
        M=M,
        MM=M @ M.T,
        d=d,
        E=E,
        rows=nrm.rows[keep],
        twin=twin,
        LinvT_Mt=nrm.LinvT_Mt[:, keep],
        ED=nrm.ED[keep],
    )
