"""A cache file is an input: doctored files (checksum recomputed) are rejected before use.

Each doctored file below keeps a valid ``content_sha256`` (the writer recomputes it), so only the
checks of :mod:`dipctl.cache_check` can catch it. Every kind must be rejected by the loading
path that ``simulate``, ``verify`` and ``compare`` share (moved aside, rebuilt, one warning line
naming the file), and shown as rejected by ``cache list``.
"""

import errno
import json
import os
import shutil

import h5py
import numpy as np
import pytest
from cases import scenario_text
from typer.testing import CliRunner

from dipctl import cache, cache_check
from dipctl.cache import CacheCorrupt
from dipctl.cli import app
from dipctl.design import mpc_problem
from dipctl.explicit import build_partition, problem_arrays
from dipctl.scenario import load_scenario


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """A folder holding paper-case1's partition (19 regions), and the scenario."""
    folder = tmp_path_factory.mktemp("good")
    sc = load_scenario("paper-case1")
    res = build_partition(sc, folder)
    return sc, res.path


def _rewrite(path, change):
    """Apply ``change(arrays, problem)`` to a cache file and write it back with a valid checksum."""
    entry = cache.load_entry(path)
    arrays, problem = dict(entry.arrays), dict(entry.problem)
    change(arrays, problem)
    tmp = path.with_name(path.name + ".doctor")
    cache._write(tmp, entry.key, arrays, problem, entry.provenance)
    os.replace(tmp, path)


def _shift(a, p):
    a["law_g"] = a["law_g"] + 5.0  # every region's u0 (and later moves) off by 5 N


def _flip(a, p):
    a["law_F"] = -a["law_F"]


def _nan(a, p):
    a["law_F"] = np.full_like(a["law_F"], np.nan)
    a["law_g"] = np.full_like(a["law_g"], np.nan)


def _wrong_shape(a, p):
    a["law_F"] = a["law_F"][:, :, :4]


def _huge_n_regions(a, p):
    a["n_regions"] = 10**12


def _huge_offset(a, p):
    a["offsets"] = a["offsets"].copy()
    a["offsets"][1] = 10**15


def _string(a, p):
    a["law_F"] = "law_F"


def _whole_box(a, p):
    # Every region becomes the whole box (its 12 faces, in the scaled form of the engine).
    lo, hi = a["lower"], a["upper"]
    ctr, hw = 0.5 * (hi + lo), 0.5 * (hi - lo)
    n, R = lo.size, int(a["n_regions"])
    rows = np.vstack([np.diag(1 / hw), -np.diag(1 / hw)])
    rhs = np.r_[1 + ctr / hw, 1 - ctr / hw]
    a["A"] = np.tile(rows, (R, 1))
    a["b"] = np.tile(rhs, R)
    a["offsets"] = np.arange(R + 1, dtype=np.int64) * 2 * n


def _other_problem(a, p):
    # A consistent file of another problem (the input bound doubled) under this key.
    for d in (a, p):
        d["W"] = 2.0 * d["W"]


def _copy_mismatch(a, p):
    a["H"] = a["H"] * 1.5  # the partition's copy of the problem differs from problem/


def _centre_outside(a, p):
    a["chebyshev_centre"] = a["chebyshev_centre"] + 10.0


def _stats_text(a, p):
    a["stats.lps"] = "many"  # shown as int(stats["lps"]) by build-regions


def _stats_nan(a, p):
    a["stats.qps"] = np.nan


DOCTORED = {
    "shifted law": (_shift, "differs from the online QP"),
    "flipped gain": (_flip, "differs from the online QP"),
    "NaN law": (_nan, "NaN"),
    "wrong shape": (_wrong_shape, "partition/law_F has shape"),
    "huge n_regions": (_huge_n_regions, "partition/offsets has shape"),
    "huge offset": (_huge_offset, "partition/offsets must rise"),
    "string dataset": (_string, "partition/law_F must be numbers"),
    "whole box": (_whole_box, "differs from the online QP"),
    "not the scenario's problem": (_other_problem, "not those the file's key was made of"),
    "problem copy differs": (_copy_mismatch, "partition/H differs from problem/H"),
    "centre outside its region": (_centre_outside, "outside that region"),
    "string statistic": (_stats_text, "partition/stats.lps must be a finite number"),
    "NaN statistic": (_stats_nan, "partition/stats.qps must be a finite number"),
}


@pytest.fixture
def doctored(good, tmp_path, request):
    sc, path = good
    change, reason = DOCTORED[request.param]
    folder = tmp_path / "cache"
    folder.mkdir()
    bad = folder / path.name
    shutil.copy(path, bad)
    _rewrite(bad, change)
    cache.load_entry(bad)  # the checksum alone does not catch it
    return sc, bad, reason


