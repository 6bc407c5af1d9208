"""A partition's region rows in the compact form the cache stores: each region's rows named by
where they come from, recomputed on load, bit for bit (:func:`compact_rows`,
:func:`expand_rows`).

Every kept region's rows are a subset, in order, of the rows of its active set
(:func:`~dipctl.mpqp.critical_region._region_rows`: multipliers, slacks, parameter-only rows)
followed by the box's own rows, scaled back to the original units; or, on a symmetric problem,
the negated rows of its mirror twin (:mod:`dipctl.mpqp.symmetry`). Both are exact functions of
data the file holds anyway (the problem, the active sets), so a region's ~140 rows of 7 numbers
(~8 KB, ~3 KB compressed) are stored as ~140 row positions (uint16) or as one twin's index.
A region whose rows are neither (none is known; the encoder checks every region) keeps its
rows as they are.

The stored form carries the SHA-256 of the original rows, and :func:`expand_rows` refuses
rows that do not reproduce it (a machine whose arithmetic rounds differently): the caller then
treats the file as unusable and builds again, so a law is never loaded with rows other than the
ones the engine certified.
"""

from __future__ import annotations

import hashlib

import numpy as np

from dipctl.mpqp import critical_region
from dipctl.mpqp.cleanup import _BOX_ROWS, _ONES
from dipctl.mpqp.finalise import _original_units
from dipctl.mpqp.licq import _licq_factor
from dipctl.mpqp.normalise import _normalise
from dipctl.regions import mirror_twins

#: The arrays a compact partition needs besides its rows.
_NEEDS = ("A", "b", "offsets", "active", "H", "F", "G", "W", "S", "c", "lower", "upper")
#: Names of the compact form's arrays (the rows' ``A`` and ``b`` are left out).
_TWIN, _PICK, _RAW_A, _RAW_B, _SHA = ("rows_twin", "rows_pick", "rows_raw_A", "rows_raw_b",
                                      "rows_sha256")
#: rows_twin values other than a twin's index: rows recomputed, rows stored as they are.
_RECOMPUTED, _RAW = -1, -2


def compact_rows(arrays: dict) -> dict:
    """``arrays`` (a :meth:`Partition.to_arrays` dict) with ``A`` and ``b`` replaced by their
    sources; a dict without the partition's arrays (or with its compact form already) is
    returned as it is.

    Added arrays: ``rows_twin`` (regions,) int64: j ≥ 0 for the negated rows of region j < k,
    -1 for rows recomputed from the active set, -2 for rows stored in ``rows_raw_A``
    (rows, nθ), ``rows_raw_b`` (rows,); ``rows_pick`` (rows,) uint16: the recomputed regions'
    row positions, region after region; ``rows_sha256``: of the original ``A`` and ``b``.
    ``offsets`` is kept (it gives each region's row count)."""
    if not _consistent(arrays):
        return arrays  # (stored as it is: the reader's checks then see it as it is)
    A = np.ascontiguousarray(arrays["A"], dtype=np.float64)
    b = np.ascontiguousarray(arrays["b"], dtype=np.float64)
    offs = np.asarray(arrays["offsets"], dtype=np.int64)
    k = len(offs) - 1
    try:
        rows = _Rows(arrays)
    except np.linalg.LinAlgError:  # (H not positive definite: no active set has rows)
        return arrays
    twin = np.full(k, _RECOMPUTED, dtype=np.int64)
    # Every row's hash, a block of rows at a time (not one copy of all the rows' bits: on
    # the 16,657-region partition that would be 130 MB more at the build's peak).
    keys = np.concatenate([np.zeros(0, dtype=np.uint64)] + [
        _hashed(_bits(A[i : i + _BLOCK], b[i : i + _BLOCK])) for i in range(0, len(b), _BLOCK)])
    picks, raw = [], []
    twins = mirror_twins(A, b, offs)
    for r in range(k):
        if twins[r] >= 0:
            twin[r] = twins[r]
            continue
        lo, hi = offs[r], offs[r + 1]
        pick = rows.pick(r, _bits(A[lo:hi], b[lo:hi]), keys[lo:hi])
        if pick is None:
            twin[r] = _RAW
            raw.append(r)
        else:
            picks.append(pick)
    out = {name: v for name, v in arrays.items() if name not in ("A", "b")}
    out[_TWIN] = twin
    out[_PICK] = np.concatenate(picks) if picks else np.zeros(0, dtype=np.uint16)
    sel = np.concatenate([np.arange(offs[r], offs[r + 1]) for r in raw]) if raw else []
    out[_RAW_A] = A[np.asarray(sel, dtype=np.int64)].reshape(-1, A.shape[1])
    out[_RAW_B] = b[np.asarray(sel, dtype=np.int64)]
    out[_SHA] = _sha(A, b)
    return out


