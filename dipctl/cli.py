"""The ``dipctl`` command line: parse, call the library, print.

Human output goes to stdout as rich tables; progress and warnings go to stderr; ``--json`` prints
exactly one JSON document on stdout (errors included, usage errors too). Exit codes are in
:mod:`dipctl.errors`. The tables, number formats and progress bars are :mod:`dipctl.console`'s.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import traceback
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.table import Table
from typer.core import TyperCommand, TyperGroup

from dipctl import __version__
from dipctl.console import (
    BuildProgress,
    fmt,
    fraction_progress,
    key_value_table,
    metrics_table,
    render_outcomes,
    say,
    stderr_console,
    stdout_console,
    steps_progress,
    verify_table,
)
from dipctl.errors import EXIT_CHECK, EXIT_FAILURE, EXIT_INPUT, CheckFailed, InputError, Stopped
from dipctl.metrics import json_safe


class _Flags:
    """Commands whose usage errors honour ``--json``, and whose flags show no ``<bool>`` type.

    A usage error (an unknown option, a bad value) is found while the arguments are parsed,
    before the command's own error handling runs; with ``--json`` among the arguments it is
    printed as the one JSON error document, like every other error.
    """

    def get_params(self, ctx):
        params = super().get_params(ctx)
        for p in params:
            # typer's help shows a flag's type (<bool>) unless it has a metavar; a flag takes
            # no value, so it gets an empty one.
            if getattr(p, "is_flag", False) and p.metavar is None:
                p.metavar = ""
        return params

    def parse_args(self, ctx, args):
        as_json = "--json" in args
        try:
            return super().parse_args(ctx, args)
        except typer.TyperException as exc:  # click's UsageError and BadParameter
            _usage_error_as_json(ctx, exc, as_json)
            raise


def _usage_error_as_json(ctx, exc, as_json: bool) -> None:
    """With --json, print a usage error as the JSON error document and exit with its code."""
    if not as_json or not hasattr(exc, "exit_code"):
        return
    message = f"{exc.format_message()} ({ctx.command_path} -h for help)"
    _emit_json({"error": {"code": exc.exit_code, "message": message}})
    raise typer.Exit(exc.exit_code) from None


class _Command(_Flags, TyperCommand):
    pass


class _Group(_Flags, TyperGroup):
    def resolve_command(self, ctx, args):
        try:
            return super().resolve_command(ctx, args)
        except typer.TyperException as exc:  # an unknown command
            _usage_error_as_json(ctx, exc, "--json" in args)
            raise


app = typer.Typer(
    name="dipctl",
    cls=_Group,
    help="Explicit MPC vs LQR for the double inverted pendulum on a cart.",
    add_completion=True,
    no_args_is_help=True,
    context_settings={"help_option_names": ["-h", "--help"]},
    pretty_exceptions_enable=False,
)

_state = {"debug": False}

ScenarioArg = Annotated[
    str | None,
    typer.Argument(help="Scenario YAML file or packaged scenario name (default: paper-case1)."),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON document on stdout.")]
CacheDirOpt = Annotated[Path | None, typer.Option("--cache-dir",
                                                  help="Cache folder (default ./regions_cache).")]


ExecutorOpt = Annotated[str, typer.Option("--executor", help="local (default: this machine) "
                                          "or dask (docs/distributed.md).")]
SchedulerOpt = Annotated[str | None, typer.Option(
    "--scheduler", help="With --executor dask: tcp://HOST:PORT of a running scheduler "
                        "(default: start a local cluster on 127.0.0.1).")]
WorkersOpt = Annotated[int | None, typer.Option(
    "--workers", help="With --executor dask: worker processes of the local cluster "
                      "(default: the CPUs).")]

_out = stdout_console
_err = stderr_console


@contextmanager
def _executor(kind, scheduler, workers, as_json):
    """The session of --executor/--scheduler/--workers (None: local) for one command; a cluster
    started for it is closed on the way out, Ctrl-C included."""
    from dipctl.executor import dask_session, executor_from_options

    spec = executor_from_options(kind, scheduler, workers)
    note = None if as_json else (lambda line: say(_err(), line))
    with dask_session(spec, on_start=note) as session:
        yield session


def _emit_json(doc: dict) -> None:
    doc = {"dipctl_version": __version__, **json_safe(doc)}
    sys.stdout.write(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    sys.stdout.flush()


def _fail(code: int, lines: list[str], as_json: bool) -> None:
    if as_json:
        _emit_json({"error": {"code": code, "message": "\n".join(lines)}})
    else:
        err = _err()
        for line in lines:  # soft_wrap: one problem stays on one line at any terminal width
            say(err, line)
    raise typer.Exit(code)


def _run(as_json: bool, fn):
    """Call fn(), turning every failure into a one-line message and the right exit code."""
    from dipctl.scenario import ScenarioError

    try:
        return _quiet(fn)
    except typer.Exit:
        raise
    except (ScenarioError, InputError) as exc:
        problems = getattr(exc, "problems", None) or [str(exc)]
        _fail(EXIT_INPUT, problems, as_json)
    except CheckFailed as exc:
        _fail(EXIT_CHECK, [f"check failed: {exc}"], as_json)
    except KeyboardInterrupt:
        _fail(EXIT_FAILURE, ["interrupted"], as_json)
    except Stopped as exc:
        _fail(EXIT_FAILURE, [str(exc).splitlines()[0]], as_json)
    except Exception as exc:  # the contract: one line, a traceback only with --debug
        if _state["debug"]:
            traceback.print_exc()
        message = f"error: {type(exc).__name__}: {exc}".splitlines()[0]
        _fail(EXIT_FAILURE, [message], as_json)


def _quiet(fn):
    """fn() with numpy's and scipy's warnings kept off the terminal (the checks that matter
    are dipctl's own); dipctl's own warnings (an engine result that failed its check) are
    printed as one line each on stderr."""
    import warnings

    with warnings.catch_warnings(record=True) as caught, np.errstate(all="ignore"):
        warnings.simplefilter("always")
        result = fn()
    if not caught:
        return result
    from dipctl.mpqp import AccuracyWarning  # (only when there is something to show)

    for w in caught:
        if issubclass(w.category, AccuracyWarning):
            say(_err(), f"warning: {str(w.message).splitlines()[0]}")
    return result


def _version_callback(value: bool):
    if value:
        typer.echo(f"dipctl {__version__}")
        raise typer.Exit()


@app.callback()
def main_callback(
    version: Annotated[bool, typer.Option("--version", callback=_version_callback,
                                          is_eager=True, help="Print the version.")] = False,
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks on failure.")] = False,
):
    """Design, verify and compare controllers for the double inverted pendulum on a cart."""
    _state["debug"] = debug


# -- commands -------------------------------------------------------------------------------
@app.command()
def validate(scenario: Annotated[str, typer.Argument(help="Scenario YAML file.")],
             as_json: JsonOpt = False):
    """Check a scenario file without running it."""
    from dipctl.scenario import load_scenario

    sc = _run(as_json, lambda: load_scenario(scenario))
    if as_json:
        _emit_json({"scenario": sc.name, "valid": True, "source": str(sc.source)})
    else:
        say(_out(), f"{sc.source}: ok ({sc.name})")


@app.command()
def schema():
    """Print the JSON Schema of scenario files."""
    from dipctl.scenario import scenario_json_schema

    sys.stdout.write(json.dumps(scenario_json_schema(), indent=2) + "\n")


def _controller_options(name: str, cache_dir, bar) -> dict:
    """Factory options of a controller: the explicit MPC needs its cache and a progress bar."""
    if name != "empc":
        return {}
    return {"cache_dir": cache_dir, "progress": bar, "on_wait": bar.waiting}


@app.command()
def simulate(
    scenario: ScenarioArg = None,
    controller: Annotated[str, typer.Option("--controller", "-c",
                                            help="lqr | mpc | empc")] = "lqr",
    out: Annotated[Path | None, typer.Option("--out", help="Write the trajectory: .h5 or .csv")]
    = None,
    plot: Annotated[Path | None, typer.Option("--plot", help="Draw the run: .png or .svg")]
    = None,
    cache_dir: CacheDirOpt = None,
    as_json: JsonOpt = False,
):
    """Simulate one controller on the nonlinear plant."""
    from dipctl.closed_loop import run as run_loop
    from dipctl.compare import check_out
    from dipctl.controllers import CONTROLLER_NAMES
    from dipctl.scenario import load_scenario
    from dipctl.simulation import resolve_controller

    def work():
        if controller not in CONTROLLER_NAMES:
            raise InputError(f"--controller: unknown controller {controller!r} "
                             f"(expected one of {', '.join(CONTROLLER_NAMES)})")
        check_out(out)
        _check_figure_path("--plot", plot)
        sc = load_scenario(scenario)
        with BuildProgress(not as_json, "building regions") as bar:
            ctrl = resolve_controller(sc, controller,
                                      **_controller_options(controller, cache_dir, bar))
            res = run_loop(sc, ctrl)
        # The explicit MPC's law: its region and active set per step go into the file.
        laws = {controller: ctrl.law} if hasattr(ctrl, "law") else {}
        if out is not None:
            from dipctl.io import write_trajectories

            write_trajectories(out, {controller: res}, laws)
        if plot is not None:
            from dipctl import plots

            plots.save(plots.scenario_response_figure(sc, {controller: res}, laws.get(controller)),
                       plot)
        return sc, res

    sc, res = _run(as_json, work)
    doc = {"scenario": sc.name, "controllers": {res.controller: {"metrics": res.metrics}}}
    if as_json:
        _emit_json(doc)
    else:
        _out().print(metrics_table(f"{sc.name}: {sc.description}".rstrip(": "),
                                   {res.controller: res.metrics}))
        if out is not None:
            say(_out(), f"trajectory written to {out}")
        if plot is not None:
            say(_out(), f"figure written to {plot}")


def _check_figure_path(option: str, path) -> None:
    """A figure goes to an existing folder as .png or .svg (an input error otherwise)."""
    if path is None:
        return
    from dipctl.plots import FORMATS

    if path.suffix.lower() not in FORMATS:
        raise InputError(f"{option}: {path}: a figure is {' or '.join(FORMATS)}")
    if not path.parent.is_dir():
        raise InputError(f"{option}: {path.parent}: no such folder")


@app.command()
def compare(
    scenarios: Annotated[list[str] | None, typer.Argument(
        help="Scenario files, packaged names or glob patterns (default: paper-case1).")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Write trajectories: .h5 or .csv")]
    = None,
    cache_dir: CacheDirOpt = None,
    junit: Annotated[Path | None, typer.Option("--junit", help="Write JUnit XML here.")] = None,
    check: Annotated[bool, typer.Option("--check",
                                        help="Exit 3 when an expectation fails.")] = False,
    executor: ExecutorOpt = "local",
    scheduler: SchedulerOpt = None,
    workers: WorkersOpt = None,
    as_json: JsonOpt = False,
):
    """Run every controller of each scenario, print their metrics and check the expectations.

    Without --check, the packaged study cases' expectations (the study's claims) are shown
    apart, reproduced or not; with --check every expectation gates the exit code.
    """
    from dipctl.compare import compare_document, run_compare

    def work():
        with _executor(executor, scheduler, workers, as_json) as session, \
                BuildProgress(not as_json) as bar, \
                fraction_progress("scenarios", enabled=not as_json and session is not None) \
                as done:
            return run_compare(scenarios or [], cache_dir=cache_dir, junit=junit, check=check,
                               out=out, progress=bar, executor=session, task_progress=done)

    result = _run(as_json, work)
    if as_json:
        _emit_json(compare_document(result))
    else:
        o = _out()
        for outcome in result.outcomes:
            for line in outcome.warnings:
                say(_err(), f"warning: {line}")
        render_outcomes(result.outcomes, o, check=check)
        for path in result.written:
            say(o, f"trajectories written to {path}")
        if result.junit is not None:
            say(o, f"JUnit XML written to {result.junit}")
        if result.exit_code:
            say(_err(), f"check failed: {result.failed} expectation(s) failed")
    if result.exit_code:
        raise typer.Exit(result.exit_code)


# -- explicit MPC ---------------------------------------------------------------------------


def _build(scenario_arg, cache_dir, force, as_json, max_regions=None, time_limit=None,
           executor=None):
    from dipctl.explicit import build_partition
    from dipctl.mpqp import BuildLimitError
    from dipctl.scenario import load_scenario

    sc = load_scenario(scenario_arg)
    with BuildProgress(not as_json, f"building regions for {sc.name}") as bar:
        try:
            res = build_partition(sc, cache_dir, force=force, progress=bar, on_wait=bar.waiting,
                                  max_regions=max_regions, time_limit=time_limit,
                                  executor=executor)
        except BuildLimitError as exc:
            raise Stopped(str(exc)) from None  # already says "mpQP build stopped: ..."
    if not as_json:
        from dipctl.explicit import box_warnings

        for line in box_warnings(sc):
            say(_err(), f"warning: {line}")
    return sc, res


def _active_set_counts(res) -> list[tuple[str, int]]:
    labels = res.problem.row_labels
    counts: dict[str, int] = {}
    for row in res.partition.active:
        name = ", ".join(labels[j] for j in np.flatnonzero(row)) or "(none: unconstrained)"
        counts[name] = counts.get(name, 0) + 1
    return sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))


def _build_doc(sc, res) -> dict:
    from dipctl.design import closed_loop_pole_moduli

    part = res.partition
    stats = res.provenance.get("stats", {})
    build_seconds = stats.get("build_seconds", part.stats.get("build_seconds"))
    return {
        "scenario": sc.name,
        "regions": int(part.n_regions),
        "box": {"lower": part.lower.tolist(), "upper": part.upper.tolist()},
        "tolerance": float(part.tol),
        "constraints": int(res.problem.n_constraints),
        # theta: the state (relative to the setpoint), then the setpoint and the previous
        # input where they are parameters of the law
        "parameters": list(res.problem.parameter_names),
        "terminal_facets": res.problem.terminal_facets,
        "lps": int(part.stats.get("lps", 0)),
        "qps": int(part.stats.get("qps", 0)),
        "build_seconds": build_seconds,
        "load_seconds": res.load_seconds if res.cache_hit else None,
        "cache_hit": bool(res.cache_hit),
        "stored": bool(res.stored),
        "cache_file": str(res.path) if res.stored else None,
        "key": res.key,
        "lqr_gain": res.problem.lqr.K.ravel().tolist(),
        # |closed-loop poles|, slowest first: the LQR's and the unconstrained MPC law's
        "closed_loop_pole_moduli": closed_loop_pole_moduli(res.problem),
        # the partition's own check (dipctl.mpqp.check_partition) and its cover of the
        # scenario's closed loop (regions kept however thin)
        "coverage": part.stats.get("coverage"),
        "coverage_samples": part.stats.get("coverage_samples"),
        # with regions.coverage: the target, the share the refinement measured on its last
        # confirmation (a fresh sample, the partition frozen) and that share's 95 % lower
        # bound, the feasible states behind them, and whether the bound meets the target
        "coverage_target": part.stats.get("coverage_target"),
        "coverage_estimate": part.stats.get("coverage_estimate"),
        "coverage_lower": part.stats.get("coverage_lower"),
        "coverage_estimate_samples": part.stats.get("coverage_estimate_samples"),
        "coverage_confirmed": part.stats.get("coverage_confirmed"),
        "coverage_met": part.stats.get("coverage_met"),
        "check_failed": part.stats.get("check_failed"),
        "cover_added": part.stats.get("cover_added"),
        # candidate active sets decided as the exact mirror image of one evaluated (a
        # centrally symmetric problem: dipctl.mpqp.symmetry), of all decided; 0 without it
        "mirrored": part.stats.get("mirrored"),
        "candidates": part.stats.get("candidates"),
        "active_sets": [{"active": a, "regions": n} for a, n in _active_set_counts(res)],
    }


def _target_rows(doc):
    """The coverage target's row of build-regions' table (none without a target)."""
    if doc["coverage_target"] is None:
        return []
    est, low = doc["coverage_estimate"], doc["coverage_lower"]
    verdict = "met" if doc["coverage_met"] else "NOT met"
    if est is None:
        return [("coverage target", f"{100 * doc['coverage_target']:g} %: {verdict}")]
    kind = "a frozen-partition sample" if doc["coverage_confirmed"] else "the search's window"
    return [("coverage target", f"{100 * doc['coverage_target']:g} %: {verdict} "
             f"({100 * est:.3f} %, 95 % lower bound {100 * (low or 0.0):.3f} %, on {kind} of "
             f"{doc['coverage_estimate_samples']} feasible states)")]


def _symmetry_rows(doc):
    """The symmetry's row of build-regions' table (none when it was not used, or for a
    partition from a cache file of an engine that did not record it)."""
    if not doc["mirrored"]:
        return []
    return [("mirror images (z(-x) = -z(x))",
             f"{doc['mirrored']} of {doc['candidates']} active sets, no solve")]


@app.command("build-regions")
def build_regions(
    scenario: ScenarioArg = None,
    cache_dir: CacheDirOpt = None,
    force: Annotated[bool, typer.Option("--force", help="Rebuild even if cached.")] = False,
    max_regions: Annotated[int | None, typer.Option("--max-regions", min=1,
                                                    help="Stop beyond this many regions.")] = None,
    time_limit: Annotated[float | None, typer.Option("--time-limit", min=0.001,
                                                     help="Stop after this many seconds.")] = None,
    executor: ExecutorOpt = "local",
    scheduler: SchedulerOpt = None,
    workers: WorkersOpt = None,
    as_json: JsonOpt = False,
):
    """Compute the explicit MPC's critical regions (or find them in the cache)."""
    def work():
        with _executor(executor, scheduler, workers, as_json) as session:
            return _build(scenario, cache_dir, force, as_json, max_regions, time_limit,
                          session)

    sc, res = _run(as_json, work)
    doc = _build_doc(sc, res)
    if as_json:
        _emit_json(doc)
        return
    out = _out()
    box = ", ".join(f"[{lo:g}, {hi:g}]" for lo, hi in zip(doc["box"]["lower"],
                                                             doc["box"]["upper"], strict=True))
    rows = [("critical regions", str(doc["regions"])),
            ("state box", box),
            ("thinness tolerance (scaled box)", f"{doc['tolerance']:g}"),
            ("constraints", str(doc["constraints"])),
            ("parameters", ", ".join(doc["parameters"])),
            ("terminal set facets", "—" if doc["terminal_facets"] is None
             else str(doc["terminal_facets"])),
            ("LPs / QPs solved", f"{doc['lps']} / {doc['qps']}"),
            *_symmetry_rows(doc),
            ("build time (s)", fmt(doc["build_seconds"])),
            ("coverage of the feasible box (sampled)", "—" if doc["coverage"] is None
             else f"{100 * doc['coverage']:.2f} % of {doc['coverage_samples']} states"),
            *_target_rows(doc),
            ("cache", ("hit, loaded in " + fmt(doc["load_seconds"]) + " s") if doc["cache_hit"]
             else "built and stored" if doc["stored"] else "built in memory, not stored"),
            ("cache file", doc["cache_file"] if doc["stored"] else "(none: folder not writable)")]
    out.print(key_value_table(f"{sc.name}: explicit MPC partition", rows))
    a = Table(title="active sets", title_justify="left")
    a.add_column("active constraints")
    a.add_column("regions", justify="right")
    for item in doc["active_sets"][:30]:
        a.add_row(item["active"], str(item["regions"]))
    if len(doc["active_sets"]) > 30:
        a.add_row(f"… {len(doc['active_sets']) - 30} more", "")
    out.print(a)


