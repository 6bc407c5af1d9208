"""The central symmetry z*(-θ) = -z*(θ) of an mpQP whose data are symmetric: every region found
gives its mirror image, exactly, for no solve (:class:`_Mirror`).

When c = 0, lower = -upper and the constraint rows (G, W, S) map onto (-G, W, -S) by a
permutation π of the rows (bit for bit), θ -> -θ, z -> -z maps the problem onto itself. So if
active set A is optimal on region {A θ ≤ b} with law z = F θ + g, then π(A) is optimal on
{-A θ ≤ b} with law z = F θ - g (Danielson and Borrelli, "Symmetric explicit model predictive
control", IFAC NMPC 2012, use the same map to store half a partition). The mirror's rows, law,
centre and box are negations of the original's, which floating point does exactly, so a
mirrored region is as exact as the one it comes from. Every symmetric-bound MPC of the DIPC
(the input and cart bounds, a box centred on the upright) has this symmetry, and the engine
then evaluates one candidate of each mirror pair: half the walk, half the refinement's seeds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Rows of the normalised problem are checked to mirror each other to this (unit rows): the
#: data mirror bit for bit, the normalisation's rounding does not quite.
_MIRROR_TOL = 1e-12


@dataclass(frozen=True)
class _Mirror:
    """π on the normalised problem's rows: ``perm[i]`` is the row that mirrors row i (an
    involution, shape (m,) int64)."""

    perm: np.ndarray
    #: ``perm`` as Python ints (for :meth:`mask`, called ~470,000 times on the refinement of
    #: both-constraints-case1 to 99.99 %: half the time of indexing the array).
    _perm: list = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "_perm", [int(j) for j in self.perm])

    def mask(self, mask: int) -> int:
        """The active set (bit mask over the normalised rows) of the mirror region."""
        perm, out = self._perm, 0
        while mask:
            low = mask & -mask
            out |= 1 << perm[low.bit_length() - 1]
            mask ^= low
        return out

    def region(self, region):
        """The mirror image of a kept region as :func:`~dipctl.mpqp.walk._task` returns it:
        (act, Rm, rm, centre, radius, bbox, law, facets), scaled units but for the law
        (original units: the box is centred on 0)."""
        act, Rm, rm, cc, rad, bbox, (law_F, law_g), facets = region
        mirrored = [([self.mask(cm) for cm in cands], -pt, -dr, reach, q)
                    for cands, pt, dr, reach, q in facets]
        return (sorted(int(self.perm[a]) for a in act), -Rm, rm, -cc, rad,
                np.stack([-bbox[1], -bbox[0]]), (law_F, -law_g), mirrored)


def _one_of_each_pair(mirror, masks):
    """``masks`` (active sets, in order) without those whose mirror image comes earlier in it
    (all of them when ``mirror`` is None): that one is evaluated, and the other is decided as
    its image (the walk's rounds, sorted by mask, and the refinement's seeds)."""
    if mirror is None:
        return list(masks)
    seen, out = set(), []
    for mk in masks:
        if mirror.mask(mk) in seen:
            continue
        seen.add(mk)
        out.append(mk)
    return out


def _mirror_of(nrm, G, W, S, c, lower, upper):
    """The problem's :class:`_Mirror`, or None when its data are not exactly symmetric.

    ``nrm`` is the normalised problem after the never-active rows were dropped (its ``rows``
    and ``twin`` relate its rows to G's); G (m, nz), W (m,), S (m, nθ), c (nz,), lower and
    upper (nθ,) are the original data."""
    if np.any(c != 0.0) or np.any(lower != -upper) or not len(nrm.rows):
        return None
    # (+ 0.0 turns -0.0 into 0.0: a zero entry mirrors itself whatever its sign bit)
    X = np.hstack([G, W[:, None], S]) + 0.0
    Y = np.hstack([-G, W[:, None], -S]) + 0.0
    where = {}
    for i, row in enumerate(X):
        where.setdefault(row.tobytes(), i)
    mirror_orig = np.array([where.get(row.tobytes(), -1) for row in Y], dtype=np.int64)
    if np.any(mirror_orig < 0):
        return None
    # On the normalised rows: kept row i (G's row rows[i]) -> the kept row its mirror maps to.
    perm = nrm.twin[mirror_orig[nrm.rows]]
    m = len(nrm.rows)
    if np.any(perm < 0) or np.any(perm[perm] != np.arange(m)):
        return None  # (the pruning kept a row but not its mirror: rounding at its verdict)
    ok = (np.abs(nrm.M[perm] + nrm.M).max() <= _MIRROR_TOL
          and np.abs(nrm.d[perm] - nrm.d).max() <= _MIRROR_TOL * max(1.0, np.abs(nrm.d).max())
          and np.abs(nrm.E[perm] + nrm.E).max() <= _MIRROR_TOL * max(1.0, np.abs(nrm.E).max()))
    return _Mirror(perm=perm) if ok else None
