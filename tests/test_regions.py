"""The oblique search tree (dipctl.regions.HyperplaneTree).

A tree may let too many regions survive for a state (they are checked exactly) but never too
few: every region within tol of a state must survive its leaf's filters. These tests check
that directly, at states where a wrong tree would fail first (on split hyperplanes and filter
breakpoints, on shared facets, just outside facets, in gaps, outside the box), and check that
the check catches a tree that drops a region.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from cases import facet_points, random_partition
from scipy.optimize import linprog

from dipctl.regions import HyperplaneTree, locate_all


@pytest.fixture(scope="module")
def parts():
    return {seed: random_partition(seed) for seed in (0, 1)}


def build(p, **kw):
    return HyperplaneTree.build(p.A, p.b, p.offsets, p.lower, p.upper, p.chebyshev_centre,
                                p.tol, **kw)


def worst_slack(p, X):
    """min(b - A θ) of every region at every state: (n, n_regions)."""
    slack = p.b[:, None] - p.A @ X.T
    return np.minimum.reduceat(slack, p.offsets[:-1], axis=0).T


def missing(tree, p, X):
    """(state, region) pairs where the region is within tol of the state but did not
    survive the state's leaf filters (must be empty)."""
    point, region = tree.candidates(X @ tree.directions.T)
    survived = np.zeros((len(X), p.n_regions), dtype=bool)
    survived[point, region] = True
    return np.argwhere((worst_slack(p, X) >= -p.tol) & ~survived)


def split_points(tree, p, n, seed):
    """Random states moved onto split hyperplanes and filter breakpoints: the states whose
    y equals a split value or a breakpoint exactly (up to rounding)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(p.lower, p.upper, (n, p.ntheta))
    D = tree.directions
    planes = [(int(d), float(v)) for d, v in zip(tree.split_dim, tree.split_val, strict=True)
              if d >= 0]
    for li in range(tree.filter_dims.shape[0]):
        for slot, d in enumerate(tree.filter_dims[li]):
            if d < 0:
                break
            f = li * tree.n_filter + slot
            pts = tree.filter_points[tree.filter_start[f] : tree.filter_start[f + 1]]
            planes += [(int(d), float(v)) for v in rng.choice(pts, min(3, len(pts)))]
    pick = rng.integers(len(planes), size=n)
    for x, q in zip(X, pick, strict=True):
        d, v = planes[q]
        x += (v - D[d] @ x) / (D[d] @ D[d]) * D[d]
    return X


def probe(tree, p, seed=0):
    """States where a wrong tree fails first: random (box widened by 10 %), centres, facets,
    just outside facets (within tol: the nearest-region rule; beyond: none), splits."""
    rng = np.random.default_rng(seed)
    mid, hw = 0.5 * (p.upper + p.lower), 0.5 * (p.upper - p.lower)
    return np.vstack([mid + hw * rng.uniform(-1.1, 1.1, (1500, p.ntheta)), p.chebyshev_centre,
                      facet_points(p), facet_points(p, 0.5 * p.tol), facet_points(p, 3 * p.tol),
                      split_points(tree, p, 1500, seed)])


CONFIGS = {
    "default": {},
    "deep": {"leaf_size": 4},
    "one leaf": {"leaf_size": 10**6},
    "one filter": {"n_filter": 1, "leaf_size": 16},
    "coarse segments": {"max_segments": 4},
    "axes only": {"n_normals": 0, "leaf_size": 8},
}


@pytest.mark.parametrize("config", list(CONFIGS))
def test_no_region_within_tol_is_dropped(parts, config):
    for p in parts.values():
        tree = build(p, **CONFIGS[config])
        X = probe(tree, p)
        assert len(missing(tree, p, X)) == 0
        np.testing.assert_array_equal(tree.locate(p.A, p.b, p.offsets, X, p.tol),
                                      locate_all(p.A, p.b, p.offsets, X, p.tol))


def test_the_check_catches_a_dropped_region(parts):
    # A tree that forgets a region in one leaf (here: a region listed in several leaves, as
    # one straddling a split is) loses the states of that region in that leaf.
    p = parts[0]
    tree = build(p, leaf_size=8)
    leaves = np.flatnonzero(tree.split_dim < 0)
    lists = {int(n): tree.items[tree.leaf_start[n] : tree.leaf_stop[n]].tolist() for n in leaves}
    X = probe(tree, p)
    node = tree.walk(X @ tree.directions.T)
    holder = locate_all(p.A, p.b, p.offsets, X, p.tol)
    count = np.bincount(tree.items, minlength=p.n_regions)
    # a region listed in at least two leaves, holding states in one of them
    r, leaf = next((r, n) for r, n in zip(holder, node, strict=True)
                   if r >= 0 and count[r] >= 2 and r in lists[int(n)])
    li, pos = int(tree.leaf_index[leaf]), lists[int(leaf)].index(int(r))
    masks = tree.masks.copy()
    W = int(tree.filter_words[li])
    for slot in range(tree.n_filter):
        f = li * tree.n_filter + slot
        block = masks[tree.mask_start[f] : tree.mask_start[f + 1]].reshape(-1, W)
        block[:, pos // 64] &= ~np.uint64(1 << (pos % 64))
    broken = dataclasses.replace(tree, masks=masks)
    assert len(missing(tree, p, X)) == 0
    lost = missing(broken, p, X)
    assert len(lost) > 0 and set(lost[:, 1]) == {r}
    assert (broken.locate(p.A, p.b, p.offsets, X, p.tol) != holder).any()


def test_intervals_bound_the_widened_regions(parts):
    # lo <= min D θ and max D θ <= hi over {A θ <= b + tol}, by an independent LP (HiGHS), and
    # the bounds are tight (certified from the extreme vertex, not the box).
    p = parts[1]
    tree = build(p)
    rng = np.random.default_rng(0)
    gaps = []
    for r in rng.choice(p.n_regions, 12, replace=False):
        a, e = p.offsets[r], p.offsets[r + 1]
        for d in range(len(tree.directions)):
            for sign in (1.0, -1.0):
                res = linprog(-sign * tree.directions[d], A_ub=p.A[a:e], b_ub=p.b[a:e] + p.tol,
                              bounds=list(zip(p.lower - 1, p.upper + 1, strict=True)),
                              method="highs")
                assert res.status == 0
                top = -res.fun
                bound = tree.hi[r, d] if sign > 0 else -tree.lo[r, d]
                assert top <= bound + 1e-9
                gaps.append(bound - top)
    assert np.median(gaps) < 1e-8


def test_nonfinite_and_far_states(parts):
    p = parts[0]
    tree = build(p, leaf_size=8)
    X = np.zeros((4, p.ntheta))
    X[0, 0], X[1, 1], X[2, 2], X[3] = np.nan, np.inf, 1e300, -1e300
    np.testing.assert_array_equal(tree.locate(p.A, p.b, p.offsets, X, p.tol), -1)
