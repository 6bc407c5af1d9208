"""Presentation: rich consoles and tables, progress bars, number formats and metric labels.

The command line (:mod:`dipctl.cli`) and the report (:mod:`dipctl.report`) print through this
module. The domain modules (scenario, expectations, compare, sweep, mpqp, ...) return data and
never import it, nor rich: tests/test_imports.py checks both.
"""

from __future__ import annotations

import math
from contextlib import contextmanager

import numpy as np
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from dipctl.expectations import format_value
from dipctl.metrics import METRIC_KEYS, TIMING_METRICS

# --------------------------------------------------------------------------------------------
# Consoles


def stdout_console() -> Console:
    """Human output: stdout, never wrapped by rich (a table is as wide as it needs)."""
    return Console(soft_wrap=False)


def stderr_console() -> Console:
    """Progress, notes and errors: stderr."""
    return Console(stderr=True)


def stderr_is_terminal() -> bool:
    """Progress bars are drawn only then: piped or captured stderr gets none."""
    return stderr_console().is_terminal


def say(console: Console, text: str, **kwargs) -> None:
    """Print plain text: no markup, no highlighting, one line at any width (paths, messages)."""
    console.print(text, markup=False, highlight=False, soft_wrap=True, **kwargs)


# --------------------------------------------------------------------------------------------
# Numbers and labels


def fmt(value) -> str:
    """A metric in a terminal table: 4 significant digits, yes/no, — for undefined."""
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


def fmt_doc(value, digits: int = 3) -> str:
    """A metric in the report: None -> "—", yes/no, ``digits`` digits, tiny values as 1.23e-05.

    The report's numbers are read next to the study's printed ones, hence fewer digits than
    :func:`fmt`, and a small value in e-notation rather than as 0.
    """
    if value is None:
        return "—"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    v = float(value)
    if not math.isfinite(v):
        return "—"
    return f"{v:.{digits}g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.2e}"


def fmt_vec(v, digits: int = 4) -> str:
    """A vector as ``[a, b, ...]`` with ``digits`` significant digits."""
    return "[" + ", ".join(f"{float(x):.{digits}g}" for x in np.ravel(v)) + "]"


def fmt_pct(p) -> str:
    """A percentage with one decimal, — for undefined."""
    return "—" if p is None else f"{p:.1f} %"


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
    "cart_final_error_m": "|cart − setpoint| at the end (m)",
    "cart_rms_error_m": "cart − setpoint, RMS (m)",
    "du_peak": "peak |u_k − u_k−1| (N per step)",
    "terminal_facets": "terminal set facets",
    "unsolved_steps": "QP steps not solved",
    "outside_partition_steps": "steps in no region (fallback)",
    "infeasible_steps": "steps with the hard QP infeasible (soft QP)",
}

CONTROLLER_LABELS = {"lqr": "LQR", "mpc": "online MPC", "empc": "explicit MPC"}


# --------------------------------------------------------------------------------------------
# Tables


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
            if key in ("outside_partition_steps", "infeasible_steps") and v:
                cell = f"[bold yellow]{cell} ⚠[/]"
            cells.append(cell)
        table.add_row(label, *cells)
    return table


def key_value_table(title: str, rows) -> Table:
    """A two-column table without header: label, right-aligned value."""
    t = Table(title=title, title_justify="left", show_header=False)
    t.add_column("")
    t.add_column("", justify="right")
    for k, v in rows:
        t.add_row(k, v)
    return t


def _share(p) -> str:
    """A share in [0, 1] as a percentage with two decimals, — for undefined."""
    return "—" if p is None else f"{100 * p:.2f} %"


def verify_table(scenario_name: str, verify: dict) -> Table:
    """The ``verify`` findings (of ``dipctl verify``, or that ``compare`` ran for an
    expectation): what was checked, coverage, the law, the fallback, the controller."""
    d = verify
    rows = [
        ("regions", fmt(d.get("regions"))),
        ("states (centres / uniform / closed loop)",
         f"{d['chebyshev_centres']} / {d['random_states']} / {d['closed_loop_states']}"),
        ("QP-feasible / infeasible states",
         f"{d['feasible_states']} / {d['infeasible_states']}"),
        ("coverage of the feasible box states", _share(d["coverage"])),
        ("coverage of the closed-loop states", _share(d["closed_loop_coverage"])),
        ("law in its region: max |du| (N)", fmt(d["max_du"])),
        ("located with |du| > tol", fmt(d["located_errors"])),
        ("QP-infeasible but located", fmt(d["infeasible_but_located"])),
        (f"fallback ({d['fallback']}): states", fmt(d["fallback_states"])),
        ("fallback: max |du| (N)", fmt(d["fallback_max_du"])),
        ("controller: max |du| (N)", fmt(d["controller_max_du"])),
        ("controller differs from the QP", fmt(d["controller_mismatches"])),
        ("differs from the soft QP where infeasible", fmt(d["infeasible_soft_mismatches"])),
        ("overlaps", fmt(d["overlaps"])),
        ("active-set mismatches", fmt(d["active_set_mismatches"])),
        ("locator mismatches", fmt(d["locator_mismatches"])),
        ("reference unsolved", fmt(d["reference_unsolved"])),
        ("reference max KKT residual", fmt(d["reference_max_kkt_residual"])),
        ("reference solvers", ", ".join(f"{k}: {v}" for k, v in d["reference_solvers"].items())),
    ]
    if d.get("worst_controller_state") is not None:
        rows.append((f"worst state ({d['worst_controller_state_kind']})",
                     "[" + ", ".join(f"{v:.6g}" for v in d["worst_controller_state"]) + "]"))
    rows.append(("result", "[green]pass[/]" if d["ok"] else "[bold red]FAIL[/]"))
    return key_value_table(f"{scenario_name}: explicit MPC vs the exact QP", rows)


