"""Tests of the command line through typer's CliRunner: exit codes, JSON documents, messages."""

import csv
import json

import h5py
import numpy as np
import pytest
from cases import scenario_text
from typer.testing import CliRunner

import dipctl
from dipctl.cli import app
from dipctl.metrics import METRIC_KEYS

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def stdout_of(result):
    return result.stdout


def stderr_of(result):
    try:
        return result.stderr
    except ValueError:  # older click: stderr mixed into output
        return result.output


def strict_json(text):
    """Parse exactly one JSON document; NaN/Infinity are errors."""

    def no_constant(name):
        raise ValueError(f"non-JSON constant {name} in the output")

    return json.loads(text, parse_constant=no_constant)


@pytest.fixture
def short(tmp_path):
    """case 1 for 0.5 s with lqr and mpc."""
    path = tmp_path / "short.yaml"
    path.write_text(scenario_text({"name": "short", "simulation.duration": 0.5,
                                   "controllers": ["lqr", "mpc"]}))
    return path


@pytest.fixture
def bad(tmp_path, monkeypatch):
    """An invalid scenario with two problems, under a short relative name."""
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "bad.yaml"
    path.write_text("name: bad\nplant:\n  cart_mass: -0.4\n  link1_length: 0\n")
    return "bad.yaml"


def assert_no_traceback(result):
    assert "Traceback" not in result.output
    assert "Traceback" not in stdout_of(result)
    assert result.exception is None or isinstance(result.exception, SystemExit)


def test_version():
    r = invoke("--version")
    assert r.exit_code == 0
    assert r.stdout.strip() == f"dipctl {dipctl.__version__}"


def test_compare_json(short):
    r = invoke("compare", short, "--json")
    assert r.exit_code == 0, r.output
    doc = strict_json(r.stdout)
    assert doc["dipctl_version"] == dipctl.__version__
    assert doc["scenario"] == "short"
    assert set(doc["controllers"]) == {"lqr", "mpc"}
    for name in ("lqr", "mpc"):
        metrics = doc["controllers"][name]["metrics"]
        assert set(METRIC_KEYS) <= set(metrics)
        for key in ("cart_peak_m", "theta1_peak_deg", "u_peak"):
            assert isinstance(metrics[key], float) and metrics[key] > 0
    # 0.5 s is too short to stabilise: a metric with no value is null, not NaN
    assert doc["controllers"]["lqr"]["metrics"]["stabilized"] is False


def test_compare_tables(short):
    r = invoke("compare", short)
    assert r.exit_code == 0, r.output
    assert "lqr" in r.stdout and "mpc" in r.stdout and "cart peak" in r.stdout


def test_simulate_writes_h5_and_csv(short, tmp_path):
    h5 = tmp_path / "run.h5"
    r = invoke("simulate", short, "--controller", "lqr", "--out", h5, "--json")
    assert r.exit_code == 0, r.output
    doc = strict_json(r.stdout)
    assert set(METRIC_KEYS) <= set(doc["controllers"]["lqr"]["metrics"])
    with h5py.File(h5, "r") as f:
        x = f["lqr/x"][...]
        assert x.shape == (101, 6) and f["lqr/u"].shape == (100,) and f["lqr/t"].shape == (101,)
        assert np.allclose(x[0, :3], [0.02, np.radians(5), np.radians(5)])
    out = tmp_path / "run.csv"
    r = invoke("simulate", short, "--controller", "lqr", "--out", out)
    assert r.exit_code == 0, r.output
    rows = list(csv.reader(out.open()))
    assert rows[0][:2] == ["controller", "t"] and "u" in rows[0]
    assert len(rows) == 1 + 101
    assert float(rows[1][rows[0].index("t")]) == 0.0


def test_simulate_bad_out_extension(short, tmp_path):
    r = invoke("simulate", short, "--out", tmp_path / "run.txt")
    assert r.exit_code == 2
    assert_no_traceback(r)


def test_invalid_scenario_lines(bad):
    r = invoke("compare", bad)
    assert r.exit_code == 2
    assert_no_traceback(r)
    lines = stderr_of(r).strip().splitlines()
    assert len(lines) == 2
    assert lines[0].startswith("bad.yaml:3: plant.cart_mass: ")
    assert lines[1].startswith("bad.yaml:4: plant.link1_length: ")
    assert r.stdout == ""


