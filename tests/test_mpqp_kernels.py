"""The compiled per-candidate kernels of the region engine (dipctl.mpqp.kernels) against plain
references: a candidate's region rows against the numpy formulation, the LICQ factor against
the textbook Cholesky loops in Python floats (the same bits: no BLAS is involved in either) and
against numpy's inverse, the LICQ extension test against its numpy formula."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dipctl.mpqp import critical_region, kernels
from dipctl.mpqp.critical_region import _KERNEL_MAX_ACTIVE, _region_rows, _rows_numpy
from dipctl.mpqp.licq import _licq_extends, _licq_factor
from dipctl.mpqp.normalise import _normalise
from dipctl.mpqp.tolerances import _LICQ_TOL


def _problem(seed, nz, nth, m):
    """A random mpQP with the special rows the row forming must handle: rows independent of θ
    (E_i = 0) with d_i = 0 (they vanish identically: the lexicographic rule) or d_i > 0
    (constant rows, negative as multipliers: empty regions), a row parallel to another (LICQ
    failures) and a parameter-only row (G_i = 0)."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((nz, nz))
    H = X @ X.T + 0.5 * np.eye(nz)
    F = rng.standard_normal((nz, nth))
    c = rng.standard_normal(nz) * 0.3
    G = rng.standard_normal((m, nz))
    W = rng.uniform(0.5, 1.5, m)
    S = rng.standard_normal((m, nth)) * 0.7
    Hinv = np.linalg.inv(H)
    for i in (0, 1):  # E_i = S_i + G_i H⁻¹ F = 0 and d_i = W_i + G_i H⁻¹ c: 0 for row 0
        S[i] = -G[i] @ Hinv @ F
    W[0] = -G[0] @ Hinv @ c
    W[1] = -G[1] @ Hinv @ c + 0.5
    G[2] = 2.0 * G[3]  # parallel to row 3 (other offset and θ-dependence)
    G[4] = 0.0  # parameter-only
    S[4] = rng.standard_normal(nth)
    W[4] = 2.0
    lower, upper = -np.ones(nth), np.ones(nth)
    return _normalise(H, F, G, W, S, c, lower, upper)


def _licq_loops(MM, act):
    """(M_A M_Aᵀ)⁻¹ by the textbook Cholesky loops in Python floats, or None (LICQ fails)."""
    k = len(act)
    K = MM[np.ix_(act, act)].tolist()
    L = [[0.0] * k for _ in range(k)]
    for i in range(k):
        for j in range(i + 1):
            acc = K[i][j] - sum(L[i][t] * L[j][t] for t in range(j))
            if i == j:
                if acc <= _LICQ_TOL * _LICQ_TOL:
                    return None
                L[i][i] = math.sqrt(acc)
            else:
                L[i][j] = acc / L[j][j]
    Linv = [[0.0] * k for _ in range(k)]
    for i in range(k):
        Linv[i][i] = 1.0 / L[i][i]
        for j in range(i):
            Linv[i][j] = -sum(L[i][t] * Linv[t][j] for t in range(j, i)) / L[i][i]
    return np.array([[sum(Linv[t][i] * Linv[t][j] for t in range(max(i, j), k))
                      for j in range(k)] for i in range(k)])


@pytest.mark.parametrize("seed, nz, nth, m", [(1, 3, 2, 12), (2, 5, 4, 20), (3, 8, 5, 30),
                                              (4, 10, 3, 25)])
