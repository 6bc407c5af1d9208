"""The Dask executor (dipctl.executor) against the local one, on real worker processes on
127.0.0.1: a LocalCluster of two workers (sweep, compare, region build, a worker's exception),
and a scheduler and two workers started by hand as separate processes, one of them killed in
the middle of a sweep. Every cluster is closed by the test (or fixture) that starts it.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from cases import assert_same_partition
from typer.testing import CliRunner

pytest.importorskip("distributed")  # in the dev extra: CI runs these

import dipctl  # noqa: E402
from dipctl import executor as dx  # noqa: E402
from dipctl.cli import app  # noqa: E402
from dipctl.compare import compare_document, junit_xml, run_compare  # noqa: E402
from dipctl.metrics import TIMING_METRICS  # noqa: E402
from dipctl.scenario import load_scenario  # noqa: E402
from dipctl.sweep import SWEEP_METRICS, sweep  # noqa: E402

ROOT = Path(dipctl.__file__).resolve().parent.parent
#: Small ranges, short runs: the tests are about where the work runs, not about its size.
RANGES = {"cart": (-0.3, 0.3), "theta1_deg": (-10, 10), "theta2_deg": (-10, 10)}
SWEEP = dict(samples=40, seed=3, param_spread=5.0, param_sets=1, duration=0.5, ranges=RANGES)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def session():
    notes = []
    with dx.dask_session(dx.DaskExecutor(workers=2), on_start=notes.append) as s:
        assert s.cluster is not None and len(s.client.nthreads()) == 2
        assert s.cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        assert len(notes) == 1 and "2 local workers" in notes[0]
        yield s
    assert s.client.status == "closed"


def _same_metrics(a, b, controllers):
    for name in controllers:
        for key in SWEEP_METRICS:
            x, y = a.metrics[name][key], b.metrics[name][key]
            assert x.dtype == y.dtype and x.shape == y.shape, (name, key)
            assert np.array_equal(x, y, equal_nan=True), (name, key)  # to the bit


def _worker_token():
    from dipctl import sweep as module

    return module._WORKER_CONTROLLERS[0]


def test_sweep_on_two_workers_equals_local(session, cache_dir):
    sc = load_scenario("paper-case1")
    local = sweep(sc, ("lqr", "empc"), cache_dir=cache_dir, **SWEEP)
    ticks = []
    # chunks of 15 states: three per parameter set, the last one short
    remote = sweep(sc, ("lqr", "empc"), cache_dir=cache_dir, executor=session, chunk_size=15,
                   progress=lambda done, total: ticks.append((done, total)), **SWEEP)
    _same_metrics(local, remote, ("lqr", "empc"))
    strip = [local.to_dict(), remote.to_dict()]
    for doc in strip:
        for row in doc["controllers"].values():
            row.pop("seconds")
    assert json.dumps(strip[0], sort_keys=True) == json.dumps(strip[1], sort_keys=True)  # NaN
    # the chunks ran on both worker processes (each set its controllers up for this sweep)
    tokens = session.client.run(_worker_token)
    assert len(tokens) == 2 and all(tokens.values()) and len(set(tokens.values())) == 1
    assert ticks[-1][0] == ticks[-1][1]  # the bar reached its end, from the futures


def _three_scenarios(folder: Path) -> list[str]:
    paths = []
    for i, (cart, th1) in enumerate([(0.02, 5), (-0.05, 3), (0.1, -4)]):
        p = folder / f"dask-{i}.yaml"
        p.write_text(f"name: dask-{i}\nsimulation: {{duration: 1.0, initial_state: "
                     f"{{cart: {cart}, theta1_deg: {th1}}}}}\ncontrollers: [lqr, empc]\n"
                     "expectations:\n  - lqr.cart_limit_held == true\n"
                     "  - empc.cart_peak_m <= 0.05\n", encoding="utf-8")
        paths.append(str(p))
    return paths


def _untimed(doc):
    """A document without the measured times (which no two runs share)."""
    if isinstance(doc, dict):
        return {k: _untimed(v) for k, v in doc.items() if k not in TIMING_METRICS}
    if isinstance(doc, list):
        return [_untimed(v) for v in doc]
    return doc


def test_three_scenario_compare_equals_local(session, cache_dir, tmp_path):
    paths = _three_scenarios(tmp_path)
    local = run_compare(paths, cache_dir=cache_dir)
    done = []
    remote = run_compare(paths, cache_dir=cache_dir, executor=session,
                         task_progress=lambda d, t: done.append((d, t)))
    assert [o.scenario.name for o in remote.outcomes] == ["dask-0", "dask-1", "dask-2"]
    assert sorted(done) == [(1, 3), (2, 3), (3, 3)]
    assert not local.ok and remote.failed == local.failed > 0  # a failure to render, too
    doc_l, doc_r = (_untimed(compare_document(c)) for c in (local, remote))
    assert json.dumps(doc_l, sort_keys=True) == json.dumps(doc_r, sort_keys=True)
    untime = re.compile(r' time="[^"]*"')
    assert untime.sub("", junit_xml(local.outcomes)) == untime.sub("", junit_xml(remote.outcomes))
    for a, b in zip(local.outcomes, remote.outcomes, strict=True):
        for name in ("lqr", "empc"):
            assert np.array_equal(a.results[name].x, b.results[name].x)


def test_region_build_on_two_workers_equals_local(session, monkeypatch):
    """The study's case 1 (19 regions): its rounds are below the pool's batch size, so the
    threshold is lowered to send every round to the workers."""
    from dipctl.design import mpc_problem
    from dipctl.mpqp import solve_mpqp
    from dipctl.mpqp.pool import _Pool

    p = mpc_problem(load_scenario("paper-case1"))
    args = (p.H, p.F, p.G, p.W, p.S, p.lower, p.upper, p.c)
    local = solve_mpqp(*args, workers=1)
    monkeypatch.setattr(_Pool, "MIN_BATCH", 1)
    remote = solve_mpqp(*args, executor=session)
    assert remote.stats["workers"] == 2 and local.stats["workers"] == 1
    # the regions, laws and active sets (the statistics: below, without times)
    assert assert_same_partition(local, remote) >= 5
    for key in ("lps", "qps", "candidates", "facet_steps", "repairs"):
        assert local.stats[key] == remote.stats[key], key


def test_coverage_refinement_on_two_workers_equals_local(session, monkeypatch):
    """A coverage target's refinement (its sample batches, seeds, the step from each seeded
    sliver and the confirmations) sent to the workers gives the local partition: two slivers
    side by side below tol (z*(θ) = max(0, θ, 2θ - w, 3θ - 3w), w = 1e-3)."""
    from dipctl.mpqp import solve_mpqp
    from dipctl.mpqp.pool import _Pool

    w = 1e-3
    args = (np.array([[1.0]]), np.zeros((1, 1)), -np.ones((3, 1)), np.array([0.0, w, 3 * w]),
            np.array([[-1.0], [-2.0], [-3.0]]), np.array([-1.0]), np.array([1.0]))
    local = solve_mpqp(*args, tol=1e-3, workers=1, coverage=0.999)
    monkeypatch.setattr(_Pool, "MIN_BATCH", 1)
    remote = solve_mpqp(*args, tol=1e-3, coverage=0.999, executor=session)
    assert local.n_regions == remote.n_regions == 4
    assert local.stats["coverage_met"] and remote.stats["coverage_met"]
    assert_same_partition(local, remote)
    for key in ("refine_added", "refine_samples", "refine_confirmations", "coverage_estimate"):
        assert local.stats[key] == remote.stats[key], key


def _break_sweeps():
    from dipctl import sweep as module

    def broken(*args, **kwargs):
        raise FloatingPointError("injected")

    module._saved_run_batch = module._run_batch
    module._run_batch = broken


def _mend_sweeps():
    from dipctl import sweep as module

    module._run_batch = module._saved_run_batch


def test_worker_exception_is_one_line_naming_scenario_and_states(session):
    session.client.run(_break_sweeps)
    try:
        with pytest.raises(dx.TaskFailed) as info:
            sweep(load_scenario("paper-case1"), ("lqr",), executor=session, chunk_size=10,
                  **SWEEP)
        address = session.cluster.scheduler_address
        result = CliRunner().invoke(app, ["sweep", "paper-case1", "--samples", "20",
                                          "--controllers", "lqr", "--executor", "dask",
                                          "--scheduler", address])
    finally:
        session.client.run(_mend_sweeps)
    text = str(info.value)
    assert "\n" not in text and "paper-case1" in text and "initial states" in text
    assert "FloatingPointError: injected" in text
    assert result.exit_code == 1
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "paper-case1" in lines[0] and "injected" in lines[0], lines


def test_unreachable_scheduler_is_exit_1_within_the_timeout(monkeypatch):
    monkeypatch.setattr(dx, "CONNECT_TIMEOUT", 2.0)
    start = time.monotonic()
    result = CliRunner().invoke(app, ["sweep", "--samples", "5", "--controllers", "lqr",
                                      "--executor", "dask", "--scheduler", "tcp://127.0.0.1:9"])
    elapsed = time.monotonic() - start
    assert result.exit_code == 1
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "tcp://127.0.0.1:9" in lines[0] and "2 s" in lines[0], lines
    assert elapsed < 2.0 + 8.0  # the timeout, and the scenario's loading around it


def test_executor_options_are_checked():
    with pytest.raises(dx.InputError, match="--scheduler"):
        dx.executor_from_options("dask", scheduler="127.0.0.1:8786")
    with pytest.raises(dx.InputError, match="only with --executor dask"):
        dx.executor_from_options("local", workers=2)
    with pytest.raises(dx.InputError, match="local or dask"):
        dx.executor_from_options("ray")
    assert dx.executor_from_options("local") is None


# --------------------------------------------------------------------------------------------
# A cluster started by hand: `dask scheduler` and two `dask worker` processes


def _env():
    # (this folder too: the test hands the scheduler a function of this module)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests")]),
               **dx.WORKER_ENV)
    env.pop("DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES", None)
    return env


def _dask(*args):
    return [sys.executable, "-c", "import sys; from dask.__main__ import main; "
            "sys.argv[0] = 'dask'; sys.exit(main())", *args]


def _wait_for(predicate, timeout, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def hand_cluster(tmp_path):
    """A scheduler and two workers (no nanny: a killed worker stays dead) on 127.0.0.1."""
    file = tmp_path / "scheduler.json"
    procs = []
    try:
        procs.append(subprocess.Popen(
            _dask("scheduler", "--host", "127.0.0.1", "--port", "0", "--dashboard-address",
                  "127.0.0.1:0", "--scheduler-file", str(file)), env=_env(),
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        _wait_for(file.exists, 60, "the scheduler")
        address = _wait_for(lambda: json.loads(file.read_text() or "{}").get("address"), 10,
                            "the scheduler's address")
        for _ in range(2):
            procs.append(subprocess.Popen(
                _dask("worker", address, "--host", "127.0.0.1", "--nthreads", "1",
                      "--no-nanny", "--no-dashboard"), env=_env(),
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        yield address, procs
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _processing(dask_scheduler=None):
    return {w.address: (w.pid, len(w.processing)) for w in dask_scheduler.workers.values()}


def test_cli_against_a_hand_started_cluster_survives_a_killed_worker(hand_cluster, cache_dir):
    from distributed import Client

    address, procs = hand_cluster
    args = ["sweep", "paper-case1", "--samples", "40", "--controllers", "lqr",
            "--param-spread", "5", "--seed", "7", "--json"]
    with Client(address, timeout=30, set_as_default=False) as watch:
        watch.wait_for_workers(2, timeout=60)
        run = subprocess.Popen([sys.executable, "-m", "dipctl", *args, "--executor", "dask",
                                "--scheduler", address], env=_env(), cwd=cache_dir,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            # Kill the first worker while it computes a chunk of the sweep.
            victim = procs[1].pid
            _wait_for(lambda: any(pid == victim and n > 0 for pid, n in
                                  watch.run_on_scheduler(_processing).values()), 60,
                      "a chunk on the worker")
            assert run.poll() is None  # mid-sweep
            os.kill(victim, signal.SIGKILL)
            out, err = run.communicate(timeout=120)
        finally:
            if run.poll() is None:
                run.kill()
                run.wait()
        assert procs[1].wait(timeout=10) == -signal.SIGKILL
        assert len(watch.run_on_scheduler(_processing)) == 1
    assert run.returncode == 0, err or out  # (with --json an error is a JSON document)
    remote = json.loads(out)
    result = CliRunner().invoke(app, args)  # the local executor, in this process
    assert result.exit_code == 0, result.output
    local = json.loads(result.output)
    for doc in (local, remote):
        for row in doc["controllers"].values():
            row.pop("seconds")
    assert json.dumps(remote, sort_keys=True) == json.dumps(local, sort_keys=True)
    assert remote["trajectories_per_controller"] == 40 * 9
