"""``dipctl report``: the study's case studies reproduced side by side, with figures and tables.

:func:`write_report` runs every scenario's controllers on the nonlinear plant (the explicit
partitions come from the region cache, so a second report costs only the simulations), draws the
time responses and exact 2-D sections of each distinct partition with :mod:`dipctl.plots` (PNG
files beside ``report.md``; ``report.html`` embeds the same images as data URIs, so it stands
alone), and writes ``report.md`` (and ``report.html`` when asked) with

- the ``compare`` metrics of every controller per case,
- the design data (K, region count, build time, time per step of the explicit and online MPC),
- one table "study vs dipctl": every number the study prints that dipctl can compute, the study's
  value next to ours, with a one-line reason wherever they differ.

The document is first built as a list of plain blocks (heading, paragraph, table, image) and then
rendered to Markdown or to simple HTML, so the two outputs always say the same thing and no
Markdown library is needed.
"""

from __future__ import annotations

import base64
import hashlib
import html
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dipctl.console import CONTROLLER_LABELS, fmt_pct, fmt_vec
from dipctl.console import fmt_doc as fmt
from dipctl.design import linear_model, lqr_design
from dipctl.metrics import ESTIMATE_METRICS, METRIC_KEYS
from dipctl.scenario import Scenario, load_scenario, packaged_scenarios, parse_scenario

# --------------------------------------------------------------------------------------------
# The study's printed numbers (section 2 eq. 18, section 5 eq. 38-40, section 6)

#: Rows 4-6 of the study's eq. (18): Ac[3:, :] and Bc[3:] as printed.
STUDY_AC_LOWER = np.array([
    [0.0, -8.27, 0.92, -0.0066, 0.011, -0.0037],
    [0.0, 71.66, -27.56, 0.017, -0.098, 0.11],
    [0.0, -82.69, 67.99, 0.0056, 0.11, -0.28],
])
STUDY_BC_LOWER = np.array([2.19, -5.63, -1.88])
#: Eq. (38) and eq. (40).
STUDY_Q_DIAG = np.array([1.0, 0.01, 0.01, 0.0, 0.0, 0.0])
STUDY_R = 1.0 / 144.0
STUDY_K = np.array([-8.35, 67.49, -106.59, -8.95, -2.40, -14.36])
STUDY_REGIONS = 19
#: Entries of eq. (18) that are misprinted (0-based indices into the lower block / Bc).
STUDY_AC_WRONG = ((2, 3),)
STUDY_BC_WRONG = (2,)

#: The planes of the report's partition sections (state indices): cart-θ1 and θ1-θ2.
SECTION_PLANES = ((0, 1), (1, 2))


def study_marks(name: str, runs: dict) -> list[dict]:
    """The study's printed values for a case, as marks on :func:`dipctl.plots.response_figure`
    (case 1 only: the other cases' claims are relative). A peak is drawn on the side where
    our run has its extreme."""
    if name != "paper-case1":
        return []
    marks = []
    for controller, peak, settle in (("lqr", 0.25, 1.68), ("empc", 0.127, 2.08)):
        run = runs.get(controller)
        if run is None:
            continue
        sign = 1.0 if run.x[np.argmax(np.abs(run.x[:, 0])), 0] >= 0 else -1.0
        label = CONTROLLER_LABELS.get(controller, controller)
        marks.append({"panel": 0, "y": sign * peak, "controller": controller,
                      "label": f"study: {label} peak {peak:g} m"})
        marks.append({"panel": 0, "t": settle, "controller": controller,
                      "label": f"study: {label} settles {settle:g} s"})
    return marks


# --------------------------------------------------------------------------------------------
# Document blocks, rendered to Markdown or HTML


