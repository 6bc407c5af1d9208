"""The refinement's point tests (dipctl.mpqp.held): the index of the regions and the compiled
loops against plain references, on partitions large enough to take them (at least
_COMPILED_MIN regions)."""

from __future__ import annotations

import numpy as np
import pytest

from dipctl.mpqp import held, kernels
from dipctl.mpqp.finalise import _Finalised


def _random_regions(rng, count, n):
    """``count`` random polytopes of [-1, 1]^n (unit rows, 3-12 each): the slab of width
    0.1-0.4 around a random centre across random directions, so that regions overlap and
    leave gaps (the test does not need a partition, only rows)."""
    fin = _Finalised(n)
    centres = []
    for _ in range(count):
        c = rng.uniform(-1.0, 1.0, n)
        m = int(rng.integers(3, 13))
        D = rng.standard_normal((m, n))
        D /= np.linalg.norm(D, axis=1, keepdims=True)
        fin.add(D, D @ c + rng.uniform(0.05, 0.2, m), [], None, c, 0.0, None)
        centres.append(c)
    return fin, np.array(centres)


def _boxed_regions(rng, count, n, half=0.3, fin=None):
    """``count`` random bounded polytopes of [-1, 1]^n: 3-12 random slabs (as in
    _random_regions) and the box of half-width ``half`` around the same centre, each with its
    bounding box (the box's, clipped: an outer box, as the clean-up's is); added to ``fin``
    if given."""
    fin = _Finalised(n) if fin is None else fin
    for _ in range(count):
        c = rng.uniform(-1.0, 1.0, n)
        m = int(rng.integers(3, 13))
        D = rng.standard_normal((m, n))
        D /= np.linalg.norm(D, axis=1, keepdims=True)
        eye = np.eye(n)
        R = np.vstack([D, eye, -eye])
        r = np.concatenate([D @ c + rng.uniform(0.05, 0.2, m), c + half, half - c])
        bb = np.stack([np.maximum(c - half, -1.0), np.minimum(c + half, 1.0)])
        fin.add(R, r, [], bb, c, 0.0, None)
    return fin


def _holders(fin, th, eps):
    """(q, regions) bool: which regions' rows hold each parameter, by numpy products."""
    return np.stack([np.all(th @ R.T <= r + eps, axis=1) for R, r in zip(fin.R, fin.r,
                                                                         strict=True)], axis=1)


@pytest.mark.parametrize("compiled", [True, False])
def test_the_index_places_a_parameter_exactly_where_some_region_holds_it(compiled):
    # Independent reference: every region's rows at every parameter. The index must give a
    # region that holds the parameter, and -1 only where none does; the regions overlap (a
    # parameter may have several holders) and leave gaps.
    rng = np.random.default_rng(21)
    n = 4
    fin = _boxed_regions(rng, 1100, n)
    train = rng.uniform(-1.0, 1.0, size=(3000, n))
    index = held._index(fin, train, 1e-9, compiled=compiled)
    assert index.compiled == compiled
    th = rng.uniform(-1.0, 1.0, size=(3000, n))
    holders = _holders(fin, th, 1e-9)
    got = held._indexed(index, th, 1e-9)
    placed = got >= 0
    np.testing.assert_array_equal(placed, holders.any(axis=1))
    assert np.all(holders[np.flatnonzero(placed), got[placed]])
    assert placed.mean() > 0.3 and (~placed).sum() > 100  # (both answers occur)
    # The regions first that are the lowest holder of most of the fixed sample.
    on = _holders(fin, train, 1e-9)
    lowest = np.argmax(on, axis=1)[on.any(axis=1)]
    counts = np.bincount(lowest, minlength=len(fin.r))[index.regions]
    assert np.all(np.diff(counts) <= 0) and counts[0] > counts[-1]
    # Each region keeps its own rows, only their order changes.
    for j in (0, 1, 500, len(index.regions) - 1):
        k = index.regions[j]
        a, e = index.offs[j], index.offs[j + 1]
        rows = {tuple(x) + (y,) for x, y in zip(index.A[a:e], index.b[a:e], strict=True)}
        assert rows == {tuple(x) + (y,) for x, y in zip(fin.R[k], fin.r[k], strict=True)}
        np.testing.assert_array_equal(index.bb[j], fin.bboxes()[k])


