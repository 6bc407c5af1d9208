"""Fast evaluation of the explicit law's first move u0(x) over a :class:`~dipctl.mpqp.Partition`.

:meth:`Partition.evaluate` is general (any number of states, the full optimiser z) and costs
about 100 µs for one state, most of it numpy call overhead. :class:`FastLaw` precomputes
everything so that one state costs a handful of numpy calls and no allocation:

1. **Packed block.** The rows of a set of regions are padded to ``P`` rows per region (``P`` a
   multiple of 8; padding rows are ``0 · θ ≤ +inf``), and the u0 rows of the regions' laws are
   appended: one matrix ``M`` of shape ``(k·P + k, ntheta)``. One ``M @ x`` gives every row's
   ``A θ`` *and* every region's ``F_0 θ``.
2. **Violations as machine words.** ``A θ > b + 1e-12`` (a state is *really* inside a region
   when every slack ``b - A θ >= -1e-12``, as in :func:`dipctl.regions.choose_region`) is
   written into a bool buffer; viewed as ``uint64``, each region is ``P / 8`` words, all zero
   exactly when the region contains θ. OR-ing a region's words and taking ``argmin`` gives the
   *lowest* index of a region containing θ (``argmin`` returns the first minimum) -- the tie
   rule of :meth:`Partition.locate`. When no region really contains θ, the rare second rule of
   ``choose_region`` applies (the region with the largest smallest slack, if that is at least
   ``-tol``), computed exactly.
3. **Large partitions.** The partition's own k-d tree (:meth:`Partition.search_tree`) is walked
   in plain Python (a few list look-ups per level) to one leaf, which holds its own packed
   block of candidate regions (ascending, so the lowest index still wins).

The answer equals ``Partition.locate`` / ``Partition.evaluate(θ)[0]`` (same rows, same rules;
NaN outside every region) up to floating-point rounding of the dot products.

The single-state method :meth:`FastLaw.u0` writes into buffers owned by the object, so one
``FastLaw`` must not be used from several threads at once (make one per thread with
:meth:`FastLaw.from_partition`).
"""

from __future__ import annotations

import math

import numpy as np

from dipctl import regions as _regions

__all__ = ["FastLaw"]

_dot = np.dot
_greater = np.greater