@app.command()
def verify(
    scenario: ScenarioArg = None,
    cache_dir: CacheDirOpt = None,
    samples: Annotated[int, typer.Option("--samples", min=0,
                                         help="Uniform random states in the box.")] = 20000,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the random states.")] = 0,
    as_json: JsonOpt = False,
):
    """Prove the explicit MPC against an exact solve of its QP (box and closed-loop states);
    exit 3 if a check fails."""
    from dipctl.scenario import load_scenario
    from dipctl.verify import verify_scenario

    def work():
        sc = load_scenario(scenario)
        with BuildProgress(not as_json, "building regions") as bar:
            doc = verify_scenario(sc, cache_dir, samples=samples, seed=seed,
                                  build_progress=bar, on_wait=bar.waiting)
        return sc, doc

    sc, report = _run(as_json, work)
    doc = {"scenario": sc.name, **report}
    if as_json:
        _emit_json(doc)
    else:
        stdout_console().print(verify_table(sc.name, doc))
    if not doc["ok"]:
        raise typer.Exit(EXIT_CHECK)


@app.command()
def report(
    scenarios: Annotated[list[str] | None, typer.Argument(
        help="Scenario files or packaged names (default: every packaged paper-*.yaml).")] = None,
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("report"),
    fmt: Annotated[str, typer.Option("--format", help="md, or html (report.md as well).")]
    = "md",
    cache_dir: CacheDirOpt = None,
):
    """Reproduce the study side by side: report.md (or .html) with figures and tables."""
    from dipctl.report import write_report
    from dipctl.scenario import load_scenario

    def run():
        if fmt not in ("md", "html"):
            raise InputError([f"--format: must be md or html, got {fmt!r}"])
        if out.exists() and not out.is_dir():
            raise InputError([f"--out: {out}: is a file; give a folder"])
        scs = [load_scenario(s) for s in scenarios or []]  # bad names fail before any work
        with steps_progress() as progress:
            return write_report(scs, out, fmt=fmt, cache_dir=cache_dir, progress=progress)

    path = _run(False, run)
    say(_out(), f"wrote {path}")


