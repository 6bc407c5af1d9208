"""Checks a cache file must pass before its partition is used: structure, then a cheap proof.

A cache file is an input like any other: it travels between machines and anyone can edit it and
recompute its ``content_sha256`` (the checksum only catches accidents). So every file is checked
before use, in two stages, both raising :class:`dipctl.cache.CacheCorrupt` with a one-line
reason (the caller then moves the file aside and rebuilds it):

1. :func:`check_structure`: every dataset the engine reads is there, with the dtype and shape
   that the problem stored beside it implies, finite, with row offsets in range; the problem
   copy inside ``partition/`` equals ``problem/``; the key recomputed from the stored problem and
   box is the file's name (so the stored problem is the one the key was made of).
2. :func:`prove_law`: at a seeded sample of regions (every region of a small partition, else
   :data:`SAMPLE_REGIONS` of them, plus the region of the origin) the law, found by point
   location as the controller finds it, reproduces the stored problem's accurate online QP
   solution at the region's Chebyshev centre, which must lie inside its own region and be
   feasible. It costs one QP solve per sampled region (measured in docs/cache-format.md).

What this does not prove: that an unsampled region is right. ``dipctl verify`` checks every
region's centre and random states; the trust model is in docs/cache-format.md.
"""

from __future__ import annotations

import numpy as np

from dipctl.cache import CacheCorrupt, CacheEntry, cache_key, load_entry

#: Regions sampled by :func:`prove_law` (besides the origin's); smaller partitions: all.
SAMPLE_REGIONS = 32
#: Seed of the sample: fixed, so that every command loading a file makes the same decision.
SAMPLE_SEED = 0
#: |z_law - z_qp| allowed, relative to max(1, |z_qp|). The law is exact to ~1e-10 inside its
#: regions, but a double-precision reference is off by up to ~5e-7 on these ill-conditioned
#: problems, so a tighter bound would reject good files.
LAW_TOL = 1e-5
#: A Chebyshev centre may be outside its own region by at most this (scaled slack).
CENTRE_SLACK = 1e-9

_PROBLEM = ("H", "F", "G", "W", "S", "c")
_INT_SCALARS = ("n_regions", "nz", "ntheta")


def check_entry(entry: CacheEntry, expected_problem: dict | None = None) -> None:
    """Both stages on a loaded entry; ``expected_problem`` (the scenario's) is compared too.

    Parameters
    ----------
    entry : CacheEntry
    expected_problem : dict of str -> ndarray, optional
        The matrices ``H F G W S c`` the scenario defines; the stored ones must be equal.

    Raises
    ------
    CacheCorrupt
        With the file and the reason.
    """
    try:
        check_structure(entry.arrays, entry.problem, entry.key,
                        cover=(entry.provenance or {}).get("cover"))
        check_provenance(entry.provenance)
        if expected_problem is not None:
            check_same_problem(entry.problem, expected_problem)
        prove_law(entry.arrays)
    except CacheCorrupt as exc:
        raise CacheCorrupt(f"{entry.path}: {exc}") from None


def _fail(reason: str):
    raise CacheCorrupt(reason)


def _array(d: dict, name: str, kinds: str, where: str) -> np.ndarray:
    if name not in d:
        _fail(f"{where}/{name} is missing")
    a = d[name]
    if isinstance(a, str) or not isinstance(a, np.ndarray | np.generic):
        _fail(f"{where}/{name} must be numbers, got a {type(a).__name__}")
    a = np.asarray(a)
    if a.dtype.kind not in kinds:
        _fail(f"{where}/{name} has dtype {a.dtype}, expected {_KIND_NAMES[kinds]}")
    return a


_KIND_NAMES = {"f": "floats", "iu": "integers", "b": "booleans"}


def _shape(a: np.ndarray, shape: tuple, where: str) -> None:
    if a.shape != shape:
        _fail(f"{where} has shape {a.shape}, expected {shape}")


def _finite(a: np.ndarray, where: str) -> None:
    if not np.isfinite(a).all():
        _fail(f"{where} holds NaN or infinite values")


