"""Checking an explicit law against the accurate online QP, state by state.

At every region's Chebyshev centre and at random states in the box (fixed seed), the explicit law
and an accurate online solve (:mod:`dipctl.qp`: normalised, proxsuite or daqp, polished to an exact
active-set solution, KKT residual reported) are compared. A check fails when

- the inputs differ by more than ``du_tol`` (default 1e-6) anywhere both are defined;
- a state where the QP is feasible lies in no region (a gap), or a state lies strictly inside
  (by more than the partition's tolerance) two regions (an overlap);
- the region's active set differs from the QP's where the QP's is unambiguous (every active
  multiplier and every inactive slack larger than 1e-6);
- a state where the QP is infeasible lies in a region by more than the partition's tolerance
  (closer than that to a region counts as in it, by the partition's own rule).
"""

from __future__ import annotations

import numpy as np

from dipctl.qp import qp_solver

DU_TOL = 1e-6
#: An active set is unambiguous when active multipliers and inactive slacks exceed this.
CLEAR_MARGIN = 1e-6


def _membership_counts(part, X, margin, chunk=256):
    """Number of regions containing each state with every scaled slack >= margin."""
    counts = np.zeros(X.shape[0], dtype=np.int64)
    if part.n_regions == 0:
        return counts
    starts = part.offsets[:-1]
    for s in range(0, X.shape[0], chunk):
        slack = part.b[:, None] - part.A @ X[s:s + chunk].T  # (rows, n)
        worst = np.minimum.reduceat(slack, starts, axis=0)  # (regions, n)
        counts[s:s + chunk] = (worst >= margin).sum(axis=0)
    return counts


def verify_law(partition, problem, samples: int = 2000, seed: int = 0,
               du_tol: float = DU_TOL, progress=None) -> dict:
    """Compare the explicit law with the online QP; return the findings (see module docstring).

    Parameters
    ----------
    partition : Partition
    problem : MPCProblem
        The problem the partition solves (its online QP is the reference).
    samples : int
        Random states drawn uniformly in the box, besides the Chebyshev centres.
    seed : int
    progress : callable, optional
        ``progress(done, total)``.
    """
    rng = np.random.default_rng(seed)
    X = np.vstack([partition.chebyshev_centre.reshape(-1, problem.lower.size),
                   rng.uniform(problem.lower, problem.upper, size=(samples, problem.lower.size))])
    n_centres = partition.n_regions
    solver = qp_solver(problem)
    regions = np.atleast_1d(partition.locate(X))
    Z = np.atleast_2d(partition.evaluate(X))
    nm = problem.n_moves
    max_du = 0.0
    max_dz = 0.0
    max_kkt = 0.0
    gaps = overlaps = unsolved = 0
    active_mismatch = 0
    solvers: dict[str, int] = {}
    worst_state = None
    infeasible = []
    for i, x in enumerate(X):
        sol = solver.solve(x)
        solvers[sol.solver] = solvers.get(sol.solver, 0) + 1
        r = regions[i]
        if sol.status != "solved":
            if sol.status == "infeasible":
                infeasible.append(i)
            else:
                unsolved += 1
            continue
        max_kkt = max(max_kkt, sol.kkt_residual)
        if r < 0:
            gaps += 1
            continue
        du = abs(Z[i, 0] - sol.z[0])
        dz = float(np.abs(Z[i, :nm] - sol.z[:nm]).max())
        if du > max_du:
            max_du, worst_state = float(du), x.tolist()
        max_dz = max(max_dz, dz)
        # Unambiguous active set: clear multipliers and clear slacks.
        slack = (problem.W + problem.S @ x) - problem.G @ sol.z
        lam = sol.multipliers
        clear = np.all((lam > CLEAR_MARGIN) | (slack > CLEAR_MARGIN))
        if clear and not np.array_equal(partition.active[r], lam > CLEAR_MARGIN):
            active_mismatch += 1
        if progress is not None and i % 200 == 0:
            progress(i, X.shape[0])
    deep = _membership_counts(partition, X, partition.tol)
    overlaps = int((deep > 1).sum())
    # Within tol of a region counts as in it (the partition's rule), so only an infeasible
    # state deeper inside a region than that is an error.
    infeasible_located = int((deep[infeasible] > 0).sum())
    ok = (max_du <= du_tol and gaps == 0 and overlaps == 0 and active_mismatch == 0
          and infeasible_located == 0 and unsolved == 0)
    return {
        "ok": bool(ok),
        "states": int(X.shape[0]),
        "chebyshev_centres": int(n_centres),
        "random_states": int(samples),
        "seed": int(seed),
        "max_du": max_du,
        "max_dz": max_dz,
        "du_tol": du_tol,
        "worst_state": worst_state,
        "gaps": int(gaps),
        "overlaps": int(overlaps),
        "active_set_mismatches": int(active_mismatch),
        "infeasible_but_located": int(infeasible_located),
        "reference_unsolved": int(unsolved),
        "reference_max_kkt_residual": max_kkt,
        "reference_solvers": solvers,
    }
