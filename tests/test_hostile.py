"""Hostile input: values that validate once accepted and then crashed, and random mutations.

Every scenario below must be refused by ``validate``, ``simulate`` and ``build-regions`` alike:
exit code 2, one line per problem (``FILE:LINE: field: reason``, naming the file and the field),
no traceback, and the cache folder untouched (not even created). The property-based tests
mutate valid scenarios and cache files at random and hold the same promises.
"""

import os
import re
import shutil
import warnings

import numpy as np
import pytest
import yaml
from cases import scenario_data, scenario_text
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from dipctl import cache, cache_check
from dipctl.cache import CacheCorrupt
from dipctl.cli import app
from dipctl.design import mpc_problem
from dipctl.explicit import build_partition
from dipctl.qp import qp_solver
from dipctl.scenario import ScenarioError, load_scenario, parse_scenario
from dipctl.simulation import simulate

BIG_INT = 10**38

# name: (YAML lines after `name: t`, [fields named, one line each])
HOSTILE = {
    "cart mass 1e308": ("plant: {cart_mass: 1.0e308}", ["plant.cart_mass"]),
    "link length 1e-300": ("plant: {link1_length: 1.0e-300}", ["plant.link1_length"]),
    "horizon 100000": ("mpc: {horizon: 100000}", ["mpc.horizon"]),
    "horizon 1e38": ("mpc: {horizon: 1.0e38}", ["mpc.horizon"]),
    "horizon 10**38": (f"mpc: {{horizon: {BIG_INT}}}", ["mpc.horizon"]),
    "horizon and control horizon 3000": ("mpc: {horizon: 3000, control_horizon: 3000}",
                                         ["mpc.horizon", "mpc.control_horizon"]),
    "hold tail too long to condition": ("mpc: {horizon: 300}", ["mpc.horizon"]),
    "too many QP rows": ("mpc: {horizon: 2000, tail: lqr, cart_bounds: [-0.5, 0.5]}",
                         ["mpc.cart_bound_steps"]),
    "QP too large": ("mpc: {horizon: 500, tail: lqr, control_horizon: 50, "
                     "cart_bounds: [-0.5, 0.5], cart_bound_steps: 300}",
                     ["mpc.cart_bound_steps"]),
    "sample time 1e-300": ("sample_time: 1.0e-300", ["sample_time"]),
    "sample time 1e308": ("sample_time: 1.0e308", ["sample_time"]),
    "sample time too coarse": ("sample_time: 0.5", ["sample_time"]),
    "duration 1e9": ("simulation: {duration: 1.0e9}", ["simulation.duration"]),
    "substeps 1e9": ("simulation: {substeps: 1000000000}", ["simulation.substeps"]),
    "RK4 steps": ("simulation: {substeps: 1000, duration: 100}", ["simulation.substeps"]),
    "input bounds 1e308": ("mpc: {input_bounds: [-1.0e308, 1.0e308]}",
                           ["mpc.input_bounds.0", "mpc.input_bounds.1"]),
    "cart bounds 1e300": ("mpc: {cart_bounds: [-1.0e300, 1]}", ["mpc.cart_bounds.0"]),
    "box 1e308": ("regions: {box: {cart: 1.0e308}}", ["regions.box.cart"]),
    "initial state 1e308": ("simulation: {initial_state: {theta1_rate: 1.0e308}}",
                            ["simulation.initial_state.theta1_rate"]),
    "initial rate 1000 rad/s": ("simulation: {initial_state: {theta1_rate: 1000}}",
                                ["simulation.initial_state.theta1_rate"]),
    "disturbance rate": ("simulation: {disturbances: [{time: 1, set: {theta2_rate_deg: 1.0e5}}]}",
                         ["simulation.disturbances.0.set.theta2_rate_deg"]),
    "1e6 N on a 1 g rig": ("mpc: {input_bounds: [-1000000, 1000000]}\n"
                           "plant: {cart_mass: 0.001, link1_mass: 0.001, link2_mass: 0.001}",
                           ["mpc.input_bounds"]),
    "Q 1e300": ("weights: {Q: [1.0e300, 1, 1, 0, 0, 0], R: 1}", ["weights.Q"]),
    "R 1e-300": ("weights: {Q: [1, 1, 1, 0, 0, 0], R: 1.0e-300}", ["weights.R"]),
    "state max 1e-300": ("weights: {bryson: {state_max: {cart: 1.0e-300}}}",
                         ["weights.bryson.state_max.cart"]),
    "tolerance 1": ("regions: {tolerance: 1}", ["regions.tolerance"]),
    "max regions 1e12": ("regions: {max_regions: 1000000000000}", ["regions.max_regions"]),
    "nested 100000 deep": ("foo: " + "[" * 100_000 + "]" * 100_000, ["yaml"]),
    "nested mappings": ("foo: " + "{a: " * 40 + "1" + "}" * 40, ["foo.a.a...."]),
    "alias bomb": ("a: &a [x, x, x, x, x, x, x, x, x, x]\n"
                   + "".join(f"{c}: &{c} [{', '.join([f'*{p}'] * 10)}]\n"
                             for p, c in zip("abcdefgh", "bcdefghi", strict=True))
                   + "controllers: *i", ["a"]),
}


