"""Fast evaluation of the explicit law's first move u0(x) over a :class:`~dipctl.mpqp.Partition`.

:meth:`Partition.evaluate` is general (any number of states, the full optimiser z) and costs
about 100 µs for one state, most of it numpy call overhead. :class:`FastLaw` precomputes
everything so that one state costs a handful of numpy calls and no allocation:

1. **Packed block.** The rows of a set of regions are padded to ``P`` rows per region (``P`` a
   multiple of 8; padding rows are ``0 · θ ≤ +inf``), and the u0 rows of the regions' laws are
   appended: one matrix ``M`` of shape ``(k·P + k, ntheta)``. One ``M @ x`` gives every row's
   ``A θ`` *and* every region's ``F_0 θ``.
2. **Violations as machine words.** ``A θ > b + tol`` (the same test as ``b - A θ < -tol`` in
   :func:`dipctl.regions.locate_all`) is written into a bool buffer; viewed as ``uint64``, each
   region is ``P / 8`` words, all zero exactly when the region contains θ. OR-ing a region's
   words and taking ``argmin`` gives the *lowest* index of a region containing θ (``argmin``
   returns the first minimum) -- the tie rule of :meth:`Partition.locate`.
3. **Large partitions.** A k-d tree over the regions' bounding boxes (the same padded boxes as
   :meth:`Partition.search_tree`) is walked in plain Python (a few list look-ups per level) to
   one leaf, which holds its own packed block of candidate regions (ascending, so the lowest
   index still wins).

The answer equals ``Partition.evaluate(θ)[0]`` (same rows, same tolerance, same tie rule; NaN
outside every region) up to floating-point rounding of the dot products.

The single-state method :meth:`FastLaw.u0` writes into buffers owned by the object, so one
``FastLaw`` must not be used from several threads at once (make one per thread with
:meth:`FastLaw.from_partition`).
"""

from __future__ import annotations

import math

import numpy as np

from dipctl.regions import SearchTree

__all__ = ["FastLaw"]

#: Partitions with at most this many padded rows are checked in one block (no tree): one
#: matvec over every region is then cheaper than walking a tree.
_SINGLE_BLOCK_ROWS = 1024
#: Leaf size of the k-d tree for large partitions (regions per leaf before splitting stops).
_LEAF_SIZE = 24
#: States per chunk in the batched evaluation (bounds the temporaries to a few MB).
_BATCH_ROWS = 2048


