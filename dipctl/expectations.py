"""Expectations: checks on a scenario's metrics that can gate a CI build.

A scenario may list expectations, each a comparison of two operands::

    expectations:
      - empc.cart_limit_held == true
      - empc.cart_peak_m <= 0.30
      - empc.cart_peak_m <= lqr.cart_peak_m
      - verify.max_du <= 1e-6

Grammar (a small tokenizer and parser; nothing is evaluated as Python)::

    expectation := operand OP operand
    operand     := CONTROLLER "." METRIC | NUMBER | "true" | "false"
    OP          := "<" | "<=" | "==" | ">=" | ">"
    CONTROLLER  := "lqr" | "mpc" | "empc" | "verify"
    NUMBER      := [+-] digits [. digits] [(e|E) [+-] digits]      (1, -2.5, .5, 1e-6)

At least one operand must be a metric. A controller must be one the scenario runs (``verify``,
the check of the explicit law against the online QP, is always allowed). Boolean metrics
(``stabilized``, ``cart_limit_held``, ``verify.ok``) compare only with ``==``, and only with a
boolean; numeric metrics only with numbers. An expectation on a metric that is undefined (null)
in the results fails, and says so. Timing metrics vary between runs; an expectation on one says
so in its message.

:func:`compare_command` is what ``dipctl compare`` calls: expand the scenario arguments (paths,
packaged names or glob patterns), validate every scenario first (an input error anywhere wins),
run them, print one metrics table per scenario and a summary of every expectation (or one JSON
document), write JUnit XML, and return the exit code.
"""

from __future__ import annotations

import glob
import json
import math
import re
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dipctl.errors import EXIT_CHECK, EXIT_OK, InputError
from dipctl.metrics import METRIC_KEYS, TIMING_METRICS, json_safe

__all__ = [
    "OPERATORS",
    "CONTROLLERS",
    "VERIFY",
    "VERIFY_METRICS",
    "VERIFY_SAMPLES",
    "Metric",
    "Constant",
    "Expectation",
    "ExpectationSyntaxError",
    "ExpectationResult",
    "ScenarioOutcome",
    "parse_expectation",
    "check_expectation",
    "evaluate",
    "expand_scenario_args",
    "load_scenarios",
    "run_scenario",
    "run_comparisons",
    "scenario_document",
    "junit_xml",
    "summary_table",
    "render_outcomes",
    "compare_command",
]

OPERATORS = ("<", "<=", "==", ">=", ">")
CONTROLLERS = ("lqr", "mpc", "empc")
VERIFY = "verify"

#: Metrics of every controller's run, and the counters only some controllers have.
CONTROLLER_METRICS = tuple(METRIC_KEYS)
EXTRA_METRICS = {"mpc": ("unsolved_steps",), "empc": ("outside_partition_steps",)}
#: The findings of :func:`dipctl.verify.verify_law` (plus the number of regions).
VERIFY_METRICS = (
    "ok", "max_du", "max_dz", "gaps", "overlaps", "active_set_mismatches",
    "infeasible_but_located", "reference_unsolved", "reference_max_kkt_residual", "states",
    "regions",
)
BOOLEAN_METRICS = {("*", "cart_limit_held"), ("*", "stabilized"), (VERIFY, "ok")}
#: Random states of the ``verify`` check (as ``dipctl verify``'s default), fixed seed 0.
VERIFY_SAMPLES = 2000
VERIFY_SEED = 0

_COMPARE = {
    "<": lambda a, b: a < b,
    "<=": lambda a, b: a <= b,
    "==": lambda a, b: a == b,
    ">=": lambda a, b: a >= b,
    ">": lambda a, b: a > b,
}
_NEGATION = {"<": ">=", "<=": ">", "==": "!=", ">=": "<", ">": "<="}


# --------------------------------------------------------------------------------------------
# Grammar


class ExpectationSyntaxError(ValueError):
    """An expectation that does not parse or does not fit the scenario (the reason is the text)."""


@dataclass(frozen=True)
class Metric:
    """An operand ``CONTROLLER.METRIC``."""

    controller: str
    name: str

    def __str__(self) -> str:
        return f"{self.controller}.{self.name}"

    @property
    def is_boolean(self) -> bool:
        key = ("*" if self.controller != VERIFY else VERIFY, self.name)
        return key in BOOLEAN_METRICS

    @property
    def is_timing(self) -> bool:
        return self.controller != VERIFY and self.name in TIMING_METRICS


