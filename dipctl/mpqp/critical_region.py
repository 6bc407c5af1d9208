"""The critical region of an active set as rows R θ̃ ≤ r (multipliers and slacks), and the
lexicographic rule that decides the rows that vanish identically."""

from __future__ import annotations

import numpy as np

from dipctl.mpqp.tolerances import _ZERO_CONST, _ZERO_ROW

#: Active sets of at most this many rows have their rows formed by the compiled kernels
#: (:mod:`dipctl.mpqp.kernels`); larger ones by numpy (:func:`_rows_numpy`). Up to 7 the
#: kernels' products are OpenBLAS's (a fused multiply-add chain, checked bit for bit); from 8
#: inner terms on, its dgemm switches kernels on some row counts and the bits would differ.
_KERNEL_MAX_ACTIVE = 7
#: Candidates a process forms with numpy (and Python floats for LICQ) before it starts the
#: compiled kernels. Starting them (numba's import and the kernels' load from its cache) costs
#: ~0.5-1 s once per process, about what numpy's overhead costs on this many candidates
#: (~100-200 µs each): so no build pays more than about twice the better of the two choices,
#: the small problems (the study's 23 candidates, Nu = 5's 81, the 20-step cart bound's ~2,900)
#: never pay the start-up, and the large ones (10⁴-10⁵ candidates) recover it many times. The
#: result does not depend on it (the same bits either way).
_NUMPY_FIRST = 5000
#: The kernels module once started, and the candidates formed before (see _kernels).
_STARTED = {"kernels": None, "formed": 0}


def _kernels(count=True):
    """:mod:`dipctl.mpqp.kernels` once this process has formed more than ``_NUMPY_FIRST``
    candidates' rows (each call with ``count`` counts one), else None."""
    kernels = _STARTED["kernels"]
    if kernels is None and count:
        _STARTED["formed"] += 1
        if _STARTED["formed"] > _NUMPY_FIRST:
            import dipctl.mpqp.kernels  # (the module itself, not the package's namespace)

            _STARTED["kernels"] = dipctl.mpqp.kernels
    return kernels


def _start_kernels():
    """Start the compiled kernels now, whatever the count (a caller about to form the rows of
    thousands of active sets: the result does not depend on it, see _NUMPY_FIRST)."""
    _STARTED["formed"] = max(_STARTED["formed"], _NUMPY_FIRST)
    _kernels()


def _region_rows(nrm, act, Kinv, with_ids=False):
    """Inequalities R θ̃ ≤ r (unit rows) of the critical region of active set ``act``.

    Rows: λ_A(θ̃) ≥ 0 for the active constraints (first ``len(act)`` rows), the slacks of the
    inactive ones, then the parameter-only rows.

    Rows that do not depend on θ̃ are constants. A negative one makes the region empty. A zero
    one (a multiplier or a slack that vanishes on the whole region: a constraint weakly active
    everywhere, or several bases of one degenerate vertex) is decided by a lexicographic
    perturbation of the right-hand sides, d_i ← d_i + ε^(i+1): the row holds iff its first
    non-zero coefficient on the perturbation is positive. This picks exactly one of the active
    sets that would otherwise describe the same (or overlapping) regions with the same law, so
    the kept regions do not overlap.

    Returns (R, r, status) with status "ok", "empty" or "lex" (non-empty only for ε = 0:
    explored, never kept); with ``with_ids`` also the origin of every row: i for λ_i
    (i in A), m + j for the slack of constraint j, -1 for parameter-only rows. Shapes: ``act``
    (na,) kept-row indices, ``Kinv`` (na, na) = (M_A M_Aᵀ)⁻¹ (ignored for na = 0), R (k, nθ),
    r (k,), ids (k,) int64.

    Once started (:func:`_kernels`), the compiled kernels (:mod:`dipctl.mpqp.kernels`) form the
    rows in two calls (one numpy call between them, for the norms) instead of ~25 numpy calls:
    the same arithmetic, the same bits as :func:`_rows_numpy`, the plain numpy formulation,
    which forms the rest (before the kernels start, and larger active sets).
    """
    na = len(act)
    kernels = _kernels()
    if kernels is None or na > _KERNEL_MAX_ACTIVE:
        R, r, status, ids = _rows_numpy(nrm, act, Kinv)
        return (R, r, status, ids) if with_ids else (R, r, status)
    m = nrm.M.shape[0]
    a = np.asarray(act, dtype=np.int64)
    R0, r0, ids0 = kernels._region_values(nrm.ED, nrm.MM, nrm.TD, a, Kinv if na else _NO_KINV)
    sumsq = np.einsum("ij,ij->i", R0, R0)
    R, r, ids, empty, vanish = kernels._scaled_rows(R0, r0, ids0, sumsq, m, _ZERO_ROW,
                                                    _ZERO_CONST)
    if empty:
        return (None, None, "empty", None) if with_ids else (None, None, "empty")
    status = "ok"
    for pos in vanish:  # (rare: a degenerate active set)
        if not _lex_positive(a, Kinv, nrm.MM, int(pos), int(ids0[pos]) - m):
            status = "lex"
            break
    return (R, r, status, ids) if with_ids else (R, r, status)