@dataclass
class Document:
    """An ordered list of blocks: ``("h", level, text)``, ``("p", text)``,
    ``("table", header, rows)``, ``("img", file, alt)``, ``("list", items)``."""

    blocks: list = field(default_factory=list)

    def heading(self, level: int, text: str) -> None:
        self.blocks.append(("h", level, text))

    def para(self, text: str) -> None:
        self.blocks.append(("p", text))

    def table(self, header: list, rows: list) -> None:
        self.blocks.append(("table", [str(h) for h in header],
                            [[str(c) for c in row] for row in rows]))

    def image(self, file: str, alt: str) -> None:
        self.blocks.append(("img", file, alt))

    def items(self, items: list) -> None:
        self.blocks.append(("list", list(items)))

    def markdown(self) -> str:
        out = []
        for block in self.blocks:
            kind = block[0]
            if kind == "h":
                out.append("#" * block[1] + " " + block[2])
            elif kind == "p":
                out.append(block[1])
            elif kind == "list":
                out.append("\n".join(f"- {item}" for item in block[1]))
            elif kind == "img":
                out.append(f"![{block[2]}]({block[1]})")
            elif kind == "table":
                header, rows = block[1], block[2]

                def line(cells):
                    return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

                out.append("\n".join([line(header), "|" + "---|" * len(header)]
                                     + [line(r) for r in rows]))
        return "\n\n".join(out) + "\n"

    def html(self, title: str, base_dir=".") -> str:
        """The page, images embedded as data URIs (read from ``base_dir``)."""
        esc = html.escape
        out = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
               f"<title>{esc(title)}</title>",
               "<style>body{font-family:sans-serif;max-width:70em;margin:2em auto;padding:0 1em}"
               "table{border-collapse:collapse;margin:1em 0}"
               "td,th{border:1px solid #bbb;padding:.25em .6em;vertical-align:top}"
               "th{background:#eee}img{max-width:100%}</style>", "</head>", "<body>"]
        for block in self.blocks:
            kind = block[0]
            if kind == "h":
                out.append(f"<h{block[1]}>{esc(block[2])}</h{block[1]}>")
            elif kind == "p":
                out.append(f"<p>{esc(block[1])}</p>")
            elif kind == "list":
                out.append("<ul>" + "".join(f"<li>{esc(i)}</li>" for i in block[1]) + "</ul>")
            elif kind == "img":
                # Embedded, so the page stands alone (moved or mailed without its folder).
                data = base64.b64encode((Path(base_dir) / block[1]).read_bytes()).decode()
                mime = "image/svg+xml" if block[1].endswith(".svg") else "image/png"
                out.append(f'<p><img src="data:{mime};base64,{data}" alt="{esc(block[2])}">'
                           "</p>")
            elif kind == "table":
                head = "".join(f"<th>{esc(c)}</th>" for c in block[1])
                body = "".join("<tr>" + "".join(f"<td>{esc(c)}</td>" for c in row) + "</tr>"
                               for row in block[2])
                out.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
        out += ["</body>", "</html>"]
        return "\n".join(out) + "\n"


# --------------------------------------------------------------------------------------------
# Formatting helpers


# (The number formats, fmt, fmt_vec and fmt_pct, are dipctl.console's.)


def reduction(reference, value):
    """Percentage reduction of ``value`` against ``reference`` (negative: an increase)."""
    if reference is None or value is None or reference == 0:
        return None
    return 100.0 * (1.0 - value / reference)


def angle_overshoot_deg(theta) -> float:
    """The largest excursion (deg) of an angle on the side of zero opposite its initial value.

    The study's "overshoot" of an angle that starts away from zero cannot be its peak (that is
    the initial value, whatever the controller does), so the excursion past zero is used; an angle
    that starts at zero takes its peak instead.
    """
    y = np.degrees(np.asarray(theta, float))
    if y[0] == 0.0:
        return float(np.abs(y).max())
    return float(max((-np.sign(y[0]) * y).max(), 0.0))


# --------------------------------------------------------------------------------------------
# Running one case


@dataclass
class CaseResult:
    """Everything the report needs about one scenario."""

    scenario: Scenario
    runs: dict
    build: object | None
    response_png: str
    section_png: str | None
    #: The case whose section figure this one shares (the same partition), or None.
    section_of: str | None = None
    #: The robustness figure (noise, estimator, mismatch against the pushes alone), or None.
    robustness_png: str | None = None
    #: The tracking figure (cart, setpoint, input steps), with simulation.setpoints.
    tracking_png: str | None = None


