"""The HDF5 partition cache: round trip, keys, corrupt files, failed builds, races, list/clear."""

import fcntl
import json
import os
import re
import signal
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import h5py
import numpy as np
import pytest

import dipctl
from dipctl import cache, cache_check
from dipctl.cache import CacheCorrupt, CacheLockTimeout

REPO = Path(__file__).resolve().parents[1]
KEY1 = "a" * 32
KEY2 = "b" * 32


def _arrays():
    """Partition-like data covering every kind of value the cache must keep exactly."""
    rng = np.random.default_rng(0)
    return {
        "A": rng.standard_normal((7, 3)),
        "b": rng.standard_normal(7),
        "offsets": np.array([0, 3, 7], dtype=np.int64),
        "law_F": rng.standard_normal((2, 1, 3)),
        "law_g": rng.standard_normal((2, 1)),
        "active": np.array([[True, False], [False, False]]),
        "big": rng.standard_normal((100, 100)),  # large enough to be gzip-compressed
        "empty": np.zeros((0, 3)),
        "small_int": np.arange(4, dtype=np.int32),
        "tol": 1e-6,
        "n_regions": 2,
        "zero_d": np.array(2.5),
        "flag": True,
        "stats.note": "ünïcode text",
    }


def _problem():
    return {"H": np.eye(2), "F": np.arange(6.0).reshape(2, 3), "W": np.ones(4)}


def _provenance():
    return {
        "scenario": "paper-case1",
        "stats": {"lps": 12, "qps": 3, "build_seconds": 0.25, "regions": 2},
        "note": None,
    }


class Counter:
    """A build function that counts its calls."""

    def __init__(self, arrays=None):
        self.calls = 0
        self.arrays = _arrays() if arrays is None else arrays

    def __call__(self):
        self.calls += 1
        return self.arrays, _problem(), _provenance()


def _assert_same(got, expected):
    assert set(got) == set(expected)
    for name, v in expected.items():
        if isinstance(v, str):
            assert got[name] == v and isinstance(got[name], str), name
            continue
        a = np.asarray(v)
        g = np.asarray(got[name])
        assert g.shape == a.shape, name
        assert g.dtype == a.dtype, name
        np.testing.assert_array_equal(g, a, err_msg=name)


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(Path(folder).iterdir()) if p.is_file()}


# --------------------------------------------------------------------------------------------
# Round trip
# --------------------------------------------------------------------------------------------


def test_round_trip_and_hit_on_second_call(tmp_path):
    build = Counter()
    first = cache.get_or_build(tmp_path / "new" / "dir", KEY1, build)
    assert build.calls == 1 and first.hit is False
    assert first.path == tmp_path / "new" / "dir" / f"{KEY1}.h5"
    _assert_same(first.arrays, _arrays())
    _assert_same(first.problem, _problem())
    prov = first.provenance
    assert prov["scenario"] == "paper-case1"
    assert prov["stats"] == _provenance()["stats"]
    assert prov["note"] is None
    assert prov["dipctl_version"] == dipctl.__version__
    created = datetime.fromisoformat(prov["created"])
    assert created.utcoffset().total_seconds() == 0
    assert abs((datetime.now(UTC) - created).total_seconds()) < 60

    second = cache.get_or_build(tmp_path / "new" / "dir", KEY1, build)
    assert build.calls == 1, "the second call must not build again"
    assert second.hit is True and second.load_seconds >= 0
    _assert_same(second.arrays, _arrays())
    _assert_same(second.problem, _problem())
    assert second.provenance == prov
    assert sorted(os.listdir(tmp_path / "new" / "dir")) == [f"{KEY1}.h5"]


def test_force_rebuilds_and_file_layout_is_as_documented(tmp_path):
    build = Counter()
    cache.get_or_build(tmp_path, KEY1, build)
    entry = cache.get_or_build(tmp_path, KEY1, build, force=True)
    assert build.calls == 2 and entry.hit is False
    with h5py.File(entry.path, "r") as f:
        assert int(f.attrs["schema_version"]) == cache.CACHE_SCHEMA_VERSION
        assert f.attrs["key"] == KEY1
        assert f.attrs["format"] == cache.FORMAT_NAME
        assert set(f) == {"partition", "problem", "provenance"}
        assert f["partition/big"].compression == "gzip"
        assert f["partition/b"].compression is None
        assert f["partition/active"].dtype == np.bool_
        assert f["provenance"].attrs["scenario"] == "paper-case1"
        assert int(f["provenance/stats"].attrs["lps"]) == 12


