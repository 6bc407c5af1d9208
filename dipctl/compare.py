"""``dipctl compare`` as data: run scenarios, evaluate their expectations, JSON and JUnit XML.

:func:`run_compare` is what the command calls: expand the scenario arguments (paths, packaged
names or glob patterns), validate every scenario first (an input error anywhere wins), run them,
evaluate their expectations (:mod:`dipctl.expectations`), write the trajectories and the JUnit
XML, and return a :class:`Comparison`. It prints nothing: the tables are drawn by
:mod:`dipctl.console` and the JSON document is written by the command line.

The grammar and the evaluation of one expectation stay in :mod:`dipctl.expectations`, which
:mod:`dipctl.scenario` uses to validate a file; this module sits above both, so neither imports
the other back.
"""

from __future__ import annotations

import glob
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dipctl.errors import EXIT_CHECK, EXIT_OK, InputError
from dipctl.expectations import VERIFY, ExpectationResult, evaluate, format_value
from dipctl.metrics import TIMING_METRICS, json_safe

__all__ = [
    "VERIFY_SAMPLES",
    "Comparison",
    "ScenarioOutcome",
    "expand_scenario_args",
    "load_scenarios",
    "run_scenario",
    "run_comparisons",
    "run_compare",
    "is_study_case",
    "scenario_document",
    "compare_document",
    "junit_xml",
    "check_out",
]

