"""Tests of scenario files: the format, every rejected input, and the packaged case studies."""

import math
import textwrap

import numpy as np
import pytest

from dipctl.plant import PlantParameters
from dipctl.scenario import (
    DEFAULT_SCENARIO,
    Scenario,
    ScenarioError,
    format_problem,
    load_scenario,
    packaged_scenario_dir,
    packaged_scenarios,
    parse_scenario,
    read_yaml,
    resolve_scenario_path,
    scenario_json_schema,
)


def write(tmp_path, text, name="scenario.yaml"):
    """Write dedented YAML text to a file in tmp_path and return its path."""
    path = tmp_path / name
    path.write_text(textwrap.dedent(text).lstrip("\n"), encoding="utf-8")
    return path


def problems_of(path):
    """The problems reported for a scenario file (which must be rejected)."""
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    err = info.value
    assert str(err) == "\n".join(err.problems)
    assert isinstance(err, ValueError)
    return err.problems


def find(problems, prefix, fragment):
    """The single problem starting with ``prefix`` and containing ``fragment``."""
    hits = [p for p in problems if p.startswith(prefix) and fragment in p]
    assert len(hits) == 1, f"expected one '{prefix}...{fragment}' in:\n" + "\n".join(problems)
    return hits[0]


# --------------------------------------------------------------------------------------------
# Rejected inputs: (YAML text, line, field path, fragment of the reason)