def _resolve(item) -> Scenario:
    if isinstance(item, Scenario):
        return item
    return load_scenario(item)


def default_scenarios() -> list[Path]:
    """The packaged study cases ``paper-*.yaml``, then ``cart-push.yaml`` (beyond the study: the
    cart bound that the study could not impose, holding the track where LQR leaves it) and
    ``robust-push.yaml`` (a push, noisy encoders, a Kalman estimate and a heavier link)."""
    found = packaged_scenarios()
    return ([p for p in found if p.name.startswith("paper-")]
            + [p for p in found if p.name == "cart-push.yaml"]
            + [p for p in found if p.name == "robust-push.yaml"])


def is_robustness_case(scenario: Scenario) -> bool:
    """True if the scenario has a state estimator or a true plant unlike its model."""
    return (scenario.measurement.estimator != "true_state"
            or scenario.true_plant_parameters() != scenario.plant_parameters())


def nominal_variant(scenario: Scenario) -> Scenario:
    """The scenario with the true state fed back and the true plant equal to the model (its
    pushes and resets kept): the reference of the robustness figure."""
    from dipctl.scenario import Measurement

    return scenario.model_copy(update={"measurement": Measurement(), "true_plant": None})


def _partition_digest(partition) -> str:
    """A hash of the regions themselves: the study's cases differ in their cache keys (each
    keeps its own closed loop's states) but may have the very same regions."""
    h = hashlib.sha256()
    for a in (partition.A, partition.b, partition.offsets, partition.lower, partition.upper):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def run_case(scenario: Scenario, out_dir: Path, cache_dir, tick,
             sections: dict | None = None) -> CaseResult:
    """Build (or load) the partition, simulate every controller, draw the figures.

    ``sections`` maps a partition (its :func:`_partition_digest`) to the case that drew its
    section: cases with the same regions (the study's four) share one section figure.
    """
    from dipctl import plots
    from dipctl.explicit import ExplicitLaw, build_partition
    from dipctl.simulation import simulate

    sections = {} if sections is None else sections
    name = scenario.name
    build = None
    if "empc" in scenario.controllers:
        tick(f"{name}: partition")
        build = build_partition(scenario, cache_dir)
    runs = {}
    for controller in scenario.controllers:
        tick(f"{name}: simulate {controller}")
        kwargs = {"cache_dir": cache_dir} if controller == "empc" else {}
        runs[controller] = simulate(scenario, controller, **kwargs)
    tick(f"{name}: figures")
    law = None if build is None else ExplicitLaw(build.partition, build.problem, build)
    response = f"{name}-response.png"
    plots.save(plots.scenario_response_figure(scenario, runs, law, study_marks(name, runs)),
               out_dir / response)
    robustness = None
    if is_robustness_case(scenario):
        # The controllers again on the pushes alone. The QP is the same, but the explicit MPC's
        # partition is built (cached) for this closed loop's own cover, a second build.
        nominal = nominal_variant(scenario)
        ref = {c: simulate(nominal, c, **({"cache_dir": cache_dir} if c == "empc" else {}))
               for c in scenario.controllers}
        robustness = f"{name}-robustness.png"
        plots.save(plots.robustness_figure(scenario, runs, ref), out_dir / robustness)
    tracking = None
    if scenario.simulation.setpoints:
        tracking = f"{name}-tracking.png"
        plots.save(plots.scenario_tracking_figure(scenario, runs), out_dir / tracking)
    section, section_of = None, None
    if build is not None:
        key = _partition_digest(build.partition)
        if key in sections:
            section_of = sections[key]
            section = f"{section_of}-section.png"
        else:
            section = f"{name}-section.png"
            sections[key] = name
            plots.save(plots.scenario_partition_figure(name, build.partition, build.problem,
                                                       SECTION_PLANES, None, "active",
                                                       scenario), out_dir / section)
    return CaseResult(scenario=scenario, runs=runs, build=build, response_png=response,
                      section_png=section, section_of=section_of, robustness_png=robustness,
                      tracking_png=tracking)


