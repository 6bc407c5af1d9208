"""Fast evaluation of the explicit law's first move u0(x) over a :class:`~dipctl.mpqp.Partition`.

:meth:`Partition.evaluate` is general (any number of states, the full optimiser z) and costs
about 100 µs for one state, most of it numpy call overhead. :class:`FastLaw` precomputes
everything so that one state costs a handful of numpy calls and no allocation.

**The rules.** A state is *really* inside a region when every slack ``b - A θ >= -1e-12``
(:func:`dipctl.regions.choose_region`); the answer is the *lowest* index of a region really
containing θ (the tie rule of :meth:`Partition.locate` on shared facets); when no region does,
the region with the largest smallest slack if that is at least ``-tol``; else none (NaN, -1).
Every path below gives that answer exactly, up to floating-point rounding of the dot products.

**Small partitions** (at most ``single_block_rows`` padded rows, e.g. the study's 19 regions):

1. *Packed block.* The rows of the regions are padded to ``P`` rows per region (``P`` a
   multiple of 8; padding rows are ``0 · θ ≤ +inf``), and the u0 rows of the regions' laws are
   appended: one matrix ``M`` of shape ``(k·P + k, ntheta)``. One ``M @ x`` gives every row's
   ``A θ`` *and* every region's ``F_0 θ``.
2. *Violations as machine words.* ``A θ > b + 1e-12`` is written into a bool buffer; viewed
   as ``uint64``, each region is ``P / 8`` words, all zero exactly when the region contains
   θ; ``argmin`` over the OR-ed words gives the lowest such region (``argmin`` returns the
   first minimum). When none really contains θ, the second rule is computed exactly.
3. *Batches* (:class:`_SmallBatch`): the regions most likely to hold a state (sampled
   uniformly in the box) are tried first, a few per matrix product, in float32 with a bound
   on its rounding; a state surely deep inside one of them is settled there, which is exact
   because a region is tried only when no lower region can reach into it
   (:func:`dipctl.regions.certify_disjoint`). The few states left go through the block's
   exact search.

**Large partitions** use the partition's :class:`dipctl.regions.HyperplaneTree` (oblique
splits along facet normals, then per-leaf interval filters that leave ~2 candidate regions of
hundreds):

4. *One state*: first the previous state's region (the closed loop's common case): if x is
   deep inside it (every slack above ``_DEEP``), that region is the answer, with one matvec.
   This is exact because a region is used so only once no lower region is certified to reach
   into it that deep (:meth:`FastLaw._warm_safe`, built over the first such hits). Otherwise
   ``y = D x`` (one matvec), a plain-Python walk (list look-ups), the leaf's filters by
   ``bisect`` on plain lists with the masks as Python ints, then the surviving regions in
   ascending order, each checked with one matvec of its own rows (and its u0 row), the first
   that really contains x wins; if none, the second rule over the survivors (which include
   every region within tol). On the sliver-bounded constrained partitions ~24 regions survive
   the filters (of ~270 per leaf), so a state far from the previous one costs ~50 µs.
5. *Batches* (:class:`_TreeBatch`): first the ordered pass of 3. over the most likely
   regions, then for the other states the same as 4., vectorised: the walk level by level,
   the filters by grid look-up, the surviving (state, region) pairs checked region by region
   in float32 with the rounding bound (float64 where undecided); a region of many rows first
   with its screen, the 8 rows that reject most random states around it, so that the pairs
   it surely rejects never meet its other rows (:func:`_screen_rows`).

The single-state methods write into buffers owned by the object, so one ``FastLaw`` must not
be used from several threads at once (make one per thread with :meth:`FastLaw.from_partition`;
the tree is built once per partition and shared).
"""

from __future__ import annotations

import math
from bisect import bisect_right as _bisect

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
#: States per chunk in the batched tree path (bounds the memory).
_BATCH_STATES = 200_000
#: States per chunk in the batched search of small partitions (arrays stay in cache).
_SMALL_CHUNK = 16_384
#: Relative bound (twice float32's worst case) used for the float32 passes.
_F32_EPS = 1e-6
#: "Deep inside" a region (ordered search): every slack above this (scaled units) beyond _TIE.
#: Above the overlap rounding leaves between neighbours (measured up to ~1e-6 on the
#: cart-bounded problems), so that their certificates hold.
_DEEP = 1e-5
#: Random states (uniform in the box) that rank the regions by how often they hold a state.
_SAMPLES = 20_000
#: Rows of a region's screen (see _screen_rows; regions of at most twice as many rows have
#: none), and the fewest states a batched check of a region screens first.
_SCREEN_ROWS = 8
_SCREEN_MIN_PAIRS = 16
#: Pairs certified per one-state call while a region's certificate is being built (see
#: FastLaw._warm_safe): one LP, about 0.3 ms on the constrained partitions.
_CERTIFY_PAIRS = 1


def _face_rows(p):
    """Rows that hold at every state inside the box, exactly: (total_rows,) bool.

    A row with a single nonzero entry ``a_j`` whose threshold lies beyond the box face
    (``a_j > 0`` and ``bt >= a_j * upper_j``, or ``a_j < 0`` and ``bt >= a_j * lower_j``,
    ``bt = b + 1e-12``) holds in IEEE arithmetic (``a_j * x_j <= a_j * upper_j``): the box
    faces, about half of the study's rows.
    """
    A, bt = p.A, p.b + _TIE
    nnz = (A != 0).sum(axis=1)
    j = np.argmax(A != 0, axis=1)
    aj = A[np.arange(len(A)), j]
    lower, upper = np.asarray(p.lower, float), np.asarray(p.upper, float)
    return (nnz == 1) & (((aj > 0) & (bt >= aj * upper[j])) | ((aj < 0) & (bt >= aj * lower[j])))