@pytest.mark.parametrize("doctored", list(DOCTORED), indirect=True)
def test_check_entry_rejects_each_doctored_kind(doctored):
    sc, bad, reason = doctored
    with pytest.raises(CacheCorrupt, match=reason) as info:
        cache_check.check_entry(cache.load_entry(bad), problem_arrays(mpc_problem(sc)))
    assert "\n" not in str(info.value) and str(bad) in str(info.value)


@pytest.mark.parametrize("doctored", list(DOCTORED), indirect=True)
def test_simulate_and_verify_move_a_doctored_file_aside_and_rebuild(doctored):
    sc, bad, reason = doctored
    folder = bad.parent
    before = bad.read_bytes()
    listing = CliRunner().invoke(app, ["cache", "list", "--cache-dir", str(folder), "--json"])
    [row] = json.loads(listing.stdout)["entries"]
    assert row["state"] == "rejected" and reason in row["reason"]
    assert bad.read_bytes() == before  # listing never moves anything

    # The same mpQP and closed loop as paper-case1 (both are in the key), under another name.
    short = folder.parent / "short.yaml"
    short.write_text(scenario_text({"name": "copy"}))
    r = CliRunner().invoke(app, ["simulate", str(short), "-c", "empc", "--cache-dir",
                                 str(folder), "--json"])
    assert r.exit_code == 0, r.output
    warnings = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(warnings) == 1 and bad.name in warnings[0] and "rejected" in warnings[0]
    asides = list(folder.glob("*.corrupt-*"))
    assert len(asides) == 1 and asides[0].read_bytes() == before
    cache_check.check_entry(cache.load_entry(bad))  # the rebuilt file is good

    v = CliRunner().invoke(app, ["verify", "--cache-dir", str(folder), "--samples", "20",
                                 "--json"])
    assert v.exit_code == 0 and json.loads(v.stdout)["ok"] and not v.stderr.strip()
    rows = json.loads(CliRunner().invoke(
        app, ["cache", "list", "--cache-dir", str(folder), "--json"]).stdout)["entries"]
    assert sorted(r["state"] for r in rows) == ["moved aside", "ok"]


@pytest.mark.parametrize("doctored", ["flipped gain", "whole box", "huge n_regions"],
                         indirect=True)
def test_verify_rejects_a_doctored_file_as_simulate_does(doctored):
    # verify and simulate load through the same check: neither uses a file the other refuses.
    sc, bad, reason = doctored
    before = bad.read_bytes()
    v = CliRunner().invoke(app, ["verify", "--cache-dir", str(bad.parent), "--samples", "20",
                                 "--json"])
    assert v.exit_code == 0 and json.loads(v.stdout)["ok"], v.output
    warnings = [line for line in v.stderr.splitlines() if line.strip()]
    assert len(warnings) == 1 and bad.name in warnings[0] and reason in warnings[0]
    [aside] = bad.parent.glob("*.corrupt-*")
    assert aside.read_bytes() == before


def test_same_problem_is_compared_number_for_number(good):
    sc, path = good
    entry = cache.load_entry(path)
    expected = {k: np.array(v) for k, v in entry.problem.items()}
    cache_check.check_same_problem(entry.problem, expected)
    expected["S"][0, 0] += 1e-12
    with pytest.raises(CacheCorrupt, match=r"not the scenario's \(S differs\)"):
        cache_check.check_same_problem(entry.problem, expected)


def test_a_dataset_claiming_more_than_the_file_holds_is_refused_unread(good, tmp_path):
    sc, path = good
    bad = tmp_path / path.name
    shutil.copy(path, bad)
    with h5py.File(bad, "r+") as f:
        del f["partition/law_F"]
        # 8 TB declared, nothing written: reading it would exhaust memory.
        f["partition"].create_dataset("law_F", shape=(10**12,), dtype="f8", chunks=(1024,))
    with pytest.raises(CacheCorrupt, match="claims shape"):
        cache.load_entry(bad)


def test_the_proof_checks_every_region_of_a_small_partition_and_a_sample_of_a_big_one():
    assert list(cache_check.sample_regions(19)) == list(range(19))
    big = cache_check.sample_regions(1700)
    assert len(big) == cache_check.SAMPLE_REGIONS == len(set(big))
    assert list(big) == list(cache_check.sample_regions(1700))  # seeded: same every load


def test_read_only_cache_folder_builds_in_memory(tmp_path, monkeypatch):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    real_open = os.open

    def refuse(path, flags, *args):
        # What a read-only folder does (root ignores the mode bits, so say it ourselves).
        if flags & os.O_CREAT and str(path).startswith(str(folder)):
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return real_open(path, flags, *args)

    monkeypatch.setattr(os, "open", refuse)
    try:
        for command in (["build-regions"], ["simulate", "-c", "empc"]):
            r = CliRunner().invoke(app, [*command, "--cache-dir", str(folder), "--json"])
            assert r.exit_code == 0, r.output
            lines = [line for line in r.stderr.splitlines() if line.strip()]
            assert len(lines) == 1 and "could not be cached" in lines[0], lines
            assert list(folder.iterdir()) == []
        assert json.loads(r.stdout)["controllers"]["empc"]["metrics"]["u_peak"] > 0
    finally:
        folder.chmod(0o755)


