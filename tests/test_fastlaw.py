"""FastLaw (dipctl.fastlaw) gives the same u0 and region as Partition.evaluate / locate.

Both searches (region by region for small partitions, the oblique tree for large ones; forced
on small partitions here), one state and batches (serial and on several threads), at states
where a wrong search fails first: on shared facets (the lowest index wins), just outside
facets (the nearest region within tol), on the tree's split hyperplanes, in gaps, outside the
box, non-finite.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from cases import facet_points, random_partition

from dipctl import fastlaw
from dipctl.explicit import build_partition
from dipctl.fastlaw import FastLaw
from dipctl.regions import LOCATE_EPS
from dipctl.scenario import load_scenario


@pytest.fixture(scope="module")
def study_partition(tmp_path_factory):
    sc = load_scenario("paper-case1")
    return build_partition(sc, cache_dir=tmp_path_factory.mktemp("cache")).partition


@pytest.fixture(scope="module")
def random_parts():
    return {seed: random_partition(seed) for seed in (0, 1, 2)}


def states(p, n, seed=1, widen=1.1):
    """Random states in the box widened by 10 % (some outside the partition) plus region
    centres (on the region interiors) and box corners."""
    rng = np.random.default_rng(seed)
    mid, hw = 0.5 * (p.upper + p.lower), 0.5 * (p.upper - p.lower)
    X = mid + hw * rng.uniform(-widen, widen, (n, p.ntheta))
    return np.vstack([X, p.chebyshev_centre, p.lower, p.upper])


def split_points(law, p, n, seed=0):
    """Random states moved onto the tree's split hyperplanes (y == split value)."""
    tree = law._tree
    rng = np.random.default_rng(seed)
    X = rng.uniform(p.lower, p.upper, (n, p.ntheta))
    inner = np.flatnonzero(tree.split_dim >= 0)
    for x, node in zip(X, rng.choice(inner, n), strict=True):
        d = tree.directions[tree.split_dim[node]]
        x += (tree.split_val[node] - d @ x) / (d @ d) * d
    return X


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
    # Force the tree path on the small partition: same answers.
    p = study_partition
    for options in ({}, {"leaf_size": 2}):
        law = FastLaw.from_partition(p, max_sequential=0, tree_options=options)
        assert law.uses_tree
        check_same(p, law, states(p, 2000))


# (partition seed, tree options): the default tree, a deep one, one leaf (masks of several
# words), one filter per leaf (many survivors).
TREES = [(0, None), (0, {"leaf_size": 4}), (1, {"leaf_size": 10**6}),
         (1, {"n_filter": 1, "leaf_size": 16}), (2, None)]


@pytest.mark.parametrize(("seed", "options"), TREES)
def test_random_partitions_match(random_parts, seed, options):
    p = random_parts[seed]
    assert p.n_regions > 100
    law = FastLaw.from_partition(p, max_sequential=0, tree_options=options)
    assert law.uses_tree
    check_same(p, law, states(p, 1500, seed=seed))


def test_points_on_facets(study_partition, random_parts):
    # Points on facets: most lie on a facet shared with a neighbour (both contain them; the
    # lowest index wins), some in the tolerance band of a neighbour only (the region really
    # containing them wins).
    p = study_partition
    X = facet_points(p)
    shared = (np.minimum.reduceat(p.b[:, None] - p.A @ X.T, p.offsets[:-1], axis=0)
              >= -LOCATE_EPS).sum(axis=0) > 1
    assert shared.sum() > 10
    for law in (FastLaw.from_partition(p), FastLaw.from_partition(p, max_sequential=0)):
        check_same(p, law, X)
    q = random_parts[1]
    check_same(q, FastLaw.from_partition(q, tree_options={"leaf_size": 4}), facet_points(q))


@pytest.mark.parametrize("push", [0.5, 3.0])
def test_points_just_outside_facets(study_partition, random_parts, push):
    # Half an eps beyond a facet without a neighbour (a box face, a gap) only the nearest-region
    # rule holds the state; three eps beyond, nothing does.
    for p in (study_partition, random_parts[0]):
        X = facet_points(p, push * LOCATE_EPS)
        if push < 1:  # (some projections fall beyond the facet's own edges)
            assert (np.asarray(p.locate(X)) >= 0).mean() > 0.8
        for law in (FastLaw.from_partition(p), FastLaw.from_partition(p, max_sequential=0)):
            check_same(p, law, X)