def test_invalid_scenario_json(bad):
    r = invoke("compare", bad, "--json")
    assert r.exit_code == 2
    assert_no_traceback(r)
    doc = strict_json(r.stdout)
    assert doc["dipctl_version"] == dipctl.__version__
    assert doc["error"]["code"] == 2
    msg = doc["error"]["message"].splitlines()
    assert msg[0].startswith("bad.yaml:3: plant.cart_mass: ")
    assert msg[1].startswith("bad.yaml:4: plant.link1_length: ")


def test_invalid_scenario_long_path_is_one_line_per_problem(tmp_path, monkeypatch):
    """Regression: rich used to wrap error lines at the terminal width (80 when piped)."""
    monkeypatch.setenv("COLUMNS", "80")
    path = tmp_path / ("a-rather-long-scenario-file-name-" * 2 + ".yaml")
    path.write_text("name: bad\nplant:\n  cart_mass: -0.4\n")
    r = invoke("validate", path)
    assert r.exit_code == 2
    lines = stderr_of(r).strip().splitlines()
    assert lines == [f"{path}:3: plant.cart_mass: must be greater than 0, got -0.4"]


def test_missing_file(tmp_path):
    r = invoke("compare", tmp_path / "nope.yaml")
    assert r.exit_code == 2
    assert_no_traceback(r)
    assert "nope.yaml" in stderr_of(r)
    r = invoke("validate", tmp_path / "nope.yaml", "--json")
    assert r.exit_code == 2
    assert strict_json(r.stdout)["error"]["code"] == 2


def test_unknown_controller(short):
    r = invoke("simulate", short, "--controller", "pid")
    assert r.exit_code == 2
    assert_no_traceback(r)
    assert "pid" in stderr_of(r)
    r = invoke("simulate", short, "--controller", "pid", "--json")
    assert r.exit_code == 2
    assert strict_json(r.stdout)["error"]["code"] == 2


def test_unknown_controller_in_scenario(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "pid.yaml").write_text("name: pid\ncontrollers: [lqr, pid]\n")
    r = invoke("compare", "pid.yaml")
    assert r.exit_code == 2
    assert_no_traceback(r)
    lines = stderr_of(r).strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pid.yaml:2: controllers")


def test_validate(short, bad):
    r = invoke("validate", short.resolve())
    assert r.exit_code == 0, r.output
    r = invoke("validate", short.resolve(), "--json")
    assert strict_json(r.stdout)["valid"] is True
    r = invoke("validate", bad)
    assert r.exit_code == 2
    assert_no_traceback(r)


def test_schema():
    r = invoke("schema")
    assert r.exit_code == 0
    doc = strict_json(r.stdout)
    assert "properties" in doc
    assert {"plant", "mpc", "simulation", "controllers"} <= set(doc["properties"])


# -- explicit MPC ---------------------------------------------------------------------------
BUILD_KEYS = {"scenario", "regions", "box", "tolerance", "constraints", "lps", "build_seconds",
              "cache_hit", "cache_file", "lqr_gain"}


def test_build_regions_reports_the_coverage_target_and_its_confirmation(tmp_path):
    path = tmp_path / "target.yaml"
    path.write_text("name: target\nregions: {coverage: 0.999}\n")
    r = invoke("build-regions", path, "--cache-dir", tmp_path / "cache", "--json")
    assert r.exit_code == 0, r.output
    d = strict_json(r.stdout)
    assert d["coverage_target"] == 0.999 and d["coverage_met"] is True
    assert d["coverage_confirmed"] is True and d["coverage_estimate_samples"] >= 10_000
    assert 0.999 <= d["coverage_lower"] <= d["coverage_estimate"] <= 1.0
    table = invoke("build-regions", path, "--cache-dir", tmp_path / "cache")
    assert table.exit_code == 0, table.output
    assert "99.9 %: met" in table.stdout and "frozen-partition" in table.stdout
    info = invoke("cache", "info", d["key"], "--cache-dir", tmp_path / "cache", "--json")
    assert info.exit_code == 0, info.output
    i = strict_json(info.stdout)
    assert (i["coverage_target"], i["coverage_lower"], i["coverage_met"]) == (
        0.999, d["coverage_lower"], True)