def test_a_wrong_index_is_caught_by_the_reference():
    # The check above must fail on a broken index: one whose region 0 is given another
    # region's number, and one whose rows were shifted.
    rng = np.random.default_rng(22)
    fin = _boxed_regions(rng, 1100, 3)
    train = rng.uniform(-1.0, 1.0, size=(2000, 3))
    index = held._index(fin, train, 1e-9, compiled=True)
    th = rng.uniform(-1.0, 1.0, size=(2000, 3))
    holders = _holders(fin, th, 1e-9)

    def passes(ix):
        got = held._indexed(ix, th, 1e-9)
        placed = got >= 0
        return bool(np.array_equal(placed, holders.any(axis=1))
                    and np.all(holders[np.flatnonzero(placed), got[placed]]))

    assert passes(index)
    renamed = index.regions.copy()
    renamed[0] = index.regions[1]
    assert not passes(held._Index(index.A, index.b, index.offs, index.bb, renamed, True))
    b = index.b.copy()
    b[: index.offs[50]] += 0.2  # (the first 50 regions grown: they hold what they must not)
    assert not passes(held._Index(index.A, b, index.offs, index.bb, index.regions, True))


def test_a_remade_index_orders_only_the_regions_added_since_and_checks_between(monkeypatch):
    # The index remade from the last one (previous=) is the one made afresh, array for array,
    # but the kernel orders the rows of the 600 new regions only, in chunks of at most
    # _INDEX_CHUNK with check() before each (a check that raises stops it).
    rng = np.random.default_rng(23)
    fin = _boxed_regions(rng, 1100, 3)
    train = rng.uniform(-1.0, 1.0, size=(2000, 3))
    old = held._index(fin, train, 1e-9, compiled=True)
    _boxed_regions(rng, 600, 3, fin=fin)
    fresh = held._index(fin, train, 1e-9, compiled=True)
    ordered, calls = [], []
    real = kernels._row_order

    def counting(T, bb, A, b, offs, *args):
        ordered.append(len(offs) - 1)
        return real(T, bb, A, b, offs, *args)

    monkeypatch.setattr(kernels, "_row_order", counting)
    remade = held._index(fin, train, 1e-9, compiled=True, previous=old,
                         check=lambda: calls.append(1))
    for name in ("A", "b", "offs", "bb", "regions", "perm"):
        np.testing.assert_array_equal(getattr(remade, name), getattr(fresh, name))
    assert ordered == [512, 88] and len(calls) == 2

    def stop():
        raise RuntimeError("time limit")

    with pytest.raises(RuntimeError):
        held._index(fin, train, 1e-9, compiled=True, check=stop)


def test_the_row_order_is_a_permutation_of_each_regions_rows_most_rejecting_first():
    # Region 0: the box [-1, 1]² cut by x ≤ -0.5 (rejects 3/4 of the box) and y ≤ 0.9
    # (rejects 1/20). The row that rejects most of the sample in the box comes first.
    R = np.array([[0.0, 1.0], [1.0, 0.0]])
    r = np.array([0.9, -0.5])
    A = np.vstack([R, R[::-1]])
    b = np.concatenate([r, r[::-1]])
    offs = np.array([0, 2, 4], dtype=np.int64)
    bb = np.array([[[-1.0, -1.0], [1.0, 1.0]]] * 2)
    T = np.random.default_rng(1).uniform(-1.0, 1.0, size=(4000, 2))
    perm = np.empty(4, dtype=np.int64)
    kernels._row_order(T, bb, A, b, offs, 4, 512, perm)
    assert list(perm) == [1, 0, 2, 3]
    kernels._row_order(T, bb, A, b, offs, 0, 512, perm)  # (no greedy pick: by count alone)
    assert list(perm) == [1, 0, 2, 3]