def test_the_thinness_tolerance_accepts_no_state(study_partition, random_parts):
    # Half the build's tol beyond a facet without a neighbour (the old tolerance band): the
    # state is in no region (the fallback answers there), in every locator.
    for p in (study_partition, random_parts[0]):
        X = facet_points(p, 0.5 * max(p.tol, 1e-6))
        worst = np.minimum.reduceat(p.b[:, None] - p.A @ X.T, p.offsets[:-1], axis=0).max(axis=0)
        beyond = worst < -2 * LOCATE_EPS
        assert beyond.sum() > 10
        assert (np.asarray(p.locate(X[beyond])) == -1).all()
        for law in (FastLaw.from_partition(p), FastLaw.from_partition(p, max_sequential=0)):
            assert (law.locate_batch(X[beyond]) == -1).all()
            assert np.isnan(law.u0_batch(X[beyond])).all()


def test_points_on_tree_splits(random_parts):
    p = random_parts[2]
    law = FastLaw.from_partition(p, tree_options={"leaf_size": 4})
    check_same(p, law, split_points(law, p, 2000))


def test_empty_and_outside(random_parts):
    p = random_parts[0]
    for law in (FastLaw.from_partition(p), FastLaw.from_partition(p, max_sequential=10**9)):
        far = np.full(p.ntheta, 10.0)
        assert np.isnan(law.u0(far)) and law.locate(far) == -1
        assert np.isnan(law.u0(np.full(p.ntheta, np.nan)))
        with np.errstate(invalid="ignore"):  # (inf * 0 in the products)
            assert np.isnan(law.u0(np.full(p.ntheta, np.inf)))
        assert law.locate(np.full(p.ntheta, np.nan)) == -1
        bad = np.zeros((5, p.ntheta))
        bad[0, 0], bad[1, 1], bad[2, 2], bad[3, 0], bad[4] = np.nan, np.inf, 1e300, -np.inf, 1e30
        idx, u = law.locate_u0_batch(bad)
        np.testing.assert_array_equal(idx, -1)
        assert np.isnan(u).all()
        # Finite but so large that the rows' products overflow (inf - inf: NaN slacks).
        big = np.finfo(float).max * np.array(
            [np.resize([1.0, -1.0], p.ntheta), np.resize([-1.0, 1.0], p.ntheta),
             np.resize([1.0, 1.0, -1.0], p.ntheta), np.full(p.ntheta, 0.9)])
        with np.errstate(all="ignore"):
            idx, u = law.locate_u0_batch(big)
            np.testing.assert_array_equal(idx, -1)
            assert [law.locate(x) for x in big] == [-1] * len(big)
            assert all(law.nearest(x) >= 0 for x in big)
        assert law.u0_batch(np.zeros((0, p.ntheta))).shape == (0,)
        with pytest.raises(ValueError):
            law.u0_batch(np.zeros((3, p.ntheta + 1)))


def test_batches_serial_and_threaded(study_partition, random_parts, monkeypatch):
    # Short batches run on one thread, long ones in chunks on numba's threads; chunks of a few
    # states (and a threshold of 1) change nothing.
    for p in (study_partition, random_parts[1]):
        law = FastLaw.from_partition(p)
        X = states(p, 700)
        ref = np.asarray(p.locate(X))
        np.testing.assert_array_equal(law.locate_batch(X), ref)
        monkeypatch.setattr(fastlaw, "_PARALLEL_STATES", 1)
        monkeypatch.setattr(fastlaw, "_CHUNK", 7)
        np.testing.assert_array_equal(law.locate_batch(X), ref)
        monkeypatch.undo()


