"""A partition's check of itself, independent of the engine's normalisation: its law
certified as the QP's optimum (KKT, in the problem's own units) at sampled parameters, and
its coverage of the feasible ones."""

from __future__ import annotations

import time

import numpy as np

#: Relative tolerance of the KKT certificate of :func:`check_partition`.
CHECK_RTOL = 1e-8
#: A partition holding less than this share of the sampled feasible parameters warns.
COVERAGE_WARN = 0.99
#: Infeasible sampled parameters checked at most for a region that holds them (each costs a
#: product with every row: ~2 ms on the 1,677-region partition), and, on larger partitions,
#: as many as _INFEASIBLE_ROWS row products allow, but at least CHECK_INFEASIBLE_MIN: the
#: check runs after a build stopped at its time limit, and with all 250 it took 3 s more on
#: 8,231 regions and 8.6 s on 15,405 (both-constraints-case1 with a coverage target).
CHECK_INFEASIBLE = 250
CHECK_INFEASIBLE_MIN = 25
_INFEASIBLE_ROWS = 60_000_000
#: Partitions with at most this many (rows x samples) locate every sample at once.
_LOCATE_ALL_ENTRIES = 20_000_000
#: Chebyshev centres checked at most (chosen at random beyond that).
CHECK_CENTRES = 500


def _certify(part, regions, thetas, rtol):
    """Whether the law of region ``regions[k]`` at ``thetas[k]`` is a KKT point of the QP there,
    (q,) bool, in the problem's own units: every row met, stationarity over the region's
    active rows with non-negative multipliers, each to ``rtol`` relative to the terms' sizes.
    The multipliers are the least-squares ones (the pseudo-inverse of each point's active
    rows, all points with as many active rows at once); where one is negative (a degenerate
    vertex, where the least-norm multipliers may be negative) a non-negative least-squares fit
    decides instead, so any valid choice certifies. Independent of the engine's normalisation,
    so it catches what ill-conditioning breaks. Shapes: regions (q,) int, thetas (q, ntheta)."""
    Th = thetas.T  # (ntheta, q)
    # (all points at once: one region at a time cost ~100 µs of numpy calls a region, most of
    # a small build's check)
    Z = np.einsum("kij,kj->ik", part.law_F[regions], thetas) + part.law_g[regions].T  # (nz, q)
    ok = np.all(np.isfinite(Z), axis=0)
    G, H = part.G, part.H
    rhs = part.W[:, None] + part.S @ Th
    # A row's natural size: |G_i|₁ |z|∞ (not |G_i| |z| term by term, which is ~0 for a row
    # like eps >= 0 at eps = 0 and would turn a rounding of 1e-17 into a violation).
    with np.errstate(invalid="ignore"):
        zmax = np.maximum(1.0, np.abs(Z).max(axis=0, initial=0.0))
        scale = (np.abs(G).sum(axis=1)[:, None] * zmax[None, :] + np.abs(part.W)[:, None]
                 + np.abs(part.S) @ np.abs(Th) + 1e-300)
        ok &= np.max((G @ Z - rhs) / scale, axis=0, initial=-np.inf) <= rtol
    grad = H @ Z + part.F @ Th + part.c[:, None]  # (nz, q)
    gscale = np.abs(H) @ np.abs(Z) + np.abs(part.F) @ np.abs(Th) + np.abs(part.c)[:, None]
    resid = grad.copy()
    # The pseudo-inverse of each region's active rows once, for all of its points.
    uniq, which = np.unique(regions, return_inverse=True)
    n_act = part.active[uniq].sum(axis=1)
    for na in np.unique(n_act[n_act > 0]):
        these = np.flatnonzero(n_act == na)  # (positions in uniq)
        at = np.flatnonzero(np.isin(which, these))  # (their points)
        rows = np.nonzero(part.active[uniq[these]])[1].reshape(len(these), na)  # (in order)
        Gr = np.swapaxes(G[rows], 1, 2)  # (regions, nz, na)
        # (numpy's lstsq cut-off, eps x the larger dimension, as the region-by-region check had)
        P = np.linalg.pinv(Gr, rcond=np.finfo(float).eps * max(Gr.shape[1:]))
        pos = np.searchsorted(these, which[at])
        Ga = Gr[pos]  # (k, nz, na): each point's active rows
        g = np.where(np.isfinite(grad[:, at]), grad[:, at], 0.0).T[:, :, None]  # (k, nz, 1)
        lam = -(P[pos] @ g)[:, :, 0]  # (k, na)
        neg = np.flatnonzero(ok[at] & np.any(lam < 0.0, axis=1))
        if len(neg):
            from scipy.optimize import nnls

            for j in neg:
                lam[j] = nnls(Ga[j], -grad[:, at[j]])[0]
        resid[:, at] += (Ga @ lam[:, :, None])[:, :, 0].T
        gscale[:, at] += (np.abs(Ga) @ np.abs(lam)[:, :, None])[:, :, 0].T
    with np.errstate(invalid="ignore"):
        ok &= np.all(np.abs(resid) <= rtol * np.maximum(gscale, 1e-300), axis=0)
    return ok