# -- speed: C export and batched sweeps ------------------------------------------------------


@app.command("export-c")
def export_c_cmd(
    scenario: ScenarioArg = None,
    out: Annotated[Path, typer.Option("--out", help="Folder for the C files (created).")] = ...,
    single: Annotated[bool, typer.Option("--float", help="Single precision (default double).")]
    = False,
    cache_dir: CacheDirOpt = None,
    as_json: JsonOpt = False,
):
    """Export the explicit law as self-contained C99: header, source and a test program."""
    from dipctl.export_c import export_c, usage_hint
    from dipctl.scenario import STATE_NAMES

    def work():
        sc, res = _build(scenario, cache_dir, False, as_json)
        paths = export_c(res.partition, out, scenario_name=sc.name, key=res.key,
                         precision="float" if single else "double", box_labels=STATE_NAMES)
        return sc, res, paths

    sc, res, paths = _run(as_json, work)
    doc = {"scenario": sc.name, "key": res.key, "regions": int(res.partition.n_regions),
           "precision": "float" if single else "double", "files": [str(p) for p in paths]}
    if as_json:
        _emit_json(doc)
        return
    o = _out()
    say(o, f"{sc.name}: {doc['regions']} regions, {doc['precision']}, key {res.key}")
    for p in paths:
        say(o, f"  wrote {p}")
    for line in usage_hint(paths, STATE_NAMES):
        say(o, f"  {line}")