def check_structure(arrays: dict, problem: dict, key: str | None = None,
                    cover: str | None = None) -> None:
    """Dtypes, shapes, index ranges and finiteness of a stored partition and its problem.

    Parameters
    ----------
    arrays, problem : dict
        ``CacheEntry.arrays`` and ``CacheEntry.problem``.
    key : str, optional
        The file's key: the key recomputed from the stored problem and box must equal it.
    cover : str, optional
        ``provenance/cover``: the JSON of what defines the closed loop the partition covers
        (:func:`dipctl.explicit.closed_loop_definition`), part of the key when not empty.

    Raises
    ------
    CacheCorrupt
        The first problem found (one line, no file name).
    """
    prob = {n: _array(problem, n, "f", "problem") for n in _PROBLEM}
    for n, a in prob.items():
        _finite(a, f"problem/{n}")
    sizes = {}
    for n in _INT_SCALARS:
        a = _array(arrays, n, "iu", "partition")
        _shape(a, (), f"partition/{n}")
        sizes[n] = int(a)
    R, nz, nth = sizes["n_regions"], sizes["nz"], sizes["ntheta"]
    if nz < 1 or nth < 1 or R < 0:
        _fail(f"partition sizes n_regions={R}, nz={nz}, ntheta={nth} are not valid")
    if prob["G"].ndim != 2:
        _fail(f"problem/G has shape {prob['G'].shape}, expected (m, {nz})")
    m = prob["G"].shape[0]
    expected = {"H": (nz, nz), "F": (nz, nth), "G": (m, nz), "W": (m,), "S": (m, nth),
                "c": (nz,)}
    for n, shape in expected.items():
        _shape(prob[n], shape, f"problem/{n}")
        copy = _array(arrays, n, "f", "partition")
        if copy.shape != prob[n].shape or not np.array_equal(copy, prob[n]):
            _fail(f"partition/{n} differs from problem/{n}")

    tol = _array(arrays, "tol", "f", "partition")
    _shape(tol, (), "partition/tol")
    if not 0 < float(tol) < 1:
        _fail(f"partition/tol = {float(tol)!r} is not in (0, 1)")
    lower = _array(arrays, "lower", "f", "partition")
    upper = _array(arrays, "upper", "f", "partition")
    for n, a in (("lower", lower), ("upper", upper)):
        _shape(a, (nth,), f"partition/{n}")
        _finite(a, f"partition/{n}")
    if not (lower < upper).all():
        _fail("partition/lower is not below partition/upper")

    A = _array(arrays, "A", "f", "partition")
    if A.ndim != 2 or A.shape[1] != nth:
        _fail(f"partition/A has shape {A.shape}, expected (rows, {nth})")
    rows = A.shape[0]
    offsets = _array(arrays, "offsets", "iu", "partition")
    _shape(offsets, (R + 1,), "partition/offsets")
    if R > 0 and (offsets[0] != 0 or offsets[-1] != rows or (np.diff(offsets) < 1).any()):
        _fail(f"partition/offsets must rise from 0 to {rows} (the rows of A), each region "
              "owning at least one row")
    if R == 0 and offsets[0] != 0:
        _fail("partition/offsets must be [0] for an empty partition")
    shapes = {"b": ((rows,), "f"), "law_F": ((R, nz, nth), "f"), "law_g": ((R, nz), "f"),
              "active": ((R, m), "b"), "chebyshev_centre": ((R, nth), "f"),
              "chebyshev_radius": ((R,), "f"), "bbox": ((R, 2, nth), "f")}
    for n, (shape, kind) in shapes.items():
        a = _array(arrays, n, kind, "partition")
        _shape(a, shape, f"partition/{n}")
        if kind == "f":
            _finite(a, f"partition/{n}")
    _finite(A, "partition/A")
    radius = np.asarray(arrays["chebyshev_radius"])
    if R and not ((radius > 0) & (radius <= 1 + 1e-9)).all():
        _fail("partition/chebyshev_radius is not in (0, 1] (scaled box units)")

    for n, v in arrays.items():
        # Build statistics are shown and converted (int(stats["lps"])): numbers only.
        if n.startswith("stats.") and not _finite_number(v):
            _fail(f"partition/{n} must be a finite number, got {_describe(v)}")

    if key is not None:
        settings = {"lower": lower.tolist(), "upper": upper.tolist(), "tol": float(tol)}
        if cover:  # what defines the closed loop the partition covers (part of the key)
            import json

            try:
                settings["cover"] = json.loads(cover)
            except (TypeError, ValueError):
                _fail("provenance/cover is not the JSON the key was made of")
        target = arrays.get("stats.coverage_target")
        if target is not None:  # regions.coverage (part of the key when given)
            settings["coverage"] = float(target)
        if cache_key(prob, settings) != key:
            _fail("the stored problem and box are not those the file's key was made of")


def _finite_number(v) -> bool:
    a = np.asarray(v) if not isinstance(v, str) else None
    return a is not None and a.shape == () and a.dtype.kind in "biuf" and bool(np.isfinite(a))


def _describe(v) -> str:
    if isinstance(v, str):
        return "a string"
    a = np.asarray(v)
    return f"{a.dtype} of shape {a.shape}" if a.shape else repr(a.item())


