"""The kept regions, accumulated in discovery order, assembled into the arrays of a
:class:`~dipctl.mpqp.Partition` (back in the original units)."""

from __future__ import annotations

import numpy as np


def _original_units(R, r, centre, halfwidth):
    """Rows ``R θ̃ ≤ r`` (k, n), (k,) in the scaled box as ``A θ ≤ b`` in the original units,
    with θ̃ = (θ - centre) / halfwidth (the slack is unchanged). Row by row the same bits
    whether the rows come stacked or a region at a time (:mod:`dipctl.mpqp.compact` relies
    on it, and checks it)."""
    A = R / halfwidth[None, :]
    return A, r + A @ centre


class _Finalised:
    """Kept regions after clean-up, accumulated in discovery order (scaled coordinates).

    All regions' rows live in one buffer (grown by half when full): ``R[k]``, ``r[k]`` are
    views of it, so stacking them (:meth:`stacked`: the refinement's compiled point test on
    every batch, the partition's arrays) is free and the rows are held once."""

    def __init__(self, n):
        self.n = n
        self.R, self.r, self.acts, self.bbox, self.cheb = [], [], [], [], []
        self.laws = []
        self._A = np.empty((1024, n))
        self._b = np.empty(1024)
        self._offs = [0]
        self._offs_arr = np.zeros(0, dtype=np.int64)  # (stacked(): self._offs as an array)
        self._bb = np.empty((0, 2, n))  # (bboxes(): the bounding boxes stacked, on demand)

    def add(self, R, r, act, bbox, centre, radius, law):
        at, m = self._offs[-1], len(r)
        if at + m > len(self._b):
            self._grow(at + m)
        self._A[at : at + m] = R
        self._b[at : at + m] = r
        self._offs.append(at + m)
        self.R.append(self._A[at : at + m])
        self.r.append(self._b[at : at + m])
        self.acts.append(act)
        self.bbox.append(bbox)
        self.cheb.append((centre, radius))
        self.laws.append(law)

    def _grow(self, rows):
        used = self._offs[-1]
        size = max(rows, len(self._b) + len(self._b) // 2)
        A, b = np.empty((size, self.n)), np.empty(size)
        A[:used], b[:used] = self._A[:used], self._b[:used]
        self._A, self._b = A, b
        # (the views move to the new buffer, so that the old one is freed)
        pairs = list(zip(self._offs[:-1], self._offs[1:], strict=True))
        self.R = [A[i:j] for i, j in pairs]
        self.r = [b[i:j] for i, j in pairs]

    def uncovered(self, samples, tol):
        """Indices of the samples (m, n) outside every region by more than tol (the rule of
        :func:`dipctl.regions.locate_all`), region by region: the samples left shrink as
        regions cover them, so this costs less than checking every region at every sample."""
        left = np.arange(len(samples))
        # The widest regions first: they cover the most samples, the later ones see fewer.
        for i in sorted(range(len(self.r)), key=lambda i: -self.cheb[i][1]):
            if not len(left):
                break
            inside = (samples[left] @ self.R[i].T <= self.r[i] + tol).all(axis=1)
            left = left[~inside]
        return np.sort(left)

    def bboxes(self):
        """The regions' bounding boxes, shape (regions, 2, n) (stacked on demand: only the
        regions added since the last call are copied)."""
        if len(self._bb) < len(self.bbox):
            new = np.asarray(self.bbox[len(self._bb):]).reshape(-1, 2, self.n)
            self._bb = np.concatenate([self._bb, new])
        return self._bb

    def stacked(self):
        """(A (rows, n), b (rows,), offsets (regions + 1,) int64): every region's rows, views of
        the buffer (region k's are ``A[offsets[k]:offsets[k + 1]]``)."""
        # (converted on demand, only the offsets added since the last call: a list of 16,000
        # made into an array took 1 ms, and the refinement asks up to three times a batch)
        if len(self._offs_arr) < len(self._offs):
            new = np.asarray(self._offs[len(self._offs_arr):], dtype=np.int64)
            self._offs_arr = np.concatenate([self._offs_arr, new])
        offs = self._offs_arr
        return self._A[: offs[-1]], self._b[: offs[-1]], offs

    def partition(self, nrm, H, F, G, W, S, c, lower, upper, tol):
        n = self.n
        nz = H.shape[0]
        nr = len(self.r)
        ctr, hw = nrm.centre, nrm.halfwidth
        Rs, rs, offs = self.stacked()
        A, b = _original_units(Rs, rs, ctr, hw)
        m_orig = G.shape[0]
        active = np.zeros((nr, m_orig), dtype=bool)
        for k, act in enumerate(self.acts):
            kept_active = np.zeros(len(nrm.rows) + 1, dtype=bool)
            kept_active[act] = True
            active[k] = kept_active[nrm.twin]  # twin == -1 picks the last (False) entry
        law_F = np.array([lf for lf, _ in self.laws]).reshape(nr, nz, n)
        law_g = np.array([lg for _, lg in self.laws]).reshape(nr, nz)
        cc = np.array([x for x, _ in self.cheb]).reshape(nr, n)
        bb = np.array(self.bbox).reshape(nr, 2, n)
        return dict(
            n_regions=nr,
            nz=nz,
            ntheta=n,
            lower=lower,
            upper=upper,
            tol=float(tol),
            A=A,
            b=b,
            offsets=offs,
            law_F=law_F,
            law_g=law_g,
            active=active,
            chebyshev_centre=ctr + hw * cc,
            chebyshev_radius=np.array([rad for _, rad in self.cheb], dtype=float),
            bbox=ctr + hw * bb,
            H=H,
            F=F,
            G=G,
            W=W,
            S=S,
            c=c,
        )