def _snapshot(folder):
    if not folder.exists():
        return None
    return sorted((p.name, p.stat().st_size) for p in folder.iterdir())


def _lines(text):
    return [line for line in text.splitlines() if line.strip()]


@pytest.mark.parametrize("case", list(HOSTILE))
@pytest.mark.parametrize("command", [["validate"], ["simulate", "-c", "empc"],
                                     ["build-regions"]])
def test_hostile_scenario_is_refused_in_one_line_per_field(tmp_path, case, command):
    body, fields = HOSTILE[case]
    path = tmp_path / "hostile.yaml"
    path.write_text(f"name: t\n{body}\n")
    folder = tmp_path / "cache"
    args = [*command, str(path)] + ([] if command == ["validate"] else ["--cache-dir",
                                                                        str(folder)])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy/scipy warning may reach the terminal
        r = CliRunner().invoke(app, args)
    assert r.exit_code == 2, (case, r.output)
    lines = _lines(r.stderr)
    assert r.stdout == "" and "Traceback" not in r.output
    fields_named = []
    for line in lines:
        m = re.fullmatch(rf"{re.escape(str(path))}:(\d+): (\S+): (.+)", line)
        assert m and int(m[1]) >= 1, line
        fields_named.append(m[2])
    # Other problems may be reported too (an unknown key next to a deep one), never fewer.
    assert all(f in fields_named for f in fields), (fields, lines)
    assert len(lines) == len(fields) or case == "alias bomb"
    assert _snapshot(folder) is None  # the cache is not even created


def test_alias_bomb_is_refused_quickly():
    # 10**9 strings if expanded: pydantic refuses the first item of each list, never expands.
    body, _ = HOSTILE["alias bomb"]
    with pytest.raises(ScenarioError):
        parse_scenario(f"name: t\n{body}\n", "bomb.yaml")


def test_a_value_at_each_limit_is_accepted_and_computable():
    # The corners of the limits build the problem and solve the QP without a warning.
    corners = [
        {"plant.cart_mass": 1e-3, "plant.link1_mass": 1e3, "plant.link2_mass": 1e3,
         "mpc.tail": "lqr"},
        {"plant.link1_length": 1e2, "plant.link2_length": 1e-2, "mpc.tail": "lqr"},
        {"plant.gravity": 100.0, "sample_time": 1e-5, "mpc.tail": "lqr",
         "simulation.duration": 1e-3},
        {"mpc.horizon": 2000, "mpc.tail": "lqr", "mpc.control_horizon": 50},
        {"mpc.horizon": 224},
    ]
    for changes in corners:
        sc = parse_scenario(scenario_text({"name": "corner", **changes}))
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            problem = mpc_problem(sc)
            sol = qp_solver(problem).solve(sc.initial_state())
        assert sol.status == "solved" and np.isfinite(sol.z).all(), changes