def _feasible(part, theta) -> bool:
    """Whether some z meets every row at θ: the least-distance problem min ½|z|² over the
    rows scaled to unit norm (daqp; ~50 µs, and independent of H, so of its conditioning),
    and an LP through HiGHS where daqp cannot tell."""
    import daqp

    m, nz = part.G.shape
    rhs = part.W + part.S @ theta
    norm = np.linalg.norm(part.G, axis=1)
    zero = norm <= 1e-12 * max(1.0, norm.max(initial=0.0))
    if np.any(rhs[zero] < -1e-9 * (1.0 + np.abs(rhs).max(initial=0.0))):
        return False
    if zero.all():
        return True
    Gq = np.ascontiguousarray(part.G[~zero] / norm[~zero, None])
    bq = rhs[~zero] / norm[~zero]
    _, _, flag, _ = daqp.solve(np.eye(nz), np.zeros(nz), Gq, bq, np.full(len(bq), -1e30),
                               np.zeros(len(bq), dtype=np.int32))
    if flag in (1, -1):
        return flag == 1
    from scipy.optimize import linprog

    res = linprog(np.r_[np.zeros(nz), 1.0], A_ub=np.hstack([Gq, -np.ones((len(bq), 1))]),
                  b_ub=bq, bounds=[(None, None)] * (nz + 1), method="highs")
    if res.status != 0:
        return res.status == 3  # unbounded below: feasible with room
    return bool(res.x[-1] <= 1e-9 * (1.0 + np.abs(bq).max()))


def _locate_one(part, x) -> int:
    """The region holding x by :func:`dipctl.regions.locate_all` (every row at once, ~2 ms on
    185,000 rows; the k-d tree of Partition.locate costs ~10 ms a point on sliver partitions)."""
    from dipctl.regions import locate_all

    with np.errstate(invalid="ignore", over="ignore"):
        return int(locate_all(part.A, part.b, part.offsets, x[None])[0])


