"""The LP back-ends: daqp's proximal-point LP mode for almost every LP, HiGHS (through
highspy, or scipy's ``linprog``) for the accurate re-solves and fallbacks; the Chebyshev-ball
LP every region decision rests on; the solve counters."""

from __future__ import annotations

import daqp
import numpy as np

from dipctl.mpqp.tolerances import _DAQP_PRIMAL_TOL, _HIGHS_OPTIONS, _INF


class _Counter:
    """Mutable solve counters (kept out of the frozen result until the end)."""

    def __init__(self):
        self.lps = 0
        self.qps = 0


_BUF = {"low": np.full(0, -_INF), "sense": np.zeros(0, dtype=np.int32)}


def _lp_bounds(k):
    """Lower bounds (-inf) and sense flags (0) for k inequality rows, as views of buffers
    reused across calls (daqp reads them only): the per-call allocations otherwise cost
    about as much as a small LP."""
    if len(_BUF["low"]) < k:
        size = max(k, 2 * len(_BUF["low"]), 256)
        _BUF["low"] = np.full(size, -_INF)
        _BUF["sense"] = np.zeros(size, dtype=np.int32)
    return _BUF["low"][:k], _BUF["sense"][:k]


_COST_LAST = {nv: np.concatenate([np.zeros(nv - 1), [-1.0]]) for nv in range(1, 64)}


def _max_last(Ar, br, counter):
    """argmax of the last variable s.t. Ar y ≤ br (feasible and bounded by construction).

    daqp's proximal-point LP mode (about 50 µs here); HiGHS if daqp does not finish (a radius
    of -inf if HiGHS does not report an optimum either).
    """
    counter.lps += 1
    k, nv = Ar.shape
    f = _COST_LAST[nv]
    low, sense = _lp_bounds(k)
    y, _, flag, _ = daqp.solve(
        _ZEROS2[nv], f, Ar, br, low, sense, eps_prox=1e-2, primal_tol=_DAQP_PRIMAL_TOL
    )
    if flag != 1:
        # (~1 % of the Chebyshev LPs of both-constraints-case1; highspy's own API costs ~1 ms
        # a solve, scipy's linprog ~3.3 ms)
        y = _highs_max_last(Ar, br)
        if y is None:
            y = np.concatenate([np.zeros(nv - 1), [-np.inf]])
    return y


def _refine_radius(R, r, n, counter, x, rad):
    """Accurate Chebyshev radius near the threshold: daqp with a tight proximal stopping
    rule, else HiGHS with tight tolerances; the larger valid value counts."""
    Ar, rb = _ball_lp(R, r, n)
    low, sense = _lp_bounds(len(rb))
    counter.lps += 1
    y, _, flag, _ = daqp.solve(
        _ZEROS2[n + 1],
        _COST_LAST[n + 1],
        Ar,
        rb,
        low,
        sense,
        eps_prox=1e-2,
        eta_prox=1e-9,
        primal_tol=_DAQP_PRIMAL_TOL,
        iter_limit=300,
    )
    if flag == 1:
        return (y[:n], float(y[n])) if y[n] > rad else (x, rad)
    counter.lps += 1
    y = _highs_max_last(Ar, rb)
    if y is not None and y[n] > rad:
        return y[:n], float(y[n])
    return x, rad


_HIGHS = {}


def _highs_max_last(Ar, br):
    """max of the last variable s.t. Ar y ≤ br, by HiGHS through highspy, its own Python API
    (one reused solver object: ~1 ms a call instead of ~4 ms through ``linprog``).
    Returns y, or None if HiGHS does not report an optimum."""
    cost = np.zeros(Ar.shape[1])
    cost[-1] = -1.0
    return _highs_min(Ar, br, cost)


def _highs_min(Ar, br, cost):
    """argmin cost·y s.t. Ar y ≤ br by HiGHS (see :func:`_highs_max_last`), or None."""
    import highspy  # only here: most builds never need the accurate re-solve

    h = _HIGHS.get("h")
    if h is None:
        h = highspy.Highs()
        h.setOptionValue("output_flag", False)
        for k, v in _HIGHS_OPTIONS.items():
            h.setOptionValue(k, v)
        _HIGHS["h"] = h
    k, nv = Ar.shape
    inf = highspy.kHighsInf
    lp = highspy.HighsLp()
    lp.num_col_ = nv
    lp.num_row_ = k
    lp.col_cost_ = np.asarray(cost, dtype=float)
    lp.col_lower_ = np.full(nv, -inf)
    lp.col_upper_ = np.full(nv, inf)
    lp.row_lower_ = np.full(k, -inf)
    lp.row_upper_ = np.asarray(br, dtype=float)
    lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    lp.a_matrix_.start_ = np.arange(0, (nv + 1) * k, k, dtype=np.int32)
    lp.a_matrix_.index_ = np.tile(np.arange(k, dtype=np.int32), nv)
    lp.a_matrix_.value_ = np.ascontiguousarray(Ar.T).ravel()
    h.passModel(lp)
    h.run()
    if h.getModelStatus() != highspy.HighsModelStatus.kOptimal:
        return None
    return np.asarray(h.getSolution().col_value)