INVALID = {
    "unknown top-level key": ("name: t\nfoo: 1\n", 2, "foo", "unknown key"),
    "unknown nested key": ("name: t\nplant:\n  cart_mas: 0.4\n", 3, "plant.cart_mas",
                           "allowed keys: cart_mass"),
    "unknown state component": ("name: t\nsimulation:\n  initial_state: {theta3: 1}\n", 3,
                                "simulation.initial_state.theta3", "unknown key"),
    "duplicate key": ("name: t\nplant:\n  cart_mass: 0.4\n  cart_mass: 0.5\n", 4,
                      "plant.cart_mass", "duplicate key (first given on line 3)"),
    "duplicate top-level key": ("name: t\nsample_time: 0.01\nname: u\n", 3, "name",
                                "duplicate key (first given on line 1)"),
    "nan": ("name: t\nsample_time: .nan\n", 2, "sample_time", "finite"),
    "inf": ("name: t\nplant:\n  gravity: .inf\n", 3, "plant.gravity", "finite"),
    "-inf in a list": ("name: t\nmpc:\n  input_bounds: [-.inf, 12]\n", 3,
                       "mpc.input_bounds.0", "finite"),
    "overflowing float": ("name: t\nsample_time: 1e400\n", 2, "sample_time", "finite"),
    "zero cart mass": ("name: t\nplant:\n  cart_mass: 0\n", 3, "plant.cart_mass",
                       "greater than 0"),
    "negative link mass": ("name: t\nplant:\n  link1_mass: -0.2\n", 3, "plant.link1_mass",
                           "greater than 0"),
    "zero length": ("name: t\nplant:\n  link2_length: 0.0\n", 3, "plant.link2_length",
                    "greater than 0"),
    "zero gravity": ("name: t\nplant:\n  gravity: 0\n", 3, "plant.gravity", "greater than 0"),
    "zero sample time": ("name: t\nsample_time: 0\n", 2, "sample_time", "greater than 0"),
    "negative sample time": ("name: t\nsample_time: -0.005\n", 2, "sample_time",
                             "greater than 0"),
    "negative damping": ("name: t\nplant:\n  link1_damping: -0.001\n", 3,
                         "plant.link1_damping", "must be between 0 and 1000"),
    "negative friction": ("name: t\nplant:\n  cart_friction: -1\n", 3, "plant.cart_friction",
                          "must be between 0 and 1000"),
    "unknown damping model": ("name: t\nplant:\n  damping: viscous\n", 3, "plant.damping",
                              "'absolute' or 'relative'"),
    "bool as number": ("name: t\nplant:\n  cart_mass: true\n", 3, "plant.cart_mass",
                       "valid number, got true"),
    "bool as integer": ("name: t\nmpc:\n  horizon: true\n", 3, "mpc.horizon",
                        "valid integer, got true"),
    "quoted number": ("name: t\nplant:\n  cart_mass: \"0.4\"\n", 3, "plant.cart_mass",
                      "write numbers without quotes"),
    "quoted exponent": ("name: t\nsample_time: '1e-3'\n", 2, "sample_time",
                        "got the string '1e-3'"),
    "float horizon": ("name: t\nmpc:\n  horizon: 150.5\n", 3, "mpc.horizon", "valid integer"),
    "N < 1": ("name: t\nmpc:\n  horizon: 0\n", 3, "mpc.horizon", "must be between 1 and 2000"),
    "Nu < 1": ("name: t\nmpc:\n  control_horizon: 0\n", 3, "mpc.control_horizon",
               "must be between 1 and 50"),
    "Nu > N": ("name: t\nmpc:\n  horizon: 10\n  control_horizon: 11\n", 4,
               "mpc.control_horizon", "must be <= horizon (N = 10)"),
    "Nu > default N": ("name: t\nmpc:\n  horizon: 20\n  control_horizon: 21\n", 4,
                       "mpc.control_horizon", "N = 20"),
    "unknown tail": ("name: t\nmpc:\n  tail: last\n", 3, "mpc.tail", "'hold', 'zero' or 'lqr'"),
    "inverted input bounds": ("name: t\nmpc:\n  input_bounds: [12, -12]\n", 3,
                              "mpc.input_bounds", "lower 12 must be < upper -12"),
    "equal input bounds": ("name: t\nmpc:\n  input_bounds: [1, 1]\n", 3, "mpc.input_bounds",
                           "must be < upper"),
    "three input bounds": ("name: t\nmpc:\n  input_bounds: [-1, 0, 1]\n", 3,
                           "mpc.input_bounds", "at most 2 item(s), got a list of 3 items"),
    "one input bound": ("name: t\nmpc:\n  input_bounds: [12]\n", 3, "mpc.input_bounds.1",
                        "a pair [lower, upper] is expected"),
    "inverted cart bounds": ("name: t\nmpc:\n  cart_bounds: [0.5, -0.5]\n", 3,
                             "mpc.cart_bounds", "must be < upper"),
    "cart_bound_steps > N": ("name: t\nmpc:\n  horizon: 5\n  cart_bounds: [-1, 1]\n"
                             "  cart_bound_steps: 6\n", 5, "mpc.cart_bound_steps",
                             "must be <= horizon"),
    "cart_bound_steps without cart_bounds": ("name: t\nmpc:\n  cart_bound_steps: 6\n", 3,
                                             "mpc.cart_bound_steps", "cart_bounds is null"),
    "non-positive soft penalty": ("name: t\nmpc:\n  soft_penalty: 0\n", 3, "mpc.soft_penalty",
                                  "greater than 0"),
    "unknown cart constraint": ("name: t\nmpc:\n  cart_constraint: elastic\n", 3,
                                "mpc.cart_constraint", "'hard' or 'soft'"),
    "inverted box": ("name: t\nregions:\n  box:\n    theta1: [0.5, -0.5]\n", 4,
                     "regions.box.theta1", "must be < upper"),
    "box without 0": ("name: t\nregions:\n  box:\n    cart: [0.1, 0.5]\n", 4,
                      "regions.box.cart", "must contain 0"),
    "zero box half-width": ("name: t\nregions:\n  box:\n    cart_velocity: 0\n", 4,
                            "regions.box.cart_velocity", "must be > 0"),
    "negative box half-width": ("name: t\nregions:\n  box:\n    cart: -1\n", 4,
                                "regions.box.cart", "must be > 0"),
    "string box": ("name: t\nregions:\n  box:\n    cart: wide\n", 4, "regions.box.cart",
                   "a number b > 0"),
    "theta1 and theta1_deg in the box": ("name: t\nregions:\n  box:\n    theta1: 0.5\n"
                                         "    theta1_deg: 20\n", 5, "regions.box.theta1_deg",
                                         "not both"),
    "non-positive tolerance": ("name: t\nregions:\n  tolerance: 0\n", 3, "regions.tolerance",
                               "greater than 0"),
    "zero max_regions": ("name: t\nregions:\n  max_regions: 0\n", 3, "regions.max_regions",
                         "must be between 1 and 1e+06"),
    "unknown fallback": ("name: t\nregions:\n  outside: clip\n", 3, "regions.outside",
                         "'lqr', 'mpc', 'nearest' or 'soft'"),
    "theta1 and theta1_deg": ("name: t\nsimulation:\n  initial_state:\n    theta1: 0.1\n"
                              "    theta1_deg: 5\n", 5, "simulation.initial_state.theta1_deg",
                              "give theta1 (rad) or theta1_deg (degrees), not both"),
    "rate and rate_deg": ("name: t\nsimulation:\n  initial_state:\n    theta2_rate: 0.1\n"
                          "    theta2_rate_deg: 5\n", 5,
                          "simulation.initial_state.theta2_rate_deg", "not both"),
    "zero duration": ("name: t\nsimulation:\n  duration: 0\n", 3, "simulation.duration",
                      "greater than 0"),
    "duration < sample time": ("name: t\nsample_time: 0.1\nsimulation:\n  duration: 0.05\n", 4,
                               "simulation.duration", "must be >= sample_time"),
    "zero substeps": ("name: t\nsimulation:\n  substeps: 0\n", 3, "simulation.substeps",
                      "must be between 1 and 1000"),
    "disturbance after the end": ("name: t\nsimulation:\n  duration: 1\n  disturbances:\n"
                                  "    - time: 2\n      set: {cart: 0.1}\n", 5,
                                  "simulation.disturbances.0.time", "must be <= simulation"),
    "negative disturbance time": ("name: t\nsimulation:\n  disturbances:\n"
                                  "    - time: -1\n      set: {cart: 0.1}\n", 4,
                                  "simulation.disturbances.0.time", "greater than or equal"),
    "empty disturbance": ("name: t\nsimulation:\n  disturbances:\n"
                          "    - time: 1\n      set: {}\n", 5,
                          "simulation.disturbances.0.set", "at least one state component"),
    "disturbance without set": ("name: t\nsimulation:\n  disturbances:\n    - time: 1\n", 4,
                                "simulation.disturbances.0", "give set (state values), or force"),
    "Q not symmetric": ("name: t\nweights:\n  R: 1\n  Q:\n"
                        "    - [1, 0.5, 0, 0, 0, 0]\n    - [0, 1, 0, 0, 0, 0]\n"
                        "    - [0, 0, 1, 0, 0, 0]\n    - [0, 0, 0, 1, 0, 0]\n"
                        "    - [0, 0, 0, 0, 1, 0]\n    - [0, 0, 0, 0, 0, 1]\n", 4, "weights.Q",
                        "must be symmetric: Q[0][1] = 0.5 but Q[1][0] = 0"),
    "Q indefinite": ("name: t\nweights:\n  Q: [1, 1, 1, -0.5, 0, 0]\n  R: 1\n", 3,
                     "weights.Q", "positive semidefinite: its smallest eigenvalue is -0.5"),
    "Q indefinite full": ("name: t\nweights:\n  R: 1\n  Q:\n"
                          "    - [1, 2, 0, 0, 0, 0]\n    - [2, 1, 0, 0, 0, 0]\n"
                          "    - [0, 0, 1, 0, 0, 0]\n    - [0, 0, 0, 1, 0, 0]\n"
                          "    - [0, 0, 0, 0, 1, 0]\n    - [0, 0, 0, 0, 0, 1]\n", 4, "weights.Q",
                          "positive semidefinite"),
    "Q wrong shape": ("name: t\nweights:\n  Q: [[1, 0], [0, 1]]\n  R: 1\n", 3, "weights.Q",
                      "must be a 6x6 matrix"),
    "Q short row": ("name: t\nweights:\n  R: 1\n  Q:\n"
                    "    - [1, 0, 0, 0, 0, 0]\n    - [0, 1, 0, 0, 0]\n"
                    "    - [0, 0, 1, 0, 0, 0]\n    - [0, 0, 0, 1, 0, 0]\n"
                    "    - [0, 0, 0, 0, 1, 0]\n    - [0, 0, 0, 0, 0, 1]\n", 4, "weights.Q",
                    "rows of lengths [6, 5, 6, 6, 6, 6]"),
    "Q diagonal of 5": ("name: t\nweights:\n  Q: [1, 1, 1, 1, 1]\n  R: 1\n", 3, "weights.Q",
                        "a diagonal must have 6 entries, got 5"),
    "Q entry a string": ("name: t\nweights:\n  Q: [1, x, 1, 1, 1, 1]\n  R: 1\n", 3,
                         "weights.Q.1.1", "valid number"),
    "R zero": ("name: t\nweights:\n  Q: [1, 1, 1, 0, 0, 0]\n  R: 0\n", 4, "weights.R",
               "greater than 0"),
    "R negative matrix": ("name: t\nweights:\n  Q: [1, 1, 1, 0, 0, 0]\n  R: [[-1]]\n", 4,
                          "weights.R", "greater than 0"),
    "R wrong shape": ("name: t\nweights:\n  Q: [1, 1, 1, 0, 0, 0]\n  R: [[1, 2]]\n", 4,
                      "weights.R", "1x1 matrix"),
    "Q without R": ("name: t\nweights:\n  Q: [1, 1, 1, 0, 0, 0]\n", 2, "weights.R",
                    "Q and R must be given together"),
    "bryson and Q/R": ("name: t\nweights:\n  bryson: {input_max: 10}\n"
                       "  Q: [1, 1, 1, 0, 0, 0]\n  R: 1\n", 4, "weights.Q", "not both"),
    "bryson null": ("name: t\nweights:\n  bryson: null\n", 3, "weights.bryson",
                    "must be a mapping"),
    "share without max": ("name: t\nweights:\n  bryson:\n    state_max: {cart: 0.5}\n"
                          "    state_share: {cart: 0.5, theta1: 0.5}\n", 5,
                          "weights.bryson.state_share.theta1", "needs a state_max"),
    "negative share": ("name: t\nweights:\n  bryson:\n    state_share: {cart: -0.5}\n", 4,
                       "weights.bryson.state_share.cart", "must be between 0 and 1e6"),
    "share in degrees": ("name: t\nweights:\n  bryson:\n    state_share: {theta1_deg: 0.5}\n", 4,
                         "weights.bryson.state_share.theta1_deg", "a share has no unit"),
    "zero state max": ("name: t\nweights:\n  bryson:\n    state_max: {cart: 0}\n", 4,
                       "weights.bryson.state_max.cart", "must be > 0"),
    "zero input max": ("name: t\nweights:\n  bryson:\n    input_max: 0\n", 4,
                       "weights.bryson.input_max", "greater than 0"),
    "unknown controller": ("name: t\ncontrollers: [lqr, pid]\n", 2, "controllers.1",
                           "'lqr', 'mpc' or 'empc', got the string 'pid'"),
    "duplicate controller": ("name: t\ncontrollers:\n  - lqr\n  - mpc\n  - lqr\n", 5,
                             "controllers.2", "duplicate controller 'lqr'"),
    "no controllers": ("name: t\ncontrollers: []\n", 2, "controllers", "at least 1 item"),
    "missing name": ("description: no name\nsample_time: 0.01\n", 1, "name",
                     "required key is missing"),
    "bad name": ("name: my scenario\n", 1, "name", "only letters, digits"),
    "numeric name": ("name: 12\n", 1, "name", "valid string"),
    "section not a mapping": ("name: t\nplant: [0.4, 0.2]\n", 2, "plant",
                              "must be a mapping (key: value), got a list of 2 items"),
    "empty section": ("name: t\nmpc:\n", 2, "mpc", "must be a mapping (key: value), got null"),
    "state values as a list": ("name: t\nsimulation:\n  initial_state: [0.02, 0, 0, 0, 0, 0]\n",
                               3, "simulation.initial_state", "must be a mapping"),
    "controllers not a list": ("name: t\ncontrollers: lqr\n", 2, "controllers",
                               "must be a list, got the string 'lqr'"),
    "non-bool flag": ("name: t\nmpc:\n  tail_input_bounds: 1\n", 3, "mpc.tail_input_bounds",
                      "valid boolean"),
}


