"""Terminal set of the MPC: the maximal output-admissible set of the LQR closed loop.

For an autonomous system ``z+ = Φ z`` with constraints ``C z <= d`` the maximal
output-admissible set is ``O_inf = {z : C Φ^k z <= d for all k >= 0}`` (Gilbert and Tan,
"Linear systems with state and control constraints: the theory and application of maximal
output admissible sets", IEEE TAC 36(9), 1991). With Φ asymptotically stable and O_inf bounded it
is *finitely determined*: ``O_inf = O_t`` for the first t at which every row of ``C Φ^(t+1)`` is
redundant on ``O_t``, which one LP per row decides. A state of the MPC whose predicted x_N lies in
it can be held there by the LQR for ever without violating a bound: that is what makes the MPC
recursively feasible.

With a cart setpoint r as a parameter, z = [x - r e_cart, r] with r constant (Φ = diag(A - BK, 1));
the setpoint range is one of the constraints, and the set is finitely determined when that range
lies strictly inside the cart bound (the steady state then has a margin).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog

#: A row is redundant when its LP maximum exceeds its bound by at most this (rows normalised).
REDUNDANCY_TOL = 1e-9


@dataclass(frozen=True)
class TerminalSet:
    """``{z : C z <= d}``, the maximal output-admissible set, redundant rows removed.

    Attributes
    ----------
    C : ndarray (n_facets, nz)
        Unit-norm rows.
    d : ndarray (n_facets,)
    n_facets : int
    steps : int
        The t at which it was finitely determined (``O_inf = O_t``).
    lps : int
        LPs solved.
    """

    C: np.ndarray
    d: np.ndarray
    n_facets: int
    steps: int
    lps: int

    def contains(self, z, tol: float = 1e-9) -> np.ndarray:
        """Whether each z (n, nz) (or one (nz,)) is in the set, to ``tol``."""
        Z = np.atleast_2d(np.asarray(z, float))
        inside = np.all(Z @ self.C.T <= self.d + tol, axis=1)
        return inside[0] if np.ndim(z) == 1 else inside


#: Bound on every coordinate in the LPs: HiGHS can report an unbounded LP as infeasible, so the
#: LPs are kept bounded; a maximum at this bound means "unbounded" (never redundant).
LP_BOX = 1e6


def _lp_max(c, A, b):
    """max c'z s.t. A z <= b, |z_i| <= LP_BOX: (value, status); inf when it reaches the box."""
    res = linprog(-c, A_ub=A, b_ub=b, bounds=[(-LP_BOX, LP_BOX)] * c.size, method="highs")
    if res.status != 0:
        raise ValueError(f"terminal set LP failed: {res.message}")
    if np.abs(res.x).max(initial=0.0) >= 0.5 * LP_BOX:
        return np.inf, 3
    return -res.fun, res.status


def _normalise(C, d):
    norm = np.linalg.norm(C, axis=1)
    keep = norm > 1e-14
    if np.any(~keep & (d < 0)):
        raise ValueError("the constraints C z <= d are infeasible at z = 0")
    return C[keep] / norm[keep, None], d[keep] / norm[keep]


#: Sets already computed, by the bytes of (Phi, C, d, max_steps): a scenario's QP is built
#: several times per run (online, explicit, soft, verify) and at the study's 5 ms sample time
#: one set costs ~20 s of LPs. A pure function's memo (the inputs fix the answer).
_MEMO: dict = {}
_MEMO_SIZE = 16


def maximal_admissible_set(Phi, C, d, max_steps: int = 5000) -> TerminalSet:
    """``O_inf`` of ``z+ = Φ z`` under ``C z <= d`` (memoised; see :func:`_maximal_set`)."""
    arrays = [np.ascontiguousarray(a, dtype=float) for a in (Phi, C, d)]
    key = (tuple(a.shape for a in arrays), b"".join(a.tobytes() for a in arrays), max_steps)
    if key not in _MEMO:
        if len(_MEMO) >= _MEMO_SIZE:
            _MEMO.pop(next(iter(_MEMO)))
        _MEMO[key] = _maximal_set(*arrays, max_steps=max_steps)
    return _MEMO[key]


