"""Step 3 (see :mod:`dipctl.mpqp`): the optimal active set at a parameter (one QP by daqp),
and the first one of the walk (at the box centre, else at the Chebyshev centre of the
feasible set). The walk, the repair and the cover passes ask it too."""

from __future__ import annotations

import threading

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
    both-constraints problem), in this thread's workspace (:func:`_qp_workspace`)."""
    counter.qps += 1
    if nrm.M.shape[0] == 0:
        return []
    lam = _multipliers(nrm, theta_s, *_qp_workspace(nrm))
    return None if lam is None else np.flatnonzero(lam > 0).tolist()


def _qp_active_masks(nrm, points):
    """The optimal active set at each parameter of ``points`` (q, nθ) as a bit mask over the
    kept rows (bit i: row i), None where the QP is infeasible: :func:`_qp_active_set` without
    its per-call overhead (~16 µs a QP instead of ~21 on both-constraints-case1; the same
    answers), for the refinement's batches of samples."""
    if nrm.M.shape[0] == 0:
        return [0] * len(points)
    ws = _qp_workspace(nrm)
    out = []
    for x in points:
        lam = _multipliers(nrm, x, *ws)
        out.append(None if lam is None else int.from_bytes(
            np.packbits(lam > 0, bitorder="little").tobytes(), "little"))
    return out


def _multipliers(nrm, theta_s, model, b, sense):
    """The least-distance QP's multipliers (m,) at ``theta_s`` in this thread's workspace
    (``model``, ``b``, ``sense``: :func:`_qp_workspace`), or None where it is infeasible."""
    np.add(nrm.d, nrm.E @ theta_s, out=b)
    # A cold start every time (the working set cleared: the answer does not depend on what
    # this process solved before, so neither does the partition on the number of workers);
    # only daqp's set-up of M is kept: ~12-19 µs a QP instead of ~26-33 µs through
    # daqp.solve on both-constraints-case1, the same active sets on 20,000 samples.
    sense.fill(0)
    model.update(bupper=b, sense=sense)
    _, _, flag, info = model.solve()
    return info["lam"] if flag == 1 else None


#: This thread's daqp workspace for the least-distance QP of one normalised problem (see
#: _qp_workspace). Per thread: a Dask worker given by the user may run several tasks at once.
_WORKSPACE = threading.local()


def _qp_workspace(nrm):
    """(daqp.Model set up with M of ``nrm``, right-hand side buffer (m,), sense buffer (m,)),
    made once per problem and thread. The model keeps the buffers it was given (and writes
    the working set into the sense flags), so they live here beside it."""
    ws = _WORKSPACE
    if getattr(ws, "nrm", None) is not nrm:
        m, nz = nrm.M.shape
        ws.low, ws.sense = (a.copy() for a in _lp_bounds(m))
        ws.b = nrm.d.copy()
        ws.model = daqp.Model()
        ws.model.settings = {"primal_tol": 1e-12}
        ws.model.setup(np.eye(nz), np.zeros(nz), nrm.M, ws.b, ws.low, ws.sense)
        ws.nrm = nrm  # (held, so that M outlives the model)
    return ws.model, ws.b, ws.sense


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