@pytest.mark.parametrize("text, line, field, fragment", INVALID.values(), ids=list(INVALID))
def test_invalid_input_is_rejected_with_file_line_and_field(tmp_path, text, line, field, fragment):
    path = write(tmp_path, text)
    problems = problems_of(path)
    find(problems, f"{path}:{line}: {field}: ", fragment)


def test_missing_key_of_a_list_item_points_at_the_item(tmp_path):
    path = write(tmp_path, """
        name: t
        simulation:
          disturbances:
            - set: {cart: 0.1}
        """)
    find(problems_of(path), f"{path}:4: simulation.disturbances.0.time: ", "missing")


def test_all_problems_are_reported_at_once_in_line_order(tmp_path):
    path = write(tmp_path, """
        name: t
        plant:
          cart_mass: -1
          link1_mass: true
          gravity: .nan
        sample_time: 0
        mpc:
          horizon: 10
          control_horizon: 20
          input_bounds: [5, -5]
        regions:
          box: {cart: [0.2, 0.1]}
          unknown: 3
        simulation:
          initial_state: {theta1: 0.1, theta1_deg: 1}
        controllers: [lqr, lqr]
        """)
    problems = problems_of(path)
    expected = [
        (3, "plant.cart_mass"),
        (4, "plant.link1_mass"),
        (5, "plant.gravity"),
        (6, "sample_time"),
        (9, "mpc.control_horizon"),
        (10, "mpc.input_bounds"),
        (12, "regions.box.cart"),
        (13, "regions.unknown"),
        (15, "simulation.initial_state.theta1_deg"),
        (16, "controllers.1"),
    ]
    assert [p.split(": ")[0:2] for p in problems] == [
        [f"{path}:{line}", field] for line, field in expected
    ]