@app.command("sweep")
def sweep_cmd(
    scenario: ScenarioArg = None,
    grid: Annotated[str | None, typer.Option(
        "--grid", help='One or two axes name:lo:hi:count, e.g. '
                       '"cart:-0.4:0.4:21,theta1_deg:-20:20:21".')] = None,
    samples: Annotated[int | None, typer.Option(
        "--samples", help="Random initial states in the partition's box.")] = None,
    controllers: Annotated[str, typer.Option(
        "--controllers", help="Comma-separated: lqr, empc, mpc (a QP per step).")] = "lqr,empc",
    seed: Annotated[int, typer.Option("--seed", help="Seed of the sampling.")] = 0,
    param_spread: Annotated[float | None, typer.Option(
        "--param-spread", help="Also vary masses and lengths by up to ±PCT % (8 draws).")]
    = None,
    cache_dir: CacheDirOpt = None,
    executor: ExecutorOpt = "local",
    scheduler: SchedulerOpt = None,
    workers: WorkersOpt = None,
    as_json: JsonOpt = False,
):
    """Simulate many initial states (and plant variations) at once; region of attraction."""
    from dipctl.scenario import load_scenario
    from dipctl.sweep import SWEEP_CONTROLLERS, parse_grid
    from dipctl.sweep import sweep as run_sweep

    def work():
        if (grid is None) == (samples is None):
            raise InputError("give exactly one of --grid and --samples")
        if samples is not None and samples < 1:
            raise InputError(f"--samples: must be >= 1, got {samples}")
        if param_spread is not None and not 0 <= param_spread < 100:
            raise InputError(f"--param-spread: must be in [0, 100), got {param_spread:g}")
        names = tuple(c.strip() for c in controllers.split(",") if c.strip())
        bad = [c for c in names if c not in SWEEP_CONTROLLERS]
        if bad or not names:
            raise InputError(f"--controllers: unknown {', '.join(bad) or '(none)'} "
                             f"(expected {', '.join(SWEEP_CONTROLLERS)})")
        if grid is not None:
            try:
                parse_grid(grid)
            except ValueError as exc:
                raise InputError(f"--grid: {exc}") from None
        sc = load_scenario(scenario)
        with _executor(executor, scheduler, workers, as_json) as session:
            if "empc" in names:  # build bar; the sweep then loads it
                _build(scenario, cache_dir, False, as_json, executor=session)
            # The bar only on a terminal: piped or captured stderr (CI logs) gets no bar frames.
            with fraction_progress("sweep", enabled=not as_json) as progress:
                res = run_sweep(sc, names, grid=grid, samples=samples, seed=seed,
                                param_spread=param_spread, cache_dir=cache_dir,
                                progress=progress, executor=session)
        return sc, res

    sc, res = _run(as_json, work)
    doc = res.to_dict()
    if as_json:
        _emit_json(doc)
        return
    summary = doc["controllers"]
    table = Table(title=f"{sc.name}: {doc['trajectories_per_controller']} trajectories of "
                        f"{res.duration:g} s")
    table.add_column("")
    for name in res.controllers:
        table.add_column(name, justify="right")

    def peak(row, key):
        # Over the stabilised trajectories only: say how many, so that one trivial start
        # stabilised (zero peaks) does not read as a perfect controller.
        v = row[key]
        if v is None:
            return "— (none stabilised)"
        return (f"{v['median']:.3g} / {v['p95']:.3g} / {v['max']:.3g} "
                f"(of {row['stabilized']})")

    rows = [("stabilised", lambda r: f"{r['stabilized']} ({r['share_stabilized']:.1%})"),
            ("|cart| ≤ limit held", lambda r: f"{r['cart_limit_held_share']:.1%}"),
            ("cart peak m (median / p95 / max)", lambda r: peak(r, "cart_peak_m")),
            ("θ1 peak deg", lambda r: peak(r, "theta1_peak_deg")),
            ("θ2 peak deg", lambda r: peak(r, "theta2_peak_deg")),
            ("peak |u| N", lambda r: peak(r, "u_peak")),
            ("steps outside the partition", lambda r: str(r["outside_partition_steps"])),
            ("wall time s", lambda r: f"{r['seconds']:.2f}")]
    for label, fn in rows:
        table.add_row(label, *(fn(summary[n]) for n in res.controllers))
    _out().print(table)
    _out().print("peaks over the stabilised trajectories (how many in brackets); --json, then "
                 "dipctl plot sweep, for the region-of-attraction map", style="dim")


