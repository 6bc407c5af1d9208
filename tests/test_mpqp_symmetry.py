"""Tests of the central symmetry z*(-θ) = -z*(θ) (dipctl.mpqp.symmetry): detected only when
the data are exactly symmetric, the same partition as the walk without it, the mirror images
exact, and the self-check catching a broken mirror.

The hand problem: min ½z² s.t. z ≥ θ - a, z ≥ 2(θ - a) - w and their mirror images
z ≤ θ + a, z ≤ 2(θ + a) + w, θ in [-1, 1]. For θ ≥ 0, z*(θ) = max(0, θ - a, 2(θ - a) - w):
nothing active on [0, a], the first row on the sliver [a, a + w], the second on
[a + w, 3a + w] (beyond it the bounds cross: infeasible); z* is odd. With w = 1e-3 the slivers'
Chebyshev radius is 5e-4, below the tolerance 1e-3: the walk drops both.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from cases import assert_same_partition

from dipctl.mpqp import AccuracyWarning, solve_mpqp
from dipctl.mpqp import symmetry as symmetry_module
from dipctl.mpqp.normalise import _normalise
from dipctl.mpqp.symmetry import _mirror_of

A_HAND, W_HAND = 0.25, 1e-3


def _hand(a=A_HAND, w=W_HAND):
    H = np.array([[1.0]])
    F = np.zeros((1, 1))
    G = np.array([[-1.0], [-1.0], [1.0], [1.0]])
    W = np.array([a, 2 * a + w, a, 2 * a + w])
    S = np.array([[-1.0], [-2.0], [1.0], [2.0]])
    return H, F, G, W, S, np.array([-1.0]), np.array([1.0])


def _z_hand(th, a=A_HAND, w=W_HAND):
    s, t = np.sign(th), abs(th)
    return s * max(0.0, t - a, 2 * (t - a) - w)


def _random_symmetric(n_theta=3, nz=4, half=8, seed=3):
    """A random mpQP whose rows come in mirror pairs (G, W, S), (-G, W, -S), with c = 0 and a
    symmetric box, rows interleaved so that a pair's rows are not neighbours."""
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((nz, nz))
    H = M @ M.T + 0.5 * np.eye(nz)
    F = rng.standard_normal((nz, n_theta))
    G0, W0, S0 = rng.standard_normal((half, nz)), rng.uniform(0.5, 1.5, half), \
        rng.standard_normal((half, n_theta))
    order = rng.permutation(2 * half)
    G = np.vstack([G0, -G0])[order]
    W = np.concatenate([W0, W0])[order]
    S = np.vstack([S0, -S0])[order]
    return H, F, G, W, S, -np.ones(n_theta), np.ones(n_theta)


def _mirror(H, F, G, W, S, lo, hi, c=None):
    c = np.zeros(H.shape[0]) if c is None else c
    return _mirror_of(_normalise(H, F, G, W, S, c, lo, hi), G, W, S, c, lo, hi)


def test_mirror_is_found_only_when_the_data_are_exactly_symmetric():
    H, F, G, W, S, lo, hi = _hand()
    m = _mirror(H, F, G, W, S, lo, hi)
    assert m is not None
    assert list(m.perm) == [2, 3, 0, 1]
    assert m.mask(0b0001) == 0b0100 and m.mask(0b0110) == 0b1001 and m.mask(0) == 0
    # A linear cost term, a shifted box, or one right-hand side off by an ulp: no symmetry.
    assert _mirror(H, F, G, W, S, lo, hi, c=np.array([1e-3])) is None
    assert _mirror(H, F, G, W, S, lo, hi + 0.5) is None
    W_off = W.copy()
    W_off[3] = np.nextafter(W_off[3], 2.0)
    assert _mirror(H, F, G, W_off, S, lo, hi) is None
    assert _mirror(*_random_symmetric()) is not None