def test_duplicate_keys_are_reported_together_with_other_problems(tmp_path):
    path = write(tmp_path, """
        name: t
        sample_time: 0.01
        sample_time: -1
        mpc: {horizon: 0}
        """)
    problems = problems_of(path)
    assert len(problems) == 3
    find(problems, f"{path}:3: sample_time: ", "duplicate key")
    find(problems, f"{path}:3: sample_time: ", "greater than 0")  # the value YAML kept
    find(problems, f"{path}:4: mpc.horizon: ", "must be between 1 and 2000")


def test_duplicate_keys_in_a_flow_mapping(tmp_path):
    path = write(tmp_path, "name: t\nsimulation:\n  initial_state: {cart: 0.1, cart: 0.2}\n")
    find(problems_of(path), f"{path}:3: simulation.initial_state.cart: ", "duplicate key")


def test_missing_file(tmp_path):
    missing = tmp_path / "nope.yaml"
    problems = problems_of(missing)
    names = ", ".join(p.stem for p in packaged_scenarios())
    assert "paper-case1, paper-case2, paper-case3, paper-case4" in names
    assert problems == [
        f"{missing}:0: file: not found: no such file, nor a packaged scenario "
        f"(packaged: {names})"
    ]


def test_missing_packaged_name():
    with pytest.raises(ScenarioError) as info:
        resolve_scenario_path("paper-case9")
    assert info.value.problems[0].startswith("paper-case9:0: file: not found")