plot_app = typer.Typer(cls=_Group, help="Draw a partition section, a response or a sweep.",
                       no_args_is_help=True,
                       context_settings={"help_option_names": ["-h", "--help"]})
app.add_typer(plot_app, name="plot")
FigureOpt = Annotated[Path, typer.Option("--out", help="The figure: .png (200 dpi) or .svg.")]


@plot_app.command("partition")
def plot_partition(
    scenario: ScenarioArg = None,
    plane: Annotated[str, typer.Option("--plane", help="Two state components, e.g. "
                                       "cart,theta1 (several planes: cart,theta1;theta1,theta2)")]
    = "cart,theta1",
    at: Annotated[str | None, typer.Option("--at", help='The fixed components, e.g. '
                                           '"theta2_deg=2,cart_velocity=0.1" (default 0).')]
    = None,
    color: Annotated[str, typer.Option("--color", help="active (by active set) or u0.")]
    = "active",
    out: FigureOpt = ...,
    cache_dir: CacheDirOpt = None,
):
    """The exact section of the explicit partition through a state, region by region."""
    from dipctl import plots
    from dipctl.sections import parse_plane, parse_state

    def work():
        _check_figure_path("--out", out)
        try:
            planes = [parse_plane(p) for p in plane.split(";")]
        except ValueError as exc:
            raise InputError(f"--plane: {exc}") from None
        try:
            point = None if at is None else parse_state(at)
        except ValueError as exc:
            raise InputError(f"--at: {exc}") from None
        if color not in ("active", "u0"):
            raise InputError(f"--color: must be active or u0, got {color!r}")
        sc, res = _build(scenario, cache_dir, False, False)
        plots.save(plots.scenario_partition_figure(sc.name, res.partition, res.problem,
                                                   planes, point, color, sc), out)

    _run(False, work)
    say(_out(), f"figure written to {out}")