def test_the_symmetric_walk_gives_the_full_walks_partition():
    prob = _random_symmetric()
    full = solve_mpqp(*prob, tol=1e-9, workers=1, symmetry=False)
    half = solve_mpqp(*prob, tol=1e-9, workers=1)
    assert full.stats["mirrored"] == 0
    assert full.n_regions > 30
    # Half the candidates are decided as mirror images (a self-symmetric one has no twin).
    assert 0.4 * half.stats["candidates"] < half.stats["mirrored"] <= 0.5 * half.stats["candidates"]
    assert half.stats["lps"] < 0.7 * full.stats["lps"]
    key = {r.tobytes(): i for i, r in enumerate(full.active)}
    assert sorted(key) == sorted(r.tobytes() for r in half.active)
    for j, r in enumerate(half.active):
        i = key[r.tobytes()]
        np.testing.assert_allclose(half.law_F[j], full.law_F[i], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(half.law_g[j], full.law_g[i], rtol=1e-12, atol=1e-12)
    for part in (full, half):
        assert part.stats["check_failed"] == 0 and part.stats["check_duplicates"] == 0
    # The mirror images are exact: z(-θ) = -z(θ) to the last bit wherever both are located.
    th = np.random.default_rng(0).uniform(-1, 1, (2000, 3))
    z, zm = half.evaluate(th), half.evaluate(-th)
    ok = ~np.isnan(z[:, 0]) & ~np.isnan(zm[:, 0])
    assert ok.sum() > 500
    np.testing.assert_allclose(zm[ok], -z[ok], rtol=0, atol=1e-12)


def test_the_refinement_finds_the_sliver_and_its_mirror_image():
    prob = _hand()
    walk = solve_mpqp(*prob, tol=1e-3, workers=1)
    assert walk.n_regions == 3  # both slivers dropped
    part = solve_mpqp(*prob, tol=1e-3, workers=1, coverage=0.9999)
    assert part.n_regions == 5
    assert part.stats["coverage_met"] is True
    assert part.stats["mirrored"] >= 2  # (the outer regions in the walk, a sliver here)
    for th in (0.3 * W_HAND, 0.7 * W_HAND):
        for x in (A_HAND + th, -A_HAND - th, 0.5, -0.5, 0.1, -0.7):
            assert part.evaluate(np.array([[x]]))[0, 0] == pytest.approx(_z_hand(x), abs=1e-12)
    assert part.stats["check_duplicates"] == 0


def test_the_cover_pass_adds_the_mirror_image_too():
    prob = _hand()
    x = A_HAND + 0.5 * W_HAND  # in the right-hand sliver
    part = solve_mpqp(*prob, tol=1e-3, workers=1, cover=np.array([[x]]))
    assert part.stats["cover_added"] == 1
    assert part.n_regions == 5
    for y in (x, -x):
        assert part.evaluate(np.array([[y]]))[0, 0] == pytest.approx(_z_hand(y), abs=1e-12)


def test_a_broken_mirror_is_caught_by_the_self_check(monkeypatch):
    real = symmetry_module._Mirror.region

    def law_not_negated(self, region):
        out = real(self, region)
        F, g = out[6]
        return out[:6] + ((F, -g),) + out[7:]  # undo the negation of g

    monkeypatch.setattr(symmetry_module._Mirror, "region", law_not_negated)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        part = solve_mpqp(*_random_symmetric(), tol=1e-9, workers=1)
    assert part.stats["mirrored"] > 0
    assert part.stats["check_failed"] > 0
    assert any(issubclass(w.category, AccuracyWarning) for w in caught)


def test_the_symmetric_refinement_in_two_workers_equals_in_process(monkeypatch):
    from dipctl.mpqp.pool import _Pool

    prob = _hand()
    one = solve_mpqp(*prob, tol=1e-3, workers=1, coverage=0.999)
    monkeypatch.setattr(_Pool, "MIN_BATCH", 1)  # every round and batch to the workers
    two = solve_mpqp(*prob, tol=1e-3, workers=2, coverage=0.999)
    assert two.stats["workers"] == 2 and one.n_regions == two.n_regions == 5
    assert_same_partition(one, two)
    for key in ("mirrored", "candidates", "refine_added", "refine_samples"):
        assert one.stats[key] == two.stats[key], key