def _maximal_set(Phi, C, d, max_steps: int = 5000) -> TerminalSet:
    """``O_inf`` of ``z+ = Φ z`` under ``C z <= d`` (Gilbert and Tan's algorithm 3.2).

    Parameters
    ----------
    Phi : ndarray (nz, nz)
        The closed-loop matrix (every eigenvalue inside the unit circle, except modes the
        constraints hold constant, such as a setpoint).
    C : ndarray (m, nz)
    d : ndarray (m,)
        ``d > 0``: the origin is strictly inside.
    max_steps : int
        Give up (ValueError) if not finitely determined by then.

    Returns
    -------
    TerminalSet
    """
    Phi = np.asarray(Phi, float)
    C, d = _normalise(np.asarray(C, float), np.asarray(d, float))
    rows, rhs = [C], [d]
    Ck = C
    lps = 0
    for t in range(1, max_steps + 1):
        Ck = Ck @ Phi
        A, b = np.vstack(rows), np.concatenate(rhs)
        new = []
        for i in range(Ck.shape[0]):
            norm = np.linalg.norm(Ck[i])
            if norm <= 1e-14:
                continue  # 0 <= d_i: holds everywhere
            c, di = Ck[i] / norm, d[i] / norm
            value, _ = _lp_max(c, A, b)
            lps += 1
            if value > di + REDUNDANCY_TOL * max(1.0, abs(di)):
                new.append((c, di))
        if not new:
            C_out, d_out, n_lp = remove_redundant(A, b)
            return TerminalSet(C=C_out, d=d_out, n_facets=int(d_out.size), steps=t - 1,
                               lps=lps + n_lp)
        rows.append(np.array([c for c, _ in new]))
        rhs.append(np.array([di for _, di in new]))
    raise ValueError(f"the maximal output-admissible set is not finitely determined within "
                     f"{max_steps} steps (an unbounded or marginally stable direction)")


def remove_redundant(A, b):
    """Rows of ``{z : A z <= b}`` that are not implied by the others: (A', b', LPs solved).

    Duplicates are dropped first; then each row in turn is maximised over the others (and
    itself relaxed by 1, which keeps the LP bounded where the row is a facet).
    """
    A, b = np.asarray(A, float), np.asarray(b, float)
    _, first = np.unique(np.round(np.c_[A, b], 12), axis=0, return_index=True)
    order = np.sort(first)
    A, b = A[order], b[order]
    keep = np.ones(b.size, dtype=bool)
    lps = 0
    for i in range(b.size):
        keep[i] = False
        relaxed = np.r_[b[keep], b[i] + 1.0]
        value, _ = _lp_max(A[i], np.vstack([A[keep], A[i]]), relaxed)
        lps += 1
        keep[i] = value > b[i] + REDUNDANCY_TOL * max(1.0, abs(b[i]))
    return A[keep], b[keep], lps


def lqr_admissible_set(scenario, model, lqr, has_setpoint: bool) -> TerminalSet:
    """The maximal output-admissible set of the scenario's LQR closed loop ``x+ = (A - BK) x``
    under its input bounds (``u = -K x``) and, with ``mpc.cart_bounds``, its cart bound.

    With ``has_setpoint`` the set is in ``(x - r e_cart, r)`` (7 dims; the cart bound reads
    ``(x - r e_cart)[0] + r``) and r is held to ``scenario.setpoint_range()``; otherwise in x
    (6 dims; with setpoints but no cart bound, x - r e_cart: the input bound does not see r).
    Input-rate limits are not part of it.
    """
    K = np.asarray(lqr.K, float).reshape(1, -1)
    Phi = model.A - model.B @ K
    u_lo, u_hi = scenario.input_bounds()
    nz = 6 + int(has_setpoint)
    rows, rhs = [], []

    def add(cx, cr, bound):
        rows.append(np.r_[cx, [cr] * has_setpoint])
        rhs.append(bound)

    add(-K[0], 0.0, u_hi)
    add(K[0], 0.0, -u_lo)
    e = np.eye(6)[0]
    if scenario.mpc.cart_bounds is not None:
        c_lo, c_hi = scenario.mpc.cart_bounds
        add(e, 1.0, c_hi)
        add(-e, -1.0, -c_lo)
    if has_setpoint:
        r_lo, r_hi = scenario.setpoint_range()
        rows += [np.r_[np.zeros(6), 1.0], np.r_[np.zeros(6), -1.0]]
        rhs += [r_hi, -r_lo]
        Phi = np.block([[Phi, np.zeros((6, 1))], [np.zeros((1, 6)), np.ones((1, 1))]])
    C, d = np.array(rows).reshape(-1, nz), np.array(rhs, float)
    if np.any(d <= 0) and not has_setpoint:
        raise ValueError("the input and cart bounds must contain the origin strictly inside")
    return maximal_admissible_set(Phi, C, d)