@plot_app.command("response")
def plot_response(
    scenario: ScenarioArg = None,
    controllers: Annotated[str | None, typer.Option(
        "--controllers", help="Comma-separated (default: the scenario's).")] = None,
    out: FigureOpt = ...,
    cache_dir: CacheDirOpt = None,
):
    """Cart, θ1, θ2 and u of the scenario's controllers, with bounds, pushes and fallbacks."""
    from dipctl import plots
    from dipctl.closed_loop import run as run_loop
    from dipctl.controllers import CONTROLLER_NAMES
    from dipctl.report import study_marks
    from dipctl.scenario import load_scenario
    from dipctl.simulation import resolve_controller

    def work():
        _check_figure_path("--out", out)
        names = None
        if controllers is not None:
            names = tuple(c.strip() for c in controllers.split(",") if c.strip())
            bad = [c for c in names if c not in CONTROLLER_NAMES]
            if bad or not names:
                raise InputError(f"--controllers: unknown {', '.join(bad) or '(none)'} "
                                 f"(expected {', '.join(CONTROLLER_NAMES)})")
        sc = load_scenario(scenario)
        runs, law = {}, None
        for name in names or sc.controllers:
            with BuildProgress(True, "building regions") as bar:
                ctrl = resolve_controller(sc, name, **_controller_options(name, cache_dir, bar))
            runs[name] = run_loop(sc, ctrl)
            law = getattr(ctrl, "law", law)
        plots.save(plots.scenario_response_figure(sc, runs, law, study_marks(sc.name, runs)),
                   out)

    _run(False, work)
    say(_out(), f"figure written to {out}")