def test_build_regions_then_cache_hit_then_verify(tmp_path):
    cache = tmp_path / "cache"
    r1 = invoke("build-regions", "paper-case1", "--cache-dir", cache, "--json")
    assert r1.exit_code == 0, r1.output
    d1 = strict_json(r1.stdout)
    assert BUILD_KEYS <= set(d1)
    assert d1["scenario"] == "paper-case1"
    assert d1["regions"] >= 15
    assert d1["cache_hit"] is False
    assert d1["constraints"] == 6 and d1["lps"] > 0 and d1["build_seconds"] > 0
    assert len(d1["lqr_gain"]) == 6
    np.testing.assert_allclose(d1["lqr_gain"],
                               dipctl.lqr_gain(dipctl.load_scenario("paper-case1"))[0])
    assert len(d1["box"]["lower"]) == 6 and len(d1["box"]["upper"]) == 6
    assert (cache / d1["cache_file"].split("/")[-1]).is_file()

    r2 = invoke("build-regions", "paper-case1", "--cache-dir", cache, "--json")
    assert r2.exit_code == 0, r2.output
    d2 = strict_json(r2.stdout)
    assert d2["cache_hit"] is True
    assert d2["build_seconds"] == d1["build_seconds"]
    assert d2["load_seconds"] is not None and d2["load_seconds"] >= 0
    assert d2["cache_file"] == d1["cache_file"] and d2["regions"] == d1["regions"]

    r3 = invoke("verify", "paper-case1", "--cache-dir", cache, "--samples", 300, "--json")
    assert r3.exit_code == 0, r3.output
    d3 = strict_json(r3.stdout)
    assert d3["ok"] is True
    assert d3["max_du"] < 1e-6
    assert d3["states"] >= 300

    # the cache commands
    r = invoke("cache", "list", "--cache-dir", cache, "--json")
    assert r.exit_code == 0, r.output
    entries = strict_json(r.stdout)["entries"]
    assert len(entries) == 1 and entries[0]["ok"] is True
    key = entries[0]["key"]
    assert d1["cache_file"].endswith(f"{key}.h5")
    r = invoke("cache", "info", key, "--cache-dir", cache, "--json")
    assert r.exit_code == 0, r.output
    info = strict_json(r.stdout)
    assert info["key"] == key and info["regions"] == d1["regions"]
    assert info["provenance"]["scenario"] == "paper-case1"
    r = invoke("cache", "info", "0" * 32, "--cache-dir", cache, "--json")
    assert r.exit_code == 2 and strict_json(r.stdout)["error"]["code"] == 2
    r = invoke("cache", "clear", "--cache-dir", cache, "--json")
    assert r.exit_code == 0, r.output
    assert strict_json(r.stdout)["removed_files"] == 1
    assert list(cache.glob("*.h5")) == []
    r = invoke("cache", "list", "--cache-dir", cache, "--json")
    assert strict_json(r.stdout)["entries"] == []


def test_compare_with_empc(tmp_path, monkeypatch):
    monkeypatch.setenv("DIPCTL_CACHE_DIR", str(tmp_path / "cache"))
    path = tmp_path / "three.yaml"
    path.write_text(scenario_text({"name": "three", "simulation.duration": 0.5,
                                   "controllers": ["lqr", "mpc", "empc"]}))
    r = invoke("compare", path, "--json")
    assert r.exit_code == 0, r.output
    doc = strict_json(r.stdout)
    assert set(doc["controllers"]) == {"lqr", "mpc", "empc"}
    empc = doc["controllers"]["empc"]["metrics"]
    assert empc["outside_partition_steps"] == 0
    assert set(METRIC_KEYS) <= set(empc)
    mpc = doc["controllers"]["mpc"]["metrics"]
    # same QP, same plant: the explicit and online MPC give the same closed loop
    assert empc["cart_peak_m"] == pytest.approx(mpc["cart_peak_m"], abs=1e-6)
    assert list((tmp_path / "cache").glob("*.h5"))


def test_build_regions_limit(tmp_path, monkeypatch):
    monkeypatch.setenv("COLUMNS", "80")  # the message is longer than a line: it must not wrap
    r = invoke("build-regions", "paper-case1", "--cache-dir", tmp_path, "--max-regions", 2)
    assert r.exit_code == 1
    assert_no_traceback(r)
    err = stderr_of(r).strip().splitlines()
    assert len(err) == 1 and "max_regions" in err[0]
    assert list(tmp_path.glob("*.h5")) == []  # nothing cached
    r = invoke("build-regions", "paper-case1", "--cache-dir", tmp_path, "--max-regions", 2,
               "--json")
    assert r.exit_code == 1
    doc = strict_json(r.stdout)
    assert doc["error"]["code"] == 1 and len(doc["error"]["message"].splitlines()) == 1