def _expectations_table(title: str, columns, outcomes, passed: str, failed: str) -> Table:
    """One row per expectation of each outcome: scenario, text, found, bound, result."""
    table = Table(title=title, title_justify="left")
    for col, justify in zip(columns, ("left", "left", "right", "right", "left"), strict=True):
        table.add_column(col, justify=justify)
    for o in outcomes:
        for r in o.expectations:
            result = passed if r.ok else failed
            if r.expectation.is_timing:
                result += " ⏱"
            table.add_row(o.scenario.name, r.expectation.text, format_value(r.found),
                          format_value(r.bound), result)
    return table


def summary_table(outcomes) -> Table:
    """Every expectation: scenario, expectation, found, bound, result."""
    return _expectations_table("expectations",
                               ("scenario", "expectation", "found", "bound", "result"),
                               outcomes, "[green]pass[/]", "[bold red]FAIL[/]")


def claims_table(outcomes) -> Table:
    """The study's claims (the packaged study cases' expectations): reproduced or not."""
    return _expectations_table("the study claims (the packaged study cases' expectations; they "
                               "gate only with --check)",
                               ("scenario", "claim", "dipctl finds", "against", "reproduced"),
                               outcomes, "yes", "[yellow]no[/]")


def render_outcomes(outcomes, console: Console, check: bool = True) -> None:
    """One metrics table per scenario, then the expectations: a summary and every failure.

    Without ``check``, the expectations of the packaged study cases are shown apart, as the
    study's claims (reproduced or not, in a neutral style), and the summary line counts only
    the others; with ``check`` every expectation gates the build and is shown as one.
    """
    for o in outcomes:
        sc = o.scenario
        title = f"{sc.name}: {sc.description}" if sc.description else sc.name
        console.print(metrics_table(title, o.metrics))
        if o.verify is not None:
            console.print(verify_table(sc.name, o.verify))
    console.print("⏱ timing metrics vary from run to run.", style="dim")
    # The packaged study cases carry the study's claims as expectations (see
    # dipctl.compare.is_study_case): several do not hold in our reproduction, and printed in red
    # as FAILED they read as a broken build, which they are not while nothing is gated.
    claims = [o for o in outcomes
              if not check and o.expectations and getattr(o, "claims", False)]
    gated = [o for o in outcomes if o not in claims]
    if claims:
        console.print(claims_table(claims))
        held = sum(r.ok for o in claims for r in o.expectations)
        total = sum(len(o.expectations) for o in claims)
        say(console, f"{held} of {total} of the study's claims reproduced (docs/reproduction.md "
                     "says why the others do not)")
    results = [r for o in gated for r in o.expectations]
    if not results:
        return
    console.print(summary_table(gated))
    for o in gated:
        for r in o.expectations:
            if not r.ok:
                say(console, f"FAILED {o.scenario.name} ({o.scenario.source}:{r.line or 0}): "
                             f"{r.message}", style="bold red")
    passed = sum(r.ok for r in results)
    say(console, f"{passed} of {len(results)} expectations passed")


# --------------------------------------------------------------------------------------------
# Progress (stderr, on a terminal only)


class BuildProgress:
    """A spinner with the region count while a partition is built (only on a terminal).

    Use it as the ``progress`` callback of a build (``bar(regions, queue, elapsed)``) and its
    ``waiting`` method as ``on_wait``. It is started on the first report only, so a cache hit
    draws nothing.
    """

    def __init__(self, enabled: bool, label: str = "building regions"):
        self.console = stderr_console()
        self.enabled = bool(enabled and self.console.is_terminal)
        self.label = label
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
            self.progress = Progress(SpinnerColumn(), TextColumn("{task.description}"),
                                     TextColumn("regions {task.fields[regions]}"),
                                     TextColumn("queue {task.fields[queue]}"),
                                     TimeElapsedColumn(), console=self.console, transient=True)
            self.progress.start()
            self.task = self.progress.add_task(self.label, regions=0, queue=0, total=None)

    def __call__(self, regions, queue, elapsed):
        self._start()
        if self.task is not None:
            self.progress.update(self.task, regions=regions, queue=queue)

    def waiting(self):
        self._start()
        if self.task is not None:
            self.progress.update(self.task, description=f"{self.label} (waiting for another "
                                 "process building the same partition)")


@contextmanager
def steps_progress(enabled: bool = True):
    """A bar for the report's steps: yields ``progress(description, done, total)``, or None
    when stderr is not a terminal (or not ``enabled``)."""
    if not (enabled and stderr_is_terminal()):
        yield None
        return
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=stderr_console(), transient=True) as bar:
        task = bar.add_task("report", total=None)

        def progress(description, done, total):
            bar.update(task, description=description, completed=done, total=total)

        yield progress


@contextmanager
def fraction_progress(label: str, enabled: bool = True):
    """A bar with a percentage and the time left: yields ``progress(done, total)``, or None when
    stderr is not a terminal (or not ``enabled``)."""
    if not (enabled and stderr_is_terminal()):
        yield None
        return
    with Progress(TextColumn(label), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                  TimeRemainingColumn(), console=stderr_console()) as bar:
        task = bar.add_task(label, total=1)

        def progress(done, total):
            bar.update(task, total=total, completed=done)

        yield progress
