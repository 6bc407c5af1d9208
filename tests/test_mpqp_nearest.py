"""The refinement's point test (dipctl.mpqp.nearest): the compiled loop against a plain
reference, on partitions large enough to take it (at least _COMPILED_MIN regions)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from dipctl.mpqp import nearest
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


def _reference(fin, th, ref_x, ref_k, eps, k):
    """For each parameter, the region of the first of its k nearest references (nearest
    first) whose rows hold it, by a plain loop; -1 if none."""
    _, nn = cKDTree(ref_x).query(th, k=k)
    out = np.full(len(th), -1, dtype=np.int64)
    for i, x in enumerate(th):
        for j in np.atleast_1d(nn[i]):
            reg = ref_k[j]
            if np.all(fin.R[reg] @ x <= fin.r[reg] + eps):
                out[i] = reg
                break
    return out


def test_the_compiled_test_gives_the_plain_loops_answers():
    rng = np.random.default_rng(11)
    n = 4
    fin, centres = _random_regions(rng, 1200, n)
    assert len(fin.r) >= nearest._COMPILED_MIN
    # References: every centre with its own region, and random points given random regions
    # (most of which do not hold them: such a reference must never lend its region).
    extra = rng.uniform(-1.0, 1.0, size=(3000, n))
    ref_x = np.concatenate([centres, extra])
    ref_k = np.concatenate([np.arange(len(centres)), rng.integers(0, len(centres), 3000)])
    th = rng.uniform(-1.0, 1.0, size=(4000, n))
    for k in (1, 5, 12):
        want = _reference(fin, th, ref_x, ref_k, 1e-9, k)
        compiled = nearest._near_held(fin, th, ref_x, ref_k, 1e-9, k=k, compiled=True)
        plain = nearest._near_held(fin, th, ref_x, ref_k, 1e-9, k=k)
        np.testing.assert_array_equal(compiled, want)
        np.testing.assert_array_equal(plain, want)
        assert (want >= 0).mean() > 0.1 and (want < 0).mean() > 0.05  # (both answers occur)
    # The region of each parameter's active set, all at once: a region that holds it or -1.
    ks = rng.integers(-1, len(centres), len(th))
    ks[:500] = ref_k[cKDTree(ref_x).query(th[:500])[1]]  # (many of these hold theirs)
    got = nearest._held_by(fin, th, ks, 1e-9, compiled=True)
    plain = nearest._held_by(fin, th, ks, 1e-9)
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
    got = nearest._held(fin, bb, th, 1e-9, compiled=True)
    plain = nearest._held(fin, bb, th, 1e-9)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(plain, want)
    assert (want >= 0).mean() > 0.5 and (want < 0).sum() > 20
    # (and the boxes matter: without them more parameters find a region)
    assert (nearest._held(fin, np.stack([-np.ones_like(bb[:, 0]), np.ones_like(bb[:, 0])],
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
    good = nearest._near_held(fin, th, centres, np.arange(len(centres)), 0.0, k=1,
                              compiled=True)
    assert (good == np.arange(200)).mean() > 0.9
    A, b, offs = fin.stacked()
    b[: offs[200]] -= 10.0  # (regions 0-199 now hold nothing)
    broken = nearest._near_held(fin, th, centres, np.arange(len(centres)), 0.0, k=1,
                                compiled=True)
    assert np.all(broken == -1)
