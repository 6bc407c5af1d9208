"""Problems shared by several test files (imported from the tests' own folder)."""

import numpy as np
import yaml

from dipctl import solve_mpqp
from dipctl.scenario import packaged_scenario_dir, read_yaml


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


def symmetric_partition(seed=3, nz=4, ntheta=3, m=8):
    """A random mpQP whose rows come in mirror pairs (G, W, S) and (-G, W, -S), c = 0, the box
    centred on 0: the engine stores half its regions as mirror images."""
    rng = np.random.default_rng(seed)
    R = rng.standard_normal((nz, nz))
    H = R @ R.T + nz * np.eye(nz)
    F = rng.standard_normal((nz, ntheta))
    G0, S0 = rng.standard_normal((m, nz)), rng.standard_normal((m, ntheta))
    W0 = rng.uniform(0.2, 1.0, m)
    G, W, S = np.vstack([G0, -G0]), np.concatenate([W0, W0]), np.vstack([S0, -S0])
    return solve_mpqp(H, F, G, W, S, -np.ones(ntheta), np.ones(ntheta), tol=1e-6)


def facet_points(p, push=0.0):
    """Each region's Chebyshev centre projected onto each of its facets (on a shared facet, or
    in the tolerance band of a neighbour), moved outwards by ``push`` (scaled units)."""
    pts = []
    for i in range(p.n_regions):
        c = p.chebyshev_centre[i]
        for r in range(p.offsets[i], p.offsets[i + 1]):
            a = p.A[r]
            pts.append(c + (p.b[r] - a @ c + push) / (a @ a) * a)
    return np.array(pts)


def scenario_data(base="paper-case1"):
    """A packaged scenario's YAML data, without its expectations (checks of the full-length
    run, not of the variants the tests make)."""
    data = read_yaml((packaged_scenario_dir() / f"{base}.yaml").read_text()).data
    data.pop("expectations", None)
    return data


def scenario_text(changes: dict, base="paper-case1") -> str:
    """YAML text of a packaged scenario with some keys changed (dotted paths)."""
    data = scenario_data(base)
    for path, value in changes.items():
        *parents, last = path.split(".")
        node = data
        for key in parents:
            node = node[key]
        node[last] = value
    return yaml.safe_dump(data, sort_keys=False)


def assert_same_partition(a, b):
    """Two partitions' arrays (``Partition.to_arrays``: regions, laws, active sets, the problem)
    equal bit for bit, the build statistics left out; returns how many arrays were compared."""
    da, db = a.to_arrays(), b.to_arrays()
    assert da.keys() == db.keys()
    keys = [k for k in da if not k.startswith("stats")]
    for key in keys:
        assert np.array_equal(np.asarray(da[key]), np.asarray(db[key])), key
    return len(keys)