def test_default_cache_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("DIPCTL_CACHE_DIR", raising=False)
    assert cache.default_cache_dir() == tmp_path / "regions_cache"
    monkeypatch.setenv("DIPCTL_CACHE_DIR", str(tmp_path / "elsewhere"))
    assert cache.default_cache_dir() == tmp_path / "elsewhere"
    monkeypatch.setenv("DIPCTL_CACHE_DIR", "rel")
    assert cache.default_cache_dir() == tmp_path / "rel"


# --------------------------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------------------------

SETTINGS = {"lower": [-1.0, -2.0, -3.0], "upper": [1.0, 2.0, 3.0], "tol": 1e-6}


def test_key_is_32_hex_and_ignores_order():
    p = _problem()
    k = cache.cache_key(p, SETTINGS)
    assert re.fullmatch(r"[0-9a-f]{32}", k)
    reordered = {name: p[name] for name in reversed(list(p))}
    settings = {name: SETTINGS[name] for name in reversed(list(SETTINGS))}
    assert cache.cache_key(reordered, settings) == k
    # The same numbers in another container or dtype: same key.
    same = {"H": [[1, 0], [0, 1]], "F": np.asfortranarray(p["F"]), "W": np.ones(4, np.float32)}
    assert cache.cache_key(same, {**SETTINGS, "lower": np.array([-1, -2, -3])}) == k


@pytest.mark.parametrize("name", ["H", "F", "W"])
def test_key_changes_with_any_number(name):
    p = _problem()
    k = cache.cache_key(p, SETTINGS)
    changed = {n: np.array(v, dtype=float) for n, v in p.items()}
    flat = changed[name].reshape(-1)
    flat[-1] = flat[-1] * (1 + 1e-12) if flat[-1] != 0 else 1e-300
    assert cache.cache_key(changed, SETTINGS) != k


@pytest.mark.parametrize(
    "settings",
    [
        {**SETTINGS, "tol": 1e-6 * (1 + 1e-12)},
        {**SETTINGS, "lower": [-1.0, -2.0, -3.0000000001]},
        {**SETTINGS, "upper": [1.0, 2.0]},
        {**SETTINGS, "max_regions": 10},
    ],
)
def test_key_changes_with_settings(settings):
    assert cache.cache_key(_problem(), settings) != cache.cache_key(_problem(), SETTINGS)


def test_key_changes_with_shape_and_names():
    p = _problem()
    k = cache.cache_key(p, SETTINGS)
    assert cache.cache_key({**p, "F": p["F"].reshape(3, 2)}, SETTINGS) != k
    assert cache.cache_key({"H": p["H"], "G": p["F"], "W": p["W"]}, SETTINGS) != k


def test_key_minus_zero_is_zero_and_engine_version_counts(monkeypatch):
    p = {"F": np.array([[0.0, 1.0]])}
    q = {"F": np.array([[-0.0, 1.0]])}
    assert cache.cache_key(p, {"tol": 0.0}) == cache.cache_key(q, {"tol": -0.0})
    k = cache.cache_key(p, {"tol": 0.0})
    monkeypatch.setattr(cache, "ENGINE_VERSION", cache.ENGINE_VERSION + "-next")
    assert cache.cache_key(p, {"tol": 0.0}) != k


def test_key_refuses_what_it_cannot_hash():
    with pytest.raises(TypeError):
        cache.cache_key({"H": np.array(["a"])}, {})
    with pytest.raises(TypeError):
        cache.cache_key({"H": np.eye(1)}, {"f": object()})


# --------------------------------------------------------------------------------------------
# Corrupt files
# --------------------------------------------------------------------------------------------


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _garbage(path):
    path.write_bytes(np.random.default_rng(1).bytes(5000))


def _wrong_schema(path):
    with h5py.File(path, "r+") as f:
        f.attrs["schema_version"] = cache.CACHE_SCHEMA_VERSION + 1


def _wrong_key_attribute(path):
    with h5py.File(path, "r+") as f:
        f.attrs["key"] = KEY2


def _missing_group(path):
    with h5py.File(path, "r+") as f:
        del f["problem"]