def _u0_at(X, idx, F0, g0):
    """u0 of each state by the law of its region ``idx`` (NaN where idx < 0): only the chosen
    region's law, as (n, ntheta) gathered rows and one row-wise dot. Shapes: X (n, ntheta),
    idx (n,), F0 (k, ntheta), g0 (k,); returns (n,)."""
    jj = np.maximum(idx, 0)
    with np.errstate(all="ignore"):
        u = np.einsum("ij,ij->i", X, F0[jj]) + g0[jj]
    u[idx < 0] = np.nan
    return u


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
        self.fast_box = self.W2 == 1 and 2 * nth <= 16
        if self.fast_box:
            self._init_fast_box(p, law_F0, ids)
        self.viol = np.empty(k * P, dtype=bool)
        words = self.viol.view(np.uint64).reshape(k, self.W)
        self.words = words
        self.word_cols = [words[:, w] for w in range(self.W)]
        self.ored = np.empty(k, dtype=np.uint64)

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

        The rows that hold on the whole box (:func:`_face_rows`) are left out of the float32
        pass, which is only used for states inside the box.
        """
        k, nth = len(ids), p.ntheta
        keep = ~_face_rows(p)
        keep_rows = [np.arange(a, e)[keep[a:e]]
                     for a, e in zip(p.offsets[ids], p.offsets[ids + 1], strict=True)]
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
        return j, _u0_at(X, j, self.F0, self.g_arr)


def partition_tree(partition, **options) -> _regions.HyperplaneTree:
    """The :class:`~dipctl.regions.HyperplaneTree` of a partition, built on first use and kept
    in the partition's own cache (building costs ~1 s per 1000 regions; the tree depends on
    nothing but the partition). ``options`` (keyword arguments of
    :meth:`HyperplaneTree.build`) give a fresh tree, not cached."""
    p = partition
    cache = getattr(p, "_cache", None)
    if not options and cache is not None and "hyperplane_tree" in cache:
        return cache["hyperplane_tree"]
    tree = _regions.HyperplaneTree.build(p.A, p.b, p.offsets, p.lower, p.upper,
                                         p.chebyshev_centre, p.tol, **options)
    if not options and cache is not None:
        cache["hyperplane_tree"] = tree
    return tree


#: Set bits of a byte: their number, and their positions (padded with 0).
_POPCOUNT = np.array([bin(v).count("1") for v in range(256)], dtype=np.int64)
_BITPOS = np.array([[j for j in range(8) if v >> j & 1] + [0] * (8 - bin(v).count("1"))
                    for v in range(256)], dtype=np.int64)


class FastLaw:
    """u0(x) of an explicit law, for one state or a batch, as fast as numpy allows.

    Build with :meth:`from_partition`. Same answers as ``partition.evaluate(x)[..., 0]`` and
    ``partition.locate(x)`` (same tolerance, lowest index on shared facets, NaN / -1 outside).

    Attributes
    ----------
    n_regions, ntheta : int
    tol : float
    uses_tree : bool
        True when the partition is large enough for the search tree
        (:class:`dipctl.regions.HyperplaneTree`).
    """

    def __init__(self, partition, *, single_block_rows=_SINGLE_BLOCK_ROWS, tree_options=None):
        p = partition
        self.n_regions = int(p.n_regions)
        self.ntheta = int(p.ntheta)
        self.tol = float(p.tol)
        law_F0 = np.ascontiguousarray(p.law_F[:, 0, :], dtype=float).reshape(-1, self.ntheta)
        law_g0 = np.ascontiguousarray(p.law_g[:, 0], dtype=float).reshape(-1)
        self._law_F0, self._law_g0 = law_F0, law_g0
        self._nan = float("nan")
        self._partition = p
        self._batch = None
        self._shared = not tree_options
        self.uses_tree = False
        self._blocks: list[_Block] = []
        self._fb = None
        if self.n_regions == 0:
            return
        counts = np.diff(p.offsets)
        padded = int(self.n_regions * 8 * math.ceil(counts.max() / 8))
        if padded <= single_block_rows:
            exact = p.locate if self.n_regions >= p.TREE_MIN_REGIONS else None
            self._blocks = [_Block(p, np.arange(self.n_regions), law_F0, law_g0, exact)]
            self._bind_fast_box()
        else:
            self._setup_tree(p, partition_tree(p, **(tree_options or {})))

    def _bind_fast_box(self):
        """The single block's in-box search data as one tuple (None if it has none)."""
        b = self._blocks[0]
        if b.fast_box:
            self._fb = (b.Mb, b.bufb, b.rowsb, b.btb, b.violb, b.wordsb, b.k, b.regw, b.lawsb,
                        b.g)

    def _setup_tree(self, p, tree):
        """Plain-Python copies of the tree for the one-state walk, and per-region checks."""
        self.uses_tree = True
        self._tree = tree
        self._A, self._b = p.A, p.b
        self._offsets = np.asarray(p.offsets, dtype=np.int64)
        self._D = np.ascontiguousarray(tree.directions)
        # Plain lists: a Python walk indexes lists much faster than numpy arrays.
        self._dim = tree.split_dim.tolist()
        self._val = tree.split_val.tolist()
        self._left = tree.left.tolist()
        self._right = tree.right.tolist()
        self._leaf_of = tree.leaf_index.tolist()
        # Each leaf: its regions, a mask with one bit per region, and its filters as
        # (direction, breakpoints, masks) with the masks as Python ints (any width; & is fast).
        self._lists, self._full, self._filters = [], [], []
        nf = tree.n_filter
        for node in np.flatnonzero(tree.split_dim < 0):
            li = int(tree.leaf_index[node])
            lst = tree.items[tree.leaf_start[node] : tree.leaf_stop[node]].tolist()
            W = int(tree.filter_words[li])
            filt = []
            for slot in range(nf):
                d = int(tree.filter_dims[li, slot])
                if d < 0:
                    break
                f = li * nf + slot
                pts = tree.filter_points[tree.filter_start[f] : tree.filter_start[f + 1]]
                words = tree.masks[tree.mask_start[f] : tree.mask_start[f + 1]].reshape(-1, W)
                ints = [int.from_bytes(w.astype("<u8").tobytes(), "little") for w in words]
                filt.append((d, pts.tolist(), ints))
            self._lists.append(lst)
            self._full.append((1 << len(lst)) - 1)
            self._filters.append(filt)
        # Each region's rows and u0 law row in one matrix (one matvec checks it and gives
        # F0 x), with its own buffers.
        self._reg = []
        off = self._offsets
        screens = _partition_screens(p)
        for r in range(self.n_regions):
            a, e = int(off[r]), int(off[r + 1])
            M = np.vstack([p.A[a:e], self._law_F0[r][None]])
            buf = np.empty(e - a + 1)
            srows = screens[r]
            screen = None if srows is None else (
                p.A[srows], p.b[srows] + _TIE, np.empty(len(srows)),
                np.empty(len(srows), dtype=bool), bytes(len(srows)))
            self._reg.append((M, p.b[a:e] + _TIE, buf, buf[: e - a],
                              np.empty(e - a, dtype=bool), float(self._law_g0[r]),
                              bytes(e - a), p.b[a:e] - _DEEP, screen))
        self._last = -1  # the region of the previous state, if safe (see _u0_tree)
        # region -> True / False (may a state deep inside it be settled there), or the pairs
        # still to certify (see _warm_safe)
        self._safe = {}

    @classmethod
    def from_partition(cls, partition, **kwargs) -> FastLaw:
        """Precompute the fast evaluator of a :class:`~dipctl.mpqp.Partition`."""
        return cls(partition, **kwargs)

    # -- one state ---------------------------------------------------------------------------
    def _survivors(self, y):
        """Leaf's region list and the filter mask (an int, bit j: list[j]) of a state's y."""
        dim, val, left, right = self._dim, self._val, self._left, self._right
        node = 0
        d = dim[0]
        while d >= 0:
            node = left[node] if y[d] <= val[node] else right[node]
            d = dim[node]
        li = self._leaf_of[node]
        m = self._full[li]
        for d, pts, masks in self._filters[li]:
            m &= masks[_bisect(pts, y[d])]
            if not m & (m - 1):  # at most one survivor left
                break
        return self._lists[li], m

    def _tree_exact(self, x, lst, m):
        """Region at one state by both rules of choose_region over the surviving regions
        ``m`` of the leaf's list ``lst`` (which include every region within tol of x): the
        rare path, when none of them really contains x. -1 if none is within tol. A region
        whose screen (_screen_rows) shows a row violated by more than tol is not within tol."""
        ids = []
        reach = self.tol + 1e-9  # (a margin over the screen products' rounding)
        for j in range(m.bit_length()):
            if m >> j & 1:
                scr = self._reg[lst[j]][8]
                if scr is None or (scr[0] @ x - scr[1]).max() <= reach:
                    ids.append(lst[j])
        if not ids:
            return -1
        off, A, b = self._offsets, self._A, self._b
        with np.errstate(all="ignore"):
            worst = [float((b[off[r] : off[r + 1]] - A[off[r] : off[r + 1]] @ x).min())
                     for r in ids]
        return int(_regions.choose_from_pairs(np.zeros(len(ids), dtype=np.int64),
                                              np.array(ids, dtype=np.int64),
                                              np.array(worst), 1, self.tol)[0])

    def _u0_tree(self, x):
        reg = self._reg
        if self._last >= 0:
            # Closed loop: the state is usually still in the previous state's region. Deep
            # inside it (every slack above _DEEP), and once no lower region is certified to
            # reach that deep into it (_warm_safe), that region is the answer by both rules,
            # with one matvec.
            M, _, buf, rows, viol, g, clear, bdeep, _ = reg[self._last]
            _dot(M, x, buf)
            _greater(rows, bdeep, viol)
            if viol.tobytes() == clear and self._warm_safe(self._last):
                u = float(buf[-1]) + g
                if u - u == 0:
                    return u
        r, direct = self._tree_search(x)
        if r < 0:
            return self._nan
        if direct:  # the region's buffer holds F0 x
            u = float(reg[r][2][-1]) + reg[r][5]
            if u - u == 0:
                self._last = r
                return u
            return self._nan  # (inf or NaN in x)
        return float(self._law_F0[r] @ x) + reg[r][5]

    def _tree_search(self, x):
        """Region at one state by the tree: (region, direct). ``direct``: the region is the
        first surviving one that really contains x, found by its own check (its buffer then
        holds its rows' products and F0 x); else the region is by the second rule
        (:meth:`_tree_exact`), -1 if none is within tol (or x is not finite).
        """
        reg = self._reg
        y = _dot(self._D, x).tolist()
        lst, m = self._survivors(y)
        m0 = m
        while m:
            low = m & -m
            r = lst[low.bit_length() - 1]
            M, bt, buf, rows, viol, _, clear, _, scr = reg[r]
            if scr is not None:
                # The region's screen first (_screen_rows): one of its rows violated, and the
                # region does not really contain x.
                Ms, bs, sbuf, sviol, sclear = scr
                _dot(Ms, x, sbuf)
                _greater(sbuf, bs, sviol)
                if sviol.tobytes() != sclear:
                    m ^= low
                    continue
            _dot(M, x, buf)
            _greater(rows, bt, viol)
            if viol.tobytes() == clear:  # no row violated (faster than viol.any())
                return r, True
            m ^= low
        if not math.isfinite(sum(y)):
            return -1, False
        return self._tree_exact(x, lst, m0), False

    def _warm_safe(self, r):
        """Whether no lower region reaches into region r deeper than _DEEP (so a state
        deep inside r belongs to r by the lowest-index rule): the tree's certified intervals
        separate most lower regions from r, an LP certifies each of the others
        (:func:`dipctl.regions.certify_disjoint`, ~0.3 ms a pair). Asked only when a state is
        deep inside the previous state's region r (random states rarely are but in the largest
        regions; a closed loop is, in the few regions it stays in). The LPs are spread over
        such calls, _CERTIFY_PAIRS at a time, so that no call pays for all of them (a region
        can have hundreds): until its certificate is complete, r is not used this way (the
        call takes the ordinary search) and the answer is False.
        """
        todo = self._safe.get(r)
        if todo is None:
            lo, hi = self._tree.lo, self._tree.hi
            near = np.flatnonzero(~((lo[:r] > hi[r]) | (hi[:r] < lo[r])).any(axis=1))
            todo = np.column_stack([near, np.full(len(near), r)])
        if todo is True or todo is False:
            return todo
        p = self._partition
        chunk, todo = todo[:_CERTIFY_PAIRS], todo[_CERTIFY_PAIRS:]
        if not _regions.certify_disjoint(p.A, p.b, p.offsets, p.lower, p.upper, chunk,
                                         _DEEP).all():
            todo = False
        elif not len(todo):
            todo = True
        self._safe[r] = todo
        return todo is True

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
            return self._u0_tree(x)
        if not self._blocks:
            return self._nan
        blk = self._blocks[0]
        j = blk.first(x)
        if j < 0:
            return self._nan
        return float(blk.laws[j]) + blk.g[j]

    def locate(self, x) -> int:
        """Region index at one state (lowest on shared facets), -1 outside."""
        if not self._blocks and not self.uses_tree:
            return -1
        if not np.isfinite(x).all():
            return -1
        if not self.uses_tree:
            blk = self._blocks[0]
            j = blk.first(x)
            return -1 if j < 0 else blk.id_list[j]
        return self._tree_search(x)[0]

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
        if n == 0 or not (self._blocks or self.uses_tree):
            return idx, u
        batch = self._batch_search()
        if not self.uses_tree:
            for s in range(0, n, batch.chunk):
                idx[s : s + batch.chunk], u[s : s + batch.chunk] = batch.locate_u0(
                    X[s : s + batch.chunk])
            return idx, u
        for s in range(0, n, batch.chunk):
            Xc = X[s : s + batch.chunk]
            with np.errstate(all="ignore"):  # (the grid look-ups need finite states)
                finite = np.isfinite(Xc).all(axis=1)
            if not finite.all():
                Xc = np.where(finite[:, None], Xc, 0.0)
            idx[s : s + len(Xc)] = np.where(finite, batch.locate(Xc), -1)
        return idx, _u0_at(X, idx, self._law_F0, self._law_g0)

    def _batch_search(self):
        """The batched search (built on first use: it samples the partition and certifies
        pairs of regions, which one-state use does not need)."""
        if self._batch is None:
            # Kept in the partition's cache like the tree (it holds no buffers: several
            # FastLaws of one partition, in several threads, share it), unless the tree is a
            # custom one.
            cache = getattr(self._partition, "_cache", None)
            key = "fastlaw_tree_batch" if self.uses_tree else "fastlaw_small_batch"
            if self._shared and cache is not None and key in cache:
                self._batch = cache[key]
            elif self.uses_tree:
                self._batch = _TreeBatch(self._partition, self._tree)
            else:
                self._batch = _SmallBatch(self._partition, self._blocks[0])
            if self._shared and cache is not None:
                cache[key] = self._batch
        return self._batch

    def u0_batch(self, X) -> np.ndarray:
        """u0 at every state: ``X`` of shape (n, ntheta) -> shape (n,), NaN outside."""
        return self.locate_u0_batch(X)[1]

    def locate_batch(self, X) -> np.ndarray:
        """Region index of every state: shape (n,) int64, -1 outside."""
        return self.locate_u0_batch(X)[0]

    @property
    def stats(self) -> dict:
        """Sizes of the precomputed data (for reports)."""
        if self.uses_tree:
            t = self._tree
            return {"regions": self.n_regions, "tree": True, "directions": len(t.directions),
                    "leaves": int(t.stats["leaves"]), "depth": int(t.stats["depth"]),
                    "listed": int(t.stats["items"]), "filter_bytes": int(t.stats["filter_bytes"]),
                    "build_seconds": float(t.stats["build_seconds"])}
        rows = sum(b.M.shape[0] for b in self._blocks)
        return {"regions": self.n_regions, "tree": False, "blocks": len(self._blocks),
                "packed_rows": rows, "bytes": int(sum(b.M.nbytes * 2 for b in self._blocks))}