def _consistent(arrays):
    """Whether ``arrays`` hold a partition whose rows :func:`compact_rows` can name: every
    array it reads present, numeric, finite and of matching shapes (a doctored or foreign
    dict is stored as it is)."""
    if _TWIN in arrays or not all(name in arrays for name in _NEEDS):
        return False
    a = {}
    for name in _NEEDS:
        v = arrays[name]
        if isinstance(v, str):
            return False
        a[name] = np.asarray(v)
        kinds = "iu" if name == "offsets" else ("b" if name == "active" else "f")
        if a[name].dtype.kind not in kinds or not np.all(np.isfinite(a[name])):
            return False
    shapes = {"A": 2, "b": 1, "offsets": 1, "active": 2, "H": 2, "F": 2, "G": 2, "W": 1,
              "S": 2, "c": 1, "lower": 1, "upper": 1}
    if any(a[name].ndim != d for name, d in shapes.items()) or not len(a["offsets"]):
        return False
    n, (m, nz) = a["lower"].shape, a["G"].shape
    offs, act = a["offsets"], a["active"]
    return (a["A"].shape[1:] == n and a["b"].shape == a["A"].shape[:1] and offs[0] == 0
            and offs[-1] == len(a["b"]) and bool(np.all(np.diff(offs) >= 0))
            and act.shape == (len(offs) - 1, m) and a["H"].shape == (nz, nz)
            and a["F"].shape == (nz,) + n and a["S"].shape == (m,) + n
            and a["W"].shape == (m,) and a["c"].shape == (nz,) and a["upper"].shape == n)


def expand_rows(arrays: dict) -> dict:
    """Inverse of :func:`compact_rows` (a dict without the compact form is returned as it is).

    Raises ValueError when the recomputed rows do not reproduce the stored checksum."""
    if _TWIN not in arrays:
        return arrays
    if "A" in arrays or "b" in arrays:
        raise ValueError("both the rows and their sources are stored")
    offs = np.asarray(arrays["offsets"], dtype=np.int64)
    twin = np.asarray(arrays[_TWIN], dtype=np.int64)
    pick = np.asarray(arrays[_PICK], dtype=np.int64)
    raw_A, raw_b = np.asarray(arrays[_RAW_A]), np.asarray(arrays[_RAW_B])
    n = int(np.asarray(arrays["lower"]).shape[0])
    if len(twin) != len(offs) - 1 or np.any(np.diff(offs) < 0) or offs[0] != 0:
        raise ValueError("rows_twin and offsets disagree")
    total = int(offs[-1])
    A, b = np.empty((total, n)), np.empty(total)
    rows = _Rows(arrays) if np.any(twin == _RECOMPUTED) else None
    at_pick = at_raw = 0
    for r in range(len(twin)):
        lo, hi = offs[r], offs[r + 1]
        t = int(twin[r])
        if t >= 0:
            if t >= r or offs[t + 1] - offs[t] != hi - lo:
                raise ValueError(f"region {r}: twin {t} is not an earlier region of as many rows")
            A[lo:hi] = -A[offs[t] : offs[t + 1]]
            b[lo:hi] = b[offs[t] : offs[t + 1]]
        elif t == _RECOMPUTED:
            Ac, bc = rows.candidates(r)
            p = pick[at_pick : at_pick + hi - lo]
            at_pick += hi - lo
            if len(p) != hi - lo or (len(p) and (p.min() < 0 or p.max() >= len(bc))):
                raise ValueError(f"region {r}: row positions out of range")
            A[lo:hi], b[lo:hi] = Ac[p], bc[p]
        elif t == _RAW:
            if at_raw + hi - lo > len(raw_b):
                raise ValueError(f"region {r}: stored rows missing")
            A[lo:hi], b[lo:hi] = raw_A[at_raw : at_raw + hi - lo], raw_b[at_raw : at_raw + hi - lo]
            at_raw += hi - lo
        else:
            raise ValueError(f"region {r}: rows_twin {t} is not a source")
    if at_pick != len(pick) or at_raw != len(raw_b):
        raise ValueError("stored row positions left over")
    if _sha(A, b) != str(np.asarray(arrays[_SHA])):
        raise ValueError("the rows recomputed here differ from those the engine stored")
    out = {name: v for name, v in arrays.items()
           if name not in (_TWIN, _PICK, _RAW_A, _RAW_B, _SHA)}
    out["A"], out["b"] = A, b
    return out