def test_unreadable_file_a_directory(tmp_path):
    folder = tmp_path / "a-folder.yaml"
    folder.mkdir()
    [problem] = problems_of(folder)
    assert problem.startswith(f"{folder}:0: file: cannot read: ")


def test_unreadable_file_not_utf8(tmp_path):
    path = tmp_path / "latin1.yaml"
    path.write_bytes("name: t\ndescription: caf\xe9\n".encode("latin-1"))
    [problem] = problems_of(path)
    assert problem.startswith(f"{path}:0: file: cannot read: not UTF-8 text")


def test_malformed_yaml_reports_the_line_of_the_error(tmp_path):
    path = write(tmp_path, "name: t\nplant:\n  cart_mass: 0.4\n   link1_mass: 0.2\n")
    [problem] = problems_of(path)
    assert problem.startswith(f"{path}:4: yaml: mapping values are not allowed here")


def test_malformed_yaml_unclosed_bracket(tmp_path):
    path = write(tmp_path, "name: t\nmpc:\n  input_bounds: [-12, 12\nregions: {}\n")
    [problem] = problems_of(path)
    assert problem.startswith(f"{path}:4: yaml: ")


def test_several_yaml_documents_are_rejected(tmp_path):
    path = write(tmp_path, "name: t\n---\nname: u\n")
    [problem] = problems_of(path)
    assert problem.startswith(f"{path}:2: yaml: expected a single document")


def test_python_tags_are_rejected(tmp_path):
    path = write(tmp_path, "name: !!python/object:os.system {}\n")
    [problem] = problems_of(path)
    assert problem.startswith(f"{path}:1: yaml: could not determine a constructor")


@pytest.mark.parametrize("text, got", [("- a\n- b\n", "a list of 2 items"),
                                       ("just text\n", "the string 'just text'"),
                                       ("12\n", "12")])
def test_top_level_must_be_a_mapping(tmp_path, text, got):
    path = write(tmp_path, text)
    assert problems_of(path) == [
        f"{path}:1: (top level): must be a mapping of keys (name, plant, ...), got {got}"
    ]


@pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n", "~\n"])
def test_empty_file(tmp_path, text):
    path = write(tmp_path, text) if text.strip() else tmp_path / "empty.yaml"
    if not text.strip():
        path.write_text(text, encoding="utf-8")
    assert problems_of(path) == [
        f"{path}:1: (top level): the file is empty: a scenario needs at least `name`"
    ]


def test_parse_scenario_names_its_source():
    with pytest.raises(ScenarioError) as info:
        parse_scenario("name: t\nfoo: 1\n", source="inline.yaml")
    assert info.value.problems[0].startswith("inline.yaml:2: foo: unknown key")
    with pytest.raises(ScenarioError) as info:
        parse_scenario("name: t\nfoo: 1\n")
    assert info.value.problems[0].startswith("<string>:2: foo:")


# --------------------------------------------------------------------------------------------
# Accepted inputs and the numbers they stand for


def test_minimal_scenario_takes_the_study_defaults():
    sc = parse_scenario("name: minimal\n")
    assert sc.description == ""
    assert sc.plant_parameters() == PlantParameters()
    assert sc.sample_time == 0.005
    assert (sc.mpc.horizon, sc.mpc.control_horizon, sc.mpc.tail) == (150, 3, "hold")
    assert sc.input_bounds() == (-12.0, 12.0)
    assert sc.mpc.cart_bounds is None and sc.mpc.cart_bound_steps is None
    assert (sc.mpc.cart_constraint, sc.mpc.soft_penalty, sc.mpc.tail_input_bounds) == (
        "hard", 1.0e4, False)
    assert (sc.regions.tolerance, sc.regions.max_regions, sc.regions.time_limit) == (
        1e-6, 100000, 600.0)
    assert sc.regions.outside == "mpc"
    assert (sc.simulation.duration, sc.simulation.substeps) == (10.0, 1)
    np.testing.assert_array_equal(sc.initial_state(), np.zeros(6))
    assert sc.disturbance_events() == []
    assert sc.controllers == ("lqr", "mpc", "empc")
    lower, upper = sc.box_bounds()
    np.testing.assert_array_equal(upper, [0.5, 0.5, 0.5, 2.0, 5.0, 5.0])
    np.testing.assert_array_equal(lower, -upper)


