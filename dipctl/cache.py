"""Content-addressed HDF5 cache of computed partitions.

A partition is expensive to build (minutes for the larger case studies) and cheap to read, so it
is stored once under ``<cache_dir>/<key>.h5`` where ``key`` is a hash of the *numbers* that define
the mpQP (:func:`cache_key`), never of the YAML text: reformatting a scenario file, or giving the
same matrices in another order, finds the same entry; changing one number builds a new one.

The cache knows little about the engine: it stores any flat ``dict`` of numpy arrays and scalars
(the engine's ``Partition.to_arrays()``), the problem matrices and a provenance ``dict``. The one
thing it knows: a partition's region rows are stored by their sources and recomputed on reading
(:mod:`dipctl.mpqp.compact`: ~10x smaller files, the same bits, checked). The file layout is
described in ``docs/cache-format.md``; :func:`export_entry` writes a file with every row in full,
for readers with h5py alone.

Robustness rules (see :func:`get_or_build`):

- every file is written to a temporary file in the same folder, fsync-ed, read back, and only then
  renamed onto its final name with :func:`os.replace` (atomic), so a reader sees either the old
  file or the complete new one, never half a file;
- a file that does not read back cleanly (truncated, garbage, wrong schema version, key attribute
  not matching its name, missing group, content checksum mismatch) is moved aside as
  ``<key>.h5.corrupt-<timestamp>`` (never deleted), a warning is issued, and it is rebuilt;
- a ``check`` (``dipctl.cache_check.check_entry`` for partitions) can reject a file that reads
  back cleanly but must not be used (a doctored law, a forged shape); it is then treated
  exactly like a corrupt one. A dataset claiming more bytes than the file can hold is refused
  before it is read;
- a folder that cannot be written builds in memory (one warning line; ``CacheEntry.stored``
  is False);
- building happens under an exclusive ``flock`` on ``<key>.lock``; a second process wanting the same
  key waits, then finds the first one's file and returns it instead of building again. The kernel
  releases the lock if the holder dies.

Examples
--------
>>> from dipctl import cache
>>> key = cache.cache_key(problem, {"lower": lo, "upper": hi, "tol": 1e-6})   # doctest: +SKIP
>>> entry = cache.get_or_build(cache.default_cache_dir(), key, build)     # doctest: +SKIP
>>> entry.hit, entry.arrays["n_regions"]                                  # doctest: +SKIP
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import math
import os
import re
import secrets
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import h5py
import numpy as np

# Version of the meaning of the engine's output: part of every key (the engine's own constant).
from dipctl.mpqp import ENGINE_VERSION
from dipctl.mpqp.compact import compact_rows, expand_rows

#: Version of the file layout. Bump when the layout changes; older files then fail to load, are
#: moved aside and rebuilt.
CACHE_SCHEMA_VERSION = 2
#: Written as the root attribute ``format`` so a stray HDF5 file is recognised as "not ours".
FORMAT_NAME = "dipctl-regions-cache"
#: Environment variable overriding :func:`default_cache_dir`.
CACHE_DIR_ENV = "DIPCTL_CACHE_DIR"

#: Length of a key in hex characters (128 bits of sha256: collisions are not a concern).
KEY_LENGTH = 32
_KEY_RE = re.compile(rf"[0-9a-f]{{{KEY_LENGTH}}}")
# The only file names the cache ever creates (and so the only ones clear() may remove).
_ENTRY_RE = re.compile(rf"(?P<key>[0-9a-f]{{{KEY_LENGTH}}})\.h5")
_ASIDE_RE = re.compile(rf"(?P<key>[0-9a-f]{{{KEY_LENGTH}}})\.h5\.corrupt-[0-9TZ.-]+")
_TMP_RE = re.compile(rf"(?P<key>[0-9a-f]{{{KEY_LENGTH}}})(\.[a-z]+)?\.h5\.tmp-(?P<pid>[0-9]+)"
                     r"-[0-9a-f]+")
_LOCK_RE = re.compile(rf"(?P<key>[0-9a-f]{{{KEY_LENGTH}}})\.lock")
# Data derived from an entry and kept beside it (store_derived): <key>.<name>.h5.
_DERIVED_RE = re.compile(rf"(?P<key>[0-9a-f]{{{KEY_LENGTH}}})\.(?P<name>[a-z]+)\.h5")
_NAME_RE = re.compile(r"[a-z]+")
#: ``format`` of a derived file.
DERIVED_FORMAT = "dipctl-derived"

#: Arrays at least this large are gzip-compressed; below it the chunk/filter overhead does not pay.
_COMPRESS_MIN_BYTES = 64 * 1024
#: Deflate cannot expand data by more than 1032:1, so a dataset that claims more bytes than this
#: times what it occupies on disk (plus a little for small and unallocated ones) is a forgery:
#: it is refused before it is read, instead of exhausting memory.
_MAX_EXPANSION = 1100
_SMALL_BYTES = 64 * 1024
_GROUPS = ("partition", "problem", "provenance")


class CacheCorrupt(RuntimeError):
    """A cache file could not be read back cleanly (the message says why)."""


class CacheLockTimeout(TimeoutError):
    """Another process held the build lock for longer than ``lock_timeout`` seconds."""


@dataclass(frozen=True)
class CacheEntry:
    """One cache entry as read from disk.

    Attributes
    ----------
    key : str
        The content key (also the file name stem).
    path : Path
        The ``.h5`` file.
    arrays : dict
        The partition datasets: name -> ndarray (0-d datasets come back as numpy scalars, string
        datasets as ``str``).
    problem : dict
        The problem datasets, same conventions.
    provenance : dict
        Attributes of ``provenance/``; sub-groups become nested dicts (e.g. ``"stats"``).
    hit : bool
        True if the file was already there (or built by another process we waited for), False if
        this call built it.
    load_seconds : float
        Wall time spent reading the file (for a build: reading back the freshly written file).
    stored : bool
        False when the folder could not be written and the entry exists in memory only.
    """

    key: str
    path: Path
    arrays: dict
    problem: dict
    provenance: dict
    hit: bool
    load_seconds: float
    stored: bool = True


# --------------------------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------------------------


def default_cache_dir() -> Path:
    """The cache folder: ``$DIPCTL_CACHE_DIR`` if set (and non-empty), else ``./regions_cache``.

    Returns
    -------
    Path
        Absolute path (resolved against the current working directory at call time).
    """
    env = os.environ.get(CACHE_DIR_ENV, "").strip()
    base = Path(env).expanduser() if env else Path("regions_cache")
    return base if base.is_absolute() else Path.cwd() / base


def cache_key(problem: dict[str, np.ndarray], settings: dict) -> str:
    """Content key of an mpQP: a hash of its numbers and of the build settings.

    The hash covers, for each problem array in sorted-name order, its name, shape and bytes in a
    canonical form (float64, C order, native byte order, ``-0.0`` turned into ``0.0``, one NaN
    bit pattern), then the settings as canonical JSON (sorted keys, numbers as floats), then
    :data:`ENGINE_VERSION` (added here so that a caller cannot forget it).

    Parameters
    ----------
    problem : dict of str -> array_like
        The matrices the engine sees (e.g. ``H F G W S c``). Any real numeric or bool values;
        an integer array and the float array of the same numbers give the same key.
    settings : dict
        Everything else that changes the result: box bounds, tolerance, limits. Values may be
        numbers, strings, bools, None, lists/tuples/arrays and nested dicts with str keys.

    Returns
    -------
    str
        32 lowercase hex characters (the first 128 bits of a sha256).

    Raises
    ------
    TypeError
        A value that is not a real number/bool array, or settings that cannot be put in JSON.
    """
    h = hashlib.sha256()
    h.update(b"dipctl-cache-key\n")
    for name in sorted(problem):
        if not isinstance(name, str):
            raise TypeError(f"problem names must be str, got {name!r}")
        a = _canonical_float64(problem[name], name)
        # The header fixes the byte count, so the concatenation cannot be ambiguous.
        header = json.dumps({"name": name, "dtype": "<f8", "shape": list(a.shape)})
        h.update(header.encode() + b"\n")
        h.update(a.tobytes())
    payload = {"settings": _canonical_json(settings, "settings"), "engine_version": ENGINE_VERSION}
    h.update(json.dumps(payload, sort_keys=True, separators=(",", ":")).encode())
    return h.hexdigest()[:KEY_LENGTH]


def _canonical_float64(value, name):
    a = np.asarray(value)
    if a.dtype.kind not in "biuf":
        raise TypeError(f"problem[{name!r}] must be real numbers, got dtype {a.dtype}")
    a = np.asarray(a, dtype="<f8", order="C")  # not ascontiguousarray: it makes 0-d 1-d
    # Adding +0.0 maps -0.0 to +0.0 and leaves every other value (NaN included) as it is; NaN
    # payloads differ between producers, so they are replaced by the one canonical NaN.
    a = a + 0.0
    if np.isnan(a).any():
        a = np.where(np.isnan(a), np.nan, a)
    return a


def _canonical_json(obj, where):
    """A JSON-able copy of ``obj`` in which equal numbers are spelled the same way."""
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise TypeError(f"{where}: keys must be str, got {k!r}")
            out[k] = _canonical_json(v, f"{where}.{k}")
        return out
    if isinstance(obj, np.ndarray):
        return _canonical_json(obj.tolist(), where)
    if isinstance(obj, list | tuple):
        return [_canonical_json(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        # 1 and 1.0 are the same number; keep ints too large for a float exact.
        f = float(obj)
        return f + 0.0 if f == int(obj) else int(obj)
    if isinstance(obj, float | np.floating):
        f = float(obj)
        return "nan" if math.isnan(f) else f + 0.0
    raise TypeError(f"{where}: cannot use a {type(obj).__name__} in a cache key")


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


def load_entry(path) -> CacheEntry:
    """Read one cache file and check it.

    Parameters
    ----------
    path : str or Path
        A ``<key>.h5`` file.

    Returns
    -------
    CacheEntry
        With ``hit=True``.

    Raises
    ------
    CacheCorrupt
        On any problem: missing, unreadable or truncated file, not an HDF5 file, another format,
        wrong ``schema_version``, ``key`` attribute not matching the file name, missing group,
        content checksum mismatch, undecodable data.
    """
    path = Path(path)
    return _read(path, expected_key=path.name.removesuffix(".h5"), hit=True)


def _read(path: Path, expected_key: str, hit: bool) -> CacheEntry:
    t0 = time.perf_counter()
    try:
        budget = _MAX_EXPANSION * path.stat().st_size + _SMALL_BYTES
        with _open_h5(path, "r") as f:
            fmt = _attr_str(f.attrs.get("format"))
            if fmt != FORMAT_NAME:
                raise CacheCorrupt(f"{path}: not a dipctl cache file (format={fmt!r})")
            version = f.attrs.get("schema_version")
            if version is None or int(version) != CACHE_SCHEMA_VERSION:
                raise CacheCorrupt(
                    f"{path}: schema_version {version!r}, this dipctl reads {CACHE_SCHEMA_VERSION}"
                )
            key = _attr_str(f.attrs.get("key"))
            if key != expected_key:
                raise CacheCorrupt(f"{path}: key attribute {key!r} does not match the file name")
            for g in _GROUPS:
                if not isinstance(f.get(g, getlink=False), h5py.Group):
                    raise CacheCorrupt(f"{path}: missing group {g!r}")
            declared = _declared_bytes(f["partition"]) + _declared_bytes(f["problem"])
            if declared > budget:
                raise CacheCorrupt(f"{path}: its datasets claim {declared} bytes, more than a "
                                   f"file of {path.stat().st_size} bytes can hold")
            arrays = _read_datasets(f["partition"])
            problem = _read_datasets(f["problem"])
            provenance = _read_attrs_tree(f["provenance"])
            stored = _attr_str(f.attrs.get("content_sha256"))
            actual = _content_hash(arrays, problem)
            if stored != actual:
                raise CacheCorrupt(f"{path}: content checksum mismatch (stored {stored!r})")
        try:
            arrays = expand_rows(arrays)
        except ValueError as exc:
            raise CacheCorrupt(f"{path}: region rows: {exc}") from None
    except CacheCorrupt:
        raise
    except Exception as exc:  # anything h5py/numpy raise on a damaged file
        text = " ".join(str(exc).split())  # one line, whatever h5py put in its message
        raise CacheCorrupt(f"{path}: cannot read: {type(exc).__name__}: {text}") from exc
    return CacheEntry(
        key=key,
        path=path,
        arrays=arrays,
        problem=problem,
        provenance=provenance,
        hit=hit,
        load_seconds=time.perf_counter() - t0,
    )


def _open_h5(path, mode):
    # HDF5's own file locking is not needed (files are never modified in place, only replaced)
    # and fails on some network file systems, where it would make every file look corrupt.
    if _HDF5_HAS_LOCKING_OPTION:
        return h5py.File(path, mode, locking=False)
    return h5py.File(path, mode)


def _hdf5_has_locking_option():
    v = h5py.version.hdf5_version_tuple[:3]
    return v >= (1, 12, 1) or (1, 10, 7) <= v < (1, 11, 0)


_HDF5_HAS_LOCKING_OPTION = _hdf5_has_locking_option()


def _attr_str(v):
    if isinstance(v, bytes):
        return v.decode("utf-8")
    return v if v is None else str(v)


def _declared_bytes(group):
    """Bytes the datasets of ``group`` would take in memory, each checked against its storage."""
    total = 0
    for name, ds in group.items():
        if not isinstance(ds, h5py.Dataset):
            raise CacheCorrupt(f"{group.name}/{name} is not a dataset")
        n = int(np.prod(ds.shape, dtype=object)) * ds.dtype.itemsize if ds.shape else 0
        if n > _MAX_EXPANSION * ds.id.get_storage_size() + _SMALL_BYTES:
            raise CacheCorrupt(f"{group.name}/{name} claims shape {ds.shape} ({n} bytes) but "
                               f"stores {ds.id.get_storage_size()} bytes")
        total += n
    return total


def _read_datasets(group):
    out = {}
    for name, ds in group.items():
        if not isinstance(ds, h5py.Dataset):
            raise CacheCorrupt(f"{group.name}/{name} is not a dataset")
        if h5py.check_string_dtype(ds.dtype) is not None:
            v = ds.asstr()[()]
            out[name] = v if ds.ndim == 0 else np.array(v.tolist(), dtype=str)
        else:
            out[name] = ds[()]
    return out


def _read_attrs_tree(group):
    out = {}
    for k, v in group.attrs.items():
        out[k] = _attr_value(v)
    for name, sub in group.items():
        if isinstance(sub, h5py.Group):
            out[name] = _read_attrs_tree(sub)
    return out


def _attr_value(v):
    if isinstance(v, h5py.Empty):
        return None
    if isinstance(v, bytes):
        return v.decode("utf-8")
    if isinstance(v, np.generic):
        return v.item()  # plain Python scalars: provenance is shown and dumped to JSON
    return v


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def export_entry(entry: CacheEntry, path) -> Path:
    """Write ``entry`` to ``path`` with every region's rows in full (``A`` and ``b``, no
    ``rows_*``): a file for readers without dipctl (h5py alone, MATLAB, Julia), and a valid
    cache file when named ``<key>.h5``. Written to a temporary name and renamed, so ``path``
    is either left as it was or complete. Returns ``path``."""
    path = Path(path)
    tmp = _tmp_beside(path)
    try:
        _write(tmp, entry.key, entry.arrays, entry.problem, entry.provenance, compact=False)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _write(path: Path, key: str, arrays: dict, problem: dict, provenance: dict,
           compact: bool = True) -> None:
    """Write a complete cache file to ``path`` (a temporary name), flushed and fsync-ed; the
    region rows by their sources (:func:`~dipctl.mpqp.compact.compact_rows`) if ``compact``."""
    arrays = _storable(compact_rows(arrays) if compact else arrays, "partition")
    problem = _storable(problem, "problem")
    with _open_h5(path, "w") as f:
        f.attrs["format"] = FORMAT_NAME
        f.attrs["schema_version"] = np.int64(CACHE_SCHEMA_VERSION)
        f.attrs["key"] = key
        f.attrs["content_sha256"] = _content_hash(arrays, problem)
        for gname, data in (("partition", arrays), ("problem", problem)):
            g = f.create_group(gname)
            for name, a in data.items():
                _create_dataset(g, name, a)
        _write_attrs_tree(f.create_group("provenance"), provenance, "provenance")
        f.flush()
    # h5py has closed the file; an fsync on any descriptor of it forces the bytes to disk before
    # the rename makes them visible under the final name.
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _storable(data, where):
    """Validate names and convert values to the numpy arrays that will be written."""
    if not isinstance(data, dict):
        raise TypeError(f"{where} must be a dict, got {type(data).__name__}")
    out = {}
    for name, v in data.items():
        if not isinstance(name, str) or not name or "/" in name or name in (".", ".."):
            raise ValueError(f"{where}: invalid dataset name {name!r}")
        if isinstance(v, str):
            out[name] = np.array(v, dtype=str)
            continue
        a = np.asarray(v)
        if a.dtype.kind not in "biufcU":
            raise TypeError(f"{where}[{name!r}]: cannot store dtype {a.dtype}")
        if a.dtype.kind != "U" and not a.dtype.isnative:
            a = a.astype(a.dtype.newbyteorder("="))
        out[name] = np.asarray(a, order="C")
    return out


def _create_dataset(group, name, a):
    if a.dtype.kind == "U":
        group.create_dataset(name, data=a.astype(object), dtype=h5py.string_dtype("utf-8"))
    elif a.ndim > 0 and a.nbytes >= _COMPRESS_MIN_BYTES:
        group.create_dataset(name, data=a, compression="gzip", compression_opts=4, shuffle=True)
    else:
        group.create_dataset(name, data=a)


def _write_attrs_tree(group, data, where):
    if not isinstance(data, dict):
        raise TypeError(f"{where} must be a dict, got {type(data).__name__}")
    for k, v in data.items():
        if not isinstance(k, str) or not k or "/" in k:
            raise ValueError(f"{where}: invalid name {k!r}")
        if isinstance(v, dict):
            _write_attrs_tree(group.create_group(k), v, f"{where}.{k}")
        elif v is None:
            group.attrs[k] = h5py.Empty("f8")  # read back as None
        elif isinstance(v, str):
            group.attrs[k] = v
        else:
            a = np.asarray(v)
            if a.dtype.kind not in "biuf":
                raise TypeError(f"{where}.{k}: cannot store a {type(v).__name__}")
            group.attrs[k] = a


def _content_hash(arrays, problem):
    """sha256 of every stored value (name, dtype, shape, bytes); detects damage inside a file."""
    h = hashlib.sha256()
    for gname, data in (("partition", arrays), ("problem", problem)):
        for name in sorted(data):
            a = np.asarray(data[name])
            if a.dtype.kind in "UO":
                body = json.dumps(a.tolist()).encode("utf-8")
                dtype = "str"
            else:
                a = np.asarray(a, dtype=a.dtype.newbyteorder("="), order="C")
                body = a.tobytes()
                dtype = a.dtype.str
            header = json.dumps([gname, name, dtype, list(a.shape), len(body)])
            h.update(header.encode() + b"\n" + body)
    return h.hexdigest()


# --------------------------------------------------------------------------------------------
# Get or build
# --------------------------------------------------------------------------------------------


def get_or_build(
    cache_dir,
    key: str,
    build: Callable[[], tuple[dict, dict, dict]],
    *,
    force: bool = False,
    lock_timeout: float | None = 3600,
    on_wait: Callable[[], None] | None = None,
    warn: Callable[[str], None] | None = None,
    check: Callable[[CacheEntry], None] | None = None,
) -> CacheEntry:
    """Return the entry for ``key``, building and storing it if needed.

    Parameters
    ----------
    cache_dir : str or Path
        Created if missing.
    key : str
        From :func:`cache_key` (32 lowercase hex characters).
    build : callable
        ``build() -> (arrays, problem, provenance)``: the partition datasets, the problem
        datasets, and provenance (e.g. ``{"scenario": ..., "stats": {...}}``). ``dipctl_version``
        and ``created`` are filled in if absent.
    force : bool
        Build even if a good file exists (it is replaced only once the new one is complete).
    lock_timeout : float or None
        Seconds to wait for another process building the same key; None waits forever.
    on_wait : callable, optional
        Called once, with no argument, if another process is building this key.
    warn : callable, optional
        ``warn(message)`` for a corrupt file moved aside, or a result that could not be
        stored; default prints one line to stderr.
    check : callable, optional
        ``check(entry)`` raising :class:`CacheCorrupt` for a file that reads back cleanly but
        must not be used (e.g. :func:`dipctl.cache_check.check_entry`); such a file is treated
        exactly like a corrupt one. A freshly built file is checked too.

    Returns
    -------
    CacheEntry
        ``hit`` is False only when this call ran ``build``. When the folder cannot be written
        (read-only, no permission) the result is built in memory, ``stored`` is False and one
        warning says so.

    Raises
    ------
    CacheLockTimeout
        The lock was not obtained within ``lock_timeout``.
    BaseException
        Whatever ``build`` or the write raised (KeyboardInterrupt included), after the temporary
        file was removed; the cache folder is then as it was before the call, except that a
        corrupt file found on the way stays moved aside.

    Notes
    -----
    1. Without the lock: if ``<key>.h5`` exists and loads, return it (the common case costs no
       lock; files are only ever replaced atomically, so reading without it is safe).
    2. Take the lock ``<key>.lock`` (waiting for another builder), then look again: the other
       builder may have just written the file. A file that fails to load is moved aside now,
       under the lock, so that two processes can never move each other's good file.
    3. Build, write ``<key>.h5.tmp-<pid>-<random>``, fsync, read it back, ``os.replace`` it onto
       ``<key>.h5``, fsync the folder, release the lock (the lock file is removed).
    """
    if not isinstance(key, str) or not _KEY_RE.fullmatch(key):
        raise ValueError(f"invalid cache key {key!r}: expected {KEY_LENGTH} lowercase hex digits")
    cache_dir = Path(cache_dir)
    final = cache_dir / f"{key}.h5"
    warn = _default_warn if warn is None else warn

    def load(path):
        entry = load_entry(path)
        if check is not None:
            check(entry)
        return entry

    if not force and final.exists():
        try:
            return load(final)
        except CacheCorrupt:
            pass  # looked at again (and moved aside) under the lock below

    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
        lock = _BuildLock(cache_dir / f"{key}.lock", lock_timeout, on_wait)
        lock.__enter__()
    except OSError as exc:
        # (CacheLockTimeout is an OSError too, without an errno: it propagates.)
        if exc.errno not in _UNWRITABLE:
            raise
        return _build_in_memory(cache_dir, key, final, build, warn, exc)
    try:
        if final.exists():
            try:
                entry = load(final)
            except CacheCorrupt as exc:
                aside = _move_aside(final)
                warn(f"cache file {final.name} rejected ({_short(exc, final)}); moved to "
                     f"{aside.name}, rebuilding")
            else:
                if not force:
                    return entry
        return _build_and_install(cache_dir, key, final, build, check)
    finally:
        lock.__exit__(None, None, None)


#: errno values meaning "this folder cannot be written": build in memory instead.
_UNWRITABLE = (errno.EACCES, errno.EPERM, errno.EROFS)


def _short(exc, path: Path) -> str:
    """The reason of a CacheCorrupt without the path it starts with (the warning names it)."""
    text = " ".join(str(exc).split())  # one line, whatever a library put in its message
    return text.removeprefix(f"{path}: ")


def _build_in_memory(cache_dir, key, final, build, warn, exc) -> CacheEntry:
    """Build without storing, for a folder that cannot be written; say so in one line."""
    t0 = time.perf_counter()
    arrays, problem, provenance = _call_build(build)
    reason = exc.strerror or str(exc)
    warn(f"the result could not be cached ({cache_dir} is not writable: {reason}); "
         "built in memory")
    return CacheEntry(key=key, path=final, arrays=arrays, problem=problem,
                      provenance=provenance, hit=False,
                      load_seconds=time.perf_counter() - t0, stored=False)


def _call_build(build):
    result = build()
    if not (isinstance(result, tuple) and len(result) == 3):
        raise TypeError("build() must return a tuple (arrays, problem, provenance)")
    arrays, problem, provenance = result
    provenance = dict(provenance)
    provenance.setdefault("dipctl_version", _dipctl_version())
    provenance.setdefault("created", datetime.now(UTC).isoformat(timespec="seconds"))
    return arrays, problem, provenance


def _tmp_beside(path: Path) -> Path:
    """The temporary name a file is written under before it is renamed onto ``path``:
    ``<name>.tmp-<pid>-<random>`` in the same folder (the names :data:`_TMP_RE` knows, so that
    :func:`clear` removes those of a process that died)."""
    return path.with_name(f"{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")


def _build_and_install(cache_dir: Path, key: str, final: Path, build, check=None) -> CacheEntry:
    tmp = _tmp_beside(final)
    try:
        arrays, problem, provenance = _call_build(build)
        _write(tmp, key, arrays, problem, provenance)
        # Read back before installing: a file that does not load is never put under its name.
        entry = _read(tmp, expected_key=key, hit=False)
        if check is not None:
            check(entry)
        os.replace(tmp, final)
        _fsync_dir(cache_dir)
    except BaseException:
        # KeyboardInterrupt included: leave no partial file behind, then let it propagate.
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        raise
    return CacheEntry(
        key=key,
        path=final,
        arrays=entry.arrays,
        problem=entry.problem,
        provenance=entry.provenance,
        hit=False,
        load_seconds=entry.load_seconds,
    )


# --------------------------------------------------------------------------------------------
# Derived data: what is computed from an entry and worth keeping beside it
# --------------------------------------------------------------------------------------------


def derived_path(entry_path, name: str) -> Path:
    """``<key>.<name>.h5`` beside the entry ``<key>.h5`` (``name``: lowercase letters)."""
    entry_path = Path(entry_path)
    if not _NAME_RE.fullmatch(name) or not _ENTRY_RE.fullmatch(entry_path.name):
        raise ValueError(f"no derived file {name!r} for {entry_path.name!r}")
    return entry_path.with_name(f"{entry_path.name.removesuffix('.h5')}.{name}.h5")


def load_derived(entry_path, name: str, source: str) -> dict | None:
    """The arrays stored by :func:`store_derived` for ``source``, or None when there are none
    usable: no file, another source (the entry was rebuilt since), or a file that does not
    read back cleanly (it is then only replaced by the next store; derived data are rebuilt,
    never trusted). The caller still checks what the arrays say (they are an input)."""
    path = derived_path(entry_path, name)
    try:
        budget = _MAX_EXPANSION * path.stat().st_size + _SMALL_BYTES
        with _open_h5(path, "r") as f:
            if (_attr_str(f.attrs.get("format")) != DERIVED_FORMAT
                    or _attr_str(f.attrs.get("name")) != name
                    or _attr_str(f.attrs.get("source")) != source
                    or not isinstance(f.get("data", getlink=False), h5py.Group)
                    or _declared_bytes(f["data"]) > budget):
                return None
            arrays = _read_datasets(f["data"])
            if _attr_str(f.attrs.get("content_sha256")) != _content_hash(arrays, {}):
                return None
    except Exception:  # noqa: BLE001 - missing, truncated, foreign: all mean "none usable"
        return None
    return arrays


def store_derived(entry_path, name: str, source: str, arrays: dict) -> bool:
    """Keep ``arrays`` (a flat dict, as an entry's) beside the entry for ``source`` (a string
    naming what they were computed from: :func:`load_derived` returns them only for the same
    one). Written to a temporary name and renamed, as an entry is. Returns False, storing
    nothing, when the folder cannot be written."""
    path = derived_path(entry_path, name)
    tmp = _tmp_beside(path)
    data = _storable(arrays, name)
    try:
        with _open_h5(tmp, "w") as f:
            f.attrs["format"] = DERIVED_FORMAT
            f.attrs["name"] = name
            f.attrs["source"] = source
            f.attrs["content_sha256"] = _content_hash(data, {})
            g = f.create_group("data")
            for k, a in data.items():
                _create_dataset(g, k, a)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.errno in _UNWRITABLE or isinstance(exc, FileNotFoundError):
            return False
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return True


def _dipctl_version():
    from dipctl import __version__

    return __version__


def _default_warn(message: str) -> None:
    print(f"dipctl: warning: {message}", file=sys.stderr)


def _move_aside(path: Path) -> Path:
    """Rename ``path`` to ``<path>.corrupt-<UTC timestamp>`` (never overwriting) and return it."""
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")
    aside = path.with_name(f"{path.name}.corrupt-{stamp}")
    n = 1
    while aside.exists():
        aside = path.with_name(f"{path.name}.corrupt-{stamp}-{n}")
        n += 1
    os.replace(path, aside)
    return aside


def _fsync_dir(folder: Path) -> None:
    # Makes the rename itself durable; not every platform/file system allows it, which is fine.
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class _BuildLock:
    """Exclusive ``flock`` on a lock file, removed again on release.

    Removing the lock file is safe because of the inode check: a waiter that obtains the lock
    on a file that has meanwhile been unlinked (or replaced by a new one) retries on the current
    file, so two processes can never both believe they hold the lock.
    """

    def __init__(self, path: Path, timeout: float | None, on_wait):
        self.path = path
        self.timeout = timeout
        self.on_wait = on_wait
        self.fd = None

    def __enter__(self):
        t0 = time.monotonic()
        waited = False
        delay = 0.02
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                os.close(fd)
                if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    raise
                if not waited:
                    waited = True
                    if self.on_wait is not None:
                        self.on_wait()
                if self.timeout is not None and time.monotonic() - t0 > self.timeout:
                    raise CacheLockTimeout(
                        f"another process has been building {self.path.stem} for more than "
                        f"{self.timeout:g} s (lock {self.path})"
                    ) from None
                time.sleep(delay)
                delay = min(2 * delay, 0.5)
                continue
            if _same_file(fd, self.path):
                self.fd = fd
                return self
            os.close(fd)  # locked a file its holder had already removed: try the current one

    def __exit__(self, *exc):
        # Unlink while still holding the lock, so nobody can lock this inode and think it valid
        # (and only if the name is still ours: never remove a lock file someone else holds).
        if _same_file(self.fd, self.path):
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass
        os.close(self.fd)  # releases the flock
        self.fd = None
        return False


def _same_file(fd, path: Path) -> bool:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    fst = os.fstat(fd)
    return (st.st_dev, st.st_ino) == (fst.st_dev, fst.st_ino)


# --------------------------------------------------------------------------------------------
# Listing and clearing
# --------------------------------------------------------------------------------------------


def list_entries(cache_dir, check: Callable[[CacheEntry], None] | None = None) -> list[dict]:
    """Describe every ``<key>.h5`` in ``cache_dir`` (each one is fully loaded and checked), and
    every file moved aside (``<key>.h5.corrupt-*``), so that those do not pile up unseen.

    Parameters
    ----------
    cache_dir : str or Path
        A missing folder gives an empty list.
    check : callable, optional
        As in :func:`get_or_build`: a file it rejects is listed with ``state`` "rejected".

    Returns
    -------
    list of dict
        Sorted by file name, each with ``key``, ``path`` (str), ``size_bytes``, ``scenario``,
        ``regions``, ``created``, ``dipctl_version``, ``state`` ("ok"; "rejected": the file
        fails to load or fails ``check`` and will be moved aside and rebuilt on next use;
        "moved aside": a ``.corrupt-*`` file), ``ok`` (state is "ok") and ``reason`` (None,
        or why; the other fields are then None).
    """
    cache_dir = Path(cache_dir)
    if not cache_dir.is_dir():
        return []
    out = []
    for path in sorted(cache_dir.iterdir()):
        kind, key, _ = _classify(path.name)
        if kind not in ("entry", "aside") or not path.is_file():
            continue
        row = {
            "key": key,
            "path": str(path),
            "size_bytes": path.stat().st_size,
            "scenario": None,
            "regions": None,
            "created": None,
            "dipctl_version": None,
            "state": "ok",
            "ok": True,
            "reason": None,
        }
        if kind == "aside":
            row.update(state="moved aside", ok=False,
                       reason="a file that failed to load, kept for inspection; "
                       "`dipctl cache clear` removes it")
            out.append(row)
            continue
        try:
            entry = load_entry(path)
            if check is not None:
                check(entry)
        except CacheCorrupt as exc:
            row.update(state="rejected", ok=False, reason=_short(exc, path))
        else:
            prov = entry.provenance
            row["scenario"] = _text(prov.get("scenario"))
            row["regions"] = _regions(entry)
            row["created"] = _text(prov.get("created"))
            row["dipctl_version"] = _text(prov.get("dipctl_version"))
        out.append(row)
    return out


def find_entry(cache_dir, key: str) -> Path:
    """The file of a cache entry given as a path, a key, or any unique prefix of a key.

    Parameters
    ----------
    cache_dir : str or Path
    key : str
        An existing file, or the start of a key (``cache list`` shows the first 12 characters).

    Returns
    -------
    Path

    Raises
    ------
    LookupError
        No entry, or several, start with ``key`` (the message names them).
    """
    path, cache_dir = Path(key), Path(cache_dir)
    if path.is_file():
        return path
    prefix = key.lower().removesuffix(".h5")
    keys = []
    if prefix and re.fullmatch(r"[0-9a-f]+", prefix) and cache_dir.is_dir():
        keys = sorted(m["key"] for p in cache_dir.iterdir()
                      if (m := _ENTRY_RE.fullmatch(p.name)) and m["key"].startswith(prefix))
    if not keys:
        raise LookupError(f"{key}: no such cache entry in {cache_dir}")
    if len(keys) > 1:
        shown = ", ".join(k[:12] for k in keys[:5]) + (", ..." if len(keys) > 5 else "")
        raise LookupError(f"{key}: ambiguous, {len(keys)} cache entries start with it ({shown})")
    return cache_dir / f"{keys[0]}.h5"


def _text(v):
    """A provenance value shown as text (files travel: it may be anything)."""
    return v if v is None or isinstance(v, str) else str(v)


def _regions(entry: CacheEntry):
    """Number of regions, from the partition itself (checked) or else its offsets."""
    try:
        return int(entry.arrays["n_regions"])
    except (KeyError, TypeError, ValueError, OverflowError):
        pass
    offsets = entry.arrays.get("offsets")
    return None if offsets is None else int(np.shape(offsets)[0]) - 1


def clear(cache_dir, keys: Iterable[str] | None = None) -> int:
    """Remove cache entries and their leftovers.

    Parameters
    ----------
    cache_dir : str or Path
        A missing folder removes nothing.
    keys : iterable of str, optional
        Only these keys; default all.

    Returns
    -------
    int
        Number of files removed.

    Notes
    -----
    Only names the cache itself creates are considered: ``<key>.h5``, ``<key>.h5.corrupt-*``,
    ``<key>.h5.tmp-<pid>-*``, ``<key>.lock`` and derived data (``<key>.<name>.h5``,
    ``<key>.<name>.h5.tmp-<pid>-*``) with a 32-hex key. A temporary file whose
    process is still running and a lock file that is held belong to a build in progress and are
    left alone; everything else in the folder is never touched.
    """
    cache_dir = Path(cache_dir)
    wanted = None
    if keys is not None:
        wanted = set(keys)
        bad = [k for k in wanted if not isinstance(k, str) or not _KEY_RE.fullmatch(k)]
        if bad:
            raise ValueError(f"invalid cache key(s): {', '.join(map(repr, sorted(bad)))}")
    if not cache_dir.is_dir():
        return 0
    removed = 0
    for path in sorted(cache_dir.iterdir()):
        kind, key, pid = _classify(path.name)
        if kind is None or (wanted is not None and key not in wanted) or not path.is_file():
            continue
        if kind == "tmp" and _pid_alive(pid):
            continue  # its build is still running
        if kind == "lock":
            removed += _remove_unheld_lock(path)
            continue
        try:
            path.unlink()
            removed += 1
        except FileNotFoundError:
            pass
    return removed


def _classify(name: str):
    """``(kind, key, pid)`` of a file name the cache creates, ``(None, None, None)`` otherwise."""
    for kind, regex in (("entry", _ENTRY_RE), ("aside", _ASIDE_RE), ("lock", _LOCK_RE),
                        ("derived", _DERIVED_RE)):
        m = regex.fullmatch(name)
        if m:
            return kind, m["key"], None
    m = _TMP_RE.fullmatch(name)
    if m:
        return "tmp", m["key"], int(m["pid"])
    return None, None, None


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, owned by someone else
    return True


def _remove_unheld_lock(path: Path) -> int:
    try:
        fd = os.open(path, os.O_RDWR)
    except FileNotFoundError:
        return 0
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return 0  # held: a build is running
        if not _same_file(fd, path):
            return 0
        path.unlink()
        return 1
    finally:
        os.close(fd)