def test_rows_are_ordered_and_box_faces_last(random_parts, study_partition):
    # The packed rows are each region's own rows, permuted (the search reads them in this
    # order), with the box faces after `core`; the box faces hold at every state of the box.
    for p in (study_partition, random_parts[0]):
        face = fastlaw._face_rows(p)
        assert face.any() and not face.all()
        X = np.random.default_rng(0).uniform(p.lower, p.upper, (2000, p.ntheta))
        assert (X @ p.A[face].T <= p.b[face] + 1e-12).all()
        for r in range(p.n_regions):
            rows, m = fastlaw._row_order(p, r, face)
            a, e = p.offsets[r], p.offsets[r + 1]
            np.testing.assert_array_equal(np.sort(rows), np.arange(a, e))
            assert not face[rows[:m]].any() and face[rows[m:]].all()


def test_overlapping_regions_keep_the_lowest_index(study_partition, random_parts):
    # Widen a low region into a higher neighbour (0.01 beyond their shared facet): the states
    # in the overlap belong to the low region. The searches that settle a state at the first
    # region it is deep inside must not use the higher one there (its certificate fails).
    for p, kw in ((study_partition, {}), (random_parts[2], {"tree_options": {"leaf_size": 8}})):
        X0 = facet_points(p)
        holders = np.asarray(p.locate(X0))
        row_region = np.repeat(np.arange(p.n_regions), np.diff(p.offsets))
        # facet points of low regions on a facet shared with a higher region
        rng = np.random.default_rng(0)
        for r in rng.permutation(len(X0)):
            x = X0[r] + 0.005 * p.A[r] / (p.A[r] @ p.A[r])  # into the neighbour
            other = p.locate(x)
            if other > row_region[r] and holders[r] == row_region[r]:
                break
        b = p.b.copy()
        b[r] += 0.01  # region row_region[r] now reaches 0.01 into `other`
        q = dataclasses.replace(p, b=b, _cache={})
        X = x + 0.002 * np.random.default_rng(1).standard_normal((200, p.ntheta)) * (
            0.5 * (p.upper - p.lower))
        X = np.vstack([X, x])
        ref = np.asarray(q.locate(X))
        assert (ref == row_region[r]).sum() > 20  # the overlap is really there
        law = FastLaw.from_partition(q, **kw)
        check_same(q, law, X)
        check_same(q, law, states(q, 300))


def test_closed_loop_paths_match(random_parts):
    # States along straight paths in small steps (as a closed loop moves), one call each:
    # every answer is Partition.locate's / evaluate's, also where the path crosses facets.
    p = random_parts[0]
    law = FastLaw.from_partition(p, max_sequential=0)
    assert law.uses_tree
    rng = np.random.default_rng(3)
    starts = rng.uniform(p.lower, p.upper, (6, p.ntheta))
    ends = rng.uniform(p.lower, p.upper, (6, p.ntheta))
    s = np.linspace(0.0, 1.0, 400)[:, None]
    X = np.vstack([a + s * (b - a) for a, b in zip(starts, ends, strict=True)])
    ref_i = np.asarray(p.locate(X))
    ref_u = p.evaluate(X)[:, 0]
    got_u = np.array([law.u0(x) for x in X])
    np.testing.assert_array_equal(np.isnan(got_u), np.isnan(ref_u))
    np.testing.assert_allclose(got_u, ref_u, rtol=0, atol=1e-9)
    assert (ref_i >= 0).mean() > 0.5
    np.testing.assert_array_equal([law.locate(x) for x in X], ref_i)


def test_nearest_region_anywhere(study_partition, random_parts):
    # FastLaw.nearest (the `nearest` fallback) is the argmax over all regions of the smallest
    # slack, inside the box, far outside it and on facets.
    for p in (study_partition, random_parts[2]):
        law = FastLaw.from_partition(p)
        X = np.vstack([states(p, 1000, seed=7, widen=2.0), facet_points(p)[:300]])
        worst = np.minimum.reduceat(p.b[:, None] - p.A @ X.T, p.offsets[:-1], axis=0)
        ref = np.argmax(worst, axis=0)
        got = np.array([law.nearest(x) for x in X])
        # (the same up to ties broken by rounding, on shared facets: then both are as near)
        diff = got != ref
        np.testing.assert_allclose(worst[got, np.arange(len(X))][diff],
                                   worst[ref, np.arange(len(X))][diff], rtol=0, atol=1e-12)
        assert diff[:1000].mean() < 0.01
        with pytest.raises(ValueError):
            law.nearest(np.full(p.ntheta, np.nan))


