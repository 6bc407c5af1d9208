"""The ``dipctl`` command line: parse, call the library, print.

Human output goes to stdout as rich tables; progress and warnings go to stderr; ``--json`` prints
exactly one JSON document on stdout (errors included). Exit codes are in :mod:`dipctl.errors`.
"""

from __future__ import annotations

import json
import sys
import traceback
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from dipctl import __version__
from dipctl.errors import EXIT_CHECK, EXIT_FAILURE, EXIT_INPUT, CheckFailed, InputError
from dipctl.metrics import METRIC_KEYS, TIMING_METRICS, json_safe

app = typer.Typer(
    name="dipctl",
    help="Explicit MPC vs LQR for the double inverted pendulum on a cart.",
    add_completion=False,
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


def _out() -> Console:
    return Console(soft_wrap=False)


def _err() -> Console:
    return Console(stderr=True)


def _emit_json(doc: dict) -> None:
    doc = {"dipctl_version": __version__, **json_safe(doc)}
    sys.stdout.write(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    sys.stdout.flush()


def _fail(code: int, lines: list[str], as_json: bool) -> None:
    if as_json:
        _emit_json({"error": {"code": code, "message": "\n".join(lines)}})
    else:
        err = _err()
        for line in lines:
            err.print(line, markup=False, highlight=False)
    raise typer.Exit(code)


def _run(as_json: bool, fn):
    """Call fn(), turning every failure into a one-line message and the right exit code."""
    from dipctl.scenario import ScenarioError

    try:
        return fn()
    except typer.Exit:
        raise
    except (ScenarioError, InputError) as exc:
        problems = getattr(exc, "problems", None) or [str(exc)]
        _fail(EXIT_INPUT, problems, as_json)
    except CheckFailed as exc:
        _fail(EXIT_CHECK, [f"check failed: {exc}"], as_json)
    except KeyboardInterrupt:
        _fail(EXIT_FAILURE, ["interrupted"], as_json)
    except Exception as exc:  # the contract: one line, a traceback only with --debug
        if _state["debug"]:
            traceback.print_exc()
        message = f"error: {type(exc).__name__}: {exc}".splitlines()[0]
        _fail(EXIT_FAILURE, [message], as_json)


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


# -- formatting -----------------------------------------------------------------------------
def fmt(value) -> str:
    """A metric for a table: 4 significant digits, yes/no, — for undefined."""
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if value != value:
            return "—"
        return f"{value:.4g}"
    return str(value)


METRIC_LABELS = {
    "cart_peak_m": "cart peak |x| (m)",
    "cart_overshoot_m": "cart overshoot, opposite side (m)",
    "theta1_peak_deg": "θ1 peak (deg)",
    "theta2_peak_deg": "θ2 peak (deg)",
    "cart_settling_s": "cart settling, 2 % (s)",
    "theta1_settling_s": "θ1 settling, 2 % (s)",
    "theta2_settling_s": "θ2 settling, 2 % (s)",
    "u_peak": "peak |u| (N)",
    "cart_limit_held": "|cart| ≤ 0.5 m held",
    "stabilized": "stabilised",
    "step_time_mean_us": "controller time, mean (µs)",
    "step_time_max_us": "controller time, max (µs)",
    "unsolved_steps": "QP steps not solved",
    "outside_partition_steps": "steps outside the partition",
}


def metrics_table(title: str, results: dict[str, dict]) -> Table:
    """Controllers as columns, metrics as rows."""
    table = Table(title=title, title_justify="left")
    table.add_column("metric")
    for name in results:
        table.add_column(name, justify="right")
    keys = list(METRIC_KEYS) + sorted(
        {k for m in results.values() for k in m if k not in METRIC_KEYS})
    for key in keys:
        label = METRIC_LABELS.get(key, key)
        if key in TIMING_METRICS:
            label += " ⏱"
        cells = []
        for m in results.values():
            v = m.get(key)
            cell = fmt(v)
            if key == "outside_partition_steps" and v:
                cell = f"[bold yellow]{cell} ⚠[/]"
            cells.append(cell)
        table.add_row(label, *cells)
    return table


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
        _out().print(f"{sc.source}: ok ({sc.name})", markup=False, highlight=False)


@app.command()
def schema():
    """Print the JSON Schema of scenario files."""
    from dipctl.scenario import scenario_json_schema

    sys.stdout.write(json.dumps(scenario_json_schema(), indent=2) + "\n")


def _write_trajectories(path: Path, results) -> None:
    from dipctl.io import write_trajectories

    write_trajectories(path, results)


@app.command()
def simulate(
    scenario: ScenarioArg = None,
    controller: Annotated[str, typer.Option("--controller", "-c",
                                            help="lqr | mpc | empc")] = "lqr",
    out: Annotated[Path | None, typer.Option("--out", help="Write the trajectory: .h5 or .csv")]
    = None,
    as_json: JsonOpt = False,
):
    """Simulate one controller on the nonlinear plant."""
    from dipctl.controllers import CONTROLLER_NAMES
    from dipctl.scenario import load_scenario
    from dipctl.simulation import simulate as run_sim

    def work():
        if controller not in CONTROLLER_NAMES:
            raise InputError(f"--controller: unknown controller {controller!r} "
                             f"(expected one of {', '.join(CONTROLLER_NAMES)})")
        if out is not None and out.suffix.lower() not in (".h5", ".hdf5", ".csv"):
            raise InputError(f"--out: {out}: extension must be .h5, .hdf5 or .csv")
        sc = load_scenario(scenario)
        res = run_sim(sc, controller)
        if out is not None:
            _write_trajectories(out, {controller: res})
        return sc, res

    sc, res = _run(as_json, work)
    doc = {"scenario": sc.name, "controllers": {res.controller: {"metrics": res.metrics}}}
    if as_json:
        _emit_json(doc)
    else:
        _out().print(metrics_table(f"{sc.name}: {sc.description}".rstrip(": "),
                                   {res.controller: res.metrics}))
        if out is not None:
            _out().print(f"trajectory written to {out}", markup=False, highlight=False)


@app.command()
def compare(
    scenario: ScenarioArg = None,
    out: Annotated[Path | None, typer.Option("--out", help="Write trajectories: .h5 or .csv")]
    = None,
    as_json: JsonOpt = False,
):
    """Run every controller of a scenario and print their metrics side by side."""
    from dipctl.scenario import load_scenario
    from dipctl.simulation import simulate as run_sim

    def work():
        if out is not None and out.suffix.lower() not in (".h5", ".hdf5", ".csv"):
            raise InputError(f"--out: {out}: extension must be .h5, .hdf5 or .csv")
        sc = load_scenario(scenario)
        results = {name: run_sim(sc, name) for name in sc.controllers}
        if out is not None:
            _write_trajectories(out, results)
        return sc, results

    sc, results = _run(as_json, work)
    doc = {"scenario": sc.name,
           "controllers": {n: {"metrics": r.metrics} for n, r in results.items()}}
    if as_json:
        _emit_json(doc)
    else:
        title = f"{sc.name}: {sc.description}" if sc.description else sc.name
        _out().print(metrics_table(title, {n: r.metrics for n, r in results.items()}))
        _out().print("⏱ timing metrics vary from run to run.", style="dim")


def main():
    """Console-script entry point."""
    app()