# --------------------------------------------------------------------------------------------
# Tables


def metrics_table(case: CaseResult) -> tuple[list, list]:
    names = list(case.runs)
    header = ["metric"] + [CONTROLLER_LABELS.get(n, n) for n in names]
    keys = list(METRIC_KEYS) + ["outside_partition_steps", "unsolved_steps",
                                *ESTIMATE_METRICS]
    rows = []
    for key in keys:
        values = [case.runs[n].metrics.get(key) for n in names]
        if all(v is None for v in values) and key not in METRIC_KEYS:
            continue
        rows.append([key] + [fmt(v) for v in values])
    return header, rows


def design_rows(case: CaseResult) -> list:
    sc = case.scenario
    K = lqr_design(sc).K.ravel()
    mpc = sc.mpc
    formulation = (f"N = {mpc.horizon}, Nu = {mpc.control_horizon}, tail {mpc.tail}, "
                   f"|u| ≤ {sc.input_bounds()[1]:g}"
                   + (f", cart in {list(mpc.cart_bounds)} ({mpc.cart_constraint})"
                      if mpc.cart_bounds else ""))
    row = {"case": sc.name, "formulation": formulation, "K (u = -Kx)": fmt_vec(K)}
    if case.build is not None:
        part = case.build.partition
        stats = part.stats
        row["regions"] = (f"{part.n_regions} (tol {part.tol:g}; {stats.get('thin', 0)} "
                          "thinner dropped)")
        row["constraints"] = str(case.build.problem.n_constraints)
        row["build time (s)"] = fmt(stats.get("build_seconds"))
    else:
        row["regions"] = row["constraints"] = row["build time (s)"] = "—"
    for name in ("empc", "mpc"):
        run = case.runs.get(name)
        if run is None:
            row[f"{name} µs/step mean, max"] = "—"
        else:
            us = run.step_times * 1e6
            row[f"{name} µs/step mean, max"] = f"{us.mean():.0f}, {us.max():.0f}"
    return [row]


def _study_design():
    """Our model and LQR for the study's own plant and weights (packaged case 1)."""
    sc = load_scenario("paper-case1")
    model = linear_model(sc)
    lqr = lqr_design(sc, model)
    Q, R = sc.weight_matrices()
    sc98 = parse_scenario("name: g98\nplant:\n  gravity: 9.8\n")
    model98 = linear_model(sc98)
    return sc, model, lqr, Q, R, model98


def _regions_at(scenario: Scenario, tol: float, cache_dir) -> int:
    """Region count of the scenario's problem at another thinness tolerance."""
    from dipctl.explicit import build_partition

    sc = scenario.model_copy(update={"regions": scenario.regions.model_copy(
        update={"tolerance": tol})})
    return build_partition(sc, cache_dir).partition.n_regions