def test_one_law_from_several_threads(random_parts):
    # No state between calls: threads sharing one FastLaw get the same answers as one thread.
    from concurrent.futures import ThreadPoolExecutor

    p = random_parts[1]
    law = FastLaw.from_partition(p)
    X = states(p, 2000, seed=9)
    ref = np.array([law.u0(x) for x in X])
    chunks = np.array_split(np.arange(len(X)), 8)
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda ix: [law.u0(X[i]) for i in ix], chunks))
        batches = list(pool.map(lambda ix: law.u0_batch(X[ix]), chunks))
    np.testing.assert_array_equal(np.concatenate(got), ref)
    np.testing.assert_array_equal(np.concatenate(batches), ref)


def test_overflowing_products_count_as_violated():
    # A finite state so large that a row's products overflow to inf - inf (a NaN slack) is not
    # inside the region (a NaN passed a "slack < 0" test): one triangle in the box, and a
    # state at the largest double in every component. (Found in review.)
    from dipctl.mpqp import Partition

    hw = np.array([0.5, 0.5])
    unit = np.array([[0.8, -0.6], [-0.6, 0.8], [-0.5**0.5, -0.5**0.5]])
    z = np.zeros
    p = Partition(n_regions=1, nz=1, ntheta=2, lower=-hw, upper=hw, tol=1e-6, A=unit / hw,
                  b=np.full(3, 0.1), offsets=np.array([0, 3]), law_F=np.ones((1, 1, 2)),
                  law_g=z((1, 1)), active=z((1, 1), bool), chebyshev_centre=z((1, 2)),
                  chebyshev_radius=np.full(1, 0.05), bbox=np.array([[-hw, hw]]), stats={},
                  H=np.eye(1), F=z((1, 2)), G=z((1, 1)), W=z(1), S=z((1, 2)), c=z(1))
    law = FastLaw.from_partition(p)
    x = np.full(2, np.finfo(float).max)
    with np.errstate(all="ignore"):
        assert law.locate(x) == -1 and np.isnan(law.u0(x))
        assert law.locate_batch(x[None])[0] == -1
        assert law.nearest(x) == 0
    assert law.locate(np.zeros(2)) == 0


# -- the tree kept beside the cache entry -----------------------------------------------------


def _entry_of(part, folder):
    """A cache entry holding ``part`` (its file path) and a BuildResult over it."""
    from dipctl import cache
    from dipctl.explicit import BuildResult
    from dipctl.mpqp import Partition

    key = cache.cache_key({"H": part.H}, {"seed": float(part.n_regions)})
    entry = cache.get_or_build(folder, key, lambda: (part.to_arrays(), {"H": part.H}, {}))
    loaded = Partition.from_arrays(entry.arrays)
    return entry.path, BuildResult(partition=loaded, problem=None, key=key, path=entry.path,
                                   cache_hit=True, load_seconds=0.0, provenance={})


def test_a_stored_tree_comes_back_whole_and_searches_alike(random_parts, tmp_path,
                                                           monkeypatch):
    from dipctl import cache
    from dipctl.explicit import ExplicitLaw

    part = random_parts[0]
    assert part.n_regions > fastlaw._MAX_SEQUENTIAL  # (the tree is used)
    path, first = _entry_of(part, tmp_path)
    fast = ExplicitLaw(partition=first.partition, problem=None, build=first).fast
    assert fast.uses_tree and cache.derived_path(path, "tree").exists()
    built = fastlaw.partition_tree(first.partition)
    # A fresh process would load the partition again: its tree now comes from the file.
    _, again = _entry_of(part, tmp_path)
    monkeypatch.setattr(fastlaw._regions.HyperplaneTree, "build", None)  # (a build would fail)
    fast2 = ExplicitLaw(partition=again.partition, problem=None, build=again).fast
    stored = fastlaw.partition_tree(again.partition)
    assert stored is not built
    for name in fastlaw._regions._TREE_ARRAYS:
        np.testing.assert_array_equal(getattr(stored, name), getattr(built, name))
    np.testing.assert_array_equal(fastlaw.row_orders(again.partition),
                                  fastlaw.row_orders(first.partition))
    for name in ("F", "I", "U", "H"):  # (what the compiled search reads: the same)
        np.testing.assert_array_equal(getattr(fast2._packed, name), getattr(fast._packed, name))
    X = states(part, 5000)
    np.testing.assert_array_equal(fast2.locate_batch(X), fast.locate_batch(X))
    np.testing.assert_array_equal(fast2.u0_batch(X), fast.u0_batch(X))