def test_bryson_weights_exactly():
    Q, R = parse_scenario("name: t\n").weight_matrices()
    assert Q.shape == (6, 6) and R.shape == (1, 1)
    expected = [0.25 / 0.5**2, 0.375 / (2 * math.pi) ** 2, 0.375 / (2 * math.pi) ** 2, 0, 0, 0]
    np.testing.assert_allclose(np.diag(Q), expected, rtol=1e-14, atol=0)
    assert Q[0, 0] == 1.0
    assert Q[1, 1] == pytest.approx(0.0094988, abs=1e-7)  # the study rounds to 0.01 (eq. 38)
    np.testing.assert_array_equal(Q, np.diag(np.diag(Q)))
    assert R[0, 0] == pytest.approx(1 / 144, rel=1e-15)


def test_bryson_weights_custom():
    sc = parse_scenario("""
name: t
weights:
  bryson:
    state_max: {cart: 0.25, theta1: 0.5, cart_velocity: 2, theta2_rate_deg: 90}
    state_share: {cart: 0.5, cart_velocity: 0.25, theta2_rate: 0.25}
    input_max: 10
    input_share: 2
""")
    Q, R = sc.weight_matrices()
    np.testing.assert_allclose(
        np.diag(Q), [0.5 / 0.0625, 0, 0, 0.25 / 4, 0, 0.25 / (math.pi / 2) ** 2], rtol=1e-14)
    assert R[0, 0] == pytest.approx(2 / 100)


def test_explicit_weights_full_matrix_and_scalar_r():
    sc = parse_scenario("""
name: t
weights:
  Q:
    - [2, 1, 0, 0, 0, 0]
    - [1, 2, 0, 0, 0, 0]
    - [0, 0, 1, 0, 0, 0]
    - [0, 0, 0, 0, 0, 0]
    - [0, 0, 0, 0, 0, 0]
    - [0, 0, 0, 0, 0, 0]
  R: 0.0069444
""")
    Q, R = sc.weight_matrices()
    assert Q.dtype == float and Q[0, 1] == Q[1, 0] == 1.0 and Q[0, 0] == 2.0
    np.testing.assert_array_equal(R, [[0.0069444]])


def test_explicit_weights_diagonal_and_matrix_r():
    Q, R = parse_scenario(
        "name: t\nweights:\n  Q: [1, 0.01, 0.01, 0, 0, 0]\n  R: [[0.5]]\n").weight_matrices()
    np.testing.assert_array_equal(Q, np.diag([1, 0.01, 0.01, 0, 0, 0]))
    np.testing.assert_array_equal(R, [[0.5]])


def test_exponent_floats_without_a_dot_are_numbers():
    sc = parse_scenario("""
name: t
sample_time: 1e-3
mpc:
  soft_penalty: 1.0e4
  input_bounds: [-1E1, +5e0]
regions:
  tolerance: 1e-8
  time_limit: 6e2
""")
    assert sc.sample_time == 0.001
    assert sc.mpc.soft_penalty == 1.0e4
    assert sc.input_bounds() == (-10.0, 5.0)
    assert sc.regions.tolerance == 1e-8
    assert sc.regions.time_limit == 600.0


def test_exponent_resolver_leaves_pyyaml_alone():
    import yaml

    assert yaml.safe_load("a: 1e-3")["a"] == "1e-3"  # only our loader changes


def test_degrees_are_converted_to_radians():
    sc = parse_scenario("""
name: t
simulation:
  initial_state:
    cart: 0.02
    theta1_deg: 5
    theta2: -0.1
    cart_velocity: 0.5
    theta1_rate_deg: 90
    theta2_rate_deg: -180
""")
    np.testing.assert_allclose(
        sc.initial_state(), [0.02, math.radians(5), -0.1, 0.5, math.pi / 2, -math.pi],
        rtol=1e-15)
    assert sc.simulation.initial_state.theta1_deg == 5  # fields keep what the file says


def test_box_numbers_pairs_and_degrees():
    sc = parse_scenario("""
name: t
regions:
  box:
    cart: [-0.3, 0.6]
    theta1_deg: 30
    theta2_rate: 7
    cart_velocity: [-1, 1.5]
""")
    lower, upper = sc.box_bounds()
    np.testing.assert_allclose(lower, [-0.3, -math.pi / 6, -0.5, -1, -5, -7], rtol=1e-15)
    np.testing.assert_allclose(upper, [0.6, math.pi / 6, 0.5, 1.5, 5, 7], rtol=1e-15)


