"""Problems shared by several test files (imported from the tests' own folder)."""

import numpy as np

from dipctl import solve_mpqp


def random_partition(seed, nz=4, ntheta=3, m=14):
    """A small random strictly convex mpQP (feasible at θ = 0; 100-200 regions), solved."""
    rng = np.random.default_rng(seed)
    R = rng.standard_normal((nz, nz))
    H = R @ R.T + nz * np.eye(nz)
    F = rng.standard_normal((nz, ntheta))
    G = rng.standard_normal((m, nz))
    W = rng.uniform(0.2, 1.0, m)
    S = rng.standard_normal((m, ntheta))
    return solve_mpqp(H, F, G, W, S, -np.ones(ntheta), np.ones(ntheta), tol=1e-6)