def _flipped_data_byte(path):
    # A bit flip inside a dataset's bytes: only the content checksum can see it.
    with h5py.File(path, "r") as f:
        offset = f["partition/b"].id.get_offset()
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x40
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    ("damage", "reason"),
    [
        (_truncate, "cannot read"),
        (_garbage, "cannot read"),
        (_wrong_schema, "schema_version"),
        (_wrong_key_attribute, "key attribute"),
        (_missing_group, "missing group 'problem'"),
        (_flipped_data_byte, "checksum"),
    ],
)
def test_corrupt_file_is_moved_aside_and_rebuilt(tmp_path, damage, reason):
    cache.get_or_build(tmp_path, KEY1, Counter())
    path = tmp_path / f"{KEY1}.h5"
    damage(path)
    bad_bytes = path.read_bytes()
    with pytest.raises(CacheCorrupt, match=reason):
        cache.load_entry(path)

    build, warnings = Counter(), []
    entry = cache.get_or_build(tmp_path, KEY1, build, warn=warnings.append)
    assert build.calls == 1 and entry.hit is False
    assert len(warnings) == 1 and KEY1 in warnings[0]
    aside = [p for p in tmp_path.iterdir() if ".corrupt-" in p.name]
    assert len(aside) == 1 and aside[0].name.startswith(f"{KEY1}.h5.corrupt-")
    assert aside[0].read_bytes() == bad_bytes
    _assert_same(cache.load_entry(path).arrays, _arrays())
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([path.name, aside[0].name])


def test_file_renamed_to_another_key_is_corrupt(tmp_path):
    cache.get_or_build(tmp_path, KEY1, Counter())
    os.replace(tmp_path / f"{KEY1}.h5", tmp_path / f"{KEY2}.h5")
    with pytest.raises(CacheCorrupt, match="key attribute"):
        cache.load_entry(tmp_path / f"{KEY2}.h5")
    with pytest.raises(CacheCorrupt):
        cache.load_entry(tmp_path / "missing.h5")


def test_default_warning_is_one_line_on_stderr(tmp_path, capsys):
    (tmp_path / f"{KEY1}.h5").write_bytes(b"not hdf5")
    cache.get_or_build(tmp_path, KEY1, Counter())
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "warning" in err and KEY1 in err


# --------------------------------------------------------------------------------------------
# Failed builds and writes leave the folder as it was
# --------------------------------------------------------------------------------------------


def _raises(exc):
    def build():
        raise exc

    return build


@pytest.mark.parametrize("exc", [RuntimeError("engine failed"), KeyboardInterrupt()])
def test_failed_build_leaves_the_folder_as_it_was(tmp_path, exc):
    cache.get_or_build(tmp_path, KEY1, Counter())
    (tmp_path / "notes.txt").write_text("mine")
    before = _snapshot(tmp_path)
    with pytest.raises(type(exc)):
        cache.get_or_build(tmp_path, KEY1, _raises(exc), force=True)
    assert _snapshot(tmp_path) == before
    with pytest.raises(type(exc)):
        cache.get_or_build(tmp_path, KEY2, _raises(exc))
    assert _snapshot(tmp_path) == before


def test_failed_write_removes_the_temporary_file(tmp_path):
    cache.get_or_build(tmp_path, KEY1, Counter())
    before = _snapshot(tmp_path)
    with pytest.raises(TypeError):
        cache.get_or_build(tmp_path, KEY1, Counter({"x": object()}), force=True)
    assert _snapshot(tmp_path) == before
    with pytest.raises(TypeError):
        cache.get_or_build(tmp_path, KEY2, lambda: ({}, {}))  # not a 3-tuple
    assert _snapshot(tmp_path) == before


def test_interrupt_during_fsync_removes_the_complete_temporary_file(tmp_path, monkeypatch):
    cache.get_or_build(tmp_path, KEY1, Counter())
    before = _snapshot(tmp_path)
    seen = []

    def interrupted_fsync(fd):
        seen.append(sorted(os.listdir(tmp_path)))
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "fsync", interrupted_fsync)
    with pytest.raises(KeyboardInterrupt):
        cache.get_or_build(tmp_path, KEY1, Counter(), force=True)
    # The temporary file did exist (in the same folder) when the interrupt came.
    assert any(re.fullmatch(rf"{KEY1}\.h5\.tmp-{os.getpid()}-[0-9a-f]+", n) for n in seen[0])
    assert _snapshot(tmp_path) == before


def test_invalid_key_is_refused(tmp_path):
    with pytest.raises(ValueError):
        cache.get_or_build(tmp_path, "../escape", Counter())
    with pytest.raises(ValueError):
        cache.clear(tmp_path, ["nope"])


# --------------------------------------------------------------------------------------------
# Locking and races between processes
# --------------------------------------------------------------------------------------------