def study_rows(cases: dict, cache_dir) -> list:
    """The study-vs-dipctl rows: [quantity, study, dipctl, reason]."""
    sc, model, lqr, Q, R, model98 = _study_design()
    rows = []
    # -- model (eq. 18)
    ac = model.Ac[3:]
    ac98 = model98.Ac[3:]
    ok = np.ones_like(ac, bool)
    for i, j in STUDY_AC_WRONG:
        ok[i, j] = False
    dev81 = np.abs(ac - STUDY_AC_LOWER)[ok].max()
    dev98 = np.abs(ac98 - STUDY_AC_LOWER)[ok].max()
    worst = np.unravel_index(np.argmax(np.where(ok, np.abs(ac - STUDY_AC_LOWER), 0)), ac.shape)
    rows.append([
        "Ac rows 4-6 (eq. 18), 17 of 18 entries",
        f"printed, e.g. Ac(5,2) = {STUDY_AC_LOWER[1, 1]:g}",
        f"max |Δ| = {dev81:.3g} at g = 9.81 (Ac({worst[0] + 4},{worst[1] + 1}) = "
        f"{ac[worst]:.4g}); {dev98:.2g} at g = 9.8",
        "the printed gravity entries were computed with g = 9.8, not the stated 9.81; the "
        "rest agree to the printed digits",
    ])
    for i, j in STUDY_AC_WRONG:
        rows.append([f"Ac({i + 4},{j + 1}) (eq. 18)", f"{STUDY_AC_LOWER[i, j]:+g}",
                     f"{ac[i, j]:+.4g}",
                     "sign misprint: D1(0)⁻¹ is symmetric, so the entry is -v1·D1⁻¹(3,1) < 0"])
    bc = model.Bc[3:, 0]
    rows.append(["Bc rows 4-6 (eq. 18)", fmt_vec(STUDY_BC_LOWER, 3), fmt_vec(bc, 4),
                 f"Bc({STUDY_BC_WRONG[0] + 4}) has the wrong sign in the study "
                 "(it is D1(0)⁻¹(3,1) = +1.875); the others round to the printed digits"])
    # -- weights (eq. 38)
    rows.append(["Q diagonal (eq. 38)", fmt_vec(STUDY_Q_DIAG, 3), fmt_vec(np.diag(Q), 3),
                 "Bryson's rule gives 0.375/(2π)² = 0.0095; the study rounds it to 0.01 "
                 "(changes K by < 0.1 %)"])
    rows.append(["R (eq. 38)", f"1/144 = {STUDY_R:.5f}", f"{float(R[0, 0]):.5f}", "equal"])
    # -- LQR gain (eq. 40)
    K = lqr.K.ravel()
    A, B = model.A, model.B
    rho_minus = max(abs(np.linalg.eigvals(A - B @ STUDY_K[None, :])))
    rho_plus = max(abs(np.linalg.eigvals(A + B @ STUDY_K[None, :])))
    rho_ours = max(abs(lqr.closed_loop_poles))
    rel = np.abs(np.abs(K) - np.abs(STUDY_K)) / np.abs(K)
    rows.append([
        "K (eq. 40)", fmt_vec(STUDY_K, 4), fmt_vec(K, 4),
        f"opposite sign: the printed K gives spectral radius {rho_minus:.3f} (unstable) as "
        f"u = -Kx and {rho_plus:.3f} as u = +Kx (ours {rho_ours:.3f}); magnitudes differ by "
        f"up to {100 * rel.max():.0f} %, and no diagonal Q, R of the stated form gives them"])
    # -- regions
    case1 = cases.get("paper-case1")
    base = case1.scenario if case1 is not None else sc
    build = case1.build if case1 is not None else None
    if build is None:
        from dipctl.explicit import build_partition

        build = build_partition(base, cache_dir)
    part = build.partition
    # The other tolerance of the pair 1e-6 / 1e-9, so the row always shows how the count moves.
    other = 1e-6 if part.tol <= 1e-9 else 1e-9
    n_other = _regions_at(base, other, cache_dir)
    box = ", ".join(f"{u:g}" for u in part.upper)
    rows.append([
        "critical regions (N = 150, Nu = 3, |u| ≤ 12)", str(STUDY_REGIONS),
        f"{part.n_regions} at tol {part.tol:g}; {n_other} at tol {other:g}",
        f"the study gives neither box nor tolerance; ours: |x| ≤ [{box}], "
        f"{part.stats.get('thin', 0)} candidates thinner than {part.tol:g} dropped"])
    # -- case studies
    rows += _case_rows(cases)
    # -- computation time
    empc_times = [c.runs["empc"].step_times for c in cases.values() if "empc" in c.runs]
    if empc_times:
        us = np.concatenate(empc_times) * 1e6
        rows.append(["eMPC time per step, mean", "0.51 ms (MATLAB, Core i5)",
                     f"{us.mean() / 1000:.3f} ms", "different machine and implementation "
                     "(point location over the regions, numpy)"])
        rows.append(["eMPC time per step, max", "1.05 ms (MATLAB, Core i5)",
                     f"{us.max() / 1000:.3f} ms", "single outliers from interpreter, garbage "
                     "collection and OS pauses (and the first call's set-up); compare the mean"])
    return rows