# --------------------------------------------------------------------------------------------
# Random mutations of a valid scenario


def _leaves(data, path=()):
    if isinstance(data, dict):
        for k, v in data.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(data, list) and data and not isinstance(data[0], dict | list):
        yield path
        for i, v in enumerate(data):
            yield from _leaves(v, (*path, i))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            yield from _leaves(v, (*path, i))
    else:
        yield path


BASE = scenario_data("cart-push")
# ... with every section #16 added, so that the mutations reach their fields too.
BASE["mpc"]["input_rate_bound"] = 2.0
BASE["simulation"]["setpoints"] = [{"time": 0.1, "cart": 0.1}]
BASE["simulation"]["disturbances"] = [*BASE["simulation"].get("disturbances", []),
                                      {"time": 0.05, "force": 5.0, "duration": 0.02},
                                      {"time": 0.1, "torque": {"theta1": 0.1}, "duration": 0.01}]
BASE["measurement"] = scenario_data("robust-push")["measurement"]
BASE["true_plant"] = {"link2_mass": 0.25}
LEAVES = list(_leaves(BASE))
SCALARS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -1, 1, 1e-300, 1e300, 1e308, -1e308, 10**12, 10**40, 3000, 0.5]),
    st.integers(min_value=-(10**20), max_value=10**20),
    st.text(max_size=8), st.booleans(), st.none(),
)
VALUES = st.one_of(SCALARS, st.lists(SCALARS, max_size=7),
                   st.dictionaries(st.sampled_from(["cart", "theta1_deg", "x"]), SCALARS,
                                   max_size=3))


def test_the_mutations_start_from_a_valid_scenario_with_every_new_section():
    """(Else every mutation would be refused, and the property tests below could not fail.)"""
    sc = parse_scenario(yaml.safe_dump(BASE, sort_keys=False), "base.yaml")
    assert sc.mpc.input_rate_bound == 2.0 and sc.simulation.setpoints
    assert sc.measurement.estimator == "kalman" and len(sc.disturbance_loads()) == 2
    assert sc.true_plant_parameters() != sc.plant_parameters()
    assert any(path[0] in ("measurement", "true_plant") for path in LEAVES)


def _set(data, path, value):
    """Set one leaf; skipped when an earlier change replaced one of its parents."""
    node = data
    try:
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    except (TypeError, KeyError, IndexError):
        pass


@settings(max_examples=120, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(LEAVES), VALUES), min_size=1, max_size=3))
def test_random_scenario_mutations_are_valid_and_computable_or_refused_by_field(changes):
    data = yaml.safe_load(yaml.safe_dump(BASE))
    for path, value in changes:
        _set(data, path, value)
    text = yaml.safe_dump(data, sort_keys=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            sc = parse_scenario(text, "mutated.yaml")
        except ScenarioError as exc:
            for line in exc.problems:
                assert re.fullmatch(r"mutated\.yaml:\d+: \S+: .+", line), line
            return
        # Accepted: then the work it asks for is computable (the cheap part of it here).
        problem = mpc_problem(sc)
        sol = qp_solver(problem).solve(problem.parameter(sc.initial_state()))
    assert sol.status in ("solved", "infeasible")


NEAR = st.one_of(st.floats(-1e4, 1e4), st.floats(-10, 10),
                 st.sampled_from([1e-3, 0.01, 100.0, 1000.0, 3.0, 1e-5, 0.2]))
NEAR_VALUES = st.one_of(NEAR, st.lists(NEAR, min_size=2, max_size=2), st.integers(1, 3000))


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(LEAVES), NEAR_VALUES), min_size=1, max_size=4))
def test_random_plausible_scenarios_simulate_or_are_refused_by_field(changes):
    # Numbers of the right kind, near and far from the study's: what validate accepts, the
    # closed loop runs (a short one: 0.2 s of LQR and online MPC) without an error or warning.
    data = yaml.safe_load(yaml.safe_dump(BASE))
    for path, value in changes:
        _set(data, path, value)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            sc = parse_scenario(yaml.safe_dump(data, sort_keys=False), "near.yaml")
        except ScenarioError as exc:
            assert all(re.fullmatch(r"near\.yaml:\d+: \S+: .+", line) for line in exc.problems)
            return
        short = sc.model_copy(update={"simulation": sc.simulation.model_copy(
            update={"duration": max(sc.sample_time, 0.2), "disturbances": ()})})
        for controller in ("lqr", "mpc"):
            run = simulate(short, controller)
            assert run.u.size == round(short.simulation.duration / short.sample_time)