class _Block:
    """The packed rows and u0 laws of a set of regions (ascending indices).

    Attributes
    ----------
    ids : ndarray of int64, shape (k,)
        Partition indices of the block's regions, ascending.
    P : int
        Rows per region after padding (a multiple of 8).
    M : ndarray, shape (k*P + k, ntheta)
        Rows ``k*P`` of region inequalities (``A``), then ``k`` u0 law rows (``law_F[:, 0]``).
    AT : ndarray, shape (ntheta, k*P)
        The inequality rows transposed, contiguous (for the batched product ``X @ AT``).
    bt : ndarray, shape (k*P,)
        ``b + tol`` (``+inf`` on padding rows).
    g : list of float, length k
        u0 law offsets (``law_g[:, 0]``).
    """

    def __init__(self, partition, ids, law_F0, law_g0):
        p = partition
        ids = np.asarray(ids, dtype=np.int64)
        k = len(ids)
        counts = p.offsets[ids + 1] - p.offsets[ids]
        P = 8 * max(1, math.ceil(int(counts.max(initial=1)) / 8))
        nth = p.ntheta
        M = np.zeros((k * P + k, nth))
        bt = np.full(k * P, np.inf)
        for j, r in enumerate(ids):
            a, e = int(p.offsets[r]), int(p.offsets[r + 1])
            M[j * P : j * P + (e - a)] = p.A[a:e]
            bt[j * P : j * P + (e - a)] = p.b[a:e] + p.tol
        M[k * P :] = law_F0[ids]
        self.ids = ids
        self.id_list = ids.tolist()
        self.k, self.P, self.W = k, P, P // 8
        self.nrows = k * P
        self.M = M
        self.AT = np.ascontiguousarray(M[: k * P].T)  # (ntheta, k*P)
        self.F0 = np.ascontiguousarray(M[k * P :])  # (k, ntheta)
        self.AT32 = self.AT.astype(np.float32)
        self.row_l1 = float(np.abs(M[: k * P]).sum(axis=1).max(initial=0.0))
        self.bt_max = float(np.abs(bt[np.isfinite(bt)]).max(initial=0.0))
        self.bt = bt
        self.g = law_g0[ids].tolist()
        self.g_arr = law_g0[ids].copy()
        # Single-state buffers and views into them (allocated once).
        self.buf = np.empty(k * P + k)
        self.rows = self.buf[: k * P]
        self.viol = np.empty(k * P, dtype=bool)
        words = self.viol.view(np.uint64).reshape(k, self.W)
        self.words = words
        self.word_cols = [words[:, w] for w in range(self.W)]
        self.ored = np.empty(k, dtype=np.uint64)

    def first(self, x):
        """Position in the block of the first region containing x, or -1 (fills ``buf``)."""
        np.dot(self.M, x, out=self.buf)
        np.greater(self.rows, self.bt, out=self.viol)
        cols = self.word_cols
        if self.W == 1:
            o = cols[0]
        else:
            o = self.ored
            np.bitwise_or(cols[0], cols[1], out=o)
            for c in cols[2:]:
                np.bitwise_or(o, c, out=o)
        j = int(o.argmin())
        return -1 if o[j] else j

    def _first_words(self, viol, n):
        """First region with no flagged row, per state, and whether it has none (n,), (n,)."""
        words = viol.view(np.uint64).reshape(n, self.k, self.W)
        o = words[:, :, 0]
        if self.W > 1:
            o = o | words[:, :, 1]  # plain ORs: much cheaper than np.bitwise_or.reduce
            for w in range(2, self.W):
                o |= words[:, :, w]
        j = np.argmin(o, axis=1)
        return j, o[np.arange(n), j] == 0

    def first_batch(self, X):
        """Positions (-1 outside) and u0 values (NaN outside) for X of shape (n, ntheta).

        The rows are first evaluated in float32 (about 10x faster than float64 here, and the
        row products dominate the cost) against thresholds moved by a margin ``eps`` that
        bounds float32's rounding error: a row is *surely violated* when ``A x > bt + eps`` and
        *possibly violated* when ``A x > bt - eps``. The first region with no possible
        violation is the exact answer when it is also the first region with no sure violation
        (every region before it is surely out); states where that fails (within ~eps of a
        facet) and states with non-finite entries are redone in float64.
        """
        n = X.shape[0]
        with np.errstate(all="ignore"):
            scale = float(np.abs(X).max(initial=0.0))
        j = np.full(n, -1, dtype=np.int64)
        if scale < 1e18:  # finite, and far from float32's range
            # |error| <= ~ntheta * 2^-24 * sum_j |a_j x_j| (+ the thresholds' own rounding);
            # eps is about 30 times that bound.
            eps = 4e-6 * (self.row_l1 * scale + self.bt_max)
            X32 = X.astype(np.float32)
            S = X32 @ self.AT32  # (n, k*P)
            j_lo, in_lo = self._first_words(S > (self.bt - eps).astype(np.float32), n)
            j_hi, in_hi = self._first_words(S > (self.bt + eps).astype(np.float32), n)
            sure = (j_lo == j_hi) & in_lo  # certainly inside region j_lo, the first one
            sure_out = ~in_hi  # surely violated somewhere in every region
            j[sure] = j_lo[sure]
            redo = np.flatnonzero(~sure & ~sure_out)
        else:
            redo = np.arange(n)
        if len(redo):
            Xr = X[redo]
            with np.errstate(all="ignore"):  # inf * 0 in a non-finite state
                jr, inr = self._first_words(Xr @ self.AT > self.bt, len(redo))
            inr &= np.isfinite(Xr).all(axis=1)  # NaN fails every row (as in locate_all)
            j[redo] = np.where(inr, jr, -1)
        inside = j >= 0
        jj = np.maximum(j, 0)
        # The law of the chosen region only: (n, ntheta) gathered rows, one row-wise dot.
        with np.errstate(all="ignore"):
            u = np.einsum("ij,ij->i", X, self.F0[jj]) + self.g_arr[jj]
        u[~inside] = np.nan
        return j, u


