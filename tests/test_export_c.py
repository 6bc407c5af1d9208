"""The exported C law (dipctl.export_c) compiled with the system compiler, against Python."""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest
from cases import facet_points, random_partition

from dipctl import __version__
from dipctl.explicit import build_partition
from dipctl.export_c import export_c
from dipctl.scenario import load_scenario

CC = shutil.which("cc") or shutil.which("gcc")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (cc or gcc) on PATH")



def states(p, n, seed=1, widen=1.1):
    """Random states in the box widened by ``widen`` plus the regions' Chebyshev centres."""
    rng = np.random.default_rng(seed)
    mid, hw = 0.5 * (p.upper + p.lower), 0.5 * (p.upper - p.lower)
    X = mid + hw * rng.uniform(-widen, widen, (n, p.ntheta))
    return np.vstack([X, p.chebyshev_centre])


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    sc = load_scenario("paper-case1")
    return build_partition(sc, cache_dir=tmp_path_factory.mktemp("cache"))


def compile_and_run(paths, X, workdir):
    exe = workdir / "law_test"
    cmd = [CC, "-std=c99", "-O2", "-Wall", "-Wextra", "-pedantic", "-Werror",
           "-o", str(exe), str(paths[1]), str(paths[2])]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    text = "\n".join(" ".join(repr(float(v)) for v in x) for x in X) + "\n"
    out = subprocess.run([str(exe)], input=text, check=True, capture_output=True,
                         text=True).stdout.split()
    idx = np.array(out[0::2], dtype=np.int64)
    u = np.array([float(v) for v in out[1::2]])
    return idx, u


def test_provenance_in_header(study, tmp_path):
    paths = export_c(study.partition, tmp_path, scenario_name="paper-case1", key=study.key)
    assert [p.name for p in paths] == ["dipctl_paper_case1.h", "dipctl_paper_case1.c",
                                       "dipctl_paper_case1_test.c"]
    head = paths[0].read_text()
    for text in ("paper-case1", study.key, __version__,
                 f"regions    : {study.partition.n_regions}", "tolerance", "box"):
        assert text in head
    with pytest.raises(ValueError):
        export_c(study.partition, tmp_path, scenario_name="x", precision="half")


@needs_cc
def test_double_matches_python(study, tmp_path):
    p = study.partition
    X = np.vstack([states(p, 4000), facet_points(p)])
    paths = export_c(p, tmp_path, scenario_name="paper-case1", key=study.key)
    idx, u = compile_and_run(paths, X, tmp_path)
    np.testing.assert_array_equal(idx, p.locate(X))
    ref = p.evaluate(X)[:, 0]
    np.testing.assert_array_equal(np.isnan(u), np.isnan(ref))
    np.testing.assert_allclose(u, ref, rtol=0, atol=1e-9)


@needs_cc
def test_float_close_to_python(study, tmp_path):
    p = study.partition
    X = states(p, 3000, widen=0.95)  # away from the box faces, where float rounding decides
    paths = export_c(p, tmp_path, scenario_name="paper-case1", precision="float")
    assert "typedef float" in paths[0].read_text()
    idx, u = compile_and_run(paths, X, tmp_path)
    ref = p.evaluate(X)[:, 0]
    # float rounding may flip the region within ~1e-6 of a facet; the law is continuous there.
    assert (idx == p.locate(X)).mean() > 0.99
    np.testing.assert_allclose(u, ref, rtol=0, atol=1e-3 * (1 + np.abs(ref).max()))


@needs_cc
@pytest.mark.parametrize("seed", [0, 1])
def test_tree_export_matches_python(seed, tmp_path):
    # Random mpQPs with 100-200 regions: the k-d tree path (forced on from 1 region).
    p = random_partition(seed)
    X = np.vstack([states(p, 3000, seed=seed), facet_points(p)])
    paths = export_c(p, tmp_path, scenario_name=f"random{seed}", tree_min_regions=1)
    assert "k-d tree" in paths[0].read_text()
    idx, u = compile_and_run(paths, X, tmp_path)
    np.testing.assert_array_equal(idx, p.locate(X))
    np.testing.assert_allclose(u, p.evaluate(X)[:, 0], rtol=0, atol=1e-9)


@needs_cc
def test_full_z_compiles(study, tmp_path):
    # The z function is exported and links; checked through a tiny extra main.
    p = study.partition
    paths = export_c(p, tmp_path, scenario_name="paper-case1")
    main = tmp_path / "z_main.c"
    x = p.chebyshev_centre[0]
    main.write_text(
        '#include <stdio.h>\n#include "dipctl_paper_case1.h"\n'
        "int main(void) { double x[6] = {" + ", ".join(repr(float(v)) for v in x) + "};\n"
        "double z[DIPCTL_PAPER_CASE1_NZ]; int r = dipctl_paper_case1_z(x, z), i;\n"
        'printf("%d", r); for (i = 0; i < DIPCTL_PAPER_CASE1_NZ; ++i) printf(" %.17g", z[i]);\n'
        "return 0; }\n")
    exe = tmp_path / "z_main"
    subprocess.run([CC, "-std=c99", "-O2", "-o", str(exe), str(paths[1]), str(main)],
                   check=True, capture_output=True)
    out = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout.split()
    assert int(out[0]) == p.locate(x)
    np.testing.assert_allclose([float(v) for v in out[1:]], p.evaluate(x), rtol=0, atol=1e-9)