def _region_radius(R, r, n, counter):
    """Chebyshev ball of {θ̃ : R θ̃ ≤ r} ∩ [-1, 1]ⁿ (unit rows): (centre, radius).

    The radius is negative when the set is empty: then -radius is the smallest uniform
    relaxation of the rows (and the box) that makes it non-empty. This one number decides
    everything in the exploration (kept: radius ≥ tol; non-empty: radius ≥ -_TOUCH), and the
    LP behind it is always feasible and bounded, so no solver has to detect infeasibility:
    daqp's least-distance solves do that unreliably on the thin slabs of the study's problem.
    Rows that hold on the whole box cannot touch a ball inside it and are left out.
    """
    y = _max_last(*_ball_lp(R, r, n), counter)
    return y[:n], float(y[n])


def _ball_lp(R, r, n):
    """The Chebyshev-ball LP of {R θ̃ ≤ r} ∩ [-1, 1]ⁿ (unit rows) as ``Ar y ≤ br`` in
    y = (θ̃, ρ): the rows that can bound a ball inside the box (the others hold on the whole
    box), then the box's."""
    need = r < np.abs(R).sum(axis=1)
    k = int(need.sum())
    Ar = np.empty((k + 2 * n, n + 1))
    Ar[:k, :n] = R[need]
    Ar[:k, n] = 1.0
    Ar[k:] = _BOX_BALL[n]
    br = np.ones(k + 2 * n)
    br[:k] = r[need]
    return Ar, br


#: The box's rows in the Chebyshev LP, [I 1; -I 1], by dimension.
_BOX_BALL = {n: np.hstack([np.vstack([np.eye(n), -np.eye(n)]), np.ones((2 * n, 1))])
             for n in range(1, 64)}


def _lp_min(R, r, f, n, counter):
    """min f·θ̃ over {R θ̃ ≤ r} (bounded; unit rows) by daqp's proximal LP mode: (x, ok)."""
    counter.lps += 1
    low, sense = _lp_bounds(R.shape[0])
    x, _, flag, _ = daqp.solve(
        _ZEROS2[n], f, R, r, low, sense, eps_prox=1e-2, primal_tol=_DAQP_PRIMAL_TOL
    )
    return x, flag == 1


class _RowsLP:
    """min f·θ̃ over {R θ̃ ≤ r} (bounded; unit rows; R (k, n), r (k,)) for several costs f, by
    daqp's proximal LP mode (:meth:`minimise`).

    ``warm``: one daqp workspace (``daqp.Model``) for all the costs, each solve starting from
    the active set the last one ended with (the same rows, only the cost changes): on the
    redundancy LPs of both-constraints-case1 (~130 rows, ~35 costs a region) ~45 µs an LP
    instead of ~160 µs, the optimum the same to the LP's accuracy (measured against HiGHS:
    both stop up to ~2e-6 short on thin slabs). Without it each cost is solved from scratch
    (``daqp.solve``), as :func:`_lp_min`."""

    def __init__(self, R, r, n, counter, warm=False):
        self.R, self.r, self.n, self.counter = R, r, n, counter
        self.model = self.pending = self.lam = None
        if warm:
            low, sense = _lp_bounds(len(r))
            self.model = daqp.Model()
            self.model.settings = {"eps_prox": 1e-2, "primal_tol": _DAQP_PRIMAL_TOL}
            # (the workspace is set up with the first cost; its own copies of the bounds: it
            # keeps them, and the shared buffers are reused)
            self.pending = (R, r, low.copy(), sense.copy())

    def accurate_min(self, f):
        """min f·θ̃ by HiGHS with 1e-10 tolerances (a vertex: exact to rounding), or None."""
        self.counter.lps += 1
        x = _highs_min(self.R, self.r, f)
        return None if x is None else float(f @ x)

    def minimise(self, f):
        """(x (n,), ok): the minimiser of f·θ̃ (a copy) and whether daqp reports an optimum."""
        self.lam = None
        if self.model is None:
            return _lp_min(self.R, self.r, f, self.n, self.counter)
        self.counter.lps += 1
        if self.pending is not None:
            R, r, low, sense = self.pending
            self.model.setup(_ZEROS2[self.n], f, R, r, low, sense)
            self.pending = None
        else:
            self.model.update(f=f)
        x, _, flag, info = self.model.solve()
        if flag != 1:  # (from scratch, as without the workspace, before the row is kept)
            return _lp_min(self.R, self.r, f, self.n, self.counter)
        self.lam = info["lam"]
        return np.array(x), True

    def dual_bound(self, f):
        """A proved lower bound of min f·θ̃ over the rows, or None: weak duality with the
        multipliers λ ≥ 0 of the last :meth:`minimise` (which must have been of this ``f``, in
        the workspace), f·θ̃ = -(Rᵀλ)·θ̃ + (f + Rᵀλ)·θ̃ ≥ -λ·r - ‖f + Rᵀλ‖₁ for every θ̃ that
        meets the rows and lies in the box |θ̃| ≤ 1. Where daqp's minimum is within its
        shortfall of a threshold, this often decides with no accurate re-solve."""
        if self.lam is None:
            return None
        lam = np.maximum(self.lam, 0.0)
        return float(-(lam @ self.r) - np.abs(f + lam @ self.R).sum())


_ZEROS2 = {n: np.zeros((n, n)) for n in range(1, 64)}
_EYE2 = {n: np.eye(n) for n in range(1, 64)}