def test_a_stored_tree_is_used_only_for_its_own_partition(random_parts, tmp_path):
    from dipctl import cache
    from dipctl.mpqp import Partition

    part = random_parts[1]
    path, res = _entry_of(part, tmp_path)
    assert fastlaw.store_tree(res.partition, path)
    fresh = lambda: Partition.from_arrays(cache.load_entry(path).arrays)  # noqa: E731
    assert fastlaw.load_tree(fresh(), path)
    other = fresh()
    other.b[0] += 1e-9  # (one number of the rows the tree is built from)
    assert not fastlaw.load_tree(other, path)
    tree_file = cache.derived_path(path, "tree")
    tree_file.write_bytes(b"not an HDF5 file")
    assert not fastlaw.load_tree(fresh(), path)
    assert fastlaw.store_tree(res.partition, path) and fastlaw.load_tree(fresh(), path)
    # cache info shows the tree file's size; only the entry is listed; clearing the entry
    # removes its tree too.
    from typer.testing import CliRunner

    from dipctl.cli import app

    info = CliRunner().invoke(app, ["cache", "info", path.stem, "--cache-dir", str(tmp_path),
                                    "--json"])
    assert json.loads(info.stdout)["tree_file_bytes"] == tree_file.stat().st_size > 0
    assert [e["key"] for e in cache.list_entries(tmp_path)] == [path.stem]
    assert cache.find_entry(tmp_path, path.stem[:6]) == path
    assert cache.clear(tmp_path, [path.stem]) == 2 and not tree_file.exists()


def _tree_arrays(random_parts):
    return fastlaw.partition_tree(random_parts[2]).to_arrays()


@pytest.mark.parametrize("doctor, reason", [
    (lambda a: a.update(items=a["items"] + 10**6), "items out of range"),
    (lambda a: a["left"].__setitem__(0, 0), "left not a later node"),
    (lambda a: a["right"].__setitem__(0, 10**6), "right not a later node"),
    (lambda a: a["split_dim"].__setitem__(0, 99), "split_dim out of range"),
    (lambda a: a["items"].__setitem__(slice(0, 2), a["items"][[1, 0]]), "does not rise"),
    (lambda a: a.update(masks=a["masks"][:-1]), "mask_start"),
    (lambda a: a.update(filter_words=np.zeros_like(a["filter_words"])), "filter_words"),
    (lambda a: a.update(filter_words=a["filter_words"] + 10**9), "filter_words"),
    (lambda a: a["filter_dims"].__setitem__((0, 0), 99), "filter_dims out of range"),
    (lambda a: a["directions"].__setitem__((0, 0), np.nan), "NaN"),
    (lambda a: a.update(items=a["items"].astype(float)), "dtype"),
    (lambda a: a.pop("masks"), "missing"),
    (lambda a: a["leaf_stop"].__setitem__(-1, 10**9), "a leaf's list out of range"),
    (lambda a: a["leaf_index"].__setitem__(-1, 0), "leaf_index"),
])
def test_a_stored_tree_that_could_misdirect_the_search_is_refused(random_parts, doctor,
                                                                  reason):
    arrays = {k: np.array(v, copy=True) for k, v in _tree_arrays(random_parts).items()}
    p = random_parts[2]
    fastlaw._regions.HyperplaneTree.from_arrays(dict(arrays), p.n_regions, p.ntheta)  # (fine)
    doctor(arrays)
    with pytest.raises(ValueError, match=reason):
        fastlaw._regions.HyperplaneTree.from_arrays(arrays, p.n_regions, p.ntheta)