def test_cache_list_fits_80_columns_and_info_takes_the_prefix_it_shows(good, tmp_path):
    sc, path = good
    folder = tmp_path / "c"
    folder.mkdir()
    shutil.copy(path, folder / path.name)
    other = "0" * 31 + "1"  # a second entry, so that a short prefix can be ambiguous
    shutil.copy(path, folder / f"{other}.h5")
    shutil.copy(path, folder / f"{path.name}.corrupt-20250101T000000.000000Z")
    r = CliRunner(env={"COLUMNS": "80"}).invoke(app, ["cache", "list", "--cache-dir",
                                                      str(folder)])
    assert r.exit_code == 0
    table = [line for line in r.stdout.splitlines() if ".h5" not in line]
    notes = [line for line in r.stdout.splitlines() if ".h5" in line]
    assert all(len(line) <= 80 for line in table)
    rows = [line for line in table if line.startswith(path.stem[:12] + " ")]
    assert sorted(line.split()[-1] for line in rows) == ["aside", "ok"]  # "moved aside"
    assert any(line.startswith("000000000000 ") and "rejected" in line for line in table)
    assert len(notes) == 2  # why each of the two bad files is bad, one line each
    shown = rows[0].split()[0]
    info = CliRunner().invoke(app, ["cache", "info", shown, "--cache-dir", str(folder),
                                    "--json"])
    assert info.exit_code == 0 and json.loads(info.stdout)["key"] == path.stem
    assert json.loads(info.stdout)["state"] == "ok"
    bad = CliRunner().invoke(app, ["cache", "info", other[:6], "--cache-dir", str(folder),
                                   "--json"])
    assert bad.exit_code == 0 and json.loads(bad.stdout)["state"] == "rejected"
    amb = CliRunner().invoke(app, ["cache", "info", "", "--cache-dir", str(folder)])
    assert amb.exit_code == 2 and "no such cache entry" in amb.stderr
    if path.stem[0] == "0":
        pytest.skip("the two keys share their first character")
    none = CliRunner().invoke(app, ["cache", "info", "f" * 33, "--cache-dir", str(folder)])
    assert none.exit_code == 2 and len(_lines(none.stderr)) == 1


def test_ambiguous_prefix_is_refused_naming_the_candidates(tmp_path):
    for key in ("ab" + "0" * 30, "ab" + "1" * 30):
        (tmp_path / f"{key}.h5").write_bytes(b"x")
    with pytest.raises(LookupError, match="ambiguous, 2 cache entries"):
        cache.find_entry(tmp_path, "ab")
    assert cache.find_entry(tmp_path, "ab1") == tmp_path / f"ab{'1' * 30}.h5"


def _lines(text):
    return [line for line in text.splitlines() if line.strip()]


def test_cache_export_writes_every_row_in_full_and_refuses_a_bad_entry(good, tmp_path):
    sc, path = good
    folder = tmp_path / "c"
    folder.mkdir()
    shutil.copy(path, folder / path.name)
    out = tmp_path / "full.h5"
    r = CliRunner().invoke(app, ["cache", "export", path.stem[:8], str(out), "--cache-dir",
                                 str(folder), "--json"])
    assert r.exit_code == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["path"] == str(out) and doc["regions"] == 19 and doc["key"] == path.stem
    rows = cache.load_entry(path).arrays["A"]
    with h5py.File(out, "r") as f, h5py.File(path, "r") as g:
        assert "A" in f["partition"] and not any(n.startswith("rows_") for n in f["partition"])
        assert "A" not in g["partition"]
        np.testing.assert_array_equal(f["partition/A"][()], rows)
    # A rejected entry, and a path that cannot be written: one line, exit 2, no file.
    _rewrite(folder / path.name, _shift)
    for args, text in (([path.stem, str(tmp_path / "x.h5")], "differs from the online QP"),
                       (["f" * 32, str(tmp_path / "x.h5")], "no such cache entry")):
        bad = CliRunner().invoke(app, ["cache", "export", *args, "--cache-dir", str(folder)])
        assert bad.exit_code == 2 and len(_lines(bad.stderr)) == 1 and text in bad.stderr
    shutil.copy(path, folder / path.name)
    bad = CliRunner().invoke(app, ["cache", "export", path.stem, str(tmp_path / "no" / "x.h5"),
                                   "--cache-dir", str(folder)])
    assert bad.exit_code == 2 and len(_lines(bad.stderr)) == 1 and "cannot write" in bad.stderr
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "no").exists()