@plot_app.command("sweep")
def plot_sweep(
    result: Annotated[Path, typer.Argument(help="A `dipctl sweep --json` document.")],
    out: FigureOpt = ...,
):
    """The region of attraction per controller (and the peaks' spread over plant variations)."""
    from dipctl import plots

    def work():
        _check_figure_path("--out", out)
        try:
            doc = json.loads(result.read_text(encoding="utf-8"))
            doc["map"]["share"], doc["controllers"]  # noqa: B018 (the keys the figure needs)
        except OSError as exc:
            raise InputError(f"{result}: {exc.strerror or exc}") from None
        except (ValueError, KeyError, TypeError) as exc:
            raise InputError(f"{result}: not a dipctl sweep --json document ({exc})") from None
        plots.save(plots.sweep_figure(doc), out)

    _run(False, work)
    say(_out(), f"figure written to {out}")


cache_app = typer.Typer(cls=_Group, help="Show and manage the region cache.", no_args_is_help=True,
                        context_settings={"help_option_names": ["-h", "--help"]})
app.add_typer(cache_app, name="cache")


def _cache_dir(cache_dir):
    from dipctl import cache

    return Path(cache_dir) if cache_dir is not None else cache.default_cache_dir()


@cache_app.command("list")
def cache_list(cache_dir: CacheDirOpt = None, as_json: JsonOpt = False):
    """List the cached partitions, and files moved aside; each one is checked as on use."""
    from dipctl import cache
    from dipctl.cache_check import check_entry

    folder = _cache_dir(cache_dir)
    entries = _run(as_json, lambda: cache.list_entries(folder, check=check_entry)
                   if folder.exists() else [])
    if as_json:
        _emit_json({"cache_dir": str(folder), "entries": entries})
        return
    # Keys are cut to 12 characters so a row fits 80 columns; `cache info` takes any unique
    # prefix, so what is shown can be typed back.
    from rich import box

    t = Table(title=f"cache: {folder}", title_justify="left", box=box.SIMPLE_HEAD,
              show_edge=False, pad_edge=False, collapse_padding=True)
    for col in ("key", "scenario", "regions", "size kB", "created", "state"):
        t.add_column(col, no_wrap=col != "scenario", overflow="fold",
                     justify="right" if col in ("regions", "size kB") else "left")
    for e in entries:
        t.add_row(e["key"][:12], str(e.get("scenario") or "—"), fmt(e.get("regions")),
                  f"{e['size_bytes'] / 1024:.0f}", str(e.get("created") or "—")[:10],
                  e["state"])
    _out().print(t)
    for e in entries:
        if not e["ok"]:
            _out().print(f"{Path(e['path']).name}: {e['state']}: {e['reason']}", markup=False,
                         highlight=False, soft_wrap=True)