# A build that cannot finish before the other process has reported waiting, so the two
# processes are guaranteed to overlap whichever of them gets the lock first.
RACE = """
import json, os, sys, time
import numpy as np
from dipctl import cache
cache_dir, key, marker, waiting = sys.argv[1:5]
def build():
    with open(marker, "a") as fh:
        fh.write(f"{os.getpid()}\\n")
    t0 = time.monotonic()
    while not os.path.exists(waiting) and time.monotonic() - t0 < 10:
        time.sleep(0.01)
    return {"x": np.arange(3.0)}, {"H": np.eye(1)}, {"scenario": "race"}
waited = []
def on_wait():
    waited.append(1)
    open(waiting, "a").close()
e = cache.get_or_build(cache_dir, key, build, on_wait=on_wait, lock_timeout=30)
print(json.dumps({"hit": e.hit, "waited": len(waited), "x": e.arrays["x"].tolist()}))
"""


def test_two_processes_build_once(tmp_path):
    d, marker, waiting = tmp_path / "c", tmp_path / "marker", tmp_path / "waiting"
    args = [sys.executable, "-c", RACE, str(d), KEY1, str(marker), str(waiting)]
    procs = [
        subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
        for _ in range(2)
    ]
    results = []
    for p in procs:
        out, err = p.communicate(timeout=60)
        assert p.returncode == 0, err
        results.append(json.loads(out))
    assert len(marker.read_text().splitlines()) == 1, "build must run exactly once"
    assert sorted(r["hit"] for r in results) == [False, True]
    waiter = next(r for r in results if r["hit"])
    builder = next(r for r in results if not r["hit"])
    assert waiter["waited"] == 1 and builder["waited"] == 0
    assert all(r["x"] == [0.0, 1.0, 2.0] for r in results)
    assert sorted(os.listdir(d)) == [f"{KEY1}.h5"]
    cache.load_entry(d / f"{KEY1}.h5")


HOLD = """
import sys, time
from dipctl import cache
cache_dir, key, started = sys.argv[1:4]
def build():
    open(started, "w").close()
    time.sleep(60)
cache.get_or_build(cache_dir, key, build)
"""


def test_lock_is_released_when_the_builder_dies(tmp_path):
    started = tmp_path / "started"
    args = [sys.executable, "-c", HOLD, str(tmp_path / "c"), KEY1, str(started)]
    proc = subprocess.Popen(args, cwd=REPO)
    try:
        t0 = time.monotonic()
        while not started.exists():
            assert proc.poll() is None and time.monotonic() - t0 < 20
            time.sleep(0.01)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert (tmp_path / "c" / f"{KEY1}.lock").exists()  # left behind, but no longer held
    waits = []
    entry = cache.get_or_build(
        tmp_path / "c", KEY1, Counter(), lock_timeout=5, on_wait=lambda: waits.append(1)
    )
    assert entry.hit is False and waits == []
    assert sorted(os.listdir(tmp_path / "c")) == [f"{KEY1}.h5"]


def test_lock_timeout_calls_on_wait_once(tmp_path):
    lock = tmp_path / f"{KEY1}.lock"
    fd = os.open(lock, os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)  # a separate open file description: conflicts in-process too
    try:
        waits, build = [], Counter()
        with pytest.raises(CacheLockTimeout):
            cache.get_or_build(
                tmp_path, KEY1, build, lock_timeout=0.3, on_wait=lambda: waits.append(1)
            )
        assert waits == [1] and build.calls == 0
        assert sorted(os.listdir(tmp_path)) == [lock.name]
    finally:
        os.close(fd)


# --------------------------------------------------------------------------------------------
# list_entries and clear
# --------------------------------------------------------------------------------------------