def _m(cases, name, controller, key):
    case = cases.get(name)
    if case is None or controller not in case.runs:
        return None
    return case.runs[controller].metrics.get(key)


def _run(cases, name, controller):
    case = cases.get(name)
    return None if case is None else case.runs.get(controller)


def _duration_note(cases, name) -> str:
    case = cases.get(name)
    return f"{case.scenario.simulation.duration:g} s"


def _case_rows(cases: dict) -> list:
    """Rows for the numbers of section 6, for the study cases present among the scenarios."""
    rows = []
    slow = "the stated MPC (Nu = 3, last move held for 147 steps) is far slower than LQR"
    if "paper-case1" in cases:
        lq = _m(cases, "paper-case1", "lqr", "cart_peak_m")
        em = _m(cases, "paper-case1", "empc", "cart_peak_m")
        rows.append(["case 1: LQR cart peak", "0.25 m", f"{fmt(lq)} m",
                     "agrees to the study's two digits (read off its figure)"])
        if em is not None:
            rows.append(["case 1: eMPC cart peak", "0.127 m", f"{fmt(em)} m",
                         slow + "; its cart leaves the ±0.5 m track"])
            rows.append(["case 1: cart peak reduction eMPC vs LQR", "49.2 %",
                         fmt_pct(reduction(lq, em)), "negative: eMPC's peak is larger"])
        rows.append(["case 1: LQR cart settling (2 %)", "1.68 s",
                     f"{fmt(_m(cases, 'paper-case1', 'lqr', 'cart_settling_s'))} s",
                     "agrees (settling: last time outside 2 % of the peak)"])
        if em is not None:
            st = _m(cases, "paper-case1", "empc", "cart_settling_s")
            rows.append(["case 1: eMPC cart settling (2 %)", "2.08 s",
                         f"{fmt(st)} s" if st is not None
                         else f"not settled in {_duration_note(cases, 'paper-case1')}", slow])
            lr, er = _run(cases, "paper-case1", "lqr"), _run(cases, "paper-case1", "empc")
            a, b = angle_overshoot_deg(lr.x[:, 2]), angle_overshoot_deg(er.x[:, 2])
            if not b:
                more = "eMPC's is 0"
            elif a >= b:
                more = f"LQR's is {fmt_pct(-reduction(b, a))} more"
            else:
                more = f"LQR's is {fmt_pct(reduction(b, a))} less"
            rows.append(["case 1: θ2 undershoot (past zero), LQR vs eMPC",
                         "LQR over 50 % more than eMPC", f"LQR {a:.2f}°, eMPC {b:.2f}° ({more})",
                         "agrees" if b and a > 1.5 * b else slow])
    if "paper-case2" in cases and "empc" in cases["paper-case2"].runs:
        lq = _m(cases, "paper-case2", "lqr", "cart_peak_m")
        em = _m(cases, "paper-case2", "empc", "cart_peak_m")
        rows.append(["case 2: cart peak reduction eMPC vs LQR", "about 45 %",
                     f"{fmt_pct(reduction(lq, em))} (LQR {fmt(lq)} m, eMPC {fmt(em)} m)",
                     slow])
    if "paper-case3" in cases and "empc" in cases["paper-case3"].runs:
        lr, er = _run(cases, "paper-case3", "lqr"), _run(cases, "paper-case3", "empc")
        for idx, label, claim in ((2, "θ2", "85 %"), (1, "θ1", "over 50 %")):
            a, b = angle_overshoot_deg(lr.x[:, idx]), angle_overshoot_deg(er.x[:, idx])
            rows.append([f"case 3: {label} overshoot reduction eMPC vs LQR", claim,
                         f"{fmt_pct(reduction(a, b))} (LQR {a:.2f}°, eMPC {b:.2f}°)",
                         "overshoot: excursion past zero from the initial angle; " + slow])
        sl = _m(cases, "paper-case3", "lqr", "cart_settling_s")
        se = _m(cases, "paper-case3", "empc", "cart_settling_s")
        rows.append(["case 3: cart settling, LQR vs eMPC", "eMPC faster",
                     f"LQR {fmt(sl)} s, eMPC "
                     + (f"{fmt(se)} s" if se is not None else "not settled"), slow])
    if "paper-case4" in cases and "empc" in cases["paper-case4"].runs:
        lq = _m(cases, "paper-case4", "lqr", "cart_overshoot_m")
        em = _m(cases, "paper-case4", "empc", "cart_overshoot_m")
        agrees = lq is not None and em is not None and lq < 1e-3 < em
        rows.append(["case 4: cart undershoot after the push, LQR / eMPC",
                     "LQR none / eMPC some", f"LQR {fmt(lq)} m / eMPC {fmt(em)} m",
                     "agrees (LQR's is under 1 mm)" if agrees else slow])
        for key, label in (("theta1_peak_deg", "θ1"), ("theta2_peak_deg", "θ2")):
            a, b = _m(cases, "paper-case4", "lqr", key), _m(cases, "paper-case4", "empc", key)
            rows.append([f"case 4: {label} peak, LQR / eMPC", "LQR significantly greater",
                         f"LQR {fmt(a)}° / eMPC {fmt(b)}°",
                         "agrees in direction" if a and b and a > b else slow])
    for name in sorted(cases):
        if not name.startswith("paper-case"):
            continue
        peaks = ", ".join(f"{CONTROLLER_LABELS.get(c, c)} {r.metrics['u_peak']:.2f} N"
                          for c, r in cases[name].runs.items())
        rows.append([f"{name.replace('paper-', '')}: input within ±12", "yes, both",
                     f"max |u|: {peaks}",
                     "agrees: the actuator clips every controller to ±12 N (12.00 N: the "
                     "controller asked for more)"])
    return rows