def _screen_rows(p, r, samples=256):
    """The rows of region r (indices into ``p.A``) that reject most states near it outside
    it, _SCREEN_ROWS of them, chosen greedily over random states in its bounding box widened by
    half; None for a region of at most twice as many rows. The sliver-bounded regions of the
    constrained partitions have ~110 rows, of which two or three (the slab's sides) reject
    nearly every such state, so a check that tries these rows first rarely needs the others.
    """
    rows = _SCREEN_ROWS
    a, e = int(p.offsets[r]), int(p.offsets[r + 1])
    if e - a <= 2 * rows or rows <= 0:
        return None
    lo, hi = p.bbox[r, 0], p.bbox[r, 1]
    mid, half = 0.5 * (lo + hi), 0.75 * (hi - lo)
    rng = np.random.default_rng(r)
    S = np.clip(mid + half * rng.uniform(-1.0, 1.0, (samples, p.ntheta)), p.lower, p.upper)
    V = S @ p.A[a:e].T > p.b[a:e] + _TIE
    V = V[V.any(axis=1)]
    chosen = []
    while len(V) and len(chosen) < rows:
        q = int(V.sum(axis=0).argmax())
        chosen.append(a + q)
        V = V[~V[:, q]]
    return np.array(chosen, dtype=np.int64) if chosen else None


