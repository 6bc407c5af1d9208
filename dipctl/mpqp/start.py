"""Step 3 (see :mod:`dipctl.mpqp`): the optimal active set at a parameter (one QP by daqp),
and the first one of the walk (at the box centre, else at the Chebyshev centre of the
feasible set). The walk, the repair and the cover passes ask it too."""

from __future__ import annotations

import daqp
import numpy as np

from dipctl.mpqp.lp import _lp_bounds
from dipctl.mpqp.prune import _joint_rows
from dipctl.mpqp.tolerances import _HIGHS_OPTIONS


def _initial_active_set(nrm, counter, theta_s=None):
    """Optimal active set (list of kept-row indices) at θ̃ (default: a feasible point near the
    centre), or None if no parameter in the box is feasible."""
    m, nz = nrm.M.shape
    n = nrm.E.shape[1]
    if theta_s is None:
        theta_s = np.zeros(n)
        if len(nrm.t) and np.any(nrm.T @ theta_s > nrm.t):
            theta_s = None
        else:
            act = _qp_active_set(nrm, theta_s, counter)
            if act is not None:
                return act, theta_s
        theta_s = _feasible_parameter(nrm, counter)
        if theta_s is None:
            return None, None
    return _qp_active_set(nrm, theta_s, counter), theta_s


def _qp_active_set(nrm, theta_s, counter):
    """Solve min ½‖v‖² s.t. M v ≤ d + E θ̃ with daqp; active set from positive multipliers.

    ``theta_s`` (nθ,). Returns the sorted list of active kept-row indices, or None where the QP
    is infeasible. The walk asks this at every facet it steps over (~30,000 times on the
    both-constraints problem): the constant arguments come from :func:`_qp_constants`."""
    m, nz = nrm.M.shape
    counter.qps += 1
    if m == 0:
        return []
    eye, zeros, low, sense = _qp_constants(m, nz)
    b = nrm.d + nrm.E @ theta_s
    _, _, flag, info = daqp.solve(eye, zeros, nrm.M, b, low, sense, primal_tol=1e-12)
    if flag != 1:
        return None
    return np.flatnonzero(info["lam"] > 0).tolist()


#: nz -> H = I (nz, nz) and f = 0 (nz,) of the least-distance QP (see _qp_active_set).
_QP_CONSTANTS = {}


def _qp_constants(m, nz):
    """The constant arguments of the least-distance QP with m rows and nz variables: H = I
    (nz, nz), f = 0 (nz,) made once per size, and the lower bounds -inf (m,) and sense flags
    (m,) of :func:`dipctl.mpqp.lp._lp_bounds` (daqp reads them only): making them on every
    call cost about half as much as the solve."""
    got = _QP_CONSTANTS.get(nz)
    if got is None:
        got = _QP_CONSTANTS[nz] = (np.eye(nz), np.zeros(nz))
    return (*got, *_lp_bounds(m))


def _feasible_parameter(nrm, counter):
    """Chebyshev centre of the feasible set in (θ̃, v) space, or None if it is empty."""
    m, nz = nrm.M.shape
    n = nrm.E.shape[1]
    A, b = _joint_rows(nrm)
    nr = np.linalg.norm(A, axis=1)
    from scipy.optimize import linprog

    counter.lps += 1
    cost = np.zeros(n + nz + 1)
    cost[-1] = -1.0
    res = linprog(
        cost,
        A_ub=np.hstack([A, nr[:, None]]),
        b_ub=b,
        bounds=[(None, None)] * (n + nz) + [(0.0, 1.0)],
        method="highs",
        options=_HIGHS_OPTIONS,
    )
    if res.status != 0 or res.x[-1] < 0:
        return None
    th = res.x[:n]
    if res.x[-1] <= 0:
        # Feasible set has no interior in (θ̃, v); the point still is feasible.
        pass
    return th