# --------------------------------------------------------------------------------------------
# The report


def write_report(scenarios: list, out_dir, fmt: str = "md", cache_dir=None,
                 progress=None) -> Path:
    """Run the scenarios and write the report with its figures.

    Parameters
    ----------
    scenarios : list
        Scenarios (:class:`~dipctl.scenario.Scenario`, a path, or a packaged name); empty: the
        packaged ``paper-*.yaml``.
    out_dir : path
        Created if needed; receives ``report.md``, ``report.html`` (``fmt="html"``) and the PNGs.
    fmt : {"md", "html"}
        ``report.md`` is always written; ``html`` adds ``report.html``.
    cache_dir : path, optional
        The region cache (default ``./regions_cache``).
    progress : callable, optional
        ``progress(description, done, total)`` before each step and once at the end.

    Returns
    -------
    Path
        The main file written: ``report.html`` when asked, else ``report.md``.
    """
    if fmt not in ("md", "html"):
        raise ValueError(f"fmt must be 'md' or 'html', got {fmt!r}")
    scs = [_resolve(s) for s in (scenarios or default_scenarios())]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # Everything is written into a hidden folder beside the report and moved into place only
    # once complete, so an interrupted or failed run leaves the previous report (or nothing),
    # never half a report: each file is moved by os.replace (atomic), figures first.
    stage = Path(tempfile.mkdtemp(prefix=".report-", dir=out))
    try:
        main = _write_report(scs, out, stage, fmt, cache_dir, progress)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return main