#: Random states of the ``verify`` check (as ``dipctl verify``'s default), fixed seed 0.
VERIFY_SAMPLES = 2000
VERIFY_SEED = 0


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
    claims : bool
        The scenario is one of the packaged study cases (:func:`is_study_case`), whose
        expectations are what the study claims rather than checks of the user's.
    warnings : list of str
        Initial states or disturbances outside the partition's box
        (:func:`dipctl.explicit.box_warnings`), when the scenario runs ``empc``.
    """

    scenario: Any
    results: dict
    verify: dict | None = None
    expectations: list[ExpectationResult] = field(default_factory=list)
    seconds: float = 0.0
    claims: bool = False
    warnings: list[str] = field(default_factory=list)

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
    """The ``verify`` findings of a scenario's explicit MPC (:func:`dipctl.verify.
    verify_scenario`: box states and every closed-loop state), with ``VERIFY_SAMPLES``
    uniform states."""
    from dipctl.verify import verify_scenario

    return verify_scenario(scenario, cache_dir, samples=VERIFY_SAMPLES, seed=VERIFY_SEED,
                           build_progress=progress,
                           on_wait=getattr(progress, "waiting", None))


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
    from dipctl.explicit import box_warnings

    warn = box_warnings(scenario) if "empc" in scenario.controllers else []
    return ScenarioOutcome(scenario, results, verify, evaluated, time.perf_counter() - start,
                           claims=is_study_case(scenario), warnings=warn)


def run_scenarios(scenarios, cache_dir=None, progress=None, executor=None,
                  task_progress=None) -> list[ScenarioOutcome]:
    """:func:`run_scenario` for each scenario, here or each as one task on Dask workers.

    Parameters
    ----------
    scenarios : list of Scenario
    cache_dir, progress
        See :func:`run_scenario` (``progress``, the build's, only here: a worker's build has
        no bar).
    executor : None, "local", "dask", DaskExecutor, DaskSession or distributed.Client
        Where the scenarios run (:mod:`dipctl.executor`). On Dask each worker builds or loads
        the explicit partition in ``cache_dir`` as seen from the worker (shared with this
        process on one machine or a shared file system; the cache's lock lets two workers
        that need the same partition build it once).
    task_progress : callable, optional
        ``task_progress(done, total)`` in scenarios, as each one comes back from Dask.

    Returns
    -------
    list of ScenarioOutcome
        In the order given, whichever finished first.
    """
    from dipctl.executor import dask_session, is_local

    if is_local(executor):
        return [run_scenario(sc, cache_dir, progress) for sc in scenarios]
    outcomes = [None] * len(scenarios)
    done = [0]

    def on_result(i, outcome):
        outcomes[i] = outcome
        done[0] += 1
        if task_progress is not None:
            task_progress(done[0], len(scenarios))

    def describe(i):
        return f"scenario {scenarios[i].name} ({scenarios[i].source})"

    with dask_session(executor) as session:
        session.stream(run_scenario, [(sc, cache_dir, None) for sc in scenarios], on_result,
                       describe)
    return outcomes


def run_comparisons(paths, cache_dir=None, progress=None, executor=None) -> list[ScenarioOutcome]:
    """Expand, validate (all first) and run several scenarios.

    Parameters
    ----------
    paths : list of str
        Paths, packaged names or glob patterns (see :func:`expand_scenario_args`).
    cache_dir : path, optional
    progress : callable, optional
        See :func:`run_scenario`.
    executor : optional
        See :func:`run_scenarios`.

    Returns
    -------
    list of ScenarioOutcome

    Raises
    ------
    InputError or ScenarioError
        Before anything runs, when any argument or scenario is invalid.
    """
    scenarios = load_scenarios(expand_scenario_args(paths))
    return run_scenarios(scenarios, cache_dir, progress, executor)



def is_study_case(scenario) -> bool:
    """True for the packaged study cases ``paper-case1`` .. ``paper-case4`` (or a byte-identical
    copy, such as the repository's ``scenarios/paper-case1.yaml``).

    Their expectations are the study's claims (the explicit MPC stabilises, holds the cart
    limit, beats LQR), kept so that the reproduction is measured against them; several do not
    hold in our reproduction (docs/reproduction.md). An edited copy is the user's own scenario,
    and its expectations are the user's checks.
    """
    import re

    from dipctl.scenario import packaged_scenario_dir

    name = getattr(scenario, "name", "")
    source = getattr(scenario, "source", None)
    if not re.fullmatch(r"paper-case\d+", name or "") or source is None:
        return False
    packaged = packaged_scenario_dir() / f"{name}.yaml"
    try:
        return Path(source).read_bytes() == packaged.read_bytes()
    except OSError:
        return False


# --------------------------------------------------------------------------------------------
# Documents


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
    if outcome.warnings:
        doc["warnings"] = list(outcome.warnings)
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



# --------------------------------------------------------------------------------------------
# The command


def check_out(out: Path | None, option: str = "--out") -> None:
    """An output file of trajectories: .h5, .hdf5 or .csv, in a folder that exists.

    Checked before anything runs, so a typo costs nothing, and named as the user wrote it
    (otherwise h5py's "unable to create file" would be the message, after the whole run).
    """
    if out is None:
        return
    out = Path(out)
    if out.is_dir():
        raise InputError(f"{option}: {out}: is a directory; give a file name")
    if out.suffix.lower() not in (".h5", ".hdf5", ".csv"):
        raise InputError(f"{option}: {out}: extension must be .h5, .hdf5 or .csv")
    if not out.parent.is_dir():
        raise InputError(f"{option}: {out}: folder {out.parent} does not exist")


def _check_junit(junit: Path | None) -> None:
    if junit is None:
        return
    junit = Path(junit)
    if junit.is_dir():
        raise InputError(f"--junit: {junit}: is a directory; give a file name")
    if not junit.parent.is_dir():
        raise InputError(f"--junit: {junit}: folder {junit.parent} does not exist")


def _write_out(out: Path, outcomes: list[ScenarioOutcome], cache_dir=None) -> list[Path]:
    from dipctl.io import write_trajectories

    written = []
    for o in outcomes:
        path = out if len(outcomes) == 1 else out.with_name(
            f"{out.stem}-{o.scenario.name}{out.suffix}")
        laws = None
        if "empc" in o.results:  # region and active set per step (from the cached law)
            from dipctl.explicit import explicit_law

            laws = {"empc": explicit_law(o.scenario, cache_dir)}
        write_trajectories(path, o.results, laws=laws)
        written.append(path)
    return written


@dataclass
class Comparison:
    """What ``dipctl compare`` ran and wrote.

    Attributes
    ----------
    outcomes : list of ScenarioOutcome
    written : list of Path
        The trajectory files written (``out``).
    junit : Path or None
        The JUnit XML file written.
    check : bool
        Whether a failed expectation fails the run (``--check``).
    """

    outcomes: list[ScenarioOutcome]
    written: list[Path] = field(default_factory=list)
    junit: Path | None = None
    check: bool = False

    @property
    def ok(self) -> bool:
        """True when every expectation of every scenario holds."""
        return all(o.ok for o in self.outcomes)

    @property
    def failed(self) -> int:
        """The number of expectations that failed."""
        return sum(not r.ok for o in self.outcomes for r in o.expectations)

    @property
    def exit_code(self) -> int:
        """0, or 3 when ``check`` and an expectation failed."""
        return EXIT_CHECK if self.check and not self.ok else EXIT_OK


def run_compare(scenarios: list[str], *, cache_dir=None, junit: Path | None = None,
                check: bool = False, out: Path | None = None, progress=None,
                executor=None, task_progress=None) -> Comparison:
    """``dipctl compare`` without the printing: run several scenarios, write the files.

    Every argument and scenario is validated before anything runs, so an input error anywhere
    wins over a failed expectation.

    Parameters
    ----------
    scenarios : list of str
        Paths, packaged names or glob patterns; empty for the default packaged scenario.
    cache_dir : path or None
        Region cache of the explicit MPC.
    junit : Path or None
        Write JUnit XML there.
    check : bool
        A failed expectation fails the run (:attr:`Comparison.exit_code` 3).
    out : Path or None
        Write the trajectories (.h5/.hdf5/.csv); with several scenarios, one file each named
        ``STEM-SCENARIO.SUFFIX``.
    progress : callable, optional
        ``progress(regions, queue, elapsed)`` while a partition is built; may have ``waiting()``.
    executor, task_progress : optional
        Run each scenario as a Dask task (:func:`run_scenarios`); the same outcomes, tables,
        JSON and JUnit (but for the measured times).

    Returns
    -------
    Comparison

    Raises
    ------
    InputError, ScenarioError
        Invalid arguments or scenarios (exit code 2), before anything runs.
    """
    out = Path(out) if out is not None else None
    junit = Path(junit) if junit is not None else None
    check_out(out)
    _check_junit(junit)
    loaded = load_scenarios(expand_scenario_args(scenarios))
    outcomes = run_scenarios(loaded, cache_dir, progress, executor, task_progress)
    written = _write_out(out, outcomes, cache_dir) if out is not None else []
    if junit is not None:
        junit.write_text(junit_xml(outcomes), encoding="utf-8")
    return Comparison(outcomes, written, junit, check)


def compare_document(comparison: Comparison) -> dict:
    """The ``--json`` document: one scenario's document, or ``{"ok", "scenarios": [...]}``."""
    docs = [scenario_document(o) for o in comparison.outcomes]
    body = docs[0] if len(docs) == 1 else {"ok": comparison.ok, "scenarios": docs}
    return json_safe(body)