def test_the_compiled_test_gives_the_plain_loops_answers():
    rng = np.random.default_rng(11)
    n = 4
    fin, centres = _random_regions(rng, 1200, n)
    assert len(fin.r) >= held._COMPILED_MIN
    # The region of each parameter's active set, all at once: a region that holds it or -1.
    th = rng.uniform(-1.0, 1.0, size=(4000, n))
    ks = rng.integers(-1, len(centres), len(th))
    near = np.argmin(((th[:500, None, :] - centres[None]) ** 2).sum(axis=2), axis=1)
    ks[:500] = near  # (many of these hold theirs)
    got = held._held_by(fin, th, ks, 1e-9, compiled=True)
    plain = held._held_by(fin, th, ks, 1e-9)
    want = np.array([k if k >= 0 and np.all(fin.R[k] @ x <= fin.r[k] + 1e-9) else -1
                     for x, k in zip(th, ks, strict=True)])
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(plain, want)
    assert (want >= 0).sum() > 100
    # The lowest region whose bounding box and rows both hold each parameter. (These boxes are
    # not the regions' own: they cut some regions, so a test that ignored them would differ.)
    bb = np.stack([np.maximum(centres - 0.6, -1.0), np.minimum(centres + 0.6, 1.0)], axis=1)
    want = np.array([next((k for k in range(len(centres))
                           if np.all((bb[k, 0] <= x) & (x <= bb[k, 1]))
                           and np.all(fin.R[k] @ x <= fin.r[k] + 1e-9)), -1) for x in th])
    got = held._held(fin, bb, th, 1e-9, compiled=True)
    plain = held._held(fin, bb, th, 1e-9)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(plain, want)
    assert (want >= 0).mean() > 0.5 and (want < 0).sum() > 20
    # (and the boxes matter: without them more parameters find a region)
    assert (held._held(fin, np.stack([-np.ones_like(bb[:, 0]), np.ones_like(bb[:, 0])],
                                        axis=1), th, 1e-9, compiled=True) >= 0).sum() > (
        want >= 0).sum()


def test_the_stacked_rows_grow_with_the_partition():
    # Regions added one by one (the buffer grows several times) are stacked as one np.vstack
    # of all of them would be, and each region's views still hold its own rows.
    rng = np.random.default_rng(5)
    fin = _Finalised(3)
    rows = []
    for count in range(3000):
        m = int(rng.integers(1, 300 if count % 500 == 0 else 12))  # (some large regions)
        R, r = rng.standard_normal((m, 3)), rng.standard_normal(m)
        fin.add(R, r, [], None, np.zeros(3), 0.0, None)
        rows.append((R, r))
        if count in (0, 1, 700, 2999):
            A, b, offs = fin.stacked()
            np.testing.assert_array_equal(A, np.vstack([R for R, _ in rows]))
            np.testing.assert_array_equal(b, np.concatenate([r for _, r in rows]))
            np.testing.assert_array_equal(offs, np.concatenate([[0], np.cumsum(
                [len(r) for _, r in rows])]))
    assert len(fin.r) == 3000
    for k in (0, 1, 1500, 2999):
        np.testing.assert_array_equal(fin.R[k], rows[k][0])
        np.testing.assert_array_equal(fin.r[k], rows[k][1])
        assert np.shares_memory(fin.R[k], fin.stacked()[0])  # (views of the one buffer)


def test_a_wrong_row_in_the_stack_changes_the_answer():
    # The compiled test reads the stacked rows: moving one block of them must show, or the
    # tests above could pass on a test that never looks at the rows.
    rng = np.random.default_rng(2)
    fin, centres = _random_regions(rng, 1100, 3)
    th = centres[:200] + 0.01 * rng.standard_normal((200, 3))
    good = held._held_by(fin, th, np.arange(200), 0.0, compiled=True)
    assert (good == np.arange(200)).mean() > 0.9
    A, b, offs = fin.stacked()
    b[: offs[200]] -= 10.0  # (regions 0-199 now hold nothing)
    broken = held._held_by(fin, th, np.arange(200), 0.0, compiled=True)
    assert np.all(broken == -1)