#: Partitions with at most this many padded rows are checked in one block (no tree): one
#: matvec over every region is then cheaper than walking a tree.
_SINGLE_BLOCK_ROWS = 1024
#: Slack above -_TIE counts as really inside (the rule of dipctl.regions.choose_region).
_TIE = getattr(_regions, "_TIE", 1e-12)
#: States per chunk in the batched evaluation: about this many row values at once (a few MB).
_BATCH_ENTRIES = 600_000
#: Blocks with more padded rows than this search one state in two stages (8 rows per region
#: first, then the survivors' other rows).
_TWO_STAGE_ROWS = 4096
#: Largest memory (bytes, estimated) for the tree leaves' packed copies of their regions' rows.
_MAX_TREE_BYTES = 64_000_000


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
        ``b + 1e-12`` (``+inf`` on padding rows).
    g : list of float, length k
        u0 law offsets (``law_g[:, 0]``).
    """

    def __init__(self, partition, ids, law_F0, law_g0, exact=None):
        p = partition
        # The exact rule for the states the fast pass cannot decide: Partition.locate itself
        # when the block is the whole of a partition located with its tree, else locate_all
        # on the block's own rows (the same answer as the tree's leaf).
        self.exact = exact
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
            bt[j * P : j * P + (e - a)] = p.b[a:e] + _TIE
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
        self._init_reduced(p, ids)
        # The block's own rows, unpadded, for the exact rule (dipctl.regions.locate_all).
        rows = np.concatenate([np.arange(p.offsets[r], p.offsets[r + 1]) for r in ids])
        self.A_loc, self.b_loc = p.A[rows], p.b[rows]
        self.off_loc = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.tol = float(p.tol)
        # Single-state buffers and views into them (allocated once).
        self.buf = np.empty(k * P + k)
        self.rows = self.buf[: k * P]
        self.laws = self.buf[k * P :]  # u0 law values F0 x of every region, after first()
        self.laws_full = self.laws
        self.two_stage = k * P > _TWO_STAGE_ROWS
        if self.two_stage:
            self._init_two_stage(p, ids, law_F0)
        self.fast_box = (not self.two_stage) and self.W2 == 1 and 2 * nth <= 16
        if self.fast_box:
            self._init_fast_box(p, law_F0, ids)
        self.viol = np.empty(k * P, dtype=bool)
        words = self.viol.view(np.uint64).reshape(k, self.W)
        self.words = words
        self.word_cols = [words[:, w] for w in range(self.W)]
        self.ored = np.empty(k, dtype=np.uint64)

    def _init_two_stage(self, p, ids, law_F0):
        """Stage 1 of the one-state search in big blocks: each region's 8 rows most often
        violated at random states in the box (one word per region), and the u0 laws."""
        k, nth = len(ids), p.ntheta
        rng = np.random.default_rng(0)
        Xs = rng.uniform(p.lower, p.upper, (256, nth))
        M1 = np.zeros((k * 8 + k, nth))
        bt1 = np.full(k * 8, np.inf)
        for i, r in enumerate(ids):
            a, e = int(p.offsets[r]), int(p.offsets[r + 1])
            hits = (Xs @ p.A[a:e].T > p.b[a:e]).sum(axis=0)
            top = a + np.argsort(-hits, kind="stable")[:8]
            M1[i * 8 : i * 8 + len(top)] = p.A[top]
            bt1[i * 8 : i * 8 + len(top)] = p.b[top] + _TIE
        M1[k * 8 :] = law_F0[ids]
        self.M1, self.bt1 = M1, bt1
        self.buf1 = np.empty(k * 8 + k)
        self.rows1 = self.buf1[: k * 8]
        self.laws = self.buf1[k * 8 :]
        self.viol1 = np.empty(k * 8, dtype=bool)
        self.words1 = self.viol1.view(np.uint64)
        self.btl = self.b_loc + _TIE
        self.off_list = self.off_loc.tolist()

    def _first_two_stage(self, x):
        np.dot(self.M1, x, out=self.buf1)
        np.greater(self.rows1, self.bt1, out=self.viol1)
        A, btl, off = self.A_loc, self.btl, self.off_list
        for j in np.flatnonzero(self.words1 == 0).tolist():  # survivors, ascending
            a, e = off[j], off[j + 1]
            if not (A[a:e] @ x > btl[a:e]).any():
                return j
        return self._nearest(x)

    def _init_fast_box(self, p, law_F0, ids):
        """One-state search for states in the box: the non-face rows (8 per region, one word),
        then the 2 * ntheta box rows (two words), then the u0 laws -- one matvec, one compare,
        one argmin, no OR."""
        k, nth = self.k, p.ntheta
        A2 = self._A2  # (k*P2, ntheta) float64, P2 == 8
        box = np.zeros((16, nth))
        box[:nth] = np.eye(nth)
        box[nth : 2 * nth] = -np.eye(nth)
        btbox = np.full(16, np.inf)
        btbox[:nth] = p.upper
        btbox[nth : 2 * nth] = -np.asarray(p.lower)
        self.Mb = np.vstack([A2, box, law_F0[ids]])
        self.btb = np.concatenate([self.bt2, btbox])
        nb = k * 8 + 16
        self.bufb = np.empty(nb + k)
        self.rowsb = self.bufb[:nb]
        self.lawsb = self.bufb[nb:]
        self.violb = np.empty(nb, dtype=bool)
        self.wordsb = self.violb.view(np.uint64)
        self.regw = self.wordsb[:k]

    def first(self, x):
        """Position in the block of the first region containing x, or -1 (fills ``laws``)."""
        if self.two_stage:
            return self._first_two_stage(x)
        if self.fast_box:
            np.dot(self.Mb, x, out=self.bufb)
            np.greater(self.rowsb, self.btb, out=self.violb)
            wb, k = self.wordsb, self.k
            if not (wb[k] or wb[k + 1]):  # x is in the box: face rows hold, skip them
                self.laws = self.lawsb
                j = int(self.regw.argmin())
                return self._nearest(x) if self.regw[j] else j
        self.laws = self.laws_full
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
        if o[j]:
            return self._nearest(x)
        return j

    def _nearest(self, x):
        """No region really contains x: the nearest one within tol (choose_region's rule)."""
        if self.exact is not None:
            return int(self.exact(x))
        with np.errstate(all="ignore"):
            slack = self.b_loc - self.A_loc @ x
        worst = np.minimum.reduceat(slack, self.off_loc[:-1])
        return int(_regions.choose_region(worst[:, None], self.tol)[0])

    def _init_reduced(self, p, ids):
        """Rows for the batched float32 pass over states inside the parameter box.

        A row with a single nonzero entry ``a_j`` whose threshold lies beyond the box face
        (``a_j > 0`` and ``bt >= a_j * upper_j``, or ``a_j < 0`` and ``bt >= a_j * lower_j``)
        holds at every state inside the box, exactly (``a_j * x_j <= a_j * upper_j`` in IEEE
        arithmetic). Such rows (the box faces, about half of the study's rows) are left out of
        the float32 pass, which is only used for states inside the box.
        """
        k, nth = len(ids), p.ntheta
        keep_rows = []
        for r in ids:
            a, e = int(p.offsets[r]), int(p.offsets[r + 1])
            A, bt = p.A[a:e], p.b[a:e] + _TIE
            nnz = (A != 0).sum(axis=1)
            j = np.argmax(A != 0, axis=1)
            aj = A[np.arange(e - a), j]
            face = (nnz == 1) & (((aj > 0) & (bt >= aj * p.upper[j]))
                                 | ((aj < 0) & (bt >= aj * p.lower[j])))
            keep_rows.append(np.arange(a, e)[~face])
        P2 = 8 * max(1, math.ceil(max((len(x) for x in keep_rows), default=1) / 8))
        A2 = np.zeros((k * P2, nth))
        bt2 = np.full(k * P2, np.inf)
        for i, rows in enumerate(keep_rows):
            A2[i * P2 : i * P2 + len(rows)] = p.A[rows]
            bt2[i * P2 : i * P2 + len(rows)] = p.b[rows] + _TIE
        self.P2, self.W2 = P2, P2 // 8
        self._A2 = A2
        self.AT2_32 = np.ascontiguousarray(A2.T).astype(np.float32)
        self.bt2 = bt2
        self.row_l1_2 = float(np.abs(A2).sum(axis=1).max(initial=0.0))
        self.bt_max_2 = float(np.abs(bt2[np.isfinite(bt2)]).max(initial=0.0))
        self.lower = np.asarray(p.lower, float)
        self.upper = np.asarray(p.upper, float)

    def _first_words(self, viol, n, W=None):
        """First region with no flagged row, per state, and whether it has none (n,), (n,)."""
        W = self.W if W is None else W
        words = viol.view(np.uint64).reshape(n, self.k, W)
        o = words[:, :, 0]
        if W > 1:
            o = o | words[:, :, 1]  # plain ORs: much cheaper than np.bitwise_or.reduce
            for w in range(2, W):
                o |= words[:, :, w]
        j = np.argmin(o, axis=1)
        return j, o[np.arange(n), j] == 0

    def _f32_pass(self, Xs, AT32, bt, W, row_l1, bt_max):
        """Float32 pass: first region (n,), surely that region (n,), surely none (n,).

        ``bt`` holds ``b + 1e-12``; ``eps`` bounds float32's rounding of ``A x`` (about 30 times
        ``ntheta * 2^-24 * sum_j |a_j x_j|``, plus the thresholds' own rounding).
        """
        m = Xs.shape[0]
        scale = float(np.abs(Xs).max(initial=0.0))
        eps = 4e-6 * (row_l1 * scale + bt_max + self.tol)
        S = Xs.astype(np.float32) @ AT32  # (m, rows)
        j_lo, in_lo = self._first_words(S > (bt - eps).astype(np.float32), m, W)
        j_hi, in_hi = self._first_words(S > (bt + eps).astype(np.float32), m, W)
        sure = (j_lo == j_hi) & in_lo  # certainly inside region j_lo, the first one
        # For the others: does every region have a slack surely below -tol (no region within
        # tol either, so the answer is surely "none")?
        surely_none = np.zeros(m, dtype=bool)
        rest = np.flatnonzero(~sure)
        if len(rest):
            _, in_far = self._first_words(S[rest] > (bt + self.tol + eps).astype(np.float32),
                                          len(rest), W)
            surely_none[rest] = ~in_far
        return j_lo, sure, surely_none

    def first_batch(self, X):
        """Positions (-1 outside) and u0 values (NaN outside) for X of shape (n, ntheta).

        States inside the parameter box go through a float32 pass over the rows that are not
        box faces (see :meth:`_init_reduced`; about 10x faster than float64 here, and the row
        products dominate the cost), against thresholds moved by a margin ``eps`` that bounds
        float32's rounding error: a row is *surely violated* when ``A x > bt + eps`` and
        *possibly violated* when ``A x > bt - eps``. The first region with no possible
        violation is the exact answer when it is also the first region with no sure violation
        (every region before it is surely out). States where that fails (within ~eps of a
        facet), states in no region (the nearest region within tol may then be chosen), states
        outside the box and non-finite states go through :func:`dipctl.regions.locate_all`.
        """
        n = X.shape[0]
        j = np.full(n, -1, dtype=np.int64)
        with np.errstate(invalid="ignore"):
            inbox = (X >= self.lower).all(axis=1) & (X <= self.upper).all(axis=1)
        fast = np.flatnonzero(inbox)
        outside = np.flatnonzero(~inbox)
        redo = [np.zeros(0, dtype=np.int64)]
        if len(fast):
            # Inside the box: the rows that are not box faces suffice.
            Xf = X if len(fast) == n else X[fast]
            jf, sure, none = self._f32_pass(Xf, self.AT2_32, self.bt2, self.W2,
                                            self.row_l1_2, self.bt_max_2)
            j[fast[sure]] = jf[sure]  # (surely-none states keep -1)
            redo.append(fast[~sure & ~none])
        if len(outside):
            # Outside the box (but near it, a region may still be within tol): every row, and
            # a third threshold that proves "no region within tol" for most of these states.
            Xo = X[outside]
            with np.errstate(invalid="ignore"):
                ok = np.isfinite(Xo).all(axis=1) & (np.abs(Xo).max(axis=1) < 1e18)
            redo.append(outside[~ok])
            out_ok, Xo = outside[ok], Xo[ok]
            if len(out_ok):
                jo, sure, none = self._f32_pass(Xo, self.AT32, self.bt, self.W, self.row_l1,
                                                self.bt_max)
                j[out_ok[sure]] = jo[sure]  # (surely-none states keep -1)
                redo.append(out_ok[~sure & ~none])
        redo = np.concatenate(redo)
        if len(redo):
            # Exactly as Partition.locate: the lowest region really containing the state, else
            # the nearest within tol, else none.
            with np.errstate(all="ignore"):  # inf * 0 in a non-finite state
                if self.exact is not None:  # the whole partition: block position = index
                    j[redo] = self.exact(X[redo])
                else:
                    j[redo] = _regions.locate_all(self.A_loc, self.b_loc, self.off_loc,
                                                  X[redo], self.tol)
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

    def __init__(self, partition, *, single_block_rows=_SINGLE_BLOCK_ROWS,
                 max_tree_bytes=_MAX_TREE_BYTES):
        self._setup(partition, single_block_rows, max_tree_bytes)
        self._bind_fast_box()

    def _setup(self, partition, single_block_rows, max_tree_bytes):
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
        tree = p.search_tree() if padded > single_block_rows else None
        if tree is not None:
            # The tree's leaves each get their own packed copy of their candidates' rows: on
            # partitions of long thin regions (the cart-bounded problems) nearly every region
            # is listed in every leaf and the copies would take gigabytes. Then one block over
            # all regions is used instead (its exact path is Partition.locate itself, so the
            # answers stay those of the tree).
            leaves = np.flatnonzero(tree.split_dim < 0)
            packed = 0
            for node in leaves:
                cand = tree.items[tree.leaf_start[node] : tree.leaf_stop[node]]
                if len(cand):
                    packed += len(cand) * 8 * math.ceil(int(counts[cand].max()) / 8)
            if packed * self.ntheta * 8 * 3 > max_tree_bytes:
                tree = None
        if tree is None:
            exact = p.locate if self.n_regions >= p.TREE_MIN_REGIONS else None
            self._blocks = [_Block(p, np.arange(self.n_regions), law_F0, law_g0, exact)]
            return
        # Large partition: the partition's own k-d tree over the bounding boxes, so that every
        # state is checked against the same candidate regions as in Partition.locate.
        self.uses_tree = True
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

    def _bind_fast_box(self):
        """The single block's in-box search data as one tuple (None if it has none)."""
        self._fb = None
        if not self.uses_tree and len(self._blocks) == 1 and self._blocks[0].fast_box:
            b = self._blocks[0]
            self._fb = (b.Mb, b.bufb, b.rowsb, b.btb, b.violb, b.wordsb, b.k, b.regw, b.lawsb,
                        b.g)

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
        fb = self._fb
        if fb is not None:
            # The common case, inlined (every attribute bound once, positional out= args):
            # one matvec, one compare, two word tests and an argmin.
            Mb, bufb, rowsb, btb, violb, wb, k, regw, lawsb, g = fb
            _dot(Mb, x, bufb)
            _greater(rowsb, btb, violb)
            if not (wb[k] or wb[k + 1]):
                j = regw.argmin()
                if not regw[j]:
                    return float(lawsb[j]) + g[j]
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
        return float(blk.laws[j]) + blk.g[j]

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
            step = max(16, _BATCH_ENTRIES // blk.nrows)
            for s in range(0, n, step):
                j, uu = blk.first_batch(X[s : s + step])
                ok = j >= 0
                idx[s : s + step] = np.where(ok, blk.ids[np.maximum(j, 0)], -1)
                u[s : s + step] = uu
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
            step = max(16, _BATCH_ENTRIES // blk.nrows)
            for s in range(0, len(group), step):
                g = group[s : s + step]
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