def _dead_pid():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_list_and_clear_leave_foreign_files_alone(tmp_path):
    key3 = "c" * 32
    cache.get_or_build(tmp_path, KEY1, Counter())
    cache.get_or_build(tmp_path, KEY2, lambda: ({"x": np.ones(2)}, {}, {"scenario": "s2"}))
    (tmp_path / f"{key3}.h5").write_bytes(b"garbage")
    foreign = {
        "notes.txt": b"mine",
        "abc.h5": b"not a key name",
        f"{KEY1}.h5.bak": b"my backup",
        f"{KEY1.upper()}.h5": b"upper-case is not ours",
        f"{KEY1}.lockfile": b"",
    }
    for name, data in foreign.items():
        (tmp_path / name).write_bytes(data)
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / f"{KEY1}.h5").write_bytes(b"in a sub-folder")

    rows = cache.list_entries(tmp_path)
    assert [r["key"] for r in rows] == [KEY1, KEY2, key3]
    r1, r2, r3 = rows
    assert r1["ok"] and r1["scenario"] == "paper-case1" and r1["regions"] == 2
    assert r1["dipctl_version"] == dipctl.__version__ and r1["created"]
    assert r1["size_bytes"] == (tmp_path / f"{KEY1}.h5").stat().st_size
    assert r1["path"] == str(tmp_path / f"{KEY1}.h5") and r1["reason"] is None
    assert r2["ok"] and r2["scenario"] == "s2" and r2["regions"] is None
    assert r3["ok"] is False and r3["reason"] and r3["scenario"] is None

    # Leftovers: a stale temporary file and lock (removed), a live build's (kept).
    stale_tmp = tmp_path / f"{KEY1}.h5.tmp-{_dead_pid()}-abcd"
    live_tmp = tmp_path / f"{KEY1}.h5.tmp-{os.getpid()}-abcd"
    aside = tmp_path / f"{KEY1}.h5.corrupt-20240101T000000.000000Z"
    stale_lock = tmp_path / f"{KEY1}.lock"
    held_lock = tmp_path / f"{KEY2}.lock"
    for p in (stale_tmp, live_tmp, aside, stale_lock, held_lock):
        p.write_bytes(b"x")
    fd = os.open(held_lock, os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        assert cache.clear(tmp_path, [KEY1]) == 4  # entry, stale tmp, aside, stale lock
        left = set(os.listdir(tmp_path))
        assert live_tmp.name in left and f"{KEY2}.h5" in left and f"{key3}.h5" in left
        assert not {f"{KEY1}.h5", stale_tmp.name, aside.name, stale_lock.name} & left
        assert cache.clear(tmp_path) == 2  # KEY2 and key3; the held lock stays
        assert held_lock.exists()
    finally:
        os.close(fd)
    assert cache.clear(tmp_path) == 1  # the lock, no longer held
    assert set(os.listdir(tmp_path)) == {*foreign, "sub", live_tmp.name}
    for name, data in foreign.items():
        assert (tmp_path / name).read_bytes() == data
    assert (tmp_path / "sub" / f"{KEY1}.h5").read_bytes() == b"in a sub-folder"
    assert cache.list_entries(tmp_path) == []
    assert cache.list_entries(tmp_path / "missing") == [] and cache.clear(tmp_path / "no") == 0


# --------------------------------------------------------------------------------------------
# With the real engine, and the documented h5py snippet
# --------------------------------------------------------------------------------------------


def _doc_snippet():
    text = (REPO / "docs" / "cache-format.md").read_text()
    section = text.split("## Reading a partition with h5py alone", 1)[1]
    return section.split("```python\n", 1)[1].split("```", 1)[0]


def test_engine_partition_round_trip_and_documented_snippet(tmp_path):
    mpqp = pytest.importorskip("dipctl.mpqp")
    # min ½z² - θz  s.t.  z ≤ 1, θ in [-2, 2]: z = θ for θ ≤ 1, z = 1 above (two regions).
    prob = {"H": [[1.0]], "F": [[-1.0]], "G": [[1.0]], "W": [1.0], "S": [[0.0]], "c": [0.0]}
    part = mpqp.solve_mpqp(*list(prob.values())[:5], [-2.0], [2.0])
    key = cache.cache_key(prob, {"lower": [-2.0], "upper": [2.0], "tol": 1e-6})
    entry = cache.get_or_build(
        tmp_path, key, lambda: (part.to_arrays(), prob, {"scenario": "1d", "stats": part.stats})
    )
    back = cache_check.load_partition(entry.path)
    thetas = np.linspace(-2.0, 2.0, 41)[:, None]
    np.testing.assert_array_equal(back.evaluate(thetas), part.evaluate(thetas))
    assert back.stats == part.stats and back.n_regions == part.n_regions == 2

    # The cache holds the rows by their sources; the snippet reads an exported file.
    with h5py.File(entry.path, "r") as f:
        assert "A" not in f["partition"] and "rows_twin" in f["partition"]
    (tmp_path / "out").mkdir()
    full = cache.export_entry(cache.load_entry(entry.path), tmp_path / "out" / f"{key}.h5")
    namespace = {}
    exec(compile(_doc_snippet(), "docs/cache-format.md", "exec"), namespace)
    for th in thetas:
        np.testing.assert_allclose(namespace["evaluate"](full, th), part.evaluate(th))
    assert namespace["evaluate"](full, np.array([5.0])) is None
    # The exported file is a cache file too (under its key's name): the same arrays.
    a, b = cache.load_entry(full).arrays, cache.load_entry(entry.path).arrays
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])
