"""Fast evaluation of the explicit law's first move u0(x) over a :class:`~dipctl.mpqp.Partition`.

:meth:`Partition.evaluate` is general (any number of states, the full optimiser z) and costs
about 100 µs for one state, most of it numpy call overhead. :class:`FastLaw` packs what point
location needs into four flat arrays once and searches them with one compiled kernel
(numba, :func:`_run`): one state costs ~3 µs from Python, most of it the call itself; a
batch is one call, spread over numba's threads when it is long.

**The rules.** A state is *really* inside a region when every slack ``b - A θ >= -1e-12``
(:func:`dipctl.regions.choose_region`); the answer is the *lowest* index of a region really
containing θ (the tie rule of :meth:`Partition.locate` on shared facets); when no region does,
the region with the largest smallest slack if that is at least ``-eps`` (lowest on ties;
``eps`` = :data:`dipctl.regions.LOCATE_EPS` = 1e-9, rounding only: the partition's thinness
tolerance plays no part in which states are accepted);
else none (NaN, -1). The search gives that answer exactly, up to floating-point rounding of
the dot products (summed in row order here, in BLAS's order by the reference).

**The search**, for each state:

1. *Candidates.* Small partitions (at most ``max_sequential`` regions, e.g. the study's 19):
   every region. Large ones: the partition's :class:`dipctl.regions.HyperplaneTree` (oblique
   splits along facet normals, then per-leaf interval filters): the leaf's regions whose
   certified intervals contain the state along the leaf's filter directions, as a bit mask
   over the leaf's list: a superset of the regions within eps of the state (~24 of ~270 per
   leaf on the sliver-bounded constrained partitions). The filters stop once at most _FEW
   candidates are left: checking one costs a row or two, a filter more.
2. *First fit.* The candidates in ascending index order, each row by row until a slack is
   below ``-1e-12``; the first region without one is the answer. Each region's rows are
   stored in the order that rejects nearby states soonest (:func:`_row_order`; on the sliver
   regions of ~110 rows the two or three rows of the slab's sides come first), so that a
   candidate not holding the state costs one or two rows (median 1 on both-constraints),
   not all of them; a state in the box skips every region's box faces (:func:`_face_rows`).
3. *Nearest within eps*, only when no candidate really holds the state: the candidates'
   smallest slacks (a region's rows stop once one is below ``-eps``: it cannot be chosen).

There is no state between calls (no buffers, no previous region), so one ``FastLaw`` can
serve several threads at once (the kernel releases the GIL).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numba
import numpy as np

from dipctl import cache
from dipctl import regions as _regions

__all__ = ["FastLaw", "load_tree", "partition_tree", "store_tree", "tree_source"]

#: Partitions of at most this many regions are searched region by region (no tree): with the
#: rows in rejection order most regions cost one row, less than walking a tree.
_MAX_SEQUENTIAL = 64
#: Slack above -_TIE counts as really inside (the rule of dipctl.regions.choose_region).
_TIE = getattr(_regions, "_TIE", 1e-12)
#: Batches of at least this many states are searched on all of numba's threads (below it,
#: starting them costs more than they save), in chunks of _CHUNK states.
_PARALLEL_STATES = 4096
_CHUNK = 1024
#: Random states around each region that rank its rows (see _row_order).
_ORDER_SAMPLES = 256

# Layout of the packed arrays (_pack): the float parts one after the other in F, the int
# parts in I; the header H holds ntheta, the filters per leaf and the longest leaf's mask
# words, then where each float part starts in F (and F's length), then where each int part
# starts in I (and I's length). _F_* and _I_* number the parts.
_FLOAT_PARTS = ("directions", "split_val", "filter_points", "A", "bt", "F0", "g0", "lower",
                "upper", "eps")
_INT_PARTS = ("split_dim", "left", "right", "leaf_start", "leaf_stop", "items", "leaf_index",
              "filter_dims", "filter_words", "filter_start", "mask_start", "offsets", "core")
(_F_D, _F_SVAL, _F_PTS, _F_A, _F_BT, _F_F0, _F_G0, _F_LOWER, _F_UPPER, _F_EPS) = range(10)
(_I_SDIM, _I_LEFT, _I_RIGHT, _I_LSTART, _I_LSTOP, _I_ITEMS, _I_LEAF, _I_FDIMS, _I_FWORDS,
 _I_FSTART, _I_MSTART, _I_OFF, _I_CORE) = range(13)
_H_F = 3  # H[_H_F + part]: start of a float part in F
_H_I = _H_F + len(_FLOAT_PARTS) + 1  # H[_H_I + part]: start of an int part in I
_H_LEN = _H_I + len(_INT_PARTS) + 1

#: Bit position of a lone set bit ``low`` of a 64-bit word: ``_CTZ[(low * _DEBRUIJN) >> 58]``.
_DEBRUIJN = np.uint64(0x03F79D71B4CB0A89)
_CTZ = np.zeros(64, dtype=np.int64)
for _j in range(64):
    _CTZ[((1 << _j) * 0x03F79D71B4CB0A89 % 2**64) >> 58] = _j
del _j
_ALL = np.uint64(0xFFFFFFFFFFFFFFFF)
_F64 = np.dtype(np.float64)
#: The filters stop once this few candidates are left (a candidate costs a row or two).
_FEW = 24


def partition_tree(partition, **options) -> _regions.HyperplaneTree:
    """The :class:`~dipctl.regions.HyperplaneTree` of a partition, built on first use and kept
    in the partition's own cache (building costs ~1.5-2 s per 1000 regions; the tree depends on
    nothing but the partition). ``options`` (keyword arguments of
    :meth:`HyperplaneTree.build`) give a fresh tree, not cached."""
    p = partition

    def build():
        return _regions.HyperplaneTree.build(p.A, p.b, p.offsets, p.lower, p.upper,
                                             p.chebyshev_centre, p.tol, **options)

    return build() if options else _memoised(p, "hyperplane_tree", build)


def _memoised(p, key, make):
    """``make()``, kept in the partition's own cache under ``key`` (made anew each time for an
    object without one)."""
    memo = getattr(p, "_cache", None)
    if memo is None:
        return make()
    if key not in memo:
        memo[key] = make()
    return memo[key]


#: Version of what :func:`partition_tree` builds from a partition: part of the name a stored
#: tree is kept under (:func:`tree_source`). Bump when the tree's build changes.
TREE_VERSION = "5"


def tree_source(partition) -> str:
    """What a partition's tree and row order are computed from, as one string: the tree's
    version and a SHA-256 of the arrays their builds read (rows, offsets, box, centres,
    bounding boxes, tolerance)."""
    p = partition

    def make():
        h = hashlib.sha256(f"hyperplane-tree {TREE_VERSION}".encode())
        for x in (p.A, p.b, p.offsets, p.lower, p.upper, p.chebyshev_centre, p.bbox,
                  [float(p.tol)]):
            a = np.ascontiguousarray(x, dtype=np.int64 if x is p.offsets else np.float64)
            h.update(str(a.shape).encode())
            h.update(memoryview(a).cast("B"))
        return f"{TREE_VERSION}:{h.hexdigest()}"

    return _memoised(p, "tree_source", make)  # (load_tree, then store_tree, ask for it)


def load_tree(partition, entry_path) -> bool:
    """Adopt the tree stored beside the cache entry ``entry_path`` for this partition
    (:func:`store_tree`), if there is one that passes its checks
    (:meth:`~dipctl.regions.HyperplaneTree.from_arrays`), with the row order of every region
    (:func:`row_orders`, checked by :func:`_checked_row_order`): :func:`partition_tree` then
    returns it instead of building it (~1.5 ms a region), and packing skips the rows'
    ranking (~0.3 ms a region). Returns whether it did."""
    p = partition
    memo = getattr(p, "_cache", None)
    if memo is None or "hyperplane_tree" in memo:
        return False
    arrays = cache.load_derived(entry_path, "tree", tree_source(p))
    if arrays is None:
        return False
    try:
        tree = _regions.HyperplaneTree.from_arrays(
            {k: v for k, v in arrays.items() if k != "row_order"}, p.n_regions, p.ntheta)
        rows = _checked_row_order(p, arrays.get("row_order"))
    except ValueError:
        return False  # (not used; the next store replaces it)
    memo["hyperplane_tree"] = tree
    memo["fastlaw_row_order"] = rows
    return True


def store_tree(partition, entry_path) -> bool:
    """Keep the partition's tree (built if needed) beside the cache entry ``entry_path``, so
    that the next process to load this partition need not build it. False when the folder
    cannot be written."""
    p = partition
    region = np.repeat(np.arange(p.n_regions), np.diff(p.offsets))
    local = row_orders(p) - p.offsets[:-1][region]  # (within each region: ~140 rows < 2^16)
    arrays = partition_tree(p).to_arrays()
    arrays["row_order"] = local.astype(np.uint16 if local.max(initial=0) < 2**16 else np.int64)
    return cache.store_derived(entry_path, "tree", tree_source(p), arrays)


def _face_rows(p):
    """Rows that hold at every state inside the box, exactly: (total_rows,) bool.

    A row with a single nonzero entry ``a_j`` whose threshold lies beyond the box face
    (``a_j > 0`` and ``bt >= a_j * upper_j``, or ``a_j < 0`` and ``bt >= a_j * lower_j``,
    ``bt = b + 1e-12``) holds in IEEE arithmetic (``a_j * x_j <= a_j * upper_j``, and the
    other terms of its product are exact zeros): the box faces, about half of the study's rows.
    Kept in the partition's cache (a stored row order's check and the packing both ask for it:
    0.2 s at 16,657 regions).
    """
    def make():
        A, bt = p.A, p.b + _TIE
        nnz = (A != 0).sum(axis=1)
        j = np.argmax(A != 0, axis=1)
        aj = A[np.arange(len(A)), j]
        lower, upper = np.asarray(p.lower, float), np.asarray(p.upper, float)
        return (nnz == 1) & (((aj > 0) & (bt >= aj * upper[j]))
                             | ((aj < 0) & (bt >= aj * lower[j])))

    return _memoised(p, "fastlaw_face_rows", make)


def _row_order(p, r, face, samples=_ORDER_SAMPLES):
    """Region r's rows (indices into ``p.A``) in the order that rejects states near it soonest,
    and how many of them are not box faces (``face``: :func:`_face_rows`).

    Greedy over random states in its bounding box widened by half (where the candidates a
    search checks against r lie): the row violated by most of the states, then the row
    violated by most of the states the first one keeps, and so on; the rows that reject none
    of them follow in their own order, the box faces last (a state in the box skips them).
    Returns ((rows,) int64, a permutation of r's rows; int).
    """
    a, e = int(p.offsets[r]), int(p.offsets[r + 1])
    lo, hi = p.bbox[r, 0], p.bbox[r, 1]
    mid, half = 0.5 * (lo + hi), 0.75 * (hi - lo)
    rng = np.random.default_rng(r)
    S = np.clip(mid + half * rng.uniform(-1.0, 1.0, (samples, p.ntheta)), p.lower, p.upper)
    V = S @ p.A[a:e].T > p.b[a:e] + _TIE
    V = V[V.any(axis=1)]
    chosen = []
    while len(V):
        q = int(V.sum(axis=0).argmax())
        chosen.append(q)
        V = V[~V[:, q]]
    chosen = [q for q in chosen if not face[a + q]]  # (they reject none in the box)
    rest = np.setdiff1d(np.arange(e - a), chosen)
    rest = np.concatenate([rest[~face[a + rest]], rest[face[a + rest]]])
    order = np.concatenate([np.array(chosen, dtype=np.int64), rest]).astype(np.int64)
    return a + order, int((~face[a:e]).sum())


@dataclass(frozen=True)
class _Packed:
    """What the kernel reads, in four flat arrays: one dispatch argument each (a compiled
    call costs ~0.1 µs more per array argument).

    Attributes
    ----------
    F : ndarray of float64
        The parts named in ``_FLOAT_PARTS``: the tree's directions (m, ntheta), split values
        and filter breakpoints (as in :class:`dipctl.regions.HyperplaneTree`); the region rows
        ``A`` (total_rows, ntheta), each region's rows in the order of :func:`_row_order`, and
        ``bt = b + 1e-12``; the u0 laws ``F0`` (k, ntheta) and ``g0`` (k,); the box; the
        location epsilon.
    I : ndarray of int64
        The parts named in ``_INT_PARTS``: the tree's nodes, lists and filters; the region
        row offsets (k + 1,); ``core`` (k,): region r's rows ``offsets[r]:core[r]`` are the
        ones that are not box faces.
    U : ndarray of uint64
        The filter masks.
    H : ndarray of int64, shape (_H_LEN,)
        The header (see ``_FLOAT_PARTS``).
    """

    F: np.ndarray
    I: np.ndarray  # noqa: E741
    U: np.ndarray
    H: np.ndarray


_TREE_PARTS = ("directions", "split_dim", "split_val", "left", "right", "leaf_start",
               "leaf_stop", "items", "leaf_index", "filter_dims", "filter_words",
               "filter_start", "filter_points", "mask_start", "masks")


def _one_leaf(k, n):
    """A tree of one leaf listing all k regions, without filters (the sequential search)."""
    i64 = np.int64
    return dict(directions=np.zeros((0, n)), split_dim=np.array([-1], i64),
                split_val=np.zeros(1), left=np.array([-1], i64), right=np.array([-1], i64),
                leaf_start=np.array([0], i64), leaf_stop=np.array([k], i64),
                items=np.arange(k, dtype=i64), leaf_index=np.array([0], i64),
                filter_dims=np.full((1, 1), -1, i64),
                filter_words=np.array([max(1, -(-k // 64))], i64),
                filter_start=np.zeros(2, i64), filter_points=np.zeros(0),
                mask_start=np.zeros(2, i64), masks=np.zeros(0, np.uint64))


def row_orders(partition):
    """Every region's rows in the order of :func:`_row_order`, stacked: (total_rows,) int64
    indices into ``partition.A`` (region r's are positions ``offsets[r]:offsets[r + 1]``).
    Kept in the partition's cache (and stored with its tree: :func:`store_tree`)."""
    p = partition

    def make():
        face = _face_rows(p)
        k = int(p.n_regions)
        return (np.concatenate([_row_order(p, r, face)[0] for r in range(k)]) if k
                else np.zeros(0, dtype=np.int64))

    return _memoised(p, "fastlaw_row_order", make)


def _nonface_counts(p, face):
    """How many of each region's rows are not box faces: (n_regions,) int64."""
    c = np.concatenate([[0], np.cumsum(~face, dtype=np.int64)])
    offs = np.asarray(p.offsets, dtype=np.int64)
    return c[offs[1:]] - c[offs[:-1]]


def _checked_row_order(p, local):
    """The stacked row order from its stored form ``local`` (each row's position within its
    region, uint16), checked: each region's a permutation of its own rows, the box faces
    (:func:`_face_rows`) last, as :func:`_row_order` puts them (the search skips a region's
    rows from its first face on for a state in the box, so a face put early would skip a row
    that matters). ValueError otherwise."""
    offs = np.asarray(p.offsets, dtype=np.int64)
    counts = np.diff(offs)
    local = np.asarray(local)
    if local.dtype.kind not in "iu" or local.shape != (int(offs[-1]),):
        raise ValueError("tree: row_order has the wrong shape or dtype")
    region = np.repeat(np.arange(len(counts)), counts)
    local = local.astype(np.int64)
    if np.any((local < 0) | (local >= counts[region])):
        raise ValueError("tree: row_order out of range")
    rows = offs[region] + local
    if np.any(np.bincount(rows, minlength=len(rows)) != 1):
        raise ValueError("tree: row_order is not a permutation of each region's rows")
    face = _face_rows(p)
    nonface = _nonface_counts(p, face)
    at = np.arange(len(rows)) - offs[region]  # (each position within its region)
    if np.any(face[rows] != (at >= nonface[region])):
        raise ValueError("tree: row_order does not put the box faces last")
    return rows


def _pack(p, tree):
    """Pack a partition, its u0 laws and its tree (None: one leaf listing every region)."""
    n, k = int(p.ntheta), int(p.n_regions)
    parts = _one_leaf(k, n) if tree is None else {f: getattr(tree, f) for f in _TREE_PARTS}
    rows = row_orders(p)
    nonface = _nonface_counts(p, _face_rows(p))
    parts.update(A=p.A[rows], bt=p.b[rows] + _TIE, F0=p.law_F[:, 0, :], g0=p.law_g[:, 0],
                 lower=p.lower, upper=p.upper, eps=[_regions.LOCATE_EPS], offsets=p.offsets,
                 core=p.offsets[:-1] + nonface)
    H = np.zeros(_H_LEN, dtype=np.int64)
    H[0], H[1] = n, parts["filter_dims"].shape[1]
    H[2] = int(parts["filter_words"].max())

    def flat(names, at, dtype):
        chunks = [np.ascontiguousarray(parts[name], dtype=dtype).ravel() for name in names]
        H[at : at + len(names) + 1] = np.cumsum([0] + [len(c) for c in chunks])
        return np.concatenate(chunks)

    return _Packed(F=flat(_FLOAT_PARTS, _H_F, np.float64), I=flat(_INT_PARTS, _H_I, np.int64),
                   U=np.ascontiguousarray(parts["masks"], dtype=np.uint64), H=H)


def _packed(p, max_sequential, tree_options):
    """The packed search of a partition and whether it uses the tree; kept in the
    partition's cache unless the tree is a custom one (it holds no buffers: several
    FastLaws, in several threads, share it)."""
    use_tree = p.n_regions > max_sequential

    def make():
        return _pack(p, partition_tree(p, **(tree_options or {})) if use_tree else None)

    if tree_options:
        return make(), use_tree
    return _memoised(p, ("fastlaw_packed", use_tree), make), use_tree


# -- compiled search ---------------------------------------------------------------------------
# One kernel holds the whole search, inline, in its loop over states: numba reference-counts
# every array passed to a compiled function (atomic operations), which cost more than the
# search itself when a helper taking the arrays was called once per state.
@numba.njit(cache=True, nogil=True)
def _run(X, F, I, U, H, idx, u, start, stop):  # noqa: E741
    """Region ``idx[s]`` and u0 ``u[s]`` of the states ``X[s]``, ``start <= s < stop`` (X of
    shape (n, ntheta)), by the rules of the module docstring (-1 and NaN where none)."""
    n, nf = H[0], H[1]
    # Views of the parts: indexed by loop counters, they spare most index arithmetic.
    f, i = H[_H_F:_H_I], H[_H_I:]
    D = F[f[_F_D] : f[_F_D + 1]].reshape((-1, n))
    split_val = F[f[_F_SVAL] : f[_F_SVAL + 1]]
    points = F[f[_F_PTS] : f[_F_PTS + 1]]
    A = F[f[_F_A] : f[_F_A + 1]].reshape((-1, n))
    bt = F[f[_F_BT] : f[_F_BT + 1]]
    F0 = F[f[_F_F0] : f[_F_F0 + 1]].reshape((-1, n))
    g0 = F[f[_F_G0] : f[_F_G0 + 1]]
    lower = F[f[_F_LOWER] : f[_F_LOWER + 1]]
    upper = F[f[_F_UPPER] : f[_F_UPPER + 1]]
    eps = F[f[_F_EPS]]
    split_dim = I[i[_I_SDIM] : i[_I_SDIM + 1]]
    left = I[i[_I_LEFT] : i[_I_LEFT + 1]]
    right = I[i[_I_RIGHT] : i[_I_RIGHT + 1]]
    leaf_start = I[i[_I_LSTART] : i[_I_LSTART + 1]]
    leaf_stop = I[i[_I_LSTOP] : i[_I_LSTOP + 1]]
    items = I[i[_I_ITEMS] : i[_I_ITEMS + 1]]
    leaf_index = I[i[_I_LEAF] : i[_I_LEAF + 1]]
    filter_dims = I[i[_I_FDIMS] : i[_I_FDIMS + 1]].reshape((-1, nf))
    filter_words = I[i[_I_FWORDS] : i[_I_FWORDS + 1]]
    filter_start = I[i[_I_FSTART] : i[_I_FSTART + 1]]
    mask_start = I[i[_I_MSTART] : i[_I_MSTART + 1]]
    offsets = I[i[_I_OFF] : i[_I_OFF + 1]]
    core = I[i[_I_CORE] : i[_I_CORE + 1]]
    mask = np.empty(H[2], dtype=np.uint64)
    for s in range(start, stop):
        idx[s], u[s] = -1, np.nan
        x = X[s]
        finite, inbox = True, True
        for j in range(n):
            if not math.isfinite(x[j]):
                finite = False
            elif not lower[j] <= x[j] <= upper[j]:
                inbox = False
        if not finite:
            continue
        # 1. Walk the tree to a leaf, then intersect the leaf's filter masks.
        node = 0
        while split_dim[node] >= 0:
            y = 0.0
            for j in range(n):
                y += D[split_dim[node], j] * x[j]
            node = left[node] if y <= split_val[node] else right[node]
        leaf = leaf_index[node]
        first, count = leaf_start[node], leaf_stop[node] - leaf_start[node]
        W = filter_words[leaf]
        for w in range(W):
            rest = count - 64 * w
            mask[w] = _ALL if rest >= 64 else (np.uint64(1) << np.uint64(rest)) - np.uint64(1)
        some = np.uint64(1)
        for slot in range(nf):
            d = filter_dims[leaf, slot]
            if d < 0:
                break
            y = 0.0
            for j in range(n):
                y += D[d, j] * x[j]
            fi = leaf * nf + slot
            # bisect_right over the breakpoints (the count of breakpoints <= y), written for
            # conditional moves rather than a branch on y that is mispredicted half the time
            lo, size = filter_start[fi], filter_start[fi + 1] - filter_start[fi]
            while size > 0:
                half = size >> 1
                go = points[lo + half] <= y
                lo = lo + half + 1 if go else lo
                size = size - half - 1 if go else half
            base = mask_start[fi] + (lo - filter_start[fi]) * W
            some = np.uint64(0)
            few = 0
            for w in range(W):
                m = mask[w] & U[base + w]
                mask[w] = m
                some |= m
                while m and few <= _FEW:
                    m &= m - np.uint64(1)
                    few += 1
            if some == 0 or few <= _FEW:
                break  # (none left; or so few that checking them costs less than a filter)
        if some == 0:
            continue  # no candidate: no region within eps either
        # A state in the box skips every region's box faces (they hold there: _face_rows).
        end = core if inbox else offsets[1:]
        # 2. The lowest candidate really containing x: slacks bt - A x >= 0.
        r = -1
        for w in range(W):
            word = mask[w]
            while word:
                low = word & (~word + np.uint64(1))
                word ^= low
                c = items[first + 64 * w + _CTZ[(low * _DEBRUIJN) >> np.uint64(58)]]
                inside = True
                q, e = offsets[c], end[c]
                while q + 1 < e:  # two rows at a time: two independent sums
                    t0, t1 = bt[q], bt[q + 1]
                    for j in range(n):
                        t0 -= A[q, j] * x[j]
                        t1 -= A[q + 1, j] * x[j]
                    if not (t0 >= 0.0 and t1 >= 0.0):  # (NaN, from products that
                        inside = False                    # overflow: violated)
                        break
                    q += 2
                if inside and q < e:
                    t0 = bt[q]
                    for j in range(n):
                        t0 -= A[q, j] * x[j]
                    inside = t0 >= 0.0
                if inside:
                    r = c
                    break
            if r >= 0:
                break
        # 3. None does: the nearest candidate within eps (lowest on ties), by the smallest
        # bt - A x = b - A x + 1e-12. (A box face cannot be a region's smallest slack here: it
        # is at least 0, the smallest is below.)
        if r < 0:
            # (The mask's bits are walked again rather than gathered into a list once: the
            # list cost the study's search 13 %, for the rare states that come here.)
            reach = _TIE - eps
            best = -np.inf
            for w in range(W):
                word = mask[w]
                while word:
                    low = word & (~word + np.uint64(1))
                    word ^= low
                    c = items[first + 64 * w + _CTZ[(low * _DEBRUIJN) >> np.uint64(58)]]
                    worst = np.inf
                    for q in range(offsets[c], end[c]):
                        t0 = bt[q]
                        for j in range(n):
                            t0 -= A[q, j] * x[j]
                        if not t0 >= worst:  # (NaN from an overflow counts as -inf)
                            worst = t0 if t0 == t0 else -np.inf
                            if worst < reach:
                                break
                    if worst > best:
                        r, best = c, worst
            if not best >= reach:
                continue
        v = g0[r]
        for j in range(n):
            v += F0[r, j] * x[j]
        idx[s], u[s] = r, v


@numba.njit(cache=True, nogil=True)
def _run_one(x, F, I, U, H):  # noqa: E741
    """(region, u0) of one state x (ntheta,), contiguous."""
    idx = np.empty(1, dtype=np.int64)
    u = np.empty(1)
    _run(x.reshape((1, x.shape[0])), F, I, U, H, idx, u, 0, 1)
    return idx[0], u[0]


@numba.njit(cache=True, nogil=True)
def _nearest(x, F, I, H):  # noqa: E741
    """The region whose smallest slack at x (ntheta,), contiguous and finite, is largest
    (lowest on ties), over every region and all its rows: -1 only for an empty partition."""
    n = H[0]
    f, i = H[_H_F:_H_I], H[_H_I:]
    A = F[f[_F_A] : f[_F_A + 1]].reshape((-1, n))
    bt = F[f[_F_BT] : f[_F_BT + 1]]
    offsets = I[i[_I_OFF] : i[_I_OFF + 1]]
    k = offsets.shape[0] - 1
    best, best_worst = (0 if k > 0 else -1), -np.inf  # (all at -inf: the lowest, as argmax)
    for c in range(k):
        worst = np.inf
        for q in range(offsets[c], offsets[c + 1]):
            t = bt[q]
            for j in range(n):
                t -= A[q, j] * x[j]
            if not t >= worst:  # (NaN from an overflow counts as -inf)
                worst = t if t == t else -np.inf
                if worst <= best_worst:
                    break  # (rows in rejection order: most regions stop at the first)
        if worst > best_worst:
            best, best_worst = c, worst
    return best


@numba.njit(cache=True, nogil=True, parallel=True)
def _run_parallel(X, F, I, U, H, idx, u, chunk):  # noqa: E741
    """:func:`_run` over all states, in chunks of ``chunk`` states spread over numba's
    threads (each chunk with its own buffer)."""
    n = X.shape[0]
    for c in numba.prange((n + chunk - 1) // chunk):
        _run(X, F, I, U, H, idx, u, c * chunk, min(n, (c + 1) * chunk))


class FastLaw:
    """u0(x) of an explicit law, for one state or a batch (see the module docstring).

    Build with :meth:`from_partition`. Same answers as ``partition.evaluate(x)[..., 0]`` and
    ``partition.locate(x)`` (same rule, lowest index on shared facets, NaN / -1 outside).

    Attributes
    ----------
    n_regions, ntheta : int
    tol : float
        The partition's thinness tolerance (for reports; it accepts no state).
    eps : float
        A state is accepted up to this scaled slack below zero (:data:`LOCATE_EPS`).
    uses_tree : bool
        True when the partition is searched through its tree
        (:class:`dipctl.regions.HyperplaneTree`), False when region by region (at most
        ``max_sequential`` regions). ``tree_options`` (keyword arguments of
        :meth:`HyperplaneTree.build`) give a custom tree, for tests.
    """

    def __init__(self, partition, *, max_sequential=_MAX_SEQUENTIAL, tree_options=None):
        p = partition
        self.n_regions = int(p.n_regions)
        self.ntheta = int(p.ntheta)
        self.tol = float(p.tol)
        self.eps = float(_regions.LOCATE_EPS)
        self._packed, self.uses_tree = _packed(p, max_sequential, tree_options)
        pk = self._packed
        self._args = (pk.F, pk.I, pk.U, pk.H)
        # Load the compiled kernels now (from numba's cache: ~0.3 s once per process; compiled
        # on the first use after an install: ~5 s), not in the first step of a closed loop.
        _run_one(np.zeros(self.ntheta), *self._args)
        _nearest(np.zeros(self.ntheta), pk.F, pk.I, pk.H)
        if self.uses_tree:
            self._tree = partition_tree(p, **(tree_options or {}))

    @classmethod
    def from_partition(cls, partition, **kwargs) -> FastLaw:
        """Precompute the fast evaluator of a :class:`~dipctl.mpqp.Partition`."""
        return cls(partition, **kwargs)

    def _state(self, x):
        """x as a contiguous float64 (ntheta,) array (copied only when it is not one)."""
        if type(x) is not np.ndarray or x.dtype is not _F64 or not x.flags.c_contiguous:
            x = np.ascontiguousarray(x, dtype=np.float64)
        if x.ndim != 1 or x.shape[0] != self.ntheta:
            raise ValueError(f"x must have shape ({self.ntheta},), got {x.shape}")
        return x

    def u0(self, x) -> float:
        """First move u0 at one state; NaN outside every region.

        Parameters
        ----------
        x : ndarray, shape (ntheta,)
            float64 for the fastest path (anything ``np.asarray`` accepts works).
        """
        return _run_one(self._state(x), *self._args)[1]

    def locate(self, x) -> int:
        """Region index at one state (lowest on shared facets), -1 outside."""
        return int(_run_one(self._state(x), *self._args)[0])

    def nearest(self, x) -> int:
        """The region nearest to a finite state x anywhere, in or out of the partition: the
        one whose most violated row (scaled slack) is violated least, lowest on ties
        (``argmax`` of ``min(b - A x)`` per region); -1 for an empty partition."""
        x = self._state(x)
        if not np.isfinite(x).all():
            raise ValueError("x must be finite")
        return int(_nearest(x, self._packed.F, self._packed.I, self._packed.H))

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
        X = np.ascontiguousarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.ntheta:
            raise ValueError(f"X must have shape (n, {self.ntheta}), got {X.shape}")
        idx = np.empty(X.shape[0], dtype=np.int64)
        u = np.empty(X.shape[0])
        if len(X) >= _PARALLEL_STATES and numba.get_num_threads() > 1:
            _run_parallel(X, *self._args, idx, u, _CHUNK)
        else:
            _run(X, *self._args, idx, u, 0, len(X))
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
        pk = self._packed
        out = {"regions": self.n_regions, "tree": self.uses_tree,
               "bytes": int(pk.F.nbytes + pk.I.nbytes + pk.U.nbytes)}
        if self.uses_tree:
            t = self._tree
            out.update({"directions": len(t.directions), "leaves": int(t.stats["leaves"]),
                        "depth": int(t.stats["depth"]), "listed": int(t.stats["items"]),
                        "filter_bytes": int(t.stats["filter_bytes"]),
                        "build_seconds": float(t.stats["build_seconds"])})
        return out