def check_provenance(provenance: dict) -> None:
    """Provenance is shown, not used, but read as a mapping: ``stats`` must be one of numbers.

    Raises
    ------
    CacheCorrupt
    """
    stats = provenance.get("stats")
    if stats is None:
        return
    if not isinstance(stats, dict):
        _fail(f"provenance/stats must be a group, got {_describe(stats)}")
    for k, v in stats.items():
        if not (v is None or isinstance(v, str) or _finite_number(v)):
            _fail(f"provenance/stats/{k} must be a finite number, got {_describe(v)}")


def check_same_problem(stored: dict, expected: dict) -> None:
    """The stored problem must be the scenario's, number for number.

    Raises
    ------
    CacheCorrupt
        Naming the first matrix that differs.
    """
    for n in _PROBLEM:
        a, e = np.asarray(stored.get(n)), np.asarray(expected[n], dtype=float)
        if a.shape != e.shape or not np.array_equal(a + 0.0, e + 0.0):
            _fail(f"the stored problem is not the scenario's ({n} differs)")


def sample_regions(n_regions: int, k: int = SAMPLE_REGIONS, seed: int = SAMPLE_SEED):
    """Indices of the regions :func:`prove_law` checks: all of them up to ``k``, else ``k``."""
    if n_regions <= k:
        return np.arange(n_regions)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n_regions, size=k, replace=False))


def prove_law(arrays: dict, k: int = SAMPLE_REGIONS) -> dict:
    """The stored law must reproduce the stored problem's online QP at sampled regions.

    Run after :func:`check_structure` (it relies on the shapes being right).

    Parameters
    ----------
    arrays : dict
        ``CacheEntry.arrays`` (the partition, with its problem).
    k : int
        Regions sampled (besides the origin's).

    Returns
    -------
    dict
        ``states_checked`` (the sampled centres and the origin), ``max_dz`` (the largest
        difference found, relative to max(1, |z|)).

    Raises
    ------
    CacheCorrupt
        The first region where the law is wrong, with the numbers.
    """
    from dipctl import regions as _regions
    from dipctl.qp import QPSolver

    p = {n: np.asarray(v) for n, v in arrays.items() if not n.startswith("stats.")}
    R = int(p["n_regions"])
    tol = float(p["tol"])
    A, b, offsets = p["A"], p["b"], p["offsets"].astype(np.int64)
    with np.errstate(all="ignore"):
        try:
            solver = QPSolver(p["H"], p["F"], p["c"], p["G"], p["W"], p["S"])
        except (np.linalg.LinAlgError, ValueError) as exc:
            _fail(f"the stored problem cannot be solved ({exc}); H must be positive definite")
        picked = sample_regions(R, k)
        X = p["chebyshev_centre"][picked] if R else np.zeros((0, p["lower"].size))
        # The origin too (the closed loop ends there), if the box holds it: a general mpQP's
        # box need not, and outside the box no region is expected.
        origin = np.zeros((1, p["lower"].size))
        if (p["lower"] <= 0).all() and (p["upper"] >= 0).all():
            X = np.vstack([X, origin])
        located = _regions.locate_all(A, b, offsets, X, tol) if R else np.full(len(X), -1)
        worst = 0.0
        for j, x in enumerate(X):
            own = int(picked[j]) if j < len(picked) else None
            where = f"the Chebyshev centre of region {own}" if own is not None else "the origin"
            if own is not None:
                rows = slice(offsets[own], offsets[own + 1])
                slack = float(np.min(b[rows] - A[rows] @ x))
                if not slack >= -CENTRE_SLACK:
                    _fail(f"the Chebyshev centre of region {own} is outside that region "
                          f"(slack {slack:.3g})")
            sol = solver.solve(x)
            r = int(located[j])
            if sol.status != "solved":
                if r >= 0:
                    _fail(f"the QP is {sol.status} at {where}, yet region {r} covers it")
                continue
            if r < 0:
                _fail(f"{where} (the QP is feasible there) is in no region")
            z = p["law_F"][r] @ x + p["law_g"][r]
            scale = max(1.0, float(np.max(np.abs(sol.z))))
            err = float(np.max(np.abs(z - sol.z))) / scale
            if not err <= LAW_TOL:
                _fail(f"the law differs from the online QP at {where} (region {r} gives "
                      f"u0 = {z[0]:.6g}, the QP {sol.z[0]:.6g})")
            worst = max(worst, err)
    return {"states_checked": len(X), "max_dz": worst}


def load_partition(path):
    """Read a cache file, check it and rebuild the engine's ``Partition`` from it.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    dipctl.mpqp.Partition

    Raises
    ------
    CacheCorrupt
        As :func:`load_entry`, or the file fails :func:`check_entry` (its
        structure, or the law at sampled regions against the stored problem's QP).
    """
    from dipctl.mpqp import Partition

    entry = load_entry(path)
    check_entry(entry)
    return Partition.from_arrays(entry.arrays)
