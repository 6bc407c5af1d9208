"""Step 5 (see :mod:`dipctl.mpqp`): the repair check after the walk: sampled parameters
that no region holds restart the walk from their optimal active set."""

from __future__ import annotations

import numpy as np

from dipctl.mpqp.partition import _time_check
from dipctl.mpqp.start import _initial_active_set
from dipctl.mpqp.walk import _explore


def _repair(nrm, tol, counter, limits, t0, state, fin, pool, repair_samples, seed):
    """Repair check: random parameters that no kept region contains get a QP solve, and the
    walk restarts from any optimal active set not seen yet (``state["repairs"]``)."""
    n = nrm.E.shape[1]
    rng = np.random.default_rng(seed)
    samples = rng.uniform(-1.0, 1.0, size=(repair_samples, n))
    check = _time_check(t0, limits[1], "while re-checking sampled parameters after the walk")
    for _ in range(10 if repair_samples else 0):
        miss = fin.uncovered(samples, tol)
        new_seeds = []
        for k in miss:
            check()
            if len(nrm.t) and np.any(nrm.T @ samples[k] > nrm.t):
                continue  # violates a parameter-only constraint: infeasible
            act, _ = _initial_active_set(nrm, counter, samples[k])
            if act is None:
                continue  # infeasible parameter: correctly outside every region
            if sum(1 << i for i in act) not in state["visited"]:
                new_seeds.append(act)
            else:
                state["unresolved"] += 1  # in a thin region (or on a dropped face)
        if not new_seeds:
            break
        state["repairs"] += len(new_seeds)
        _explore(nrm, tol, counter, limits, t0, new_seeds, state, fin, pool)