def _locate_by_active_set(part, U, feasible):
    """Regions (or -1) of the parameters ``U`` (k, ntheta) on a large partition, each from its
    QP's active set (a dictionary look-up, then the region's rows checked strictly); only those
    it does not settle go through every row (~2 ms a point on 185,000 rows; the k-d tree of
    Partition.locate costs ~10 ms a point on sliver partitions, the look-up ~0.1 ms). Sets
    ``feasible`` (k,) where the QP is feasible; of the infeasible ones only the first
    ``CHECK_INFEASIBLE`` (fewer on partitions of more than 240,000 rows, see
    ``CHECK_INFEASIBLE_MIN``) are located (each costs a product with every row)."""
    from dipctl.qp import QPSolver
    from dipctl.regions import LOCATE_EPS

    idx = np.full(len(U), -1, dtype=np.int64)
    by_active = {row.tobytes(): i for i, row in enumerate(part.active)}
    solver = QPSolver(part.H, part.F, part.c, part.G, part.W, part.S, backend="daqp")
    infeasible_checked = 0
    infeasible_max = max(CHECK_INFEASIBLE_MIN,
                         min(CHECK_INFEASIBLE, _INFEASIBLE_ROWS // max(1, len(part.b))))
    for k, x in enumerate(U):
        if not _feasible(part, x):
            if infeasible_checked < infeasible_max:
                idx[k] = _locate_one(part, x)
                infeasible_checked += 1
            continue
        feasible[k] = True
        sol = solver.solve(x)
        r = (by_active.get((sol.multipliers > 0).tobytes(), -1)
             if sol.status == "solved" else -1)
        a, e = (part.offsets[r], part.offsets[r + 1]) if r >= 0 else (0, 0)
        if r >= 0 and np.min(part.b[a:e] - part.A[a:e] @ x) >= -LOCATE_EPS:
            idx[k] = r
        else:
            idx[k] = _locate_one(part, x)
    return idx


def check_partition(part, samples: int = 1000, seed: int = 0, rtol: float = CHECK_RTOL) -> dict:
    """A partition's check of itself: its law certified as the QP's optimum (KKT, in the
    problem's own units: :func:`_certify`) at up to ``CHECK_CENTRES`` Chebyshev centres and at
    ``samples`` uniform parameters of the box (seeded), of which those where the QP is
    infeasible must lie in no region (on a large partition only the first
    ``CHECK_INFEASIBLE`` are located); and its coverage: the share of the
    uniform parameters where the QP is feasible (:func:`_feasible`) that some region holds.

    Also counts ``check_duplicates``: regions whose active set an earlier region already has
    (the engine keeps one region per active set, so any is a bug; cheap, exact).

    Returns ``check_points``, ``check_failed`` (points where the law is not certified),
    ``check_worst`` (one such point, or None), ``coverage`` (None without feasible samples),
    ``coverage_samples``, ``check_seconds``."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    n_cent = min(part.n_regions, CHECK_CENTRES)
    which = (np.arange(part.n_regions) if part.n_regions <= CHECK_CENTRES
             else np.sort(rng.choice(part.n_regions, CHECK_CENTRES, replace=False)))
    centres = part.chebyshev_centre.reshape(-1, part.ntheta)[which]
    U = rng.uniform(part.lower, part.upper, size=(samples, part.ntheta))
    X = np.vstack([centres, U])
    # A centre's region is its own. On a small partition every uniform parameter is located
    # at once (one product with every row); on a large one from its QP's active set
    # (_locate_by_active_set).
    idx = np.full(len(X), -1, dtype=np.int64)
    idx[:n_cent] = which
    feasible = np.zeros(samples, dtype=bool)
    small = len(part.b) * samples <= _LOCATE_ALL_ENTRIES
    if part.n_regions and small:
        from dipctl.regions import locate_all

        with np.errstate(invalid="ignore", over="ignore"):
            idx[n_cent:] = locate_all(part.A, part.b, part.offsets, U)
    elif part.n_regions:
        idx[n_cent:] = _locate_by_active_set(part, U, feasible)
    ok = np.zeros(len(X), dtype=bool)
    held = np.flatnonzero(idx >= 0)
    ok[held] = _certify(part, idx[held], X[held], rtol)
    in_u = idx[n_cent:] >= 0
    if small:
        # A certified law meets every row, so its parameter is feasible; the QP decides the
        # others (an infeasible one that a region holds fails its certificate above).
        feasible |= in_u & ok[n_cent:]
        for k in np.flatnonzero(~feasible):
            feasible[k] = _feasible(part, U[k])
    failed = np.flatnonzero((idx >= 0) & ~ok)
    in_u &= feasible
    feasible = int(feasible.sum())
    return {
        "check_points": int(len(X)),
        "check_failed": len(failed),
        "check_duplicates": int(part.n_regions - len({row.tobytes() for row in part.active})),
        "check_worst": None if not len(failed) else X[failed[0]].tolist(),
        "coverage": (float(in_u.sum()) / feasible) if feasible else None,
        "coverage_samples": int(samples),
        "check_seconds": time.perf_counter() - t0,
    }