class FastLaw:
    """u0(x) of an explicit law, for one state or a batch, as fast as numpy allows.

    Build with :meth:`from_partition`. Same answers as ``partition.evaluate(x)[..., 0]`` and
    ``partition.locate(x)`` (same tolerance, lowest index on shared facets, NaN / -1 outside).

    Attributes
    ----------
    n_regions, ntheta : int
    tol : float
    uses_tree : bool
        True when the partition is large enough for the k-d tree.
    """

    def __init__(self, partition, *, single_block_rows=_SINGLE_BLOCK_ROWS, leaf_size=_LEAF_SIZE):
        p = partition
        self.n_regions = int(p.n_regions)
        self.ntheta = int(p.ntheta)
        self.tol = float(p.tol)
        law_F0 = np.ascontiguousarray(p.law_F[:, 0, :], dtype=float).reshape(-1, self.ntheta)
        law_g0 = np.ascontiguousarray(p.law_g[:, 0], dtype=float).reshape(-1)
        self._law_F0, self._law_g0 = law_F0, law_g0
        self._nan = float("nan")
        self.uses_tree = False
        self._blocks: list[_Block] = []
        if self.n_regions == 0:
            return
        counts = np.diff(p.offsets)
        padded = int(self.n_regions * 8 * math.ceil(counts.max() / 8))
        if padded <= single_block_rows:
            self._blocks = [_Block(p, np.arange(self.n_regions), law_F0, law_g0)]
            return
        # Large partition: k-d tree over the bounding boxes, padded exactly like
        # Partition.search_tree (location tolerance in original units, with margin).
        self.uses_tree = True
        hw = 0.5 * (p.upper - p.lower)
        pad = 2.0 * p.tol * hw
        tree = SearchTree.build(p.bbox[:, 0] - pad, p.bbox[:, 1] + pad, p.lower, p.upper,
                                leaf_size=leaf_size)
        self._tree = tree
        # Plain lists: a Python walk indexes lists much faster than numpy arrays.
        self._dim = tree.split_dim.tolist()
        self._val = tree.split_val.tolist()
        self._left = tree.left.tolist()
        self._right = tree.right.tolist()
        block_of = [-1] * len(self._dim)
        for node in np.flatnonzero(tree.split_dim < 0):
            cand = tree.items[tree.leaf_start[node] : tree.leaf_stop[node]]
            if len(cand):
                block_of[int(node)] = len(self._blocks)
                self._blocks.append(_Block(p, np.sort(cand), law_F0, law_g0))
        self._block_of = block_of

    @classmethod
    def from_partition(cls, partition, **kwargs) -> FastLaw:
        """Precompute the fast evaluator of a :class:`~dipctl.mpqp.Partition`."""
        return cls(partition, **kwargs)

    # -- one state ---------------------------------------------------------------------------
    def _leaf_block(self, x):
        """The block of the tree leaf containing x (None if that leaf lists no region)."""
        xs = x.tolist() if isinstance(x, np.ndarray) else list(x)
        dim, val, left, right = self._dim, self._val, self._left, self._right
        node = 0
        d = dim[0]
        while d >= 0:
            node = left[node] if xs[d] <= val[node] else right[node]
            d = dim[node]
        b = self._block_of[node]
        return None if b < 0 else self._blocks[b]

    def u0(self, x) -> float:
        """First move u0 at one state; NaN outside every region.

        Parameters
        ----------
        x : ndarray, shape (ntheta,)
            float64 for the fastest path (anything ``np.dot`` accepts works).

        Returns
        -------
        float
        """
        if self.uses_tree:
            blk = self._leaf_block(x)
            if blk is None:
                return self._nan
        elif self._blocks:
            blk = self._blocks[0]
        else:
            return self._nan
        j = blk.first(x)
        if j < 0:
            return self._nan
        return float(blk.buf[blk.nrows + j]) + blk.g[j]

    def locate(self, x) -> int:
        """Region index at one state (lowest on shared facets), -1 outside."""
        if self.uses_tree:
            blk = self._leaf_block(x)
        else:
            blk = self._blocks[0] if self._blocks else None
        if blk is None or not np.isfinite(x).all():
            return -1
        j = blk.first(x)
        return -1 if j < 0 else blk.id_list[j]

    # -- many states ---------------------------------------------------------------------------
    def locate_u0_batch(self, X):
        """Region index and u0 of every state.

        Parameters
        ----------
        X : array_like, shape (n, ntheta)

        Returns
        -------
        idx : ndarray of int64, shape (n,)
            -1 outside every region.
        u : ndarray, shape (n,)
            NaN outside every region.
        """
        X = np.ascontiguousarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != self.ntheta:
            raise ValueError(f"X must have shape (n, {self.ntheta}), got {X.shape}")
        n = X.shape[0]
        idx = np.full(n, -1, dtype=np.int64)
        u = np.full(n, np.nan)
        if not self._blocks or n == 0:
            return idx, u
        if not self.uses_tree:
            blk = self._blocks[0]
            for s in range(0, n, _BATCH_ROWS):
                j, uu = blk.first_batch(X[s : s + _BATCH_ROWS])
                ok = j >= 0
                idx[s : s + _BATCH_ROWS] = np.where(ok, blk.ids[np.maximum(j, 0)], -1)
                u[s : s + _BATCH_ROWS] = uu
            return idx, u
        # Tree: descend vectorised, then evaluate each leaf's points with its block.
        leaf = self._tree.leaves(X)
        order = np.argsort(leaf, kind="stable")
        sorted_leaf = leaf[order]
        cuts = np.flatnonzero(np.diff(sorted_leaf)) + 1
        for group in np.split(order, cuts):
            b = self._block_of[int(leaf[group[0]])]
            if b < 0:
                continue
            blk = self._blocks[b]
            for s in range(0, len(group), _BATCH_ROWS):
                g = group[s : s + _BATCH_ROWS]
                j, uu = blk.first_batch(X[g])
                idx[g] = np.where(j >= 0, blk.ids[np.maximum(j, 0)], -1)
                u[g] = uu
        return idx, u

    def u0_batch(self, X) -> np.ndarray:
        """u0 at every state: ``X`` of shape (n, ntheta) -> shape (n,), NaN outside."""
        return self.locate_u0_batch(X)[1]

    def locate_batch(self, X) -> np.ndarray:
        """Region index of every state: shape (n,) int64, -1 outside."""
        return self.locate_u0_batch(X)[0]

    @property
    def stats(self) -> dict:
        """Sizes of the precomputed data (for reports)."""
        rows = sum(b.M.shape[0] for b in self._blocks)
        return {"regions": self.n_regions, "tree": self.uses_tree, "blocks": len(self._blocks),
                "packed_rows": rows, "bytes": int(sum(b.M.nbytes * 2 for b in self._blocks))}