def test_long_error_message_stays_one_line(short, monkeypatch):
    import dipctl.simulation

    monkeypatch.setenv("COLUMNS", "80")
    message = "a failure whose message is longer than a terminal line " * 3

    def boom(*args, **kwargs):
        raise RuntimeError(message)

    monkeypatch.setattr(dipctl.simulation, "simulate", boom)
    r = invoke("compare", short)
    assert r.exit_code == 1
    assert stderr_of(r).strip().splitlines() == [f"error: RuntimeError: {message}".strip()]


# -- unexpected failures ---------------------------------------------------------------------
def test_unexpected_exception_one_line_and_debug(short, monkeypatch):
    import dipctl.simulation

    def boom(*args, **kwargs):
        raise RuntimeError("boom\nsecond line")

    monkeypatch.setattr(dipctl.simulation, "simulate", boom)
    r = invoke("compare", short)
    assert r.exit_code == 1
    assert_no_traceback(r)
    assert stderr_of(r).strip().splitlines() == ["error: RuntimeError: boom"]
    r = invoke("compare", short, "--json")
    assert r.exit_code == 1
    doc = strict_json(r.stdout)
    assert doc["error"] == {"code": 1, "message": "error: RuntimeError: boom"}
    r = invoke("--debug", "compare", short)
    assert r.exit_code == 1
    assert "Traceback" in stderr_of(r)
    assert "boom" in stderr_of(r)


# -- house keeping: completion, help, usage errors, output paths, progress, C export ---------
def test_shell_completion_is_on_and_flags_show_no_bool_type():
    r = invoke("--help")
    assert r.exit_code == 0
    assert "--install-completion" in r.stdout and "--show-completion" in r.stdout
    for command in ("compare", "build-regions", "export-c", "sweep", "cache", "verify"):
        args = ["cache", "list", "--help"] if command == "cache" else [command, "--help"]
        r = invoke(*args)
        assert r.exit_code == 0, r.output
        assert "<bool>" not in r.stdout, command
    assert "<path>" in invoke("compare", "--help").stdout  # options with a value keep theirs


@pytest.mark.parametrize("args", [["compare", "--json", "--frobnicate"],
                                  ["sweep", "--samples", "many", "--json"],
                                  ["cache", "list", "--json", "--bogus"],
                                  ["frobnicate", "--json"]])
def test_usage_errors_with_json_print_one_json_error(args):
    r = invoke(*args)
    assert r.exit_code == 2
    doc = strict_json(r.stdout)
    assert set(doc) == {"dipctl_version", "error"}
    assert doc["error"]["code"] == 2 and "-h for help" in doc["error"]["message"]
    assert stderr_of(r) == ""


def test_usage_error_without_json_is_clicks():
    r = invoke("compare", "--frobnicate")
    assert r.exit_code == 2
    assert "No such option: --frobnicate" in stderr_of(r) and r.stdout == ""


def test_out_in_a_missing_folder_is_an_input_error_naming_it(short, tmp_path):
    missing = tmp_path / "missing" / "dir"
    for command in ("simulate", "compare"):
        r = invoke(command, short, "--out", missing / "x.h5")
        assert r.exit_code == 2, r.output
        assert stderr_of(r).strip() == (f"--out: {missing / 'x.h5'}: folder {missing} does not "
                                        "exist")
        r = invoke(command, short, "--out", missing / "x.h5", "--json")
        assert r.exit_code == 2 and str(missing) in strict_json(r.stdout)["error"]["message"]
    r = invoke("simulate", short, "--out", tmp_path)
    assert r.exit_code == 2 and "is a directory" in stderr_of(r)


def test_sweep_draws_no_bar_when_stderr_is_not_a_terminal(short):
    r = invoke("sweep", short, "--samples", 2, "--controllers", "lqr")
    assert r.exit_code == 0, r.output
    assert stderr_of(r) == ""
    assert "trajectories" in r.stdout