def test_disturbance_events_sorted_in_si():
    sc = parse_scenario("""
name: t
simulation:
  duration: 3
  disturbances:
    - time: 2.5
      set: {theta1_deg: 10, theta2_rate: 0.5}
    - time: 0.5
      set: {cart: 0.1}
    - time: 3
      set: {cart_velocity: -1}
""")
    events = sc.disturbance_events()
    assert [t for t, _ in events] == [0.5, 2.5, 3.0]
    assert events[0][1] == {0: 0.1}
    assert events[1][1] == {1: pytest.approx(math.radians(10)), 5: 0.5}
    assert events[2][1] == {3: -1.0}


def test_other_options():
    sc = parse_scenario("""
name: soft-cart
description: "a soft cart bound on the first 20 steps"
plant: {damping: relative, cart_mass: 1}
mpc:
  tail: lqr
  tail_input_bounds: true
  cart_bounds: [-0.5, 0.5]
  cart_bound_steps: 20
  cart_constraint: soft
  soft_penalty: 100
regions: {outside: soft, max_regions: 10}
simulation: {substeps: 4}
controllers: [empc]
""")
    assert sc.plant_parameters() == PlantParameters(cart_mass=1.0, damping="relative")
    assert sc.mpc.cart_bounds == (-0.5, 0.5)
    assert (sc.mpc.cart_bound_steps, sc.mpc.cart_constraint, sc.mpc.tail) == (20, "soft", "lqr")
    assert sc.regions.outside == "soft" and sc.simulation.substeps == 4
    assert sc.controllers == ("empc",)


def test_integers_are_accepted_as_floats():
    sc = parse_scenario("name: t\nplant: {cart_mass: 1}\nmpc: {input_bounds: [-5, 5]}\n")
    assert isinstance(sc.plant.cart_mass, float)
    assert all(isinstance(b, float) for b in sc.input_bounds())


def test_scenario_is_frozen():
    sc = parse_scenario("name: t\n")
    with pytest.raises(ValueError):
        sc.sample_time = 1.0
    with pytest.raises(ValueError):
        sc.mpc.horizon = 3


def test_dump_and_validate_round_trip():
    sc = load_scenario("paper-case4")
    again = Scenario.model_validate(sc.model_dump())
    assert again.model_dump() == sc.model_dump()
    assert again.disturbance_events() == sc.disturbance_events()
    assert "source" not in sc.model_dump() and "_source" not in sc.model_dump()


def test_line_of_and_problem(tmp_path):
    path = write(tmp_path, """
        name: t
        mpc:
          horizon: 20
          input_bounds: [-5, 5]
        """)
    sc = load_scenario(path)
    assert sc.source == str(path)
    assert sc.line_of(("mpc", "horizon")) == 3
    assert sc.line_of(("mpc", "input_bounds", 1)) == 4
    assert sc.line_of(("mpc", "cart_bounds")) == 2  # not in the file: its section
    assert sc.line_of(("mpc", "cart_bounds"), exact=True) is None
    assert sc.line_of(("regions", "box")) == 1  # section not in the file: the top
    assert sc.problem(("mpc", "horizon"), "too short") == f"{path}:3: mpc.horizon: too short"
    assert Scenario(name="built").line_of(("mpc",)) is None
    assert Scenario(name="built").source == "<python>"


def test_read_yaml_line_map():
    doc = read_yaml("a:\n  b: 1\n  c:\n    - x\n    - y\n", source="f.yaml")
    assert doc.lines == {(): 1, ("a",): 1, ("a", "b"): 2, ("a", "c"): 3, ("a", "c", 0): 4,
                         ("a", "c", 1): 5}
    assert doc.line_of(("a", "d")) == 1
    assert doc.problems == ()


def test_format_problem():
    assert format_problem("f.yaml", 3, ("mpc", "input_bounds", 0), "bad") == (
        "f.yaml:3: mpc.input_bounds.0: bad")
    assert format_problem("f.yaml", None, (), "bad") == "f.yaml:0: (top level): bad"
    assert format_problem("f.yaml", 1, "file", "bad") == "f.yaml:1: file: bad"


def test_scenario_error_is_an_input_error():
    from dipctl.errors import InputError

    err = ScenarioError(["a:1: x: one", "a:2: y: two"])
    assert isinstance(err, InputError) and isinstance(err, ValueError)
    assert err.problems == ["a:1: x: one", "a:2: y: two"]
    assert str(err) == "a:1: x: one\na:2: y: two"


