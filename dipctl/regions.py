"""Point location in a polyhedral partition stored as stacked inequalities.

A partition with ``n_regions`` regions stores every region's inequalities in one matrix:
region ``i`` is ``{θ : A[o[i]:o[i+1]] θ ≤ b[o[i]:o[i+1]]}`` with ``o = offsets``. The rows are
scaled so that ``b - A θ`` is the Euclidean distance to the facet *measured in the parameter box
scaled to [-1, 1]* (see :mod:`dipctl.mpqp`), so one tolerance means the same thing in every
direction and in every region: θ is inside region ``i`` when ``min(b - A θ) ≥ -eps`` over the
region's rows, with ``eps = LOCATE_EPS`` (1e-9): rounding, not a tolerance band. The thinness
tolerance of the build decides which regions are *kept*, never which states are *accepted*.

Three locators, with the same answer (see :func:`choose_region`: the lowest region index that
contains θ; within eps of the partition, the nearest region; -1 if none):

- :func:`locate_all` evaluates every row for a block of points at once (numpy, no Python loop over
  points). Its cost grows with the total number of rows.
- :class:`SearchTree` first narrows the candidates with a k-d tree over the regions' bounding
  boxes, then checks only the candidates' rows (:meth:`Partition.locate` on large partitions).
- :class:`HyperplaneTree` narrows them with oblique splits along the regions' own facet normals
  and per-leaf interval filters, to ~2 candidates where bounding boxes leave tens to hundreds
  (thin and wedge-shaped regions); :mod:`dipctl.fastlaw` walks it (compiled).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: A state is in a region when every scaled slack ``b - A θ`` is at least ``-LOCATE_EPS``.
#: Why 1e-9: the rows are unit normals in the box scaled to [-1, 1], so a slack is a distance
#: there; rounding of ``b - A θ`` is ~1e-15, and two neighbours' copies of a shared facet, each
#: computed from its own law, agree to ~1e-10 (the laws' KKT residuals), so a state on a facet
#: may miss both by that much. 1e-9 accepts those and nothing else. The build's thinness
#: tolerance (1e-3 on the cart-bound scenarios) is no acceptance band: a state 1e-3 outside a
#: region may be QP-infeasible or in a dropped sliver whose law differs by tens of newtons.
#: Accepting a state 1e-9 beyond a facet extrapolates the law by 1e-9 (scaled), an error of
#: 1e-9 times the jump in the laws' slopes: ~1e-5 N at worst on the sliver-bounded partitions
#: (slopes ~2e4 N per scaled unit), ~1e-7 N on the study's.
LOCATE_EPS = 1e-9

#: Rows x points evaluated at once in :func:`locate_all`: it bounds the temporary memory
#: (2 MB), and a block that stays in the cache is faster than a larger one (measured on
#: 250 to 185,746 rows: 1.2-2x).
_BLOCK_ENTRIES = 250_000


def locate_all(A, b, offsets, theta, tol=LOCATE_EPS):
    """Lowest index of the region containing each point, by checking every region.

    Parameters
    ----------
    A : ndarray, shape (total_rows, ntheta)
    b : ndarray, shape (total_rows,)
    offsets : ndarray of int, shape (n_regions + 1,)
        Region ``i`` owns rows ``offsets[i]:offsets[i+1]``; every region has at least one row.
    theta : ndarray, shape (n, ntheta)
    tol : float
        A point is inside a region when every scaled slack ``b - A θ`` is at least ``-tol``
        (default :data:`LOCATE_EPS`).

    Returns
    -------
    ndarray of int, shape (n,)
        Region index, or -1 where no region contains the point.
    """
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    n = theta.shape[0]
    n_regions = len(offsets) - 1
    out = np.full(n, -1, dtype=np.int64)
    if n_regions == 0 or n == 0:
        return out
    starts = np.asarray(offsets[:-1], dtype=np.int64)
    block = max(1, _BLOCK_ENTRIES // max(1, A.shape[0]))
    # Points by rows, each region's rows contiguous (_worst_slacks): θ Aᵀ is ~4x faster than
    # A θᵀ through BLAS on these shapes (few columns), and the per-region minimum runs along
    # memory. The slacks are the same bits as A θᵀ's (checked on 250 to 185,746 rows).
    At = A.T  # (a view: BLAS takes it transposed; a copy costs more than the product)
    for s in range(0, n, block):
        out[s : s + block] = choose_region(_worst_slacks(At, b, starts, theta[s : s + block]),
                                           tol)
    return out


def _worst_slacks(At, b, starts, theta):
    """The smallest slack ``b - A θ`` of each region at each point, (n_regions, k), from
    ``At`` = Aᵀ (ntheta, rows), ``b`` (rows,), the regions' first rows ``starts``
    (n_regions,) and ``theta`` (k, ntheta)."""
    slack = theta @ At  # (k, rows)
    np.subtract(b, slack, out=slack)
    return np.minimum.reduceat(slack, starts, axis=1).T


#: Slacks above -_TIE count as "inside" exactly (rounding of b - Aθ on a facet is ~1e-16).
_TIE = 1e-12


def mirror_twins(A, b, offsets) -> np.ndarray:
    """For each region k, an earlier region j whose rows are k's negated, bit for bit
    (``A_k = -A_j``, ``b_k = b_j``: the mirror image -P_j of a symmetric problem's region,
    :mod:`dipctl.mpqp.symmetry`), else -1: shape (n_regions,) int64.

    ``A`` (rows, n) float64, C order; ``b`` (rows,); ``offsets`` (n_regions + 1,)."""
    A = np.ascontiguousarray(A, dtype=np.float64)
    b = np.ascontiguousarray(b, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.int64)
    out = np.full(len(offsets) - 1, -1, dtype=np.int64)
    seen: dict = {}  # (row count, the b bytes) -> the regions with them (a twin has the same b)
    for k in range(len(out)):
        lo, hi = offsets[k], offsets[k + 1]
        sig = (int(hi - lo), b[lo:hi].tobytes())
        mine = A[lo:hi].view(np.uint64)
        # (bits, not ==: -0.0 == 0.0, and the twin's negation must give these bits)
        for j in seen.get(sig, ()):
            if np.array_equal((-A[offsets[j] : offsets[j + 1]]).view(np.uint64), mine):
                out[k] = j
                break
        seen.setdefault(sig, []).append(k)
    return out


def choose_region(worst, tol):
    """Pick a region for each point from the smallest slack of each candidate region.

    Parameters
    ----------
    worst : ndarray, shape (n_candidates, n)
        ``min(b_i - A_i θ)`` of candidate region i (in ascending index order) at each point.
    tol : float

    Returns
    -------
    ndarray of int, shape (n,)
        Position in the candidate list: the lowest candidate that contains the point (slack
        >= -1e-12, so on a shared facet the lowest index); if none does, the candidate that is
        nearest (largest smallest slack) provided it is within ``tol``; else -1. Preferring a
        region the point is really in matters: the band of width tol beyond a facet belongs to
        the neighbour, whose law is exact there, while extrapolating the lower-index region's
        law into it is off by tol times the jump in the laws' gradients (4e-4 on the study's
        problem).
    """
    inside = worst >= -_TIE
    first = np.argmax(inside, axis=0)
    nearest = np.argmax(worst, axis=0)
    near_ok = worst[nearest, np.arange(worst.shape[1])] >= -tol
    return np.where(inside.any(axis=0), first, np.where(near_ok, nearest, -1))


@dataclass(frozen=True)
class SearchTree:
    """A k-d tree over region bounding boxes, for fast point location in large partitions.

    Leaves hold at most ``leaf_size`` region indices; a point descends to the one leaf whose cell
    contains it (cells split the parameter box along one coordinate at a time), and only the
    regions listed in that leaf are checked. A region is listed in every leaf whose cell its
    bounding box (widened by the tolerance) meets, so the answer equals :func:`locate_all`'s.

    Attributes
    ----------
    split_dim, split_val : ndarray, shape (n_nodes,)
        Internal nodes: go to ``left`` when ``θ[split_dim] <= split_val``, else ``right``.
        Leaves have ``split_dim == -1``.
    left, right : ndarray of int, shape (n_nodes,)
    leaf_start, leaf_stop : ndarray of int, shape (n_nodes,)
        A leaf's region indices are ``items[leaf_start:leaf_stop]`` (sorted ascending).
    items : ndarray of int
    """

    split_dim: np.ndarray
    split_val: np.ndarray
    left: np.ndarray
    right: np.ndarray
    leaf_start: np.ndarray
    leaf_stop: np.ndarray
    items: np.ndarray

    @staticmethod
    def build(box_lo, box_hi, lower, upper, leaf_size=16, max_depth=40):
        """Build the tree.

        Parameters
        ----------
        box_lo, box_hi : ndarray, shape (n_regions, ntheta)
            Bounding box of every region (already widened by the location tolerance).
        lower, upper : ndarray, shape (ntheta,)
            The parameter box (the root cell).
        leaf_size : int
            Stop splitting when a cell lists at most this many regions.
        """
        split_dim, split_val, left, right, leaf_start, leaf_stop = [], [], [], [], [], []
        items: list[np.ndarray] = []
        n_items = 0

        def new_node():
            for lst in (split_dim, split_val, left, right, leaf_start, leaf_stop):
                lst.append(-1)
            return len(split_dim) - 1

        root = new_node()
        lower, upper = np.array(lower, float), np.array(upper, float)
        stack = [(root, np.arange(box_lo.shape[0]), lower, upper, 0)]
        while stack:
            node, ids, lo, hi, depth = stack.pop()
            best = None
            if len(ids) > leaf_size and depth < max_depth:
                # Split the widest side of the cell at the median of the regions' box centres;
                # keep the split only if it actually separates regions.
                widths = hi - lo
                for dim in np.argsort(-widths)[:3]:
                    centres = 0.5 * (box_lo[ids, dim] + box_hi[ids, dim])
                    val = float(np.median(centres))
                    val = min(max(val, lo[dim]), hi[dim])
                    in_left = box_lo[ids, dim] <= val
                    in_right = box_hi[ids, dim] >= val
                    worst = max(in_left.sum(), in_right.sum())
                    if worst < len(ids) and (best is None or worst < best[0]):
                        best = (worst, dim, val, in_left, in_right)
            if best is None:
                leaf_start[node] = n_items
                items.append(np.sort(ids))
                n_items += len(ids)
                leaf_stop[node] = n_items
                continue
            _, dim, val, in_left, in_right = best
            split_dim[node], split_val[node] = int(dim), val
            lnode, rnode = new_node(), new_node()
            left[node], right[node] = lnode, rnode
            lhi = hi.copy()
            lhi[dim] = val
            rlo = lo.copy()
            rlo[dim] = val
            stack.append((lnode, ids[in_left], lo, lhi, depth + 1))
            stack.append((rnode, ids[in_right], rlo, hi, depth + 1))
        return SearchTree(
            split_dim=np.array(split_dim, dtype=np.int64),
            split_val=np.array(split_val, dtype=float),
            left=np.array(left, dtype=np.int64),
            right=np.array(right, dtype=np.int64),
            leaf_start=np.array(leaf_start, dtype=np.int64),
            leaf_stop=np.array(leaf_stop, dtype=np.int64),
            items=np.concatenate(items) if items else np.zeros(0, dtype=np.int64),
        )

    def leaves(self, theta):
        """Leaf node of every point, vectorised over points. theta: (n, ntheta) -> (n,) int."""
        node = np.zeros(theta.shape[0], dtype=np.int64)
        active = self.split_dim[node] >= 0
        while active.any():
            idx = np.nonzero(active)[0]
            nd = node[idx]
            go_left = theta[idx, self.split_dim[nd]] <= self.split_val[nd]
            node[idx] = np.where(go_left, self.left[nd], self.right[nd])
            active[idx] = self.split_dim[node[idx]] >= 0
        return node

    def locate(self, A, b, offsets, theta, tol=LOCATE_EPS):
        """Same contract as :func:`locate_all`, checking only the regions of each point's leaf."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        n = theta.shape[0]
        out = np.full(n, -1, dtype=np.int64)
        if n == 0:
            return out
        leaf = self.leaves(theta)
        offsets = np.asarray(offsets, dtype=np.int64)
        # Group the points by leaf; within a leaf, test candidate regions in ascending order,
        # vectorised over the leaf's points (the lowest index wins).
        order = np.argsort(leaf, kind="stable")
        sorted_leaf = leaf[order]
        bounds = np.flatnonzero(np.diff(sorted_leaf)) + 1
        for group in np.split(order, bounds):
            if len(group) == 0:
                continue
            lf = leaf[group[0]]
            cand = self.items[self.leaf_start[lf] : self.leaf_stop[lf]]
            if len(cand) == 0:
                continue
            rows = np.concatenate([np.arange(offsets[r], offsets[r + 1]) for r in cand])
            counts = offsets[cand + 1] - offsets[cand]
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            At, br = A[rows].T, b[rows]
            # Points in chunks: a leaf of a sliver partition can hold thousands of regions'
            # rows, and (rows x points) slacks must stay within _BLOCK_ENTRIES.
            step = max(1, _BLOCK_ENTRIES // len(rows))
            for s in range(0, len(group), step):
                part = group[s : s + step]
                pick = choose_region(_worst_slacks(At, br, starts, theta[part]), tol)
                out[part] = np.where(pick >= 0, cand[pick], -1)
        return out


# --------------------------------------------------------------------------------------------
# Oblique search tree with interval filters
# --------------------------------------------------------------------------------------------

#: Slack (scaled units) added to certified bounds against the rounding of y = D θ at run time.
_ROUND_PAD = 1e-10
#: A certified bound this much above the extreme vertex's value counts as loose (try better).
_LOOSE = 1e-9


@dataclass(frozen=True)
class HyperplaneTree:
    """Point location for partitions of thin or wedge-shaped regions, with exact candidate sets.

    Bounding boxes do not separate long slivers and wedges (on the cart-bounded problems
    about 20 to 40 boxes contain a random state, on the study-like one 156 of 195). This
    structure uses ``m`` directions instead: the ``ntheta`` axes and up to ``n_normals`` of the
    regions' own facet normals, spread out on the sphere (farthest-point sampling), and for
    every region a *certified* interval ``[lo, hi]`` of ``y = D θ`` along each direction: an
    outer polytope of the region (with 32 facet normals it nearly coincides with the region).

    1. **Tree.** A state first descends a shallow binary tree of oblique hyperplanes
       ``D[d] · θ <= v`` (``y`` once, then one comparison per level). A region is listed on
       each side its interval reaches (regions straddling a split go to both children), so
       every leaf lists, ascending, every region whose outer polytope meets the leaf's cell.
       Thin regions at many angles straddle every split, so the tree alone stalls at ~50
       listed regions on the cart-bounded problems; it only bounds the lists' length.
    2. **Filter.** A region can contain the state only if its interval contains ``y`` along
       every direction. Each leaf keeps, for a few directions chosen for it, the sorted
       endpoints of its regions' intervals and, for each segment between two endpoints, the
       set (a bit mask over the leaf's list) of regions whose interval meets it. Intersecting
       the sets of the state's segments leaves ~2 survivors of hundreds, a superset of the
       regions that can contain the state, which are then checked exactly.

    The intervals bound each region *widened by* ``expand`` (``{θ : A θ <= b + expand}``; with
    ``expand = tol`` the survivors include every region within ``tol`` of the state, so both
    rules of :func:`choose_region` give the same answer from the survivors as from all
    regions). They are rigorous: each bound is ``λ · (b + expand) + ‖D_d - Aᵀλ‖₁ (1 + expand)``
    for some ``λ >= 0`` (weak LP duality over the region, which lies in the box), with ``λ`` from
    the rows meeting at the region's vertex that is extreme along ``D_d`` (Qhull), so a missed or
    inaccurate vertex can only make a bound looser, never wrong.

    Attributes
    ----------
    directions : ndarray, shape (m, ntheta)
        ``y = directions @ θ`` (original units).
    lo, hi : ndarray, shape (n_regions, m)
        Certified bounds of ``y`` over each widened region (padded against rounding).
    split_dim, split_val, left, right : ndarray, shape (n_nodes,)
        Internal nodes: go to ``left`` when ``y[split_dim] <= split_val``, else ``right``.
        Leaves have ``split_dim == -1``.
    leaf_start, leaf_stop : ndarray of int, shape (n_nodes,)
        A leaf's regions are ``items[leaf_start:leaf_stop]`` (ascending).
    items : ndarray of int64
    leaf_index : ndarray of int64, shape (n_nodes,)
        Leaf number of a leaf node (-1 for internal nodes); indexes the filters.
    filter_dims : ndarray of int64, shape (n_leaves, n_filter)
        Directions filtered in each leaf (-1: unused slot).
    filter_words : ndarray of int64, shape (n_leaves,)
        64-bit words per mask in each leaf (``ceil(len(list) / 64)``).
    filter_start : ndarray of int64, shape (n_leaves * n_filter + 1,)
        Filter ``f = leaf * n_filter + slot`` has breakpoints
        ``filter_points[filter_start[f]:filter_start[f + 1]]`` (ascending).
    mask_start : ndarray of int64, shape (n_leaves * n_filter + 1,)
        ... and masks ``masks[mask_start[f]:mask_start[f + 1]]``, ``len(points) + 1`` of
        ``filter_words[leaf]`` words each: a state goes to mask
        ``bisect_right(points, y[d])``; bit ``j`` of word ``w`` is region
        ``64 w + j`` of the leaf's list.
    stats : dict
        Sizes and build times.
    """

    directions: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    split_dim: np.ndarray
    split_val: np.ndarray
    left: np.ndarray
    right: np.ndarray
    leaf_start: np.ndarray
    leaf_stop: np.ndarray
    items: np.ndarray
    leaf_index: np.ndarray
    filter_dims: np.ndarray
    filter_words: np.ndarray
    filter_start: np.ndarray
    filter_points: np.ndarray
    mask_start: np.ndarray
    masks: np.ndarray
    stats: dict

    @staticmethod
    def build(A, b, offsets, lower, upper, centres, expand, *, n_normals=32, leaf_size=64,
              n_filter=8, max_segments=256, max_depth=32, max_items=None):
        """Build the tree and its filters.

        Parameters
        ----------
        A, b, offsets :
            Region rows as in :func:`locate_all`, scaled as in :mod:`dipctl.mpqp` (unit
            normals in the box scaled to [-1, 1]); every region bounded by its rows, inside
            the box.
        lower, upper : ndarray, shape (ntheta,)
        centres : ndarray, shape (n_regions, ntheta)
            A point inside each region (its Chebyshev centre).
        expand : float
            Regions are widened by this slack (scaled units) before bounding: the location
            tolerance.
        n_normals : int
            Facet normals used as directions besides the axes.
        leaf_size : int
            Stop splitting a node that lists at most this many regions.
        n_filter : int
            Directions filtered per leaf.
        max_segments : int
            At most this many segments per filter (memory: segments x regions bits).
        max_items : int, optional
            Bound on the total length of the leaves' lists; default 8 per region.
        """
        import time

        t0 = time.perf_counter()
        A = np.asarray(A, dtype=float)
        b = np.asarray(b, dtype=float)
        offsets = np.asarray(offsets, dtype=np.int64)
        lower, upper = np.asarray(lower, float), np.asarray(upper, float)
        n_regions = len(offsets) - 1
        ctr, hw = 0.5 * (upper + lower), 0.5 * (upper - lower)
        # Scaled units (θ̃ = (θ - ctr) / hw in [-1, 1]): unit normals, one tolerance everywhere.
        As = A * hw
        bs = b - A @ ctr
        xbound = 1.0 + expand + 1e-12  # every widened region lies in |θ̃_j| <= xbound
        cs = (np.asarray(centres, float) - ctr) / hw
        D = _spread_normals(As, n_normals)  # (m, n) scaled units, axes first
        stats = {"directions": len(D)}
        hi_s, lo_s, cert = _certified_intervals(As, bs, offsets, cs, D, xbound, expand)
        stats.update(cert)
        stats["interval_seconds"] = time.perf_counter() - t0
        # Original units: y = D θ̃ = (D / hw) θ - (D / hw) ctr.
        Do = D / hw
        shift = Do @ ctr
        lo = lo_s + shift - _ROUND_PAD
        hi = hi_s + shift + _ROUND_PAD
        if max_items is None:
            max_items = 8 * n_regions
        tree = _build_interval_tree(lo, hi, leaf_size, max_depth, max_items)
        stats.update(tree.pop("stats"))
        leaves = np.flatnonzero(tree["split_dim"] < 0)
        leaf_index = np.full(len(tree["split_dim"]), -1, dtype=np.int64)
        leaf_index[leaves] = np.arange(len(leaves))
        lists = [tree["items"][tree["leaf_start"][i] : tree["leaf_stop"][i]] for i in leaves]
        filters = _leaf_filters(lo, hi, lists, n_filter, max_segments)
        stats["filter_bytes"] = int(filters["masks"].nbytes + filters["filter_points"].nbytes)
        stats["build_seconds"] = time.perf_counter() - t0
        return HyperplaneTree(directions=Do, lo=lo, hi=hi, leaf_index=leaf_index, stats=stats,
                              **tree, **filters)

    @property
    def n_filter(self) -> int:
        return self.filter_dims.shape[1]

    def to_arrays(self) -> dict:
        """The tree as a flat dict of arrays (``stats`` entries as ``"stats.<name>"``
        numbers), for storing (:meth:`from_arrays` reads it back)."""
        out = {name: np.asarray(getattr(self, name)) for name in _TREE_ARRAYS}
        out.update({f"stats.{k}": v for k, v in self.stats.items()
                    if isinstance(v, int | float) and not isinstance(v, bool)})
        return out

    @classmethod
    def from_arrays(cls, d: dict, n_regions: int, ntheta: int) -> HyperplaneTree:
        """The tree of :meth:`to_arrays`, for a partition of ``n_regions`` regions in
        ``ntheta`` dimensions.

        A stored tree is an input: every index the compiled search reads
        (:func:`dipctl.fastlaw._run`) is checked to lie in range, every internal node to
        point to later nodes (so a walk ends), each leaf's list to rise and each filter's
        masks to have the length its breakpoints call for. Raises ValueError (the reason)
        otherwise. What the checks cannot see, a region left off a list, only sends its
        states to the nearest listed region within rounding or to the fallback: the
        search still tests every candidate's own rows."""
        a = _checked_tree(d, int(n_regions), int(ntheta))
        stats = {k[6:]: np.asarray(v).item() for k, v in d.items() if k.startswith("stats.")}
        return cls(stats=stats, **a)

    def walk(self, Y):
        """Leaf node of every point from its ``y = D θ``, vectorised: (n, m) -> (n,) int64.

        NaN goes right (as in a one-state walk ``y <= v``)."""
        n = Y.shape[0]
        node = np.zeros(n, dtype=np.int64)
        act = np.arange(n) if self.split_dim[0] >= 0 else np.zeros(0, dtype=np.int64)
        dim, val, left, right = self.split_dim, self.split_val, self.left, self.right
        while len(act):
            nd = node[act]
            nd = np.where(Y[act, dim[nd]] <= val[nd], left[nd], right[nd])
            node[act] = nd
            act = act[dim[nd] >= 0]
        return node

    def leaf_masks(self, leaf, Y):
        """Filter masks of points in one leaf: (n, m) -> (n, words) uint64 (bit j of word w:
        region 64 w + j of the leaf's list may contain the point)."""
        li = self.leaf_index[leaf]
        W = int(self.filter_words[li])
        k = int(self.leaf_stop[leaf] - self.leaf_start[leaf])
        m = np.zeros((Y.shape[0], W), dtype=np.uint64)
        full = np.zeros(64 * W, dtype=bool)
        full[:k] = True
        m[:] = np.packbits(full, bitorder="little").view("<u8")
        for slot in range(self.n_filter):
            d = self.filter_dims[li, slot]
            if d < 0:
                break
            f = li * self.n_filter + slot
            pts = self.filter_points[self.filter_start[f] : self.filter_start[f + 1]]
            masks = self.masks[self.mask_start[f] : self.mask_start[f + 1]].reshape(-1, W)
            m &= masks[np.searchsorted(pts, Y[:, d], side="right")]
        return m

    def candidates(self, Y):
        """Every (point, region) pair that survives the filters, vectorised over points.

        Parameters
        ----------
        Y : ndarray, shape (n, m)
            ``y = D θ`` of each point.

        Returns
        -------
        point, region : ndarray of int64, shape (n_pairs,)
            Sorted by point, then region (ascending).
        """
        node = self.walk(Y)
        order = np.argsort(node, kind="stable")
        cuts = np.flatnonzero(np.diff(node[order])) + 1
        pts, regs = [], []
        for group in np.split(order, cuts) if len(order) else []:
            leaf = node[group[0]]
            lst = self.items[self.leaf_start[leaf] : self.leaf_stop[leaf]]
            if len(lst) == 0:
                continue
            m = self.leaf_masks(leaf, Y[group])
            bits = np.unpackbits(m.view(np.uint8), axis=1, bitorder="little")
            i, j = np.nonzero(bits)
            pts.append(group[i])
            regs.append(lst[j])
        if not pts:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        point, region = np.concatenate(pts), np.concatenate(regs)
        order = np.lexsort((region, point))
        return point[order], region[order]

    def locate(self, A, b, offsets, theta, tol=LOCATE_EPS):
        """Same contract as :func:`locate_all`, checking only each point's surviving regions.

        Exact when the tree was built with ``expand >= tol``.
        """
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        n = theta.shape[0]
        if n == 0:
            return np.full(0, -1, dtype=np.int64)
        with np.errstate(invalid="ignore"):
            point, region = self.candidates(theta @ self.directions.T)
        offsets = np.asarray(offsets, dtype=np.int64)
        worst = pair_worst_slack(A, b, offsets, theta, point, region)
        return choose_from_pairs(point, region, worst, n, tol)


#: The arrays of a HyperplaneTree (its fields but ``stats``).
_TREE_ARRAYS = ("directions", "lo", "hi", "split_dim", "split_val", "left", "right",
                "leaf_start", "leaf_stop", "items", "leaf_index", "filter_dims", "filter_words",
                "filter_start", "filter_points", "mask_start", "masks")
_TREE_FLOAT = ("directions", "lo", "hi", "split_val", "filter_points")


def _checked_tree(d, n_regions, n):
    """The arrays of a stored tree (see :meth:`HyperplaneTree.from_arrays`), typed and
    checked; ValueError names the first problem."""
    a = {}
    for name in _TREE_ARRAYS:
        if name not in d or isinstance(d[name], str):
            raise ValueError(f"tree/{name} is missing")
        v = np.asarray(d[name])
        kinds = "f" if name in _TREE_FLOAT else ("u" if name == "masks" else "iu")
        if v.dtype.kind not in kinds:
            raise ValueError(f"tree/{name} has dtype {v.dtype}")
        a[name] = np.ascontiguousarray(
            v, dtype=np.float64 if name in _TREE_FLOAT else
            (np.uint64 if name == "masks" else np.int64))
        if name in _TREE_FLOAT and not np.isfinite(a[name]).all():
            raise ValueError(f"tree/{name} holds NaN or infinite values")

    def fail_unless(ok, what):
        if not ok:
            raise ValueError(f"tree: {what}")

    D, sd = a["directions"], a["split_dim"]
    fail_unless(D.ndim == 2 and D.shape[1] == n and len(D) >= 1, "directions' shape")
    m, nodes = len(D), len(sd)
    fail_unless(a["lo"].shape == a["hi"].shape == (n_regions, m), "lo/hi shape")
    fail_unless(nodes >= 1 and all(a[k].shape == (nodes,) for k in (
        "split_val", "left", "right", "leaf_start", "leaf_stop", "leaf_index")), "node arrays")
    fail_unless(np.all((sd >= -1) & (sd < m)), "split_dim out of range")
    inner = np.flatnonzero(sd >= 0)
    for side in ("left", "right"):
        ch = a[side][inner]
        fail_unless(np.all((ch > inner) & (ch < nodes)), f"{side} not a later node")
    leaves = np.flatnonzero(sd < 0)
    L, fd = len(leaves), a["filter_dims"]
    fail_unless(fd.ndim == 2 and len(fd) == L and fd.shape[1] >= 1, "filter_dims' shape")
    fail_unless(np.array_equal(np.sort(a["leaf_index"][leaves]), np.arange(L)),
                "leaf_index not a numbering of the leaves")
    items, start, stop = a["items"], a["leaf_start"][leaves], a["leaf_stop"][leaves]
    fail_unless(items.ndim == 1 and np.all((items >= 0) & (items < n_regions)),
                "items out of range")
    fail_unless(np.all((0 <= start) & (start <= stop) & (stop <= len(items))),
                "a leaf's list out of range")
    for s0, s1 in zip(start, stop, strict=True):
        fail_unless(np.all(np.diff(items[s0:s1]) > 0), "a leaf's list does not rise")
    nf = fd.shape[1]
    words = a["filter_words"]
    counts = np.zeros(L, dtype=np.int64)
    counts[a["leaf_index"][leaves]] = stop - start
    # (exactly the words a leaf's list needs, as the build makes them: the search's mask
    # buffer is as long as the largest, and it loops over a leaf's words)
    fail_unless(words.shape == (L,) and np.array_equal(words, np.maximum(1, -(-counts // 64))),
                "filter_words do not fit the leaves' lists")
    fail_unless(np.all((fd >= -1) & (fd < m)), "filter_dims out of range")
    fs, ms, pts = a["filter_start"], a["mask_start"], a["filter_points"]
    for name, x, top in (("filter_start", fs, len(pts)), ("mask_start", ms, len(a["masks"]))):
        fail_unless(x.shape == (L * nf + 1,) and x[0] == 0 and x[-1] == top
                    and np.all(np.diff(x) >= 0), f"{name} not a rising split of its array")
    for li in range(L):
        for slot in range(nf):
            if fd[li, slot] < 0:
                break  # (the search stops at the first unused slot)
            f = li * nf + slot
            fail_unless(ms[f + 1] - ms[f] == (fs[f + 1] - fs[f] + 1) * words[li],
                        "a filter's masks do not match its breakpoints")
    return a


def pair_worst_slack(A, b, offsets, theta, point, region):
    """``min(b_r - A_r θ_p)`` of every (point, region) pair, grouped by region (vectorised).

    theta: (n, ntheta); point, region: (n_pairs,) -> (n_pairs,)."""
    worst = np.empty(len(point))
    order = np.argsort(region, kind="stable")
    cuts = np.flatnonzero(np.diff(region[order])) + 1
    for group in np.split(order, cuts) if len(order) else []:
        r = region[group[0]]
        a, e = offsets[r], offsets[r + 1]
        with np.errstate(invalid="ignore"):
            worst[group] = (b[a:e] - theta[point[group]] @ A[a:e].T).min(axis=1)
    return worst


def choose_from_pairs(point, region, worst, n, tol):
    """The rule of :func:`choose_region` from (point, region, worst slack) pairs sorted by
    point then region: the lowest region really containing each point, else the nearest
    within tol (lowest on ties), else -1. Returns (n,) int64."""
    out = np.full(n, -1, dtype=np.int64)
    if len(point) == 0:
        return out
    starts = np.flatnonzero(np.r_[True, point[1:] != point[:-1]])
    pts = point[starts]
    big = np.iinfo(np.int64).max
    inside = np.minimum.reduceat(np.where(worst >= -_TIE, region, big), starts)
    w = np.where(np.isnan(worst), -np.inf, worst)
    best = np.maximum.reduceat(w, starts)
    rep = np.repeat(best, np.diff(np.r_[starts, len(point)]))
    nearest = np.minimum.reduceat(np.where(w == rep, region, big), starts)
    pick = np.where(inside < big, inside, np.where(best >= -tol, nearest, -1))
    out[pts] = pick
    return out


def _spread_normals(As, k):
    """The axes and ``k`` facet normals spread out on the sphere (greedy farthest point).

    ``As`` (rows, n) are unit normals. Box faces (a single nonzero) are the axes already; a
    normal and its opposite are the same direction. Returns (n + k', n), k' <= k.
    """
    n = As.shape[1]
    U = As[(np.abs(As) > 1e-12).sum(axis=1) > 1]
    D = [np.eye(n)]
    if len(U) and k > 0:
        dist = 1.0 - np.abs(U).max(axis=1)  # 1 - |cos| to the nearest chosen direction
        for _ in range(k):
            i = int(np.argmax(dist))
            if dist[i] < 1e-9:  # every normal is (nearly) chosen already
                break
            D.append(U[i][None])
            dist = np.minimum(dist, 1.0 - np.abs(U @ U[i]))
    return np.vstack(D)


#: Regions with more rows than this get their direction bounds from LPs, not from vertices.
_QHULL_MAX_ROWS = 100


def _region_vertices(As, bs, centre):
    """Vertices (k, n) of the polytope {x : As x <= bs} (Qhull; ``centre`` strictly inside)."""
    from scipy.spatial import HalfspaceIntersection

    return HalfspaceIntersection(np.hstack([As, -bs[:, None]]), centre).intersections


def _dual_bound(Ar, br, d, lam, xbound):
    """Upper bound of d · x over {Ar x <= br} ∩ {|x_j| <= xbound}, from multipliers lam."""
    lam = np.maximum(lam, 0.0)
    res = d - Ar.T @ lam
    bound = float(lam @ br + np.abs(res).sum() * xbound)
    return bound + 1e-13 * (1.0 + abs(bound))


def _certified_intervals(As, bs, offsets, centres, D, xbound, expand):
    """Certified max of D x and of -D x over every region {As x <= bs + expand} (scaled units).

    Returns (hi (n_regions, m), lo (n_regions, m), stats). For each region and direction, the
    n rows nearest to the region's extreme vertex along it (Qhull, on the region itself) give
    multipliers ``λ`` solving ``A_rowsᵀ λ = d``; the bound ``λ⁺ · (b + expand) + ‖d - Aᵀλ⁺‖₁
    xbound`` holds for any ``λ⁺ >= 0``. Where it is loose (a degenerate vertex, where any n of
    the rows meeting there need not span its normal cone), all rows active at the vertex are
    tried (non-negative least squares), then an LP (daqp); for regions Qhull cannot handle,
    LPs; the box bound is the last resort.
    """
    from scipy.optimize import nnls

    n_regions = len(offsets) - 1
    m, n = D.shape
    DD = np.vstack([D, -D])  # (2m, n)
    bound = np.empty((n_regions, 2 * m))
    stats = {"qhull_failed": 0, "loose": 0, "lps": 0, "mirrored": 0}
    box_bound = np.abs(DD).sum(axis=1) * xbound
    # A region whose rows are an earlier one's negated (a symmetric problem's mirror image:
    # half the regions) is that region through θ -> -θ: its bound along d is the twin's along
    # -d, with the same certificate (λ for -d on the twin is λ for d here), so no solve.
    twins = mirror_twins(As, bs, offsets)
    half = np.r_[m : 2 * m, 0:m]  # DD[half[q]] = -DD[q]
    for i in range(n_regions):
        if twins[i] >= 0:
            bound[i] = bound[twins[i], half]
            stats["mirrored"] += 1
            continue
        a, e = int(offsets[i]), int(offsets[i + 1])
        Ar, br = As[a:e], bs[a:e]
        bx = br + expand
        try:
            if e - a > _QHULL_MAX_ROWS:
                # Sliver-bounded regions (the cart-bound problems: ~100 facets in 6-D) have so
                # many vertices that Qhull takes seconds each; LPs are cheaper there.
                raise ValueError("too many rows for vertex enumeration")
            V = _region_vertices(Ar, br, centres[i])
        except Exception:  # noqa: BLE001 - qhull errors: degenerate or unbounded input
            stats["qhull_failed"] += 1
            bound[i] = np.minimum(_lp_bounds_all(Ar, bx, DD, xbound, stats), box_bound)
            continue
        vals = V @ DD.T  # (k, 2m)
        best = np.argmax(vals, axis=0)  # extreme vertex per direction
        vmax = vals[best, np.arange(2 * m)]
        slack = br[None, :] - V[best] @ Ar.T  # (2m, rows)
        R = np.argpartition(slack, n - 1, axis=1)[:, :n]  # (2m, n) rows meeting there
        M = np.transpose(Ar[R], (0, 2, 1))  # columns: the rows' normals
        try:
            lam = np.linalg.solve(M, DD[..., None])[..., 0]
        except np.linalg.LinAlgError:
            lam = np.einsum("kij,kj->ki", np.linalg.pinv(M), DD)
        lam = np.maximum(lam, 0.0)
        res = DD - np.einsum("kij,kj->ki", M, lam)
        bnd = (lam * bx[R]).sum(axis=1) + np.abs(res).sum(axis=1) * xbound
        bnd += 1e-13 * (1.0 + np.abs(bnd))
        # Widening every row by ``expand`` moves the extreme point by about expand * Σλ.
        target = vmax + expand * lam.sum(axis=1) + _LOOSE
        for q in np.flatnonzero(~(bnd <= target)):
            # Degenerate vertex: the rows active there span its whole normal cone.
            stats["loose"] += 1
            act = np.flatnonzero(slack[q] <= 1e-9)
            if len(act) > n:
                lam_a, _ = nnls(Ar[act].T, DD[q])
                full = np.zeros(e - a)
                full[act] = lam_a
                bnd[q] = min(bnd[q], _dual_bound(Ar, bx, DD[q], full, xbound))
            if not bnd[q] <= vmax[q] + expand * 10 + _LOOSE:
                bnd[q] = min(bnd[q], _lp_bounds_all(Ar, bx, DD[q : q + 1], xbound, stats)[0])
        bound[i] = np.minimum(bnd, box_bound)
    return bound[:, :m], -bound[:, m:], stats


#: A direction's bound from daqp's multipliers within this of the LP's own maximum is not
#: tightened further by a least-squares fit of the active rows' multipliers (it cannot gain
#: more than this; the bound is certified either way).
_TIGHT = 1e-9


def _lp_bounds_all(Ar, br, DD, xbound, stats):
    """Certified upper bounds of d · x over {Ar x <= br} (in the box) for every row d of
    ``DD`` (q, n): (q,), the box's bound where daqp does not solve. Each bound is weak LP
    duality with daqp's multipliers at the LP's optimum. The q LPs share one daqp workspace,
    each starting from the active set the last one ended with (the rows are the same, only the
    cost changes: ~60 µs an LP with its bound, against ~125 µs from scratch on
    both-constraints-case1's sliver regions), their dual bounds are formed at once, and the
    multipliers are refitted on the active rows (NNLS) only where daqp's leave the bound more
    than _TIGHT above the LP's maximum."""
    import daqp
    from scipy.optimize import nnls

    k, n = Ar.shape
    q = len(DD)
    box = np.abs(DD).sum(axis=1) * xbound
    X, lam, solved = np.zeros((q, n)), np.zeros((q, k)), np.zeros(q, dtype=bool)
    low, sense = np.full(k, -1e30), np.zeros(k, dtype=np.int32)
    model = daqp.Model()
    model.settings = {"eps_prox": 1e-2}
    for i in range(q):
        stats["lps"] += 1
        if i == 0:
            model.setup(np.zeros((n, n)), -DD[i], Ar, br, low, sense)
        else:
            model.update(f=-DD[i])
        x, _, flag, info = model.solve()
        if flag != 1:  # (from scratch)
            x, _, flag, info = daqp.solve(np.zeros((n, n)), -DD[i], Ar, br, low, sense,
                                          eps_prox=1e-2)
        if flag == 1:
            X[i], lam[i], solved[i] = x, info["lam"], True
    lam = np.maximum(lam, 0.0)
    bnd = lam @ br + np.abs(DD - lam @ Ar).sum(axis=1) * xbound
    bnd += 1e-13 * (1.0 + np.abs(bnd))
    reach = np.einsum("ij,ij->i", DD, X)  # (each LP's own maximum, a feasible point's)
    for i in np.flatnonzero(solved & (bnd > reach + _TIGHT * (1.0 + np.abs(reach)))):
        # daqp's multipliers can be loose on thin slabs: the rows active at its point, by NNLS.
        act = np.flatnonzero(br - Ar @ X[i] <= 1e-7)
        if len(act):
            lam_a, _ = nnls(Ar[act].T, DD[i])
            full = np.zeros(k)
            full[act] = lam_a
            bnd[i] = min(bnd[i], _dual_bound(Ar, br, DD[i], full, xbound))
    return np.where(solved, np.minimum(bnd, box), box)


def _build_interval_tree(lo, hi, leaf_size, max_depth, max_items):
    """k-d tree over the boxes [lo, hi] (n_regions, m) in y-space.

    Each split minimises the larger child (regions whose interval reaches both sides go to
    both). Breadth first, so that the item budget stops the deepest nodes, not one branch.
    """
    from collections import deque

    n_regions, m = lo.shape
    split_dim, split_val, left, right, leaf_start, leaf_stop = [], [], [], [], [], []
    items: list[np.ndarray] = []
    n_items = 0
    pending = n_regions  # items the queued nodes would hold as leaves
    qs = np.array([0.2, 0.35, 0.5, 0.65, 0.8])

    def new_node():
        for lst in (split_dim, split_val, left, right, leaf_start, leaf_stop):
            lst.append(-1)
        return len(split_dim) - 1

    queue = deque([(new_node(), np.arange(n_regions), 0)])
    depth_max = 0
    while queue:
        node, ids, depth = queue.popleft()
        pending -= len(ids)
        best = None
        k = len(ids)
        if k > leaf_size and depth < max_depth:
            L, H = lo[ids], hi[ids]  # (k, m)
            # Score every direction at a few quantiles of the intervals' centres ...
            vals = np.quantile(0.5 * (L + H), qs, axis=0)  # (nq, m)
            nl = (L[None] <= vals[:, None]).sum(axis=1)  # (nq, m)
            nr = (H[None] > vals[:, None]).sum(axis=1)
            score = np.maximum(nl, nr) + 0.01 * (nl + nr)
            # ... then, on the 3 best, every region's upper end as the split value.
            for d in np.argsort(score.min(axis=0))[:3]:
                hs = np.sort(H[:, d])
                cl = np.searchsorted(np.sort(L[:, d]), hs, side="right")
                cr = k - np.searchsorted(hs, hs, side="right")
                sc = np.maximum(cl, cr) + 0.01 * (cl + cr)
                j = int(np.argmin(sc))
                if max(cl[j], cr[j]) < k and (best is None or sc[j] < best[0]):
                    best = (sc[j], int(d), float(hs[j]))
            if best is not None:
                _, d, v = best
                in_left, in_right = L[:, d] <= v, H[:, d] > v
                grown = int(in_left.sum() + in_right.sum())
                if n_items + pending + grown > max_items:
                    best = None
        if best is None:
            leaf_start[node] = n_items
            items.append(np.sort(ids))
            n_items += k
            leaf_stop[node] = n_items
            depth_max = max(depth_max, depth)
            continue
        _, d, v = best
        split_dim[node], split_val[node] = d, v
        ln, rn = new_node(), new_node()
        left[node], right[node] = ln, rn
        queue.append((ln, ids[in_left], depth + 1))
        queue.append((rn, ids[in_right], depth + 1))
        pending += grown
    split_dim = np.array(split_dim, dtype=np.int64)
    leaf_start = np.array(leaf_start, dtype=np.int64)
    leaf_stop = np.array(leaf_stop, dtype=np.int64)
    sizes = (leaf_stop - leaf_start)[split_dim < 0]
    return {
        "split_dim": split_dim,
        "split_val": np.array(split_val, dtype=float),
        "left": np.array(left, dtype=np.int64),
        "right": np.array(right, dtype=np.int64),
        "leaf_start": leaf_start,
        "leaf_stop": leaf_stop,
        "items": np.concatenate(items) if items else np.zeros(0, dtype=np.int64),
        "stats": {"nodes": len(split_dim), "leaves": int((split_dim < 0).sum()),
                  "items": int(n_items), "depth": depth_max,
                  "leaf_max": int(sizes.max(initial=0))},
    }


def _leaf_filters(lo, hi, lists, n_filter, max_segments):
    """Interval filters of every leaf (see :class:`HyperplaneTree`).

    Directions are chosen greedily per leaf to minimise the expected number of survivors for
    a state spread uniformly over the hull of the leaf's intervals, each region counting the
    product of its relative widths along the chosen directions.

    Parameters
    ----------
    lo, hi : ndarray, shape (n_regions, m)
    lists : list of ndarray of int
        The regions of each leaf (ascending).
    n_filter, max_segments : int

    Returns
    -------
    dict with ``filter_dims``, ``filter_words``, ``filter_start``, ``filter_points``,
    ``mask_start``, ``masks`` (see :class:`HyperplaneTree`).
    """
    n_leaves = len(lists)
    dims = np.full((n_leaves, n_filter), -1, dtype=np.int64)
    words = np.zeros(n_leaves, dtype=np.int64)
    points, masks, pstart, mstart = [], [], [0], [0]
    for li, ids in enumerate(lists):
        k = len(ids)
        W = max(1, -(-k // 64))
        words[li] = W
        L, H = lo[ids], hi[ids]
        chosen: list[int] = []
        if k > 1:
            ext = H.max(axis=0) - L.min(axis=0)
            frac = np.clip((H - L) / np.maximum(ext, 1e-300), 0.0, 1.0)  # (k, m)
            alive = np.ones(k)
            for _ in range(n_filter):
                expect = alive @ frac
                expect[chosen] = np.inf
                d = int(np.argmin(expect))
                if not expect[d] < alive.sum() * (1 - 1e-3):
                    break  # no direction filters any more
                chosen.append(d)
                alive = alive * frac[:, d]
        dims[li, : len(chosen)] = chosen
        for slot in range(n_filter):
            if slot >= len(chosen):
                pstart.append(pstart[-1])
                mstart.append(mstart[-1])
                continue
            d = chosen[slot]
            bp = np.unique(np.concatenate([L[:, d], H[:, d]]))
            if len(bp) > max_segments:
                # Memory grows as segments x regions: merge segments (a superset again).
                bp = bp[np.linspace(0, len(bp) - 1, max_segments).round().astype(int)]
            # Mask s >= 1 is for [bp[s-1], bp[s]) and holds every region whose (closed)
            # interval meets [bp[s-1], bp[s]] (a superset); mask 0 (y < bp[0]) is empty.
            seg_lo, seg_hi = bp, np.append(bp[1:], np.inf)
            cover = np.zeros((len(bp) + 1, 64 * W), dtype=bool)
            cover[1:, :k] = ((L[:, d][None, :] <= seg_hi[:, None])
                             & (H[:, d][None, :] >= seg_lo[:, None]))
            mw = np.packbits(cover, axis=1, bitorder="little").view("<u8")
            points.append(bp)
            masks.append(mw.astype(np.uint64).ravel())
            pstart.append(pstart[-1] + len(bp))
            mstart.append(mstart[-1] + mw.size)
    return {
        "filter_dims": dims,
        "filter_words": words,
        "filter_start": np.array(pstart, dtype=np.int64),
        "filter_points": np.concatenate(points) if points else np.zeros(0),
        "mask_start": np.array(mstart, dtype=np.int64),
        "masks": np.concatenate(masks) if masks else np.zeros(0, dtype=np.uint64),
    }