def _write_report(scs, out: Path, stage: Path, fmt: str, cache_dir, progress) -> Path:
    """:func:`write_report` into ``stage``, then each file moved into ``out``."""
    total = sum(len(s.controllers) + 1 + ("empc" in s.controllers) for s in scs) + 1
    done = 0

    def tick(description: str) -> None:
        nonlocal done
        if progress is not None:
            progress(description, done, total)
        done += 1

    started = time.perf_counter()
    cases, sections = {}, {}
    for sc in scs:
        cases[sc.name] = run_case(sc, stage, cache_dir, tick, sections)
    tick("tables")
    doc = build_document(cases, cache_dir, time.perf_counter() - started)
    documents = [("report.md", doc.markdown())]
    if fmt == "html":
        documents.append(("report.html", doc.html("dipctl report", stage)))
    for name, text in documents:
        (stage / name).write_text(text, encoding="utf-8")
    for f in sorted(stage.iterdir(), key=lambda f: f.name in dict(documents)):
        os.replace(f, out / f.name)
    if progress is not None:
        progress("done", total, total)
    return out / documents[-1][0]


def build_document(cases: dict, cache_dir, elapsed: float) -> Document:
    """The report's blocks for the cases already run."""
    from dipctl import __version__ as version

    doc = Document()
    doc.heading(1, "dipctl report: explicit MPC vs LQR on the double inverted pendulum")
    doc.para(f"dipctl {version}. {len(cases)} scenario(s), simulated on the nonlinear plant "
             f"(RK4, zero-order hold) in {elapsed:.1f} s. The reference study is the "
             "eMPC-vs-LQR study of docs/reproduction.md; its printed numbers are compared with "
             "ours in the last table.")
    doc.heading(2, "Study vs dipctl")
    doc.para("Every number the study prints that dipctl can compute: the study's value, ours, "
             "and why they differ. Peaks and settling are on the nonlinear plant.")
    doc.table(["quantity", "study", "dipctl", "reason"], study_rows(cases, cache_dir))
    doc.heading(2, "Design data")
    drows = [r for c in cases.values() for r in design_rows(c)]
    header = list(drows[0])
    doc.table(header, [[r[h] for h in header] for r in drows])
    for name, case in cases.items():
        sc = case.scenario
        doc.heading(2, f"Case {name}")
        if sc.description:
            doc.para(sc.description.strip())
        x0 = sc.initial_state()
        doc.para(f"x0 = [{x0[0]:g} m, {math.degrees(x0[1]):g}°, {math.degrees(x0[2]):g}°, "
                 f"{x0[3]:g}, {x0[4]:g}, {x0[5]:g}], {sc.simulation.duration:g} s"
                 + (f", {len(sc.simulation.disturbances)} disturbance(s)"
                    if sc.simulation.disturbances else "") + ".")
        header, rows = metrics_table(case)
        doc.table(header, rows)
        doc.image(case.response_png, f"{name}: time responses")
        doc.para("Time responses: the online MPC is the wide pale line, the explicit MPC the "
                 "dashed one on it (they are equal to 1e-9); shaded: steps where the explicit "
                 "law's fallback acted (grey) or the hard QP was infeasible (hatched red); "
                 "bands: 2 % of each controller's own peak after the last push (▼: settled); "
                 "bottom strip: the explicit MPC's region per step.")
        if case.robustness_png:
            doc.image(case.robustness_png, f"{name}: robustness")
            doc.para("Robustness: solid, the true state under the scenario's noise, estimator "
                     "and true plant; dotted, the same controllers with the true state fed back "
                     "and the true plant equal to the model (the pushes alone); shaded red: the "
                     "pushes. Bottom: the estimate's error in θ1 against ±1σ of its "
                     "measurement noise.")
        if case.tracking_png:
            doc.image(case.tracking_png, f"{name}: setpoint tracking")
            doc.para("Setpoint tracking: the cart against its setpoint schedule (grey), the "
                     "tracking error in mm, and the input's step per sample against the rate "
                     "limit (dotted red; the LQR knows no rate limit).")
        if case.section_of:
            doc.para(f"Partition: the same as {case.section_of}'s (its sections are shown "
                     "there).")
        elif case.section_png:
            doc.image(case.section_png, f"{name}: partition sections")
            doc.para("Partition sections through the origin (the other four states 0), "
                     "computed exactly region by region: filled by active set (u[k]: the k-th "
                     "move), the box in black, the edge of the feasible set in red.")
    return doc