_NO_KINV = np.zeros((0, 0))


def _rows_numpy(nrm, act, Kinv):
    """:func:`_region_rows` with numpy (the reference the kernels are tested against, and the
    path of active sets of more than ``_KERNEL_MAX_ACTIVE`` rows): (R, r, status, ids)."""
    m = nrm.M.shape[0]
    R, r, norms, const, act, inact = _affine_rows(nrm, act, Kinv)
    status = "ok"
    any_const = const.any()
    if any_const:
        if np.any(r[const] < -_ZERO_CONST):
            return None, None, "empty", None
        if _lex_rejecting(nrm, act, Kinv, r, const, inact) is not None:
            status = "lex"
        keep = ~const
        R, r, norms = R[keep], r[keep], norms[keep]
    inv = 1.0 / norms
    ids = np.concatenate(
        [np.asarray(act, dtype=np.int64), m + inact, np.full(len(nrm.t), -1, dtype=np.int64)]
    )
    return R * inv[:, None], r * inv, status, (ids[keep] if any_const else ids)


def _affine_rows(nrm, act, Kinv):
    """The rows of :func:`_rows_numpy` before the constant ones are decided and the others
    scaled: (R (k, nθ), r (k,), their norms (k,), which are constant (k,) bool, ``act`` and the
    inactive constraints (int64)), the multipliers first, then the slacks, then the
    parameter-only rows."""
    m = nrm.M.shape[0]
    na = len(act)
    n1 = nrm.E.shape[1] + 1
    act = np.asarray(act, dtype=np.int64)
    if na:
        mask = np.ones(m, dtype=bool)
        mask[act] = False
        inact = np.flatnonzero(mask)
        # Affine data [E | d] of λ_A = -K⁻¹(d_A + E_A θ̃) and of the slacks
        # d_I + E_I θ̃ - P(d_A + E_A θ̃) with P = MM[I, A] K⁻¹ (computed for every row, then the
        # active ones are left out: cheaper than gathering the inactive rows first).
        KiED = Kinv @ nrm.ED[act]  # (na, n+1)
        MA = nrm.MM[:, act]  # (m, na)
        SL = (nrm.ED - MA @ KiED)[mask]
        X = np.concatenate([-KiED, SL, nrm.TD])  # rows: value(θ̃) = X[:, :n] θ̃ + X[:, n] ≥ 0
    else:
        inact = np.arange(m)
        X = np.concatenate([nrm.ED, nrm.TD])
    # value ≥ 0  <=>  -X[:, :n] θ̃ ≤ X[:, n].
    R = -X[:, : n1 - 1]
    r = X[:, n1 - 1]
    norms = np.sqrt(np.einsum("ij,ij->i", R, R))
    const = norms <= _ZERO_ROW * np.maximum(1.0, np.abs(r))
    return R, r, norms, const, act, inact


def _lex_rejecting(nrm, act, Kinv, r, const, inact):
    """Position, among the rows of :func:`_affine_rows`, of the first row that vanishes
    identically with a negative perturbation term (the lexicographic rule then rejects the
    active set), or None."""
    m, na = nrm.M.shape[0], len(act)
    for pos in np.flatnonzero(const & (np.abs(r) <= _ZERO_CONST)):
        if pos >= m:
            continue  # parameter-only rows never vanish (zero ones were removed)
        if not _lex_positive(act, Kinv, nrm.MM, pos, inact[pos - na] if pos >= na else -1):
            return int(pos)
    return None


def _lex_row(nrm, act, Kinv):
    """The origin (as the ids of :func:`_region_rows`: i for λ_i, m + j for the slack of
    constraint j) of the row for which the lexicographic rule rejects active set ``act``, or
    None where it does not. With numpy: it is asked only of the rare rejected ones."""
    m = nrm.M.shape[0]
    R, r, norms, const, act, inact = _affine_rows(nrm, act, Kinv)
    if not const.any() or np.any(r[const] < -_ZERO_CONST):
        return None
    pos = _lex_rejecting(nrm, act, Kinv, r, const, inact)
    if pos is None:
        return None
    return int(act[pos]) if pos < len(act) else m + int(inact[pos - len(act)])


def _lex_positive(act, Kinv, MM, pos, j):
    """Sign of the perturbation term of the vanishing row at position ``pos`` of the rows of
    :func:`_region_rows` (before constant rows are dropped): λ_pos for pos < len(act), else
    the slack of constraint ``j``. ``act`` (na,) int64, ``Kinv`` (na, na), ``MM`` (m, m)."""
    na = len(act)
    if pos < na:
        # λ_i = -[K⁻¹]_i (d_A + δ_A + ...): coefficients on δ at the active indices.
        coef = -Kinv[pos]
        idx = np.asarray(act)
    else:
        # slack_j = (d_j + δ_j) - P_j (d_A + δ_A): P_j = MM[j, A] K⁻¹.
        pj = MM[j, act] @ Kinv if na else np.zeros(0)
        coef = np.concatenate([[1.0], -pj])
        idx = np.concatenate([[j], np.asarray(act, dtype=np.int64)])
    order = np.argsort(idx)
    for cf in coef[order]:
        if abs(cf) > 1e-9:
            return cf > 0
    return True