# --------------------------------------------------------------------------------------------
# Random mutations of a cache file


@pytest.fixture(scope="module")
def good_file(tmp_path_factory):
    folder = tmp_path_factory.mktemp("good")
    return build_partition(load_scenario("paper-case1"), folder).path


def _mutations():
    # (a key changed twice may already be text: the numeric mutations leave it as it is)
    def scale(a, rng):
        if np.asarray(a).dtype.kind not in "biuf":
            return a
        with np.errstate(over="ignore"):
            return a * rng.choice([-1.0, 0.5, 2.0, 1e300])

    def poke(a, rng):
        try:
            a = np.array(a, dtype=float, copy=True)
        except (TypeError, ValueError):
            return a
        if a.size:
            a.flat[rng.integers(a.size)] = rng.choice([np.nan, np.inf, 1e15, -7.0])
        return a

    def reshape(a, rng):
        return np.asarray(a).ravel()[: max(0, np.size(a) - 1)]

    def retype(a, rng):
        pick = rng.integers(3)
        if pick == 2 and np.asarray(a).dtype.kind in "biuf":
            return np.asarray(a).astype(np.int8)
        return ["text", np.int64(10**15), "text"][pick]

    return {"scale": scale, "poke": poke, "reshape": reshape, "retype": retype}


MUTATIONS = _mutations()
NAMES = ["n_regions", "nz", "ntheta", "tol", "lower", "upper", "A", "b", "offsets", "law_F",
         "law_g", "active", "chebyshev_centre", "chebyshev_radius", "bbox", "H", "W",
         "problem/H", "problem/G", "problem/c", "stats.lps", "stats.build_seconds"]


@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(NAMES), st.sampled_from(sorted(MUTATIONS)),
                          st.integers(0, 2**32 - 1)), min_size=1, max_size=2))
def test_random_cache_mutations_are_rejected_in_one_line_or_harmless(good_file, tmp_path,
                                                                     changes):
    entry = cache.load_entry(good_file)
    arrays, problem = dict(entry.arrays), dict(entry.problem)
    for name, kind, seed in changes:
        group, key = (problem, name[8:]) if name.startswith("problem/") else (arrays, name)
        group[key] = MUTATIONS[kind](group[key], np.random.default_rng(seed))
    back, path = _doctored(entry, arrays, problem, tmp_path / good_file.name)
    if back is None:
        return
    # Passed: then the law is still the QP's at every centre (19 regions: all are sampled).
    part = cache_check.load_partition(path)
    assert part.n_regions == 19


def _doctored(entry, arrays, problem, path):
    """``arrays`` and ``problem`` written as ``entry``'s cache file at ``path`` (as the cache
    writes one: a temporary name, then a rename), then read back and checked with every
    warning an error: (the entry, path), or (None, path) when it was refused, which must be
    in one line naming the file."""
    tmp = path.with_name("doctor.tmp")
    cache._write(tmp, entry.key, arrays, problem, entry.provenance)
    os.replace(tmp, path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            back = cache.load_entry(path)
            cache_check.check_entry(back)
        except CacheCorrupt as exc:
            assert "\n" not in str(exc) and str(path) in str(exc)
            return None, path
    return back, path


COMPACT_NAMES = ["rows_twin", "rows_pick", "rows_raw_A", "rows_raw_b", "rows_sha256",
                 "offsets", "active"]


@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(COMPACT_NAMES), st.sampled_from(sorted(MUTATIONS)),
                          st.integers(0, 2**32 - 1)), min_size=1, max_size=2))