@cache_app.command("info")
def cache_info(key: Annotated[str, typer.Argument(help="Cache key, a unique prefix of one, or "
                                                       "a file.")],
               cache_dir: CacheDirOpt = None, as_json: JsonOpt = False):
    """Show the provenance and the state of one cached partition."""
    from dipctl import cache
    from dipctl.cache_check import check_entry

    def work():
        try:
            path = cache.find_entry(_cache_dir(cache_dir), key)
        except LookupError as exc:
            raise InputError(str(exc)) from None
        # A file that fails to load or to pass its check is shown as such (its state is what
        # one asks info for), with whatever provenance could be read.
        entry = None
        try:
            entry = cache.load_entry(path)
            check_entry(entry)
        except cache.CacheCorrupt as exc:
            return path, entry, "rejected", " ".join(str(exc).removeprefix(f"{path}: ").split())
        return path, entry, "ok", None

    path, entry, state, reason = _run(as_json, work)
    prov = None if entry is None else {k: v for k, v in entry.provenance.items()
                                       if k != "row_labels"}
    stats = (prov or {}).get("stats") or {}
    doc = {"key": path.name.removesuffix(".h5"), "path": str(path), "state": state,
           "reason": reason, "regions": int(entry.arrays["n_regions"]) if state == "ok" else None,
           # the build's own measure of the partition (its self-check; absent in older files)
           "coverage": stats.get("coverage"), "coverage_samples": stats.get("coverage_samples"),
           "check_failed": stats.get("check_failed"),
           # with regions.coverage: the target, the confirmed share's 95 % lower bound, met?
           "coverage_target": stats.get("coverage_target"),
           "coverage_lower": stats.get("coverage_lower"),
           "coverage_met": stats.get("coverage_met"),
           "file_bytes": path.stat().st_size if path.exists() else None,
           # the explicit law's search tree kept beside it (docs/cache-format.md), if any
           "tree_file_bytes": _derived_bytes(path, "tree"),
           "provenance": prov}
    if as_json:
        _emit_json(doc)
    else:
        _out().print_json(json.dumps(json_safe(doc), default=str))


def _derived_bytes(path, name):
    """Size of the derived file ``name`` beside the entry ``path``, None if there is none."""
    from dipctl import cache

    try:
        derived = cache.derived_path(path, name)
    except ValueError:  # (a path that is not named <key>.h5)
        return None
    return derived.stat().st_size if derived.exists() else None


@cache_app.command("export")
def cache_export(key: Annotated[str, typer.Argument(help="Cache key, a unique prefix of one, or "
                                                         "a file.")],
                 out: Annotated[Path, typer.Argument(help="The HDF5 file to write.")],
                 cache_dir: CacheDirOpt = None, as_json: JsonOpt = False):
    """Write one cached partition with every region's rows in full, for readers with h5py
    alone (the cache stores most rows by their sources)."""
    from dipctl import cache
    from dipctl.cache_check import check_entry

    def work():
        try:
            path = cache.find_entry(_cache_dir(cache_dir), key)
        except LookupError as exc:
            raise InputError(str(exc)) from None
        try:
            entry = cache.load_entry(path)
            check_entry(entry)
        except cache.CacheCorrupt as exc:
            raise InputError(" ".join(str(exc).split())) from None
        try:
            cache.export_entry(entry, out)
        except OSError as exc:
            raise InputError(f"{out}: cannot write: {exc.strerror or exc}") from None
        return path, entry

    path, entry = _run(as_json, work)
    doc = {"key": entry.key, "from": str(path), "path": str(out),
           "regions": int(entry.arrays["n_regions"]), "file_bytes": out.stat().st_size}
    if as_json:
        _emit_json(doc)
    else:
        _out().print(f"wrote {out} ({doc['regions']} regions, {doc['file_bytes'] / 1024:.0f} kB, "
                     "rows in full)", markup=False, highlight=False)


@cache_app.command("clear")
def cache_clear(keys: Annotated[list[str] | None, typer.Argument(help="Keys (default all).")]
                = None, cache_dir: CacheDirOpt = None, as_json: JsonOpt = False):
    """Remove cached partitions and files moved aside (all, or the given keys)."""
    from dipctl import cache

    folder = _cache_dir(cache_dir)

    def work():
        if not folder.exists():
            return 0
        try:
            return cache.clear(folder, keys or None)
        except ValueError as exc:
            raise InputError(str(exc)) from None

    n = _run(as_json, work)
    if as_json:
        _emit_json({"cache_dir": str(folder), "removed_files": n})
    else:
        _out().print(f"removed {n} file(s) from {folder}", markup=False, highlight=False)


# Every command parses through _Command (usage errors as JSON with --json, no <bool> in --help);
# set here once rather than on each decorator.
for _typer_app in (app, cache_app, plot_app):
    for _info in _typer_app.registered_commands:
        if _info.cls in (None, TyperCommand):
            _info.cls = _Command


def _quiet_workers_on_interrupt() -> None:
    """Forked workers (the region build's pool) ignore Ctrl-C: the terminal sends SIGINT to
    the whole process group, and each worker would print its own ``Process ForkPoolWorker-1:``
    traceback on stderr. The main process still gets it, prints one line (one JSON document
    with --json) and terminates the workers."""
    os.register_at_fork(after_in_child=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))


def main():
    """Console-script entry point."""
    _quiet_workers_on_interrupt()
    app()