def _partition_screens(p):
    """:func:`_screen_rows` of every region, computed once per partition and kept in its
    cache (the one-state search and the batched checks both use them)."""
    cache = getattr(p, "_cache", None)
    key = ("fastlaw_screens", _SCREEN_ROWS)
    if cache is not None and key in cache:
        return cache[key]
    screens = [_screen_rows(p, r) for r in range(int(p.n_regions))]
    if cache is not None:
        cache[key] = screens
    return screens


class _RegionChecks:
    """Every region's rows for batched exact checks.

    Rows are padded to a multiple of 8 per region (``0 · θ <= +inf``), so that a state's
    row flags are whole 64-bit words. The products go through float32 (float64 GEMM with 6
    columns is 3-6x slower here), with ``eps``, a bound on float32's rounding: ``8 u sum_j
    |a_j| |x_j|`` for the conversions, products and sum (``u = 2^-24``) plus the threshold's
    and the subtraction's rounding; twice that is used, for ``|x_j| <= xlim_j`` (twice the
    box). A row is surely satisfied when ``A x - bt <= -eps`` in float32 and surely violated
    when ``A x - bt > eps`` (``bt = b + 1e-12``); states in between, or outside xlim, are
    checked in float64.

    Per region r: ``AT[r]``, ``bt[r]`` (float64, (ntheta, P), (P,)), ``AT32[r]``, ``bt32[r]``,
    ``eps[r]`` (its largest row bound), ``hi32[r] = bt + eps`` and ``deep32[r] = bt - _DEEP -
    eps`` (per row), ``W[r] = P / 8``.
    """

    def __init__(self, p, inbox=False):
        self.lower, self.upper = np.asarray(p.lower, float), np.asarray(p.upper, float)
        self.inbox = inbox
        self.xlim = 2.0 * np.maximum(np.abs(self.lower), np.abs(self.upper))
        off = np.asarray(p.offsets, dtype=np.int64)
        # With inbox=True only states inside the box are checked, and the rows that hold on
        # the whole box are left out (fewer rows, often one word per region).
        keep = ~_face_rows(p) if inbox else np.ones(len(p.b), dtype=bool)
        self.kept = keep
        self.AT, self.bt, self.AT32, self.bt32, self.eps = [], [], [], [], []
        self.hi32, self.deep32, self.W = [], [], []
        self.tol32 = np.float32(p.tol)
        for r in range(int(p.n_regions)):
            rows = np.arange(off[r], off[r + 1])[keep[off[r] : off[r + 1]]]
            k = len(rows)
            P = 8 * max(1, math.ceil(k / 8))
            AT = np.zeros((p.ntheta, P))
            AT[:, :k] = p.A[rows].T
            bt = np.full(P, np.inf)
            bt[:k] = p.b[rows] + _TIE
            eps = _F32_EPS * (np.abs(AT).T @ self.xlim + np.abs(bt[:k]).max(initial=0.0))
            self.AT.append(AT)
            self.bt.append(bt)
            self.AT32.append(AT.astype(np.float32))
            self.bt32.append(bt.astype(np.float32))
            self.eps.append(np.float32(1.01 * eps.max(initial=0.0)))
            with np.errstate(invalid="ignore"):  # (inf - inf on padding rows: inf)
                self.hi32.append((bt + eps).astype(np.float32))
                self.deep32.append((bt - _DEEP - eps).astype(np.float32))
            self.W.append(P // 8)
        # Screens (see _screen_rows) for the checks over all rows; with inbox=True the rows
        # differ and no screen is used.
        self.screen = [None] * int(p.n_regions)
        for r, rows in enumerate([] if inbox else _partition_screens(p)):
            if rows is not None:
                cols = rows - off[r]
                self.screen[r] = (np.ascontiguousarray(self.AT32[r][:, cols]),
                                  self.bt32[r][cols])

    def near(self, X):
        """States these checks may handle: (n,) bool (inside the box with inbox=True, else
        within xlim; never non-finite ones)."""
        with np.errstate(invalid="ignore"):
            if self.inbox:
                return (X >= self.lower).all(axis=1) & (X <= self.upper).all(axis=1)
            return (np.abs(X) <= self.xlim).all(axis=1)

    @staticmethod
    def _any(viol, W):
        """Any row flagged, per state: (n, P) bool -> (n,) bool, P = 8 W."""
        w = viol.view(np.uint64)
        if W == 1:
            return w[:, 0] != 0
        if W == 2:
            return (w[:, 0] | w[:, 1]) != 0
        return w.any(axis=1)

    def inside(self, r, X, X32, st, near):
        """Which of the states ``st`` region r really contains (``A x <= b + 1e-12``), and
        which it surely does not hold within tol either (a row violated by more than tol):
        (n_r,) bool, (n_r,) bool. X (n, ntheta) float64, X32 its float32 copy, near =
        self.near(X)."""
        e = self.eps[r]  # (with the subtraction's rounding, still within eps)
        scr = self.screen[r]
        if scr is not None and len(st) >= _SCREEN_MIN_PAIRS:
            # The screen first: a state one of its rows surely violates is out (and beyond
            # tol if by more than tol); only the others get every row.
            Ss = X32[st] @ scr[0]
            Ss -= scr[1]
            ms = Ss.max(axis=1)
            rest = np.flatnonzero(~(ms > e) | ~near[st])
            inside = np.zeros(len(st), dtype=bool)
            beyond = ms > self.tol32 + e
            if len(rest):
                inside[rest], beyond[rest] = self._inside_all_rows(r, X, X32, st[rest], near, e)
            return inside, beyond
        return self._inside_all_rows(r, X, X32, st, near, e)

    def _inside_all_rows(self, r, X, X32, st, near, e):
        """:meth:`inside` with every row of region r."""
        S = X32[st] @ self.AT32[r]  # (n_r, P)
        S -= self.bt32[r]
        m = S.max(axis=1)  # largest violation, float32 (NaN: undecided)
        inside = m <= -e  # every row surely satisfied
        out = m > e  # some row surely violated
        beyond = (m > self.tol32 + e) & near[st]  # ... by more than tol
        redo = np.flatnonzero(~(inside | out) | ~near[st])
        if len(redo):
            with np.errstate(over="ignore", invalid="ignore"):
                inside[redo] = ((X[st[redo]] @ self.AT[r]) <= self.bt[r]).all(axis=1)
        return inside, beyond


class _OrderedGroups:
    """Regions tried one group after another, most likely first, on states inside the box.

    A state surely *deep* inside a region (every slack above ``_DEEP``: float32 with the
    rounding bound of :class:`_RegionChecks`, rows that are box faces left out) is settled
    there. That is exact because, for each region, every lower region that can hold the state
    is certified not to reach that deep (:func:`_safe_order`), except a few that overlap it
    (``overlaps``): a state settled in such a region that is not surely outside them is
    handed back. The other states go on to the next group (a state near the boundary of a
    region of one group may still be deep inside a later one: then that is its lowest region,
    by the same certificates), and what is left at the end needs the full search. The box is
    tested first (its faces, same rounding bound, NaN-safe through ``<=``; inside the first
    group's product when its regions are one word each): states not surely inside it are
    returned apart.
    """

    group = 4
    words = 8
    full = np.uint64(0x0101010101010101)  # a word of 8 rows, all satisfied

    def __init__(self, checks, regions, overlaps=None, samples=None):
        self.checks = checks
        self.overlaps = overlaps or {}
        n = checks.AT32[0].shape[0] if checks.AT32 else 0
        lower, upper = checks.lower, checks.upper
        nb = math.ceil(2 * n / 8)  # words of box faces
        box_AT = np.zeros((n, 8 * nb), dtype=np.float32)
        box_AT[:, :n] = np.eye(n)
        box_AT[:, n : 2 * n] = -np.eye(n)
        eps = _F32_EPS * (checks.xlim + np.maximum(np.abs(lower), np.abs(upper)))
        box_deep = np.full(8 * nb, np.inf, dtype=np.float32)
        box_deep[:n] = upper - eps
        box_deep[n : 2 * n] = -lower - eps
        self.box = (box_AT, box_deep)
        # Groups in order, each region padded to its group's words: at most `group` regions
        # and `words` words per group, so that a long region does not pad the short ones
        # (any order is exact: each settled state is deep inside a region certified for it).
        split, cur = [], []
        for r in regions:
            if cur and (len(cur) >= self.group
                        or max(checks.W[q] for q in cur + [r]) * (len(cur) + 1) > self.words):
                split.append(cur)
                cur = []
            cur.append(r)
        split.append(cur)
        self.groups = []  # (regions, AT32 (n, 8 W k [+ box]), deep32, k, W)
        for s, rs in enumerate(split):
            W = max([checks.W[r] for r in rs], default=1)
            cols, deep = [], []
            for r in rs:
                pad = 8 * W - checks.AT32[r].shape[1]
                cols.append(np.pad(checks.AT32[r], ((0, 0), (0, pad))))
                deep.append(np.pad(checks.deep32[r], (0, pad), constant_values=np.inf))
            if s == 0 and W == 1:
                cols.append(box_AT)
                deep.append(box_deep)
            self.groups.append((np.array(rs, dtype=np.int64), np.hstack(cols),
                                np.concatenate(deep), len(rs), W))
        self.box_in_group = bool(self.groups) and self.groups[0][4] == 1
        # A region alone in its group with 3 or more words first tests 8 "gate" rows, the
        # ones that reject most sample states outside it (greedy cover), and its other rows
        # only on the states that pass: most states tried on a region are not in it.
        self.gates = {}
        if samples is not None:
            S32 = samples.astype(np.float32)
            for q, (_, AT, deep, k, W) in enumerate(self.groups):
                if k == 1 and W >= 3 and not (q == 0 and self.box_in_group):
                    self.gates[q] = self._gate(AT, deep, S32)

    @staticmethod
    def _gate(AT, deep, S32):
        """(gate AT (n, 8), gate deep (8,), rest AT, rest deep) for one region's rows."""
        viol = (S32 @ AT) > deep  # (n_samples, P): rows that keep a sample from being deep
        alive = viol.any(axis=1)
        gate = []
        for _ in range(8):
            counts = viol[alive].sum(axis=0)
            counts[gate] = -1
            j = int(np.argmax(counts))
            if counts[j] <= 0:
                break
            gate.append(j)
            alive &= ~viol[:, j]
        gate += [j for j in range(AT.shape[1]) if j not in gate][: 8 - len(gate)]
        rest = [j for j in range(AT.shape[1]) if j not in gate]
        P = 8 * math.ceil(max(len(rest), 1) / 8)
        rAT = np.zeros((AT.shape[0], P), dtype=np.float32)
        rdeep = np.full(P, np.inf, dtype=np.float32)
        rAT[:, : len(rest)] = AT[:, rest]
        rdeep[: len(rest)] = deep[rest]
        return AT[:, gate].copy(), deep[gate].copy(), rAT, rdeep

    def settle(self, X32, g, idx):
        """Try the groups on the states ``g`` (rows of X32); write ``idx`` of the settled ones.

        Returns (states left inside the box, states not surely inside the box).
        """
        Xr = X32[g]
        outside = g[:0]
        if not self.box_in_group:
            box_AT, box_deep = self.box
            with np.errstate(invalid="ignore"):
                inbox = (np.less_equal(Xr @ box_AT, box_deep).view(np.uint64)
                         == self.full).all(axis=1)
            outside, g, Xr = g[~inbox], g[inbox], Xr[inbox]
        for q, (rs, AT, deep, k, W) in enumerate(self.groups):
            if not len(g):
                break
            if q in self.gates:
                gAT, gdeep, rAT, rdeep = self.gates[q]
                with np.errstate(invalid="ignore"):
                    ok = np.less_equal(Xr @ gAT, gdeep).view(np.uint64)[:, 0] == self.full
                    c = np.flatnonzero(ok)
                    okr = np.less_equal(Xr[c] @ rAT, rdeep).view(np.uint64) == self.full
                ok[c] = okr.all(axis=1)
                ok = ok[:, None]
            else:
                with np.errstate(invalid="ignore"):
                    ok = np.less_equal(Xr @ AT, deep).view(np.uint64) == self.full
                if W > 1:
                    ok = ok.reshape(len(g), -1, W).all(axis=2)
            inbox = None
            if q == 0 and self.box_in_group:
                inbox = ok[:, k]
                for w in range(k + 1, ok.shape[1]):
                    inbox = inbox & ok[:, w]
                outside, ok = g[~inbox], ok[:, :k]
            if not k:  # (no region to try: only the box test)
                g, Xr = g[inbox], Xr[inbox]
                continue
            j = ok.argmax(axis=1)
            settled = ok[np.arange(len(g)), j]
            if inbox is not None:
                settled &= inbox
            for t, r in enumerate(rs.tolist()):
                if r in self.overlaps:  # hand back what may lie in an overlapping region
                    mine = np.flatnonzero(settled & (j == t))
                    for i in self.overlaps[r]:
                        S = Xr[mine] @ self.checks.AT32[i]
                        out = self.checks._any(S > self.checks.hi32[i], self.checks.W[i])
                        settled[mine[~out]] = False
            idx[g[settled]] = rs[j[settled]]
            keep = ~settled if inbox is None else ~settled & inbox
            g, Xr = g[keep], Xr[keep]
        return g, outside


def _safe_order(p, checks, regions, lower_ids, bounds=None, max_overlaps=4):
    """The regions of ``regions`` (ranked) that the ordered search may settle states in, and
    for each the lower regions that may reach into it.

    For every region i < r in ``lower_ids(r)`` (the regions that can hold a state where r is
    tried), the pair is certified when no state really inside i is deep inside r: cheaply when
    the certified intervals of i and r are disjoint along some direction (``bounds = (lo,
    hi)``, (n_regions, m)), else by an LP (:func:`dipctl.regions.certify_disjoint`). The pairs
    that fail are real overlaps (the cart-bounded partitions have a few, of 1e-5 to 3e-4 in
    scaled units) or too close to call; a region with more than ``max_overlaps`` of them is
    left out.

    Returns (regions kept, in order; {region: [lower regions it must be checked against]}).
    """
    pairs = sorted({(int(i), int(r)) for r in regions for i in lower_ids(r) if i < r})
    if not pairs:
        return list(regions), {}
    pairs = np.array(pairs, dtype=np.int64)
    ok = np.zeros(len(pairs), dtype=bool)
    if bounds is not None:
        lo, hi = bounds
        i, r = pairs[:, 0], pairs[:, 1]
        ok = ((lo[i] > hi[r]) | (hi[i] < lo[r])).any(axis=1)
    rest = np.flatnonzero(~ok)
    if len(rest):
        # (only the rows the checks test are shrunk: box faces hold for states in the box)
        ok[rest] = _regions.certify_disjoint(p.A, p.b, p.offsets, p.lower, p.upper,
                                             pairs[rest], _DEEP * checks.kept)
    overlaps = {}
    for i, r in pairs[~ok].tolist():
        overlaps.setdefault(r, []).append(i)
    kept = [r for r in regions if len(overlaps.get(r, ())) <= max_overlaps]
    return kept, {r: overlaps[r] for r in kept if r in overlaps}


class _SmallBatch:
    """Batched search of a partition small enough for one block (no tree).

    Ranked by how often they hold a random state (uniform in the box), the regions are tried
    a few at a time, most likely first (:class:`_OrderedGroups`, float32, only the rows that
    are not box faces): on the study's 19 regions two regions hold 80 % of the box, so nearly
    every state is settled by the first matrix product, of 32 rows instead of 152. The states
    left (near a region's boundary, in no region, outside the box, non-finite) go through the
    block's exact search.
    """

    chunk = _SMALL_CHUNK

    def __init__(self, p, block):
        self.block = block
        self.F0 = block.F0[np.argsort(block.ids)]  # (n_regions, ntheta) by region index
        self.g0 = block.g_arr[np.argsort(block.ids)]
        checks = _RegionChecks(p, inbox=True)
        rng = np.random.default_rng(0)
        S = rng.uniform(p.lower, p.upper, (_SAMPLES, p.ntheta))
        j, _ = block.first_batch(S)
        counts = np.bincount(block.ids[j[j >= 0]], minlength=int(p.n_regions))
        ranked = [int(r) for r in np.argsort(-counts, kind="stable") if counts[r] > 0]
        self.top, overlaps = _safe_order(p, checks, ranked, lambda r: range(r))
        self.ordered = _OrderedGroups(checks, self.top, overlaps, S)

    def locate_u0(self, X):
        """Region index and u0 of every state: (n, ntheta) -> (n,), (n,)."""
        n = X.shape[0]
        idx = np.full(n, -1, dtype=np.int64)
        with np.errstate(over="ignore"):  # (|x| > 3e38: inf, not inside the box)
            X32 = X.astype(np.float32)
        left, outside = self.ordered.settle(X32, np.arange(n), idx)
        u = _u0_at(X, idx, self.F0, self.g0)
        rest = np.concatenate([left, outside])
        if len(rest):
            j, uu = self.block.first_batch(X[rest])
            idx[rest] = np.where(j >= 0, self.block.ids[np.maximum(j, 0)], -1)
            u[rest] = uu
        return idx, u

    def locate(self, X):
        return self.locate_u0(X)[0]


class _TreeBatch:
    """Batched search with the partition's HyperplaneTree, vectorised over states.

    1. An ordered first pass (:class:`_OrderedGroups`) over the regions most likely to hold
       a state (on the cart-bounded problems 16 regions hold ~90 % of the box), with gates of
       8 rows for the long ones: it settles most states.
    2. The others: the walk, level by level for all states at once (y along split directions
       only; leaves loop onto themselves so every state takes the same number of steps).
    3. Per leaf (states sorted by leaf): y along the leaf's filter directions, the filters by
       grid look-up, AND-ed masks, and their set bits as (state, region) pairs.
    4. Per region (pairs sorted by region, regions in *descending* order): the exact check
       (:meth:`_RegionChecks.inside`); a later (lower) region overwrites, so each state ends
       with the lowest region really containing it.
    5. States with survivors but none really containing them: the nearest-within-tol rule
       (the survivors include every region within tol; those surely beyond tol are dropped
       first), exactly.
    """

    chunk = _BATCH_STATES

    def __init__(self, p, tree):
        self.p, self.tree = p, tree
        self.A, self.b = p.A, p.b
        self.offsets = np.asarray(p.offsets, dtype=np.int64)
        self.tol = float(p.tol)
        self.n_regions = int(p.n_regions)
        nodes = len(tree.split_dim)
        leaf = tree.split_dim < 0
        D = tree.directions
        walk_dims, dim = np.unique(np.where(leaf, 0, tree.split_dim), return_inverse=True)
        self.walk_DT = np.ascontiguousarray(D[walk_dims].T)  # (ntheta, n_walk)
        self.dim = dim.ravel()
        self.val = np.where(leaf, np.inf, tree.split_val)
        child = np.stack([np.where(leaf, np.arange(nodes), tree.left),
                          np.where(leaf, np.arange(nodes), tree.right)], axis=1)
        self.child = child.ravel()  # children of node i: [2 i] left, [2 i + 1] right
        self.depth = int(tree.stats["depth"])
        n_leaves = int(leaf.sum())
        self.leaf_key = np.uint16 if n_leaves < 2**16 else np.int64
        self.region_key = np.uint16 if self.n_regions < 2**16 else np.int64
        self.lists = [tree.items[tree.leaf_start[i] : tree.leaf_stop[i]]
                      for i in np.flatnonzero(leaf)]
        # Per leaf: y along its filter directions, scaled and shifted so that it is the grid
        # cell + 1 (clipped to [0, G + 1]), and per filter (cell -> mask row, masks).
        nf = tree.n_filter
        self.leaf_filters = []
        for li, lst in enumerate(self.lists):
            W = int(tree.filter_words[li])
            full = np.zeros(64 * W, dtype=bool)
            full[: len(lst)] = True
            full = np.packbits(full, bitorder="little").view("<u8").copy()
            dims = [int(d) for d in tree.filter_dims[li] if d >= 0]
            f = li * nf + np.arange(len(dims))
            sc = tree.grid_scale[f]
            DTs = np.ascontiguousarray(D[dims].T * sc)  # (ntheta, n_filter)
            shift = 1.0 - tree.grid_lo[f] * sc
            top = np.array([len(tree.grid_mask[k]) - 1.0 for k in f])
            filt = [(tree.grid_mask[k], tree.masks[tree.mask_start[k] : tree.mask_start[k + 1]]
                     .reshape(-1, W)) for k in f]
            self.leaf_filters.append((DTs, shift, top, filt, full))
        self.checks = _RegionChecks(p)
        self.ordered = self._rank()

    def _rank(self):
        """The regions that hold at least 0.5 % of random states (uniform in the box), up to
        16, most likely first, kept where certified safe, for the ordered first pass: on the
        cart-bounded problems the first 8 hold ~90 % of the box."""
        p = self.p
        rng = np.random.default_rng(0)
        S = rng.uniform(p.lower, p.upper, (max(_SAMPLES, 20 * self.n_regions), p.ntheta))
        idx = self._search(S)
        counts = np.bincount(idx[idx >= 0], minlength=self.n_regions)
        ranked = [int(r) for r in np.argsort(-counts, kind="stable")[:16]
                  if counts[r] >= max(3, 0.005 * len(S))]
        inbox = _RegionChecks(p, inbox=True)
        top, overlaps = _safe_order(p, inbox, ranked, lambda r: range(r),
                                    (self.tree.lo, self.tree.hi))
        return _OrderedGroups(inbox, top, overlaps, S) if top else None

    def walk(self, X):
        """Leaf node of every state: (n, ntheta) -> (n,) int64."""
        with np.errstate(over="ignore", invalid="ignore"):
            Y = X @ self.walk_DT  # (n, n_walk)
        Yf = Y.ravel()
        base = np.arange(X.shape[0]) * Y.shape[1]
        node = np.zeros(X.shape[0], dtype=np.int64)
        dim, val, child = self.dim, self.val, self.child
        for _ in range(self.depth):
            right = Yf[base + dim[node]] > val[node]
            node = child[2 * node + right]
        return node

    def locate(self, X):
        """Region of every finite state: (n, ntheta) -> (n,) int64, -1 outside."""
        n = X.shape[0]
        if self.ordered is None:
            return self._search(X)
        idx = np.full(n, -1, dtype=np.int64)
        with np.errstate(over="ignore"):  # (|x| > 3e38: inf, not inside the box)
            X32 = X.astype(np.float32)
        left = []
        for s in range(0, n, _SMALL_CHUNK):  # (in pieces that keep the products in cache)
            left += self.ordered.settle(X32, np.arange(s, min(s + _SMALL_CHUNK, n)), idx)
        g = np.concatenate(left)
        if len(g):
            idx[g] = self._search(X[g])
        return idx

    def _search(self, X):
        """Steps 2-5: region of every finite state, (n, ntheta) -> (n,) int64."""
        n = X.shape[0]
        idx = np.full(n, -1, dtype=np.int64)
        li = self.tree.leaf_index[self.walk(X)]
        order = np.argsort(li.astype(self.leaf_key), kind="stable")
        bounds = np.searchsorted(li[order], np.arange(len(self.lists) + 1))
        checks = self.checks
        with np.errstate(over="ignore"):  # (|x| > 3e38: inf, beyond xlim anyway)
            X32 = X.astype(np.float32)
        near = checks.near(X)
        ps, pr = [], []
        one = np.uint64(1)
        for leaf in np.flatnonzero(np.diff(bounds)):
            g = order[bounds[leaf] : bounds[leaf + 1]]
            lst = self.lists[leaf]
            if len(lst) == 0:
                continue
            DTs, shift, top, filt, full = self.leaf_filters[leaf]
            if not filt:
                mk = np.repeat(full[None], len(g), axis=0)
            else:
                with np.errstate(over="ignore", invalid="ignore"):
                    C = X[g] @ DTs  # (n_g, n_filter): grid cells + 1 once shifted, clipped
                    C += shift
                    np.clip(C, 0.0, top, out=C)
                cells = C.astype(np.intp)
                cell, masks = filt[0]
                mk = masks[cell[cells[:, 0]]]
                for j in range(1, len(filt)):
                    cell, masks = filt[j]
                    mk &= masks[cell[cells[:, j]]]
            si, wi = np.nonzero(mk)
            w = mk[si, wi]
            while len(w):
                low = w & (~w + one)  # lowest set bit
                pos = (np.frexp(low.astype(np.float64))[1] - 1) + 64 * wi
                ps.append(g[si])
                pr.append(lst[pos])
                w ^= low
                keep = np.flatnonzero(w)
                si, wi, w = si[keep], wi[keep], w[keep]
        if not ps:
            return idx
        pair_state, pair_region = np.concatenate(ps), np.concatenate(pr)
        order = np.argsort(pair_region.astype(self.region_key), kind="stable")
        bounds = np.searchsorted(pair_region[order], np.arange(self.n_regions + 1))
        beyond = np.empty(len(pair_state), dtype=bool)  # region surely not within tol
        for r in np.flatnonzero(np.diff(bounds))[::-1]:
            at = order[bounds[r] : bounds[r + 1]]
            st = pair_state[at]
            inside, beyond[at] = checks.inside(r, X, X32, st, near)
            idx[st[inside]] = r
        # States in no region: the nearest within tol, from the survivors that may be
        # within tol (the others cannot be chosen); none of those: -1.
        rare = (idx[pair_state] < 0) & ~beyond
        if rare.any():
            ps, pr = pair_state[rare], pair_region[rare]
            order = np.lexsort((pr, ps))
            ps, pr = ps[order], pr[order]
            worst = _regions.pair_worst_slack(self.A, self.b, self.offsets, X, ps, pr)
            nearest = _regions.choose_from_pairs(ps, pr, worst, n, self.tol)
            idx[ps] = nearest[ps]
        return idx