@dataclass(frozen=True)
class Constant:
    """A number or boolean operand, with the text it was written as."""

    value: bool | int | float
    text: str

    def __str__(self) -> str:
        return self.text

    @property
    def is_boolean(self) -> bool:
        return isinstance(self.value, bool)


Operand = Metric | Constant


@dataclass(frozen=True)
class Expectation:
    """A parsed expectation ``left op right``."""

    left: Operand
    op: str
    right: Operand
    text: str

    def metrics(self) -> list[Metric]:
        """The metric operands, left first."""
        return [o for o in (self.left, self.right) if isinstance(o, Metric)]

    @property
    def is_timing(self) -> bool:
        return any(m.is_timing for m in self.metrics())

    def __str__(self) -> str:
        return f"{self.left} {self.op} {self.right}"


_NUMBER = re.compile(r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?(?![\w.])")
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*(?![\w.])")
_OP = re.compile(r"<=|>=|==|!=|=<|=>|<|>|=")


def _tokens(text: str) -> list[tuple[str, str]]:
    """Split an expectation into (kind, text) tokens: number, name or op."""
    tokens = []
    pos = 0
    while True:
        while pos < len(text) and text[pos].isspace():
            pos += 1
        if pos == len(text):
            return tokens
        for kind, pattern in (("number", _NUMBER), ("name", _NAME), ("op", _OP)):
            m = pattern.match(text, pos)
            if m:
                tokens.append((kind, m.group()))
                pos = m.end()
                break
        else:
            bad = text[pos:].split()[0]
            raise ExpectationSyntaxError(
                f"unexpected {bad!r}: expected CONTROLLER.METRIC, a number, true/false or one "
                "of < <= == >= >")


def _operand(kind: str, value: str) -> Operand:
    if kind == "number":
        number = float(value)
        if not math.isfinite(number):
            raise ExpectationSyntaxError(f"{value!r} is not a finite number")
        is_int = re.fullmatch(r"[-+]?\d+", value) is not None
        return Constant(int(value) if is_int else number, value)
    if kind == "name":
        if value in ("true", "false"):
            return Constant(value == "true", value)
        if value in ("True", "False", "yes", "no", "TRUE", "FALSE"):
            raise ExpectationSyntaxError(f"write booleans as true or false, not {value!r}")
        parts = value.split(".")
        if len(parts) != 2:
            raise ExpectationSyntaxError(
                f"{value!r} is not an operand: expected CONTROLLER.METRIC (e.g. empc.u_peak), "
                "a number or true/false")
        return Metric(parts[0], parts[1])
    raise ExpectationSyntaxError(f"unexpected {value!r}: expected CONTROLLER.METRIC, a number "
                                 "or true/false")


def parse_expectation(text: str) -> Expectation:
    """Parse ``OPERAND OP OPERAND`` (syntax only; see :func:`check_expectation`).

    Parameters
    ----------
    text : str

    Returns
    -------
    Expectation

    Raises
    ------
    ExpectationSyntaxError
        With a reason that names what is wrong.
    """
    if not isinstance(text, str) or not text.strip():
        raise ExpectationSyntaxError("empty expectation: write e.g. 'empc.cart_peak_m <= 0.3'")
    tokens = _tokens(text)
    ops = "< <= == >= >"
    for kind, value in tokens:
        if kind == "op" and value not in OPERATORS:
            hint = {"=": "==", "=<": "<=", "=>": ">="}.get(value)
            extra = f"; did you mean {hint!r}?" if hint else ""
            raise ExpectationSyntaxError(f"unknown operator {value!r} (use one of {ops}){extra}")
    op_positions = [i for i, (kind, _) in enumerate(tokens) if kind == "op"]
    if not op_positions:
        raise ExpectationSyntaxError(
            f"no comparison operator: expected OPERAND OP OPERAND with OP one of {ops}")
    if len(op_positions) > 1:
        raise ExpectationSyntaxError("more than one comparison operator: write one comparison "
                                     "per expectation")
    i = op_positions[0]
    if i == 0:
        raise ExpectationSyntaxError(f"missing left operand before {tokens[0][1]!r}")
    if i == len(tokens) - 1:
        raise ExpectationSyntaxError(f"missing right operand after {tokens[i][1]!r}")
    if i > 1:
        raise ExpectationSyntaxError(
            f"unexpected {tokens[1][1]!r} after the left operand {tokens[0][1]!r}")
    if len(tokens) > 3:
        raise ExpectationSyntaxError(f"unexpected trailing {' '.join(v for _, v in tokens[3:])!r}"
                                     " after the right operand")
    left = _operand(*tokens[0])
    right = _operand(*tokens[2])
    return Expectation(left, tokens[1][1], right, " ".join(text.split()))


def _known_metrics(controller: str) -> tuple[str, ...]:
    if controller == VERIFY:
        return VERIFY_METRICS
    return CONTROLLER_METRICS + EXTRA_METRICS.get(controller, ())


def check_expectation(text: str, controllers) -> Expectation:
    """Parse an expectation and check it against a scenario's controllers and the metrics.

    Parameters
    ----------
    text : str
    controllers : sequence of str, or None
        The scenario's controllers; ``None`` skips the controller check (they are invalid).

    Returns
    -------
    Expectation

    Raises
    ------
    ExpectationSyntaxError
        Unknown controller or metric, no metric at all, or mismatched types.
    """
    exp = parse_expectation(text)
    metrics = exp.metrics()
    if not metrics:
        raise ExpectationSyntaxError("compares two constants: at least one side must be "
                                     "CONTROLLER.METRIC")
    for m in metrics:
        if m.controller != VERIFY and m.controller not in CONTROLLERS:
            raise ExpectationSyntaxError(
                f"unknown controller {m.controller!r} in {m}: expected one of "
                f"{', '.join((*CONTROLLERS, VERIFY))}")
        if controllers is not None and m.controller != VERIFY and m.controller not in controllers:
            raise ExpectationSyntaxError(
                f"controller {m.controller!r} is not run by this scenario (controllers: "
                f"{', '.join(controllers)})")
        known = _known_metrics(m.controller)
        if m.name not in known:
            raise ExpectationSyntaxError(
                f"unknown metric {m.name!r} of {m.controller}: expected one of {', '.join(known)}")
    left_bool, right_bool = exp.left.is_boolean, exp.right.is_boolean
    if left_bool != right_bool:
        raise ExpectationSyntaxError(
            "compares a boolean with a number")
    if left_bool and exp.op != "==":
        raise ExpectationSyntaxError(f"booleans compare only with '==', not {exp.op!r}")
    return exp


# --------------------------------------------------------------------------------------------
# Evaluation


@dataclass(frozen=True)
class ExpectationResult:
    """The outcome of one expectation on one scenario's results.

    Attributes
    ----------
    expectation : Expectation
    ok : bool
    left, right : bool, int, float or None
        The values of the operands (None: undefined).
    message : str
        What was found, with the numbers.
    line : int or None
        Line of the expectation in the scenario file.
    """

    expectation: Expectation
    ok: bool
    left: Any
    right: Any
    message: str
    line: int | None = None

    @property
    def found(self):
        """The value of the first metric operand."""
        return self.left if isinstance(self.expectation.left, Metric) else self.right

    @property
    def bound(self):
        """The value of the other operand."""
        return self.right if isinstance(self.expectation.left, Metric) else self.left

    def document(self) -> dict:
        """JSON-ready form."""
        return {
            "expectation": self.expectation.text,
            "ok": bool(self.ok),
            "found": self.found,
            "bound": self.bound,
            "left": self.left,
            "right": self.right,
            "timing": self.expectation.is_timing,
            "message": self.message,
            "line": self.line,
        }


def format_value(value) -> str:
    """A value in messages: true/false, integers as is, floats with 6 significant digits."""
    if value is None:
        return "undefined"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    return f"{float(value):.6g}"


def _value(operand: Operand, results: dict, verify: dict | None):
    if isinstance(operand, Constant):
        return operand.value
    source = verify if operand.controller == VERIFY else results.get(operand.controller)
    if source is None:
        return None
    value = source.get(operand.name)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def evaluate(exp: Expectation, results: dict[str, dict], verify: dict | None = None,
             line: int | None = None) -> ExpectationResult:
    """Evaluate an expectation.

    Parameters
    ----------
    exp : Expectation
    results : dict
        Controller name -> metrics dict.
    verify : dict, optional
        The ``verify`` findings (see :data:`VERIFY_METRICS`).
    line : int, optional
        The expectation's line in the file (kept in the result).

    Returns
    -------
    ExpectationResult
        Fails when an operand is undefined (null or not run), with a message saying so.
    """
    left = _value(exp.left, results, verify)
    right = _value(exp.right, results, verify)
    undefined = [str(o) for o, v in ((exp.left, left), (exp.right, right))
                 if isinstance(o, Metric) and v is None]
    timing = (" (timing metric: it varies between runs and machines, so this check may not "
              "be reproducible)") if exp.is_timing else ""
    if undefined:
        what = " and ".join(undefined)
        message = (f"{exp.text}: failed: {what} {'was' if len(undefined) == 1 else 'were'} "
                   "undefined (null)" + timing)
        return ExpectationResult(exp, False, left, right, message, line)
    ok = bool(_COMPARE[exp.op](left, right))
    a, b = format_value(left), format_value(right)
    if a == b and left != right:
        a, b = repr(left), repr(right)
    shown = f"{exp.left} = {a}" if isinstance(exp.left, Metric) else a
    shown_right = f"{exp.right} = {b}" if isinstance(exp.right, Metric) else b
    if ok:
        message = f"{exp.text}: ok: {shown} {exp.op} {shown_right}" + timing
    else:
        message = f"{exp.text}: failed: {shown} {_NEGATION[exp.op]} {shown_right}" + timing
    return ExpectationResult(exp, ok, left, right, message, line)


# --------------------------------------------------------------------------------------------
# Running scenarios


@dataclass
class ScenarioOutcome:
    """One scenario run: metrics of every controller, verify findings, expectation results.

    Attributes
    ----------
    scenario : Scenario
    results : dict
        Controller name -> :class:`dipctl.simulation.SimulationResult`.
    verify : dict or None
        The ``verify`` findings, when an expectation needs them.
    expectations : list of ExpectationResult
    seconds : float
        Wall time of the run.
    """

    scenario: Any
    results: dict
    verify: dict | None = None
    expectations: list[ExpectationResult] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        """True when every expectation holds (also when there are none)."""
        return all(r.ok for r in self.expectations)

    @property
    def metrics(self) -> dict[str, dict]:
        """Controller name -> metrics."""
        return {name: r.metrics for name, r in self.results.items()}


def _has_glob(text: str) -> bool:
    return any(ch in text for ch in "*?[")


def expand_scenario_args(args) -> list[Path]:
    """Turn scenario arguments into files: paths, packaged names, or glob patterns.

    A relative pattern that matches nothing in the working directory is also tried against the
    folder that holds the packaged ``scenarios/`` (so ``scenarios/ci-example/*.yaml`` works from
    anywhere dipctl is installed).

    Parameters
    ----------
    args : list of str, or None
        No argument means the default packaged scenario.

    Returns
    -------
    list of Path
        In the order given (the matches of a pattern sorted), without repeats.

    Raises
    ------
    InputError
        One line per argument that is not found or pattern that matches nothing (all of them).
    """
    from dipctl.scenario import (
        ScenarioError,
        format_problem,
        packaged_scenario_dir,
        resolve_scenario_path,
    )

    if not args:
        return [resolve_scenario_path(None)]
    paths: list[Path] = []
    problems: list[str] = []
    for arg in args:
        arg = str(arg)
        if _has_glob(arg) and not Path(arg).exists():
            matches = sorted(glob.glob(arg, recursive=True))
            if not matches and not Path(arg).is_absolute():
                base = packaged_scenario_dir().parent
                matches = sorted(glob.glob(str(base / arg), recursive=True))
            matches = [m for m in matches if Path(m).is_file()]
            if not matches:
                problems.append(format_problem(arg, 0, "file", "no scenario file matches this "
                                               "pattern"))
            paths.extend(Path(m) for m in matches)
            continue
        try:
            paths.append(resolve_scenario_path(arg))
        except ScenarioError as exc:
            problems.extend(exc.problems)
    if problems:
        raise InputError(problems)
    unique: list[Path] = []
    seen = set()
    for p in paths:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique


def load_scenarios(paths) -> list:
    """Load and validate every scenario, reporting the problems of all of them at once.

    Raises
    ------
    ScenarioError
        With every problem of every file.
    """
    from dipctl.scenario import ScenarioError, load_scenario

    scenarios, problems = [], []
    for path in paths:
        try:
            scenarios.append(load_scenario(path))
        except ScenarioError as exc:
            problems.extend(exc.problems)
    if problems:
        raise ScenarioError(problems)
    return scenarios


def _needs_verify(scenario) -> bool:
    return any(m.controller == VERIFY for exp in scenario.parsed_expectations()
               for m in exp.metrics())


def run_verify(scenario, cache_dir=None, progress=None) -> dict:
    """The ``verify`` findings of a scenario's explicit law (built or loaded from the cache)."""
    from dipctl.explicit import build_partition
    from dipctl.verify import verify_law

    kwargs = {} if progress is None else {"progress": progress,
                                          "on_wait": getattr(progress, "waiting", None)}
    res = build_partition(scenario, cache_dir, **kwargs)
    report = verify_law(res.partition, res.problem, samples=VERIFY_SAMPLES, seed=VERIFY_SEED)
    return {**report, "regions": int(res.partition.n_regions)}


def run_scenario(scenario, cache_dir=None, progress=None) -> ScenarioOutcome:
    """Run a scenario's controllers (and ``verify`` if needed) and evaluate its expectations.

    Parameters
    ----------
    scenario : Scenario
    cache_dir : path, optional
        Region cache of the explicit MPC.
    progress : callable, optional
        ``progress(regions, queue, elapsed)`` while a partition is built; may have ``waiting()``.

    Returns
    -------
    ScenarioOutcome
    """
    from dipctl.simulation import simulate

    start = time.perf_counter()
    results = {}
    for name in scenario.controllers:
        kwargs = {}
        if name == "empc":
            kwargs = {"cache_dir": cache_dir}
            if progress is not None:
                kwargs.update(progress=progress, on_wait=getattr(progress, "waiting", None))
        results[name] = simulate(scenario, name, **kwargs)
    verify = run_verify(scenario, cache_dir, progress) if _needs_verify(scenario) else None
    metrics = {name: r.metrics for name, r in results.items()}
    evaluated = [
        evaluate(exp, metrics, verify, scenario.line_of(("expectations", i)))
        for i, exp in enumerate(scenario.parsed_expectations())
    ]
    return ScenarioOutcome(scenario, results, verify, evaluated, time.perf_counter() - start)


def run_comparisons(paths, cache_dir=None, progress=None) -> list[ScenarioOutcome]:
    """Expand, validate (all first) and run several scenarios.

    Parameters
    ----------
    paths : list of str
        Paths, packaged names or glob patterns (see :func:`expand_scenario_args`).
    cache_dir : path, optional
    progress : callable, optional
        See :func:`run_scenario`.

    Returns
    -------
    list of ScenarioOutcome

    Raises
    ------
    InputError or ScenarioError
        Before anything runs, when any argument or scenario is invalid.
    """
    scenarios = load_scenarios(expand_scenario_args(paths))
    return [run_scenario(sc, cache_dir, progress) for sc in scenarios]


# --------------------------------------------------------------------------------------------
# Output


def scenario_document(outcome: ScenarioOutcome) -> dict:
    """The JSON document of one scenario (as ``compare --json``), with expectations and ok."""
    doc = {
        "scenario": outcome.scenario.name,
        "source": str(outcome.scenario.source),
        "controllers": {n: {"metrics": r.metrics} for n, r in outcome.results.items()},
        "timing_metrics": list(TIMING_METRICS),
    }
    if outcome.verify is not None:
        doc["verify"] = outcome.verify
    doc["expectations"] = [r.document() for r in outcome.expectations]
    doc["ok"] = outcome.ok
    return json_safe(doc)


def junit_xml(outcomes: list[ScenarioOutcome]) -> str:
    """JUnit XML: one test suite per scenario, one test case per expectation.

    A failed expectation has a ``<failure>`` whose message carries the numbers.

    Returns
    -------
    str
        The XML document (UTF-8 declaration included).
    """
    total = sum(len(o.expectations) for o in outcomes)
    failures = sum(not r.ok for o in outcomes for r in o.expectations)
    root = ET.Element("testsuites", name="dipctl", tests=str(total), failures=str(failures),
                      errors="0", time=f"{sum(o.seconds for o in outcomes):.3f}")
    for o in outcomes:
        sc = o.scenario
        suite = ET.SubElement(
            root, "testsuite", name=sc.name, tests=str(len(o.expectations)),
            failures=str(sum(not r.ok for r in o.expectations)), errors="0", skipped="0",
            time=f"{o.seconds:.3f}", file=str(sc.source))
        props = ET.SubElement(suite, "properties")
        ET.SubElement(props, "property", name="source", value=str(sc.source))
        ET.SubElement(props, "property", name="controllers", value=",".join(sc.controllers))
        for r in o.expectations:
            case = ET.SubElement(suite, "testcase", classname=f"dipctl.{sc.name}",
                                 name=r.expectation.text, file=str(sc.source), time="0")
            if r.line:
                case.set("line", str(r.line))
            if not r.ok:
                failure = ET.SubElement(case, "failure", message=r.message,
                                        type="ExpectationFailed")
                failure.text = (f"{sc.source}:{r.line or 0}: {r.message}\n"
                                f"found {format_value(r.found)}, bound {format_value(r.bound)}")
            elif r.expectation.is_timing:
                ET.SubElement(case, "system-out").text = r.message
    ET.indent(root)
    return ET.tostring(root, encoding="unicode", xml_declaration=True) + "\n"


def summary_table(outcomes: list[ScenarioOutcome]):
    """A rich table of every expectation: scenario, expectation, found, bound, result."""
    from rich.table import Table

    table = Table(title="expectations", title_justify="left")
    for col, justify in (("scenario", "left"), ("expectation", "left"), ("found", "right"),
                         ("bound", "right"), ("result", "left")):
        table.add_column(col, justify=justify)
    for o in outcomes:
        for r in o.expectations:
            result = "[green]pass[/]" if r.ok else "[bold red]FAIL[/]"
            if r.expectation.is_timing:
                result += " ⏱"
            table.add_row(o.scenario.name, r.expectation.text, format_value(r.found),
                          format_value(r.bound), result)
    return table


def _verify_table(outcome: ScenarioOutcome):
    from rich.table import Table

    from dipctl.cli import fmt

    t = Table(title=f"{outcome.scenario.name}: explicit law vs online QP", title_justify="left",
              show_header=False)
    t.add_column("")
    t.add_column("", justify="right")
    for key in VERIFY_METRICS:
        t.add_row(key.replace("_", " "), fmt(outcome.verify.get(key)))
    return t


def render_outcomes(outcomes: list[ScenarioOutcome], console) -> None:
    """Print one metrics table per scenario, then the summary of every expectation."""
    from dipctl.cli import metrics_table

    for o in outcomes:
        sc = o.scenario
        title = f"{sc.name}: {sc.description}" if sc.description else sc.name
        console.print(metrics_table(title, o.metrics))
        if o.verify is not None:
            console.print(_verify_table(o))
    console.print("⏱ timing metrics vary from run to run.", style="dim")
    results = [r for o in outcomes for r in o.expectations]
    if not results:
        return
    console.print(summary_table(outcomes))
    for o in outcomes:
        for r in o.expectations:
            if not r.ok:
                console.print(f"FAILED {o.scenario.name} ({o.scenario.source}:{r.line or 0}): "
                              f"{r.message}", markup=False, highlight=False, soft_wrap=True,
                              style="bold red")
    passed = sum(r.ok for r in results)
    console.print(f"{passed} of {len(results)} expectations passed", markup=False,
                  highlight=False)


class _Progress:
    """A rich progress display on a console while a partition is built (only on a terminal)."""

    def __init__(self, console, enabled: bool):
        self.console = console
        self.enabled = bool(enabled and console is not None and console.is_terminal)
        self.progress = None
        self.task = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.progress is not None:
            self.progress.stop()
            self.progress = None
            self.task = None

    def _start(self):
        if self.enabled and self.progress is None:
            from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

            self.progress = Progress(SpinnerColumn(), TextColumn("{task.description}"),
                                     TextColumn("regions {task.fields[regions]}"),
                                     TimeElapsedColumn(), console=self.console, transient=True)
            self.progress.start()
            self.task = self.progress.add_task("building regions", regions=0, total=None)

    def __call__(self, regions, queue, elapsed):
        self._start()
        if self.task is not None:
            self.progress.update(self.task, regions=regions)

    def waiting(self):
        self._start()
        if self.task is not None:
            self.progress.update(self.task, description="waiting for another process building "
                                 "the same partition")


def _check_out(out: Path | None) -> None:
    if out is not None and out.suffix.lower() not in (".h5", ".hdf5", ".csv"):
        raise InputError(f"--out: {out}: extension must be .h5, .hdf5 or .csv")


def _check_junit(junit: Path | None) -> None:
    if junit is None:
        return
    junit = Path(junit)
    if junit.is_dir():
        raise InputError(f"--junit: {junit}: is a directory; give a file name")
    if not junit.parent.is_dir():
        raise InputError(f"--junit: {junit}: folder {junit.parent} does not exist")


def _write_out(out: Path, outcomes: list[ScenarioOutcome]) -> list[Path]:
    from dipctl.io import write_trajectories

    written = []
    for o in outcomes:
        path = out if len(outcomes) == 1 else out.with_name(
            f"{out.stem}-{o.scenario.name}{out.suffix}")
        write_trajectories(path, o.results)
        written.append(path)
    return written


def compare_command(scenarios: list[str], *, cache_dir, as_json: bool, junit: Path | None,
                    check: bool, out_console, err_console, out: Path | None = None) -> int:
    """``dipctl compare``: run several scenarios, report, write JUnit; return the exit code.

    Every argument and scenario is validated before anything runs, so an input error anywhere
    wins over a failed expectation.

    Parameters
    ----------
    scenarios : list of str
        Paths, packaged names or glob patterns; empty for the default packaged scenario.
    cache_dir : path or None
        Region cache of the explicit MPC.
    as_json : bool
        Print one JSON document on stdout instead of tables: the scenario's document with
        ``expectations`` and ``ok`` for one scenario, ``{"ok", "scenarios": [...]}`` for several.
    junit : Path or None
        Write JUnit XML there.
    check : bool
        Return 3 when an expectation fails (otherwise failures are shown and 0 is returned).
    out_console, err_console : rich.console.Console
        Where tables, and progress and notes, go.
    out : Path or None
        Write the trajectories (.h5/.hdf5/.csv); with several scenarios, one file each named
        ``STEM-SCENARIO.SUFFIX``.

    Returns
    -------
    int
        0, or 3 (``check`` and an expectation failed).

    Raises
    ------
    InputError, ScenarioError
        Invalid arguments or scenarios (exit code 2), before anything runs.
    """
    from dipctl import __version__

    out = Path(out) if out is not None else None
    junit = Path(junit) if junit is not None else None
    _check_out(out)
    _check_junit(junit)
    loaded = load_scenarios(expand_scenario_args(scenarios))
    with _Progress(err_console, not as_json) as bar:
        outcomes = [run_scenario(sc, cache_dir, bar) for sc in loaded]
    ok = all(o.ok for o in outcomes)
    written = _write_out(out, outcomes) if out is not None else []
    if junit is not None:
        junit.write_text(junit_xml(outcomes), encoding="utf-8")
    if as_json:
        docs = [scenario_document(o) for o in outcomes]
        body = docs[0] if len(docs) == 1 else {"ok": ok, "scenarios": docs}
        doc = {"dipctl_version": __version__, **json_safe(body)}
        sys.stdout.write(json.dumps(doc, indent=2, allow_nan=False) + "\n")
        sys.stdout.flush()
    else:
        render_outcomes(outcomes, out_console)
        for path in written:
            out_console.print(f"trajectories written to {path}", markup=False, highlight=False)
        if junit is not None:
            out_console.print(f"JUnit XML written to {junit}", markup=False, highlight=False)
    if not ok and check:
        if err_console is not None and not as_json:
            failed = sum(not r.ok for o in outcomes for r in o.expectations)
            err_console.print(f"check failed: {failed} expectation(s) failed", markup=False,
                              highlight=False)
        return EXIT_CHECK
    return EXIT_OK