def test_a_symmetric_partitions_mirrored_intervals_still_hold_every_region():
    """Half the regions of a symmetric problem get their tree intervals from their mirror
    twin's (no solve): the search must still find every region, on shared facets and just
    outside them too."""
    from cases import symmetric_partition

    from dipctl.regions import mirror_twins

    p = symmetric_partition()
    twins = mirror_twins(p.A, p.b, p.offsets)
    assert (twins >= 0).sum() >= p.n_regions // 2 - 1 and p.n_regions > fastlaw._MAX_SEQUENTIAL
    law = FastLaw(p)
    assert law.uses_tree and fastlaw.partition_tree(p).stats["mirrored"] == (twins >= 0).sum()
    for X in (states(p, 4000), facet_points(p), facet_points(p, push=0.5 * LOCATE_EPS)):
        np.testing.assert_array_equal(law.locate_batch(X), p.locate(X))


def test_a_stored_row_order_that_could_skip_a_row_is_refused(random_parts):
    p = random_parts[2]
    face = fastlaw._face_rows(p)
    assert face.any()
    region = np.repeat(np.arange(p.n_regions), np.diff(p.offsets))
    good = fastlaw.row_orders(p) - p.offsets[region]
    np.testing.assert_array_equal(fastlaw._checked_row_order(p, good.astype(np.uint16)),
                                  fastlaw.row_orders(p))
    r = int(region[np.flatnonzero(face)[0]])  # a region with a box face
    lo, hi = p.offsets[r], p.offsets[r + 1]
    doctored = {
        "out of range": lambda x: x.__setitem__(lo, hi - lo),
        "not a permutation": lambda x: x.__setitem__(lo, x[lo + 1]),
        "box faces last": lambda x: x.__setitem__(slice(lo, hi), x[lo:hi][::-1]),
        "wrong shape": lambda x: x.resize(len(x) - 1, refcheck=False),
    }
    for reason, change in doctored.items():
        x = good.copy()
        change(x)
        with pytest.raises(ValueError, match=reason):
            fastlaw._checked_row_order(p, x)


@pytest.mark.parametrize("which", ["random", "symmetric"])
def test_the_lp_certified_intervals_hold_every_region(random_parts, monkeypatch, which):
    """Sliver regions of many rows get their tree intervals from LPs in one warm daqp workspace
    (regions._lp_bounds_all) instead of their vertices: forced here for every region. Each
    interval must contain the region (checked at its centre and its facets' points, and
    against an exact LP by scipy's HiGHS for a few, where it must also be tight), and the
    search must find every region."""
    from cases import symmetric_partition
    from scipy.optimize import linprog

    from dipctl import regions

    p = random_parts[0] if which == "random" else symmetric_partition()
    monkeypatch.setattr(regions, "_QHULL_MAX_ROWS", 0)
    tree = fastlaw.partition_tree(p, n_normals=16)  # (options: a fresh tree, not the memo's)
    assert tree.stats["qhull_failed"] == p.n_regions - tree.stats["mirrored"] > 0
    pts = np.vstack([p.chebyshev_centre, facet_points(p)])
    Y = pts @ tree.directions.T
    owner = p.locate(pts)
    inside = owner >= 0
    assert np.all(Y[inside] <= tree.hi[owner[inside]] + 1e-12)
    assert np.all(Y[inside] >= tree.lo[owner[inside]] - 1e-12)
    hw = 0.5 * (p.upper - p.lower)
    for r in range(0, p.n_regions, max(1, p.n_regions // 6)):
        a, e = p.offsets[r], p.offsets[r + 1]
        for d in range(0, len(tree.directions), 5):
            res = linprog(-tree.directions[d], A_ub=p.A[a:e], b_ub=p.b[a:e] + p.tol,
                          bounds=list(zip(p.lower - hw * p.tol, p.upper + hw * p.tol,
                                          strict=True)), method="highs")
            assert res.status == 0
            assert -res.fun <= tree.hi[r, d] + 1e-9 <= -res.fun + 1e-6 * (1 + abs(res.fun))
    law = FastLaw(p, tree_options={"n_normals": 16})
    for X in (states(p, 3000), facet_points(p), facet_points(p, push=0.5 * LOCATE_EPS)):
        np.testing.assert_array_equal(law.locate_batch(X), p.locate(X))