def test_json_schema():
    schema = scenario_json_schema()
    assert isinstance(schema, dict)
    assert set(schema["properties"]) == {
        "name", "description", "plant", "sample_time", "weights", "mpc", "regions",
        "simulation", "true_plant", "measurement", "controllers", "expectations"}
    assert schema["required"] == ["name"]
    assert schema["additionalProperties"] is False
    import json

    json.dumps(schema)  # serialisable


# --------------------------------------------------------------------------------------------
# Packaged scenarios

CASES = {
    "paper-case1": [0.02, 5, 5],
    "paper-case2": [0.05, -3, 4],
    "paper-case3": [0.05, 3, -2],
    "paper-case4": [0.0, 0, 0],
}


def test_packaged_scenarios_include_the_four_case_studies_and_all_load():
    names = [p.stem for p in packaged_scenarios()]
    assert [n for n in names if n.startswith("paper-")] == list(CASES)
    assert packaged_scenario_dir().is_dir()
    for path in packaged_scenarios():
        assert load_scenario(path).name == path.stem


@pytest.mark.parametrize("name", list(CASES))
def test_packaged_scenario_loads_with_the_study_formulation(name):
    sc = load_scenario(packaged_scenario_dir() / f"{name}.yaml")
    assert sc.name == name
    cart, theta1_deg, theta2_deg = CASES[name]
    np.testing.assert_allclose(
        sc.initial_state(), [cart, math.radians(theta1_deg), math.radians(theta2_deg), 0, 0, 0],
        rtol=1e-15)
    assert (sc.mpc.horizon, sc.mpc.control_horizon, sc.mpc.tail) == (150, 3, "hold")
    assert sc.input_bounds() == (-12.0, 12.0)
    assert sc.mpc.cart_bounds is None
    assert sc.sample_time == 0.005 and sc.simulation.duration == 10.0
    assert sc.controllers == ("lqr", "mpc", "empc")
    assert sc.plant_parameters() == PlantParameters()
    default = parse_scenario("name: default\n")
    for mine, theirs in zip(sc.weight_matrices(), default.weight_matrices(), strict=True):
        np.testing.assert_array_equal(mine, theirs)
    # the default box, but |cart| <= 1 m: the study's closed loops leave |cart| <= 0.5 m
    for mine, theirs, side in zip(sc.box_bounds(), default.box_bounds(), (-1, 1), strict=True):
        np.testing.assert_array_equal(mine, np.r_[side * 1.0, theirs[1:]])
    expected_events = [(0.5, {0: 0.1})] if name == "paper-case4" else []
    assert sc.disturbance_events() == expected_events


def test_packaged_scenarios_write_every_section():
    # The study's cases (and their both-constraints variants) double as format examples.
    for path in packaged_scenarios():
        if not path.stem.startswith(("paper-", "both-constraints-")):
            continue
        data = read_yaml(path.read_text(encoding="utf-8")).data
        assert set(data) == set(Scenario.model_fields), path.name
        for section in ("plant", "mpc", "regions", "simulation", "measurement"):
            model = Scenario.model_fields[section].annotation
            assert set(data[section]) == set(model.model_fields), (path.name, section)


@pytest.mark.parametrize("arg", ["paper-case2", "paper-case2.yaml"])
def test_packaged_scenarios_resolve_by_name_from_any_directory(tmp_path, monkeypatch, arg):
    monkeypatch.chdir(tmp_path)
    assert resolve_scenario_path(arg) == packaged_scenario_dir() / "paper-case2.yaml"
    assert load_scenario(arg).name == "paper-case2"


def test_default_scenario(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_scenario_path(None) == packaged_scenario_dir() / f"{DEFAULT_SCENARIO}.yaml"
    assert load_scenario().name == DEFAULT_SCENARIO


def test_an_existing_file_wins_over_a_packaged_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "paper-case2.yaml").write_text("name: local\n", encoding="utf-8")
    assert load_scenario("paper-case2.yaml").name == "local"
    assert load_scenario("paper-case2").name == "paper-case2"


def test_examples_in_the_format_reference_are_valid():
    from pathlib import Path

    doc = Path(__file__).resolve().parents[1] / "docs" / "scenario-format.md"
    if not doc.is_file():
        pytest.skip("docs/ is not next to the tests")
    blocks = doc.read_text(encoding="utf-8").split("```yaml\n")[1:]
    assert len(blocks) >= 2
    for block in blocks:
        parse_scenario(block.split("```")[0], source=str(doc))
    case4 = parse_scenario(blocks[0].split("```")[0])
    # The example leaves out the study's expectations (tested in tests/test_expectations.py).
    assert (case4.model_dump(exclude={"expectations"})
            == load_scenario("paper-case4").model_dump(exclude={"expectations"}))