def _sha(A, b):
    """SHA-256 of the rows' float64 bytes, ``A`` (C order) then ``b`` (read in place: no
    copy of the rows)."""
    h = hashlib.sha256()
    for x in (A, b):
        h.update(memoryview(np.ascontiguousarray(x, dtype=np.float64)).cast("B"))
    return h.hexdigest()


class _Rows:
    """The candidate rows of the partition's regions: every row of a region's active set
    (:func:`~dipctl.mpqp.critical_region._region_rows`) and then the box's own, in original
    units, as :meth:`dipctl.mpqp.finalise._Finalised.partition` writes a kept region's."""

    def __init__(self, arrays):
        get = {name: np.asarray(arrays[name], dtype=np.float64)
               for name in ("H", "F", "G", "W", "S", "c", "lower", "upper")}
        self.nrm = _normalise(get["H"], get["F"], get["G"], get["W"], get["S"], get["c"],
                              get["lower"], get["upper"])
        self.active = np.asarray(arrays["active"], dtype=bool)
        self.n = get["lower"].shape[0]
        if len(self.active) > critical_region._NUMPY_FIRST:
            critical_region._start_kernels()  # (the same bits, ~15x faster a region)

    def candidates(self, r):
        """(A (k, nθ), b (k,)) of region r's active set, or two empty arrays when that active
        set has no rows (LICQ fails, empty: not a region the engine kept)."""
        nrm, n = self.nrm, self.n
        act = sorted({int(i) for i in nrm.twin[np.flatnonzero(self.active[r])] if i >= 0})
        Kinv = _licq_factor(nrm, act) if act else None
        if act and Kinv is None:
            return np.zeros((0, n)), np.zeros(0)
        R, rr, status = critical_region._region_rows(nrm, act, Kinv)
        if status == "empty":
            return np.zeros((0, n)), np.zeros(0)
        # (as _Finalised.partition writes them: back to the original units)
        return _original_units(np.concatenate([R, _BOX_ROWS[n]]),
                               np.concatenate([rr, _ONES[2 * n]]), nrm.centre, nrm.halfwidth)

    def pick(self, r, mine, km):
        """Positions (uint16) of region r's rows among its candidates, or None when one of them
        is not among them bit for bit. ``mine`` (k, nθ + 1) uint64: the bits of its rows
        ``[A | b]``; ``km`` (k,): their :func:`_hashed`."""
        Ac, bc = self.candidates(r)
        if not len(bc) or len(bc) > np.iinfo(np.uint16).max:
            return None
        # Each row's bits hashed to one integer, the candidates' sorted: a search per row
        # (~15x faster than a dict of the rows' bytes); the rows found are then compared bit
        # for bit, so a collision only leaves a region's rows stored as they are.
        cand = _bits(Ac, bc)
        kc = _hashed(cand)
        order = np.argsort(kc, kind="stable")  # (stable: the first of equal rows)
        at = np.minimum(np.searchsorted(kc[order], km), len(kc) - 1)
        pos = order[at]
        if not np.array_equal(cand[pos], mine):
            return None
        return pos.astype(np.uint16)


#: Rows hashed at a time by compact_rows.
_BLOCK = 1 << 16
_MUL = np.uint64(0x9E3779B97F4A7C15)  # (odd; splitmix64's increment)
_SHIFT = np.uint64(31)


def _bits(A, b):
    """The bits of the rows ``[A | b]``: (k, nθ + 1) uint64 (a copy)."""
    return np.column_stack([A, b]).view(np.uint64)


def _hashed(X):
    """One uint64 per row of the bits ``X`` (k, c) uint64: column by column, xor, multiply
    (wrapping) and fold the high bits down. (A plain weighted sum would not do: rows that
    differ in the sign bits of an even number of columns, a row and its partner of opposite
    signs, would collide.)"""
    h = np.zeros(len(X), dtype=np.uint64)
    for j in range(X.shape[1]):
        h = (h ^ X[:, j]) * _MUL
        h ^= h >> _SHIFT
    return h
