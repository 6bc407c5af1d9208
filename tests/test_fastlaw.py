"""FastLaw (dipctl.fastlaw) gives the same u0 and region as Partition.evaluate / locate."""

from __future__ import annotations

import numpy as np
import pytest
from cases import random_partition

from dipctl.explicit import build_partition
from dipctl.fastlaw import FastLaw
from dipctl.scenario import load_scenario


@pytest.fixture(scope="module")
def study_partition(tmp_path_factory):
    sc = load_scenario("paper-case1")
    return build_partition(sc, cache_dir=tmp_path_factory.mktemp("cache")).partition



def states(p, n, seed=1, widen=1.1):
    """Random states in the box widened by 10 % (some outside the partition) plus region
    centres (on the region interiors) and box corners."""
    rng = np.random.default_rng(seed)
    mid, hw = 0.5 * (p.upper + p.lower), 0.5 * (p.upper - p.lower)
    X = mid + hw * rng.uniform(-widen, widen, (n, p.ntheta))
    return np.vstack([X, p.chebyshev_centre, p.lower, p.upper])


def check_same(p, law, X):
    ref_u = p.evaluate(X)[:, 0]
    ref_i = np.asarray(p.locate(X))
    idx, u = law.locate_u0_batch(X)
    np.testing.assert_array_equal(idx, ref_i)
    np.testing.assert_array_equal(np.isnan(u), np.isnan(ref_u))
    np.testing.assert_allclose(u, ref_u, rtol=0, atol=1e-9)
    single_u = np.array([law.u0(x) for x in X])
    single_i = np.array([law.locate(x) for x in X])
    np.testing.assert_array_equal(single_i, ref_i)
    np.testing.assert_allclose(single_u, ref_u, rtol=0, atol=1e-9)
    assert np.isnan(single_u[ref_i < 0]).all()


def test_study_partition_matches(study_partition):
    p = study_partition
    law = FastLaw.from_partition(p)
    assert not law.uses_tree
    check_same(p, law, states(p, 5000))


def test_study_partition_tree_path_matches(study_partition):
    # Force the k-d tree path on the small partition: same answers.
    p = study_partition
    law = FastLaw.from_partition(p, single_block_rows=0)
    assert law.uses_tree
    check_same(p, law, states(p, 3000))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_partitions_match(seed):
    p = random_partition(seed)
    assert p.n_regions > 5
    for law in (FastLaw.from_partition(p),
                FastLaw.from_partition(p, single_block_rows=0)):
        check_same(p, law, states(p, 3000, seed=seed))


def test_points_on_facets(study_partition):
    # Points projected from each region's Chebyshev centre onto each of its facets: most lie on
    # a facet shared with a neighbour (both contain them; the lowest index wins), some in the
    # tolerance band of a neighbour only (the region really containing them wins).
    p = study_partition
    law = FastLaw.from_partition(p)
    pts = []
    for i in range(p.n_regions):
        c = p.chebyshev_centre[i]
        for r in range(p.offsets[i], p.offsets[i + 1]):
            a = p.A[r]
            pts.append(c + (p.b[r] - a @ c) / (a @ a) * a)
    X = np.array(pts)
    shared = 0
    for x in X:
        inside = [j for j in range(p.n_regions)
                  if (p.b[p.offsets[j]:p.offsets[j + 1]]
                      - p.A[p.offsets[j]:p.offsets[j + 1]] @ x).min() >= -p.tol]
        shared += len(inside) > 1
    assert shared > 10
    check_same(p, law, X)


def test_empty_and_outside():
    p = random_partition(0)
    law = FastLaw.from_partition(p)
    far = np.full(p.ntheta, 10.0)
    assert np.isnan(law.u0(far)) and law.locate(far) == -1
    assert np.isnan(law.u0(np.full(p.ntheta, np.nan)))
    assert law.locate(np.full(p.ntheta, np.nan)) == -1
    bad = np.zeros((3, p.ntheta))
    bad[0, 0], bad[1, 1], bad[2, 2] = np.nan, np.inf, 1e300
    idx, u = law.locate_u0_batch(bad)
    np.testing.assert_array_equal(idx, -1)
    assert np.isnan(u).all()
    assert law.u0_batch(np.zeros((0, p.ntheta))).shape == (0,)
    with pytest.raises(ValueError):
        law.u0_batch(np.zeros((3, p.ntheta + 1)))


def test_two_stage_search_matches(study_partition, monkeypatch):
    # Big blocks search one state in two stages; force it on small partitions.
    from dipctl import fastlaw

    monkeypatch.setattr(fastlaw, "_TWO_STAGE_ROWS", 0)
    for p in (study_partition, random_partition(1)):
        law = FastLaw.from_partition(p)
        assert law._blocks[0].two_stage
        check_same(p, law, states(p, 2000))


def test_big_tree_falls_back_to_one_block(monkeypatch):
    # When the tree leaves' copies would be too big, one block is used; same answers.
    p = random_partition(2)
    law = FastLaw.from_partition(p, single_block_rows=0, max_tree_bytes=0)
    assert not law.uses_tree and law._blocks[0].exact is not None
    check_same(p, law, states(p, 2000))
