"""Tests of the compact rows (dipctl.mpqp.compact): each region's rows stored by their sources
come back bit for bit; rows that are not named exactly are kept as they are; and a stored form
that does not recompute to the engine's rows is refused, by expand_rows and by the cache."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from cases import random_partition, symmetric_partition

from dipctl import cache
from dipctl.mpqp.compact import compact_rows, expand_rows


def _same(a, b):
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


@pytest.fixture(scope="module")
def symmetric():
    return symmetric_partition().to_arrays()


@pytest.fixture(scope="module")
def asymmetric():
    return random_partition(5).to_arrays()


def test_every_region_is_named_and_comes_back_bit_for_bit(symmetric, asymmetric):
    for arrays, twins in ((symmetric, True), (asymmetric, False)):
        c = compact_rows(arrays)
        assert "A" not in c and "b" not in c
        src = c["rows_twin"]
        assert len(src) == arrays["n_regions"] > 50
        assert not np.any(src == -2)  # every region named: none stored raw
        assert np.any(src >= 0) == twins and np.any(src == -1)
        assert np.all(src[src >= 0] < np.flatnonzero(src >= 0))  # twins come earlier
        assert len(c["rows_pick"]) == sum(np.diff(arrays["offsets"])[src == -1])
        _same(expand_rows(c), arrays)


def test_rows_not_named_exactly_are_stored_as_they_are(asymmetric):
    arrays = dict(asymmetric)
    A = arrays["A"].copy()
    lo = arrays["offsets"][4]
    A[lo, 0] = np.nextafter(A[lo, 0], np.inf)  # one bit off in region 4
    arrays["A"] = A
    c = compact_rows(arrays)
    assert np.flatnonzero(c["rows_twin"] == -2).tolist() == [4]
    assert len(c["rows_raw_b"]) == arrays["offsets"][5] - lo
    _same(expand_rows(c), arrays)


def test_a_dict_that_is_not_a_partition_is_kept_as_it_is(asymmetric):
    for change in ({"active": np.int64(10**15)}, {"offsets": asymmetric["offsets"][:-1]},
                   {"A": asymmetric["A"][:, :2]}, {"H": "text"}):
        arrays = {**asymmetric, **change}
        assert compact_rows(arrays) is arrays
    other = {"x": np.ones(3)}
    assert compact_rows(other) is other and expand_rows(other) is other


@pytest.mark.parametrize("doctor, reason", [
    (lambda c: c.update(rows_pick=c["rows_pick"][[1, 0, *range(2, len(c["rows_pick"]))]]),
     "differ"),
    (lambda c: c.update(active=~c["active"]), "differ|out of range"),
    (lambda c: c.update(rows_sha256="0" * 64), "differ"),
    (lambda c: c.update(rows_pick=np.full_like(c["rows_pick"], 60000)), "out of range"),
    (lambda c: c.update(rows_pick=c["rows_pick"][:-1]), "out of range"),
    (lambda c: c.update(rows_pick=np.concatenate([c["rows_pick"], [0]])), "left over"),
    (lambda c: c["rows_twin"].__setitem__(1, 5), "not an earlier region"),
    (lambda c: c["rows_twin"].__setitem__(1, -7), "not a source"),
    (lambda c: c.update(A=np.zeros((1, 3))), "both"),
])
def test_a_stored_form_that_does_not_recompute_is_refused(symmetric, doctor, reason):
    c = compact_rows(symmetric)
    c["rows_twin"] = c["rows_twin"].copy()
    doctor(c)
    with pytest.raises(ValueError, match=reason):
        expand_rows(c)


def test_the_cache_stores_the_sources_and_refuses_a_doctored_one(tmp_path, symmetric):
    key = "0" * 32
    build = lambda: (symmetric, {"H": symmetric["H"]}, {"scenario": "x"})  # noqa: E731
    entry = cache.get_or_build(tmp_path, key, build)
    _same(entry.arrays, {k: v for k, v in symmetric.items()})
    with h5py.File(entry.path, "r") as f:
        assert {"rows_twin", "rows_pick", "rows_sha256"} <= set(f["partition"])
        assert "A" not in f["partition"]
    # One position changed, the content checksum recomputed: only the rows' own check sees it.
    with h5py.File(entry.path, "r+") as f:
        pick = f["partition/rows_pick"][()]
        pick[0] += 1
        del f["partition/rows_pick"]
        f["partition/rows_pick"] = pick
        arrays = {k: d[()] for k, d in f["partition"].items()}
        arrays["rows_sha256"] = arrays["rows_sha256"].decode()
        problem = {k: d[()] for k, d in f["problem"].items()}
        f.attrs["content_sha256"] = cache._content_hash(arrays, problem)
    with pytest.raises(cache.CacheCorrupt, match="region rows: the rows recomputed") as exc:
        cache.load_entry(entry.path)
    assert "\n" not in str(exc.value)
    warned = []
    again = cache.get_or_build(tmp_path, key, build, warn=warned.append)
    assert len(warned) == 1 and "moved to" in warned[0] and not again.hit
    _same(again.arrays, symmetric)


@pytest.mark.parametrize("write_compiled", [True, False])
def test_the_kernels_and_numpy_name_the_same_rows(symmetric, asymmetric, monkeypatch,
                                                  write_compiled):
    """A file is written by a process whose compiled kernels have started (a large build) and
    read by one whose have not (a fresh process, numpy's rows), or the other way round."""
    from dipctl.mpqp import critical_region, kernels

    def started(yes):
        monkeypatch.setitem(critical_region._STARTED, "kernels", kernels if yes else None)
        monkeypatch.setitem(critical_region._STARTED, "formed", 0)
        monkeypatch.setattr(critical_region, "_NUMPY_FIRST", 10**9)

    for arrays in (symmetric, asymmetric):
        started(write_compiled)
        c = compact_rows(arrays)
        assert not np.any(c["rows_twin"] == -2)
        started(not write_compiled)
        _same(expand_rows(c), arrays)