def test_random_mutations_of_the_stored_row_sources_are_rejected_in_one_line_or_harmless(
        good_file, tmp_path, changes):
    """The rows as the file stores them (by their sources, dipctl.mpqp.compact), doctored with
    the checksum recomputed: refused in one line, or they recompute to the engine's rows."""
    from dipctl.mpqp.compact import compact_rows

    entry = cache.load_entry(good_file)
    arrays = compact_rows(entry.arrays)
    assert "rows_twin" in arrays
    for name, kind, seed in changes:
        arrays[name] = MUTATIONS[kind](arrays[name], np.random.default_rng(seed))
    back, _ = _doctored(entry, arrays, entry.problem, tmp_path / good_file.name)
    if back is None:
        return
    for name in ("A", "b"):  # (passed: then these are the engine's rows, bit for bit)
        np.testing.assert_array_equal(back.arrays[name], entry.arrays[name])


@settings(max_examples=25, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), min_size=1, max_size=8))
def test_random_bytes_of_a_cache_file_are_caught_or_harmless(good_file, tmp_path, pokes):
    path = tmp_path / good_file.name
    shutil.copy(good_file, path)
    data = bytearray(path.read_bytes())
    for where, value in pokes:
        data[min(len(data) - 1, int(where * len(data)))] = value
    path.write_bytes(bytes(data))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            cache_check.load_partition(path)
        except CacheCorrupt as exc:
            assert "\n" not in str(exc)


# ----------------------------------------------------------------------------------------------
# Time limits that hold
# ----------------------------------------------------------------------------------------------

# A 480-row problem (20 moves, the cart bounded on all 220 steps): its walk tasks take ~60 ms
# each, so a chunk of them in a worker lasts seconds; the limit must not wait for it.
_LONG_TASKS = {"mpc.horizon": 220, "mpc.control_horizon": 20, "mpc.cart_bounds": [-0.5, 0.5],
               "regions.tolerance": 1.0e-3}


@pytest.mark.parametrize("workers", [1, 2])
def test_time_limit_holds_within_half_a_second_in_the_walk(workers):
    import time

    from dipctl.mpqp import BuildLimitError, solve_mpqp

    p = mpc_problem(parse_scenario(scenario_text(_LONG_TASKS, base="both-constraints-case1")))
    for limit in (0.5, 2.5):
        start = time.perf_counter()
        with pytest.raises(BuildLimitError, match=f"time limit of {limit:g} s"):
            solve_mpqp(p.H, p.F, p.G, p.W, p.S, p.lower, p.upper, p.c, tol=1e-3,
                       time_limit=limit, workers=workers)
        assert time.perf_counter() - start < limit + 0.5


def test_time_limit_of_a_scenario_build_counts_its_closed_loop_run(tmp_path):
    """The closed-loop run that the cover needs is part of the build's time."""
    import time

    from dipctl.mpqp import BuildLimitError

    sc = parse_scenario(scenario_text(_LONG_TASKS, base="both-constraints-case1"))
    for limit in (0.2, 3.0):  # in the closed-loop run; in the walk after it
        start = time.perf_counter()
        with pytest.raises(BuildLimitError, match=f"time limit of {limit:g} s .*closed-loop run"):
            build_partition(sc, tmp_path, time_limit=limit)
        assert time.perf_counter() - start < limit + 1.0
        assert not [p for p in tmp_path.rglob("*.h5")]


def test_a_law_returning_nan_stops_the_run_in_one_line():
    """A broken controller (NaN input) stops the run at once with the controller and time
    named, instead of filling the trajectory and the metrics with NaN."""
    from dipctl.closed_loop import run
    from dipctl.errors import Diverged

    class Broken:
        name = "broken"

        def evaluate(self, x, **context):
            return np.array([np.nan]) if x[0] > 0.2 else np.array([5.0])

    sc = load_scenario("paper-case1")
    with pytest.raises(Diverged, match=r"simulation of broken stopped at t = \S+ s: the "
                                       "controller returned a non-finite input"):
        run(sc, Broken())
