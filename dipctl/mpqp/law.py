"""The affine law z*(θ) of an active set, in the original coordinates (a null-space KKT
solve with iterative refinement in extended precision)."""

from __future__ import annotations

import numpy as np


def _affine_law(H, Fc, G, SW, rows):
    """z*(θ) = Fz θ + gz for the active rows ``rows`` of G, by a null-space KKT solve.

    With z_Y = G_A⁺ (W_A + S_A θ) (least-norm) and N an orthonormal basis of the null space
    of G_A: z = z_Y + N z_N,  z_N = -(NᵀHN)⁻¹ Nᵀ (H z_Y + Fθ + c).
    A fully active set (|A| = nz) gives z from G_A alone. The pseudo-inverse and (NᵀHN)⁻¹
    are formed explicitly (at most nz unknowns: matmuls cost a few µs where solver calls cost
    tens), which alone would lose about cond·eps (NᵀHN = H for an empty active set, and the
    study's H has cond ≈ 5e9: ~5e-7 relative); two steps of iterative refinement with the KKT
    residual computed in extended precision (``np.longdouble``) each contract the error by
    that factor, so the law is accurate to the data's last digits (tested against the QP).

    ``Fc`` = [F | c], shape (nz, nθ + 1), and ``SW`` = [S | W], shape (m, nθ + 1): the
    problem's affine data as [linear | constant].

    Returns (Fz (nz, nθ), gz (nz,)).
    """
    nz = H.shape[0]
    k = len(rows)
    GA = G[rows]
    bA = SW[rows]
    if k:
        # G_Aᵀ = U_k Σ Vᵀ (an SVD, complete U: the same bases as a QR, and cheaper in numpy
        # for these tiny matrices); the null space is N = U[:, k:] and the least-norm solution
        # of G_A z = r_prim is U_k Σ⁻¹ Vᵀ r_prim. The systems have at most nz (a handful of)
        # unknowns: explicit inverses and matmuls cost a few µs where scipy's solvers cost
        # ~30 µs a call, and the refinement below removes their rounding (it contracts by
        # cond·eps per step).
        U, sv, Vt = np.linalg.svd(GA.T)
        N = U[:, k:]
        YR = (U[:, :k] / sv) @ Vt  # (nz, k)
    else:
        N, YR = np.eye(nz), None
    # z_N part: N (NᵀHN)⁻¹ Nᵀ, (nz, nz); none when the active set fixes z.
    P = N @ np.linalg.inv(N.T @ H @ N) @ N.T if k < nz else None

    def kkt_solve(r_stat, r_prim):
        # Solve H z + G_Aᵀ λ = r_stat, G_A z = r_prim for z (λ not needed).
        zY = YR @ r_prim if k else 0.0 * r_stat
        if P is None:
            return zY
        return zY + P @ (r_stat - H @ zY)

    negFc, Hl, negFl = _build_constants(H, Fc)
    z = kkt_solve(negFc, bA)
    # Iterative refinement; residuals of the stationarity condition projected on the null
    # space (the multipliers absorb the range part) and of the active constraints.
    Gl, bl = GA.astype(np.longdouble), bA.astype(np.longdouble)
    for _ in range(2):
        zl = z.astype(np.longdouble)
        r_stat = (negFl - Hl @ zl).astype(float)
        r_prim = (bl - Gl @ zl).astype(float) if k else np.zeros((0, Fc.shape[1]))
        dz = kkt_solve(r_stat, r_prim)
        z = z + dz
        if np.abs(dz).max() <= 1e-16 * np.abs(z).max():
            break  # converged to the last digit: a second step changes nothing
    return z[:, :-1], z[:, -1]


#: The last build's (H, Fc, -Fc, H and -Fc in extended precision), see _build_constants.
_CONSTANTS = [None]


def _build_constants(H, Fc):
    """(-Fc, H and -Fc in extended precision) for :func:`_affine_law`: the same for every
    region of a build (the walk passes the same H and Fc objects), so made once per build
    instead of once per region. Kept in one tuple with the objects they were made from (read
    and replaced as one reference: a new problem's arrays are never mistaken for them)."""
    got = _CONSTANTS[0]
    if got is None or got[0] is not H or got[1] is not Fc:
        got = (H, Fc, -Fc, H.astype(np.longdouble), -Fc.astype(np.longdouble))
        _CONSTANTS[0] = got
    return got[2:]