def test_export_c_prints_a_compile_line_that_works(tmp_path, monkeypatch):
    import shlex
    import shutil
    import subprocess

    monkeypatch.chdir(tmp_path)
    r = invoke("export-c", "paper-case1", "--out", "law/", "--cache-dir", tmp_path / "cache")
    assert r.exit_code == 0, r.output
    lines = [line.strip() for line in r.stdout.splitlines()]
    compile_line = next(line for line in lines if line.startswith("compile:"))
    run_line = next(line for line in lines if line.startswith("run:"))
    argv = shlex.split(compile_line.removeprefix("compile:"))
    assert argv[argv.index("-o") + 1] == "law/dipctl_paper_case1_test"  # not the folder "law"
    assert "states.txt" not in r.stdout and "one state per line on stdin" in r.stdout
    assert "cart, theta1, theta2, cart_velocity, theta1_rate, theta2_rate" in r.stdout
    if shutil.which("cc") is None:
        pytest.skip("no cc on PATH")
    subprocess.run(argv, check=True, capture_output=True)
    out = subprocess.run(run_line.removeprefix("run:"), shell=True, check=True,
                         capture_output=True, text=True).stdout.split()
    assert len(out) == 2 and int(out[0]) >= 0 and abs(float(out[1])) < 12


def _ctrl_c_default():
    """In the Ctrl-C tests' subprocesses, before exec: SIGINT back to its default. An ignored
    signal stays ignored across exec, and Python leaves an ignored SIGINT ignored, so a test
    run started in the background of a non-interactive shell (``make test &``: the shell
    ignores SIGINT in it) would send a signal nobody hears."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_interrupt_with_json_leaves_one_document_and_no_worker_tracebacks(tmp_path):
    """Ctrl-C reaches the whole process group: only the main process reports it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    # The shipped both-constraints-case1: its walk starts the worker pool within about a
    # second and runs ~8 s more, so the signal lands in the middle of it. (The 20-step cart
    # bound of 831 regions, used before, ends ~1.4 s after its workers start, little more
    # than the 0.5 s this test waits.)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen([sys.executable, "-m", "dipctl", "build-regions",
                             "both-constraints-case1", "--cache-dir", str(tmp_path / "cache"),
                             "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, start_new_session=True, preexec_fn=_ctrl_c_default)
    children = f"/proc/{proc.pid}/task/{proc.pid}/children"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            with open(children) as f:
                if f.read().split():
                    break
        except OSError:
            break
        time.sleep(0.05)
    if proc.poll() is not None:
        pytest.skip("the build finished before its workers started")
    time.sleep(0.5)  # the workers are busy
    sent = time.monotonic()
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert time.monotonic() - sent < 2.0
    assert proc.returncode == 1, err
    assert strict_json(out)["error"] == {"code": 1, "message": "interrupted"}
    assert "Traceback" not in err and "ForkPoolWorker" not in err, err
    # No partial entry: nothing but (at most) the lock file of the interrupted build.
    left = [p.name for p in (tmp_path / "cache").rglob("*") if p.is_file()]
    assert all(name.endswith(".lock") for name in left), left


def test_sigint_during_a_long_sweep_ends_within_two_seconds(tmp_path):
    """Ctrl-C in the middle of a sweep's batched integration: exit 1, one JSON error document,
    within 2 s, nothing written."""
    import os
    import signal
    import subprocess
    import sys
    import time

    # (PYTHONFAULTHANDLER: should it not end, SIGABRT makes it print every thread's stack)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path), "PYTHONFAULTHANDLER": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "dipctl", "sweep", "--samples", "100000",
                             "--controllers", "lqr", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, start_new_session=True, cwd=tmp_path,
                            preexec_fn=_ctrl_c_default)
    time.sleep(5)  # imports, set-up, then well inside the 100,000 trajectories
    if proc.poll() is not None:
        pytest.skip("the sweep finished before the signal")
    sent = time.monotonic()
    os.killpg(proc.pid, signal.SIGINT)
    try:
        out, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGABRT)
        out, err = proc.communicate(timeout=30)
        pytest.fail(f"the sweep did not end within 30 s of SIGINT; its stacks:\n{err[:6000]}")
    assert time.monotonic() - sent < 2.0
    assert proc.returncode == 1, err
    assert strict_json(out)["error"] == {"code": 1, "message": "interrupted"}
    assert "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_build_regions_reports_the_mirror_images(tmp_path):
    # paper-case1 is centrally symmetric (|u| <= 12, a box centred on the upright): about half
    # its active sets are decided as mirror images; cart-push (a constant disturbance) has none.
    r = invoke("build-regions", "paper-case1", "--cache-dir", tmp_path, "--json")
    assert r.exit_code == 0, r.output
    doc = strict_json(r.stdout)
    assert 0 < doc["mirrored"] <= doc["candidates"] / 2
    r = invoke("build-regions", "paper-case1", "--cache-dir", tmp_path)
    assert r.exit_code == 0, r.output
    assert f"{doc['mirrored']} of {doc['candidates']} active sets, no solve" in r.stdout