def test_region_rows_and_licq_match_the_references(seed, nz, nth, m, monkeypatch):
    # The kernels as once a process has formed _NUMPY_FIRST candidates (before, numpy and
    # Python floats form them: compared below too).
    monkeypatch.setitem(critical_region._STARTED, "kernels", kernels)
    nrm = _problem(seed, nz, nth, m)
    mk = nrm.M.shape[0]
    assert len(nrm.t) == 1  # the parameter-only row is apart
    rng = np.random.default_rng(100 + seed)
    seen = {"ok": 0, "empty": 0, "lex": 0, "licq": 0}
    # Random active sets of every size, and the special rows' own (0, 1 and the pair 2-3 are
    # the normalised rows of the first four: no row is dropped as a duplicate here).
    sets = [sorted(rng.choice(mk, int(rng.integers(0, nz + 1)), replace=False).tolist())
            for _ in range(400)]
    sets += [[0], [1], [0, 5], [1, 5], [2, 3], [2, 3, 6], [0, 1]]
    for act in sets:
        if act:
            K = _licq_factor(nrm, act)
            K_ref = _licq_loops(nrm.MM, act)
            with monkeypatch.context() as mp:
                mp.setitem(critical_region._STARTED, "kernels", None)
                K_py = _licq_factor(nrm, act)  # the Python floats' path
            assert (K is None) == (K_ref is None) == (K_py is None), act
            if K is None:
                seen["licq"] += 1
                continue
            assert np.array_equal(K, K_ref), act  # the same loops: the same bits
            assert np.array_equal(K_py, K_ref), act
            np.testing.assert_allclose(K, np.linalg.inv(nrm.MM[np.ix_(act, act)]),
                                       rtol=1e-6, atol=1e-9)
        else:
            K = np.zeros((0, 0))
        got = _region_rows(nrm, act, K, with_ids=True)
        ref = _rows_numpy(nrm, act, K)
        assert got[2] == ref[2], act
        seen[got[2]] += 1
        if got[2] == "empty":
            assert got[0] is None and got[3] is None
            continue
        assert np.array_equal(got[3], ref[3]), act
        # The same arithmetic; bit for bit with OpenBLAS (its dgemm's order), to rounding
        # with any other BLAS.
        np.testing.assert_allclose(got[0], ref[0], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(got[1], ref[1], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(np.linalg.norm(got[0], axis=1), 1.0, rtol=1e-12)
        # Without ids: the same rows.
        R, r, status = _region_rows(nrm, act, K)
        assert status == got[2] and np.array_equal(R, got[0]) and np.array_equal(r, got[1])
    # Every path was exercised (the kernel for at most _KERNEL_MAX_ACTIVE rows, numpy above).
    assert all(seen.values()), seen


@pytest.mark.parametrize("started", [False, True])
def test_licq_extends_matches_its_formula(started, monkeypatch):
    monkeypatch.setitem(critical_region._STARTED, "kernels", kernels if started else None)
    nrm = _problem(5, 6, 3, 24)
    mk = nrm.M.shape[0]
    rng = np.random.default_rng(7)
    for _ in range(300):
        act = sorted(rng.choice(mk, int(rng.integers(1, 6)), replace=False).tolist())
        K = _licq_factor(nrm, act)
        if K is None:
            continue
        for j in rng.choice(mk, 4):
            v = nrm.MM[act, j]
            pivot = 1.0 - v @ K @ v
            if abs(pivot - _LICQ_TOL ** 2) > 1e-12:
                assert _licq_extends(nrm, act, int(j), K) == (pivot > _LICQ_TOL ** 2)
    # A row of the active set itself, or one parallel to an active row, does not extend it.
    K = _licq_factor(nrm, [3, 7])
    assert not _licq_extends(nrm, [3, 7], 3, K)
    assert not _licq_extends(nrm, [3, 7], 2, K)
    assert _KERNEL_MAX_ACTIVE >= 3


def test_the_kernels_start_after_numpy_first_candidates(monkeypatch):
    monkeypatch.setattr(critical_region, "_STARTED", {"kernels": None, "formed": 0})
    monkeypatch.setattr(critical_region, "_NUMPY_FIRST", 3)
    nrm = _problem(1, 3, 2, 12)
    for _ in range(3):
        _region_rows(nrm, [], None)
        assert critical_region._STARTED["kernels"] is None
    _region_rows(nrm, [], None)
    assert critical_region._STARTED["kernels"] is kernels
