"""Figures: partition sections, closed-loop responses, sweep maps (matplotlib, Agg backend).

The one plotting module: ``dipctl plot``, ``simulate --plot`` and the report all draw with these
functions. Each ``*_figure`` function takes plain data (a :class:`~dipctl.sections.Section`,
simulation results, a sweep's JSON document) and returns a matplotlib Figure; :func:`save`
writes it as PNG (200 dpi) or SVG, :func:`figure_bytes` returns the bytes (for a report that
embeds its figures).

Print choices: the palettes are colour-blind safe (Okabe and Ito for lines, Paul Tol's *light*
scheme for filled regions, cividis and RdBu for values); legends and keys sit outside the axes;
the online MPC is a wide pale line under the explicit MPC's thin dashed one, since the two are
equal to 1e-9 and one would otherwise hide the other.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

__all__ = ["FORMATS", "active_set_label", "figure_bytes", "partition_figure",
           "response_figure", "robustness_figure", "save", "sweep_figure"]

#: File suffixes :func:`save` writes.
FORMATS = (".png", ".svg")
PNG_DPI = 200

#: Okabe-Ito colours and line styles per controller: the online MPC wide and pale underneath,
#: the explicit MPC thin, dashed and dark on top (they coincide).
LINE_STYLES = {
    "lqr": {"color": "#0072B2", "lw": 1.4, "ls": "-", "zorder": 3},
    "mpc": {"color": "#E69F00", "lw": 4.0, "ls": "-", "alpha": 0.55, "zorder": 2},
    "empc": {"color": "#000000", "lw": 1.0, "ls": (0, (4, 2)), "zorder": 4},
}
LABELS = {"lqr": "LQR", "mpc": "online MPC", "empc": "explicit MPC"}
#: Paul Tol's "light" scheme, for filled areas (colour-blind safe); past it, hatched repeats.
FILLS = ("#77AADD", "#EE8866", "#EEDD88", "#FFAABB", "#99DDFF", "#44BB99", "#BBCC33", "#AAAA00")
HATCHES = ("", "////", "....")
OTHER_FILL = "#DDDDDD"
EDGE_COLOUR = "#CC3311"  # Tol vibrant red: the feasible set's edge
AXIS_LABELS = ("cart (m)", "θ1 (deg)", "θ2 (deg)", "cart velocity (m/s)", "θ̇1 (deg/s)",
               "θ̇2 (deg/s)")
SHORT_NAMES = ("cart", "θ1", "θ2", "ẋ", "θ̇1", "θ̇2")
SHORT_UNITS = (" m", "°", "°", " m/s", "°/s", "°/s")
#: Display factor per state component (angles in degrees).
DISPLAY = (1.0, 180 / math.pi, 180 / math.pi, 1.0, 180 / math.pi, 180 / math.pi)
#: The law's parameters past the state (MPCProblem.parameter_names): short name, unit, factor.
EXTRA_PARAMETERS = {"setpoint": ("r", " m", 1.0), "previous_input": ("u_prev", " N", 1.0)}
SETTLING_FRACTION = 0.02
SLACK_LABELS = {"eps >= 0": "slack 0"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only: no display needed, same output everywhere
    import matplotlib.pyplot as plt

    return plt


def save(fig, path) -> Path:
    """Write ``fig`` to ``path`` (.png at 200 dpi, or .svg), atomically, and close it."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise ValueError(f"{path}: a figure is .png or .svg")
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        fig.savefig(tmp, format=suffix[1:], dpi=PNG_DPI, bbox_inches="tight")
        tmp.replace(path)
    finally:
        _pyplot().close(fig)
        if tmp.exists():
            tmp.unlink()
    return path


def figure_bytes(fig, fmt: str = "png") -> bytes:
    """The figure as PNG (200 dpi) or SVG bytes; the figure is closed."""
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format=fmt, dpi=PNG_DPI, bbox_inches="tight")
    finally:
        _pyplot().close(fig)
    return buf.getvalue()


# --------------------------------------------------------------------------------------------
# Partition sections


def active_set_label(active_row, row_labels) -> str:
    """``"unconstrained"`` or the active rows' labels, e.g. ``"u[0] <= 12, u[2] >= -12"``."""
    # The soft problem's slack bound active means the slack is zero: say so.
    names = [SLACK_LABELS.get(row_labels[k], row_labels[k]) for k in np.flatnonzero(active_row)]
    return ", ".join(names) if names else "unconstrained"


def _fixed_text(section, parameter_names=None) -> str:
    """The fixed components of a section, e.g. ``ẋ = 0 m/s, r = 0.1 m``; past the six states
    the names come from ``parameter_names`` (``MPCProblem.parameter_names``)."""
    parts = []
    for k, v in enumerate(section.at):
        if k in section.plane:
            continue
        if k < len(SHORT_NAMES):
            name, unit, factor = SHORT_NAMES[k], SHORT_UNITS[k], DISPLAY[k]
        else:
            extra = parameter_names[k] if parameter_names and k < len(parameter_names) else ""
            name, unit, factor = EXTRA_PARAMETERS.get(extra, (f"θ{k}", "", 1.0))
        parts.append(f"{name} = {v * factor:.3g}{unit}")
    return ", ".join(parts)


def partition_figure(sections, row_labels, *, titles=None, color: str = "active", law=None,
                     input_bounds=None, suptitle: str | None = None, parameter_names=None):
    """Sections of a partition side by side: filled by active set (with a key) or by u0.

    Parameters
    ----------
    sections : Section or list of Section
        From :func:`dipctl.sections.partition_section`.
    row_labels : sequence of str
        The problem's constraint labels (``MPCProblem.row_labels``), for the key.
    titles : list of str, optional
        One per section.
    color : {"active", "u0"}
        Fill by active set, or by the law's first move u0 (needs ``law``: the partition).
    law : Partition, optional
        For ``color="u0"``: ``law_F``, ``law_g`` of each region.
    input_bounds : (float, float), optional
        The colour range of u0 (default: its range in the sections).
    parameter_names : sequence of str, optional
        ``MPCProblem.parameter_names``: names the fixed components past the six states
        (setpoint, previous input) in the subtitles.
    """
    if color not in ("active", "u0"):
        raise ValueError(f"color must be 'active' or 'u0', got {color!r}")
    plt = _pyplot()
    from matplotlib.patches import Patch, Polygon, Rectangle

    sections = list(sections) if isinstance(sections, (list, tuple)) else [sections]
    fig, axes = plt.subplots(1, len(sections), figsize=(5.0 * len(sections) + 0.6, 4.6),
                             layout="constrained", squeeze=False)
    axes = axes[0]
    # One key for every panel: active sets ordered by their area over all panels.
    area: dict[tuple, float] = {}
    for s in sections:
        for a, row in zip(s.area, s.active, strict=True):
            key = tuple(np.flatnonzero(row))
            area[key] = area.get(key, 0.0) + a / s.box_area()
    order = sorted(area, key=lambda k: (len(k) > 0, -area[k]))  # unconstrained first
    n_named = len(FILLS) * len(HATCHES)
    style = {}
    for rank, key in enumerate(order):
        if rank < n_named:
            style[key] = (FILLS[rank % len(FILLS)], HATCHES[rank // len(FILLS)])
        else:
            style[key] = (OTHER_FILL, "")
    mappable = None
    for ax, s, title in zip(axes, sections, titles or [None] * len(sections), strict=True):
        fi, fj = DISPLAY[s.plane[0]], DISPLAY[s.plane[1]]
        lo, hi = s.lower * (fi, fj), s.upper * (fi, fj)
        # What no region covers shows the hatched background.
        ax.add_patch(Rectangle(lo, *(hi - lo), facecolor="white", edgecolor="#999999",
                               hatch="xx", lw=0, zorder=0))
        polys = [P * (fi, fj) for P in s.polygons]
        if color == "active":
            for P, row in zip(polys, s.active, strict=True):
                fill, hatch = style[tuple(np.flatnonzero(row))]
                ax.add_patch(Polygon(P, closed=True, facecolor=fill, hatch=hatch,
                                     edgecolor="#333333", lw=0.5, zorder=1))
        else:
            mappable = _u0_fill(ax, s, polys, law, input_bounds)
            for P in polys:
                ax.add_patch(Polygon(P, closed=True, fill=False, edgecolor="#333333", lw=0.4,
                                     zorder=2))
        for a, b in s.edge:
            ax.plot([a[0] * fi, b[0] * fi], [a[1] * fj, b[1] * fj], color=EDGE_COLOUR, lw=2.0,
                    solid_capstyle="butt", zorder=3)
        ax.add_patch(Rectangle(lo, *(hi - lo), fill=False, edgecolor="black", lw=1.5, zorder=4))
        pad = 0.03 * (hi - lo)
        ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
        ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
        ax.set_xlabel(AXIS_LABELS[s.plane[0]])
        ax.set_ylabel(AXIS_LABELS[s.plane[1]])
        n_sets = len({tuple(np.flatnonzero(r)) for r in s.active})
        head = title or ""
        fixed = _fixed_text(s, parameter_names)
        sub = (f"{len(s.polygons)} regions cut, {n_sets} active sets\nat {fixed}"
               if s.in_box else f"the point is outside the box:\n{fixed}")
        ax.set_title(f"{head}\n{sub}" if head else sub, fontsize=8)
    handles = []
    if color == "active":
        for key in order[:n_named]:
            fill, hatch = style[key]
            row = np.zeros(len(row_labels), bool)
            row[list(key)] = True
            handles.append(Patch(facecolor=fill, hatch=hatch, edgecolor="#333333", lw=0.5,
                                 label=active_set_label(row, row_labels)))
        if len(order) > n_named:
            handles.append(Patch(facecolor=OTHER_FILL, edgecolor="#333333", lw=0.5,
                                 label=f"{len(order) - n_named} other active sets"))
    else:
        fig.colorbar(mappable, ax=list(axes), label="u0 (N)", shrink=0.9)
    # The background and the edge are keyed only where they show.
    if any(s.area.sum() < (1 - 1e-9) * s.box_area() for s in sections):
        handles.append(Patch(facecolor="white", edgecolor="#999999", hatch="xx",
                             label="no region: QP infeasible, or a sliver thinner than tol"))
    if any(s.edge.size for s in sections):
        handles.append(plt.Line2D([], [], color=EDGE_COLOUR, lw=2,
                                  label="edge of the regions (beyond: infeasible or too thin)"))
    handles.append(Patch(facecolor="none", edgecolor="black", lw=1.5, label="partition box"))
    fig.legend(handles=handles, fontsize=7,
               loc="outside right upper" if color == "active" else "outside lower center",
               ncols=1 if color == "active" else 3,
               title="active constraints" if color == "active" else None, title_fontsize=7)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    return fig


def _u0_fill(ax, section, polys, partition, bounds):
    """Gouraud-shaded triangles: u0 is affine in each region, so linear shading is exact."""
    from matplotlib.tri import Triangulation

    if partition is None:
        raise ValueError("color='u0' needs the partition (law=...)")
    i, j = section.plane
    pts, tris, vals = [], [], []
    start = 0
    for P, r in zip(section.polygons, section.regions, strict=True):
        theta = np.tile(section.at, (P.shape[0], 1))
        theta[:, i], theta[:, j] = P[:, 0], P[:, 1]
        vals.append(theta @ partition.law_F[r][0] + partition.law_g[r][0])
        m = P.shape[0]
        tris += [(start, start + k, start + k + 1) for k in range(1, m - 1)]
        start += m
    for P in polys:
        pts.append(P)
    if not pts:
        return None
    xy = np.vstack(pts)
    u = np.concatenate(vals)
    lo, hi = bounds if bounds is not None else (-np.abs(u).max(), np.abs(u).max())
    tri = Triangulation(xy[:, 0], xy[:, 1], np.array(tris))
    return ax.tripcolor(tri, u, shading="gouraud", cmap="RdBu_r", vmin=lo, vmax=hi, zorder=1)


# --------------------------------------------------------------------------------------------
# Closed-loop responses


def _spans(flags):
    """(first, last+1) of each run of True in a boolean array."""
    f = np.r_[False, np.asarray(flags, bool), False].astype(np.int8)
    d = np.diff(f)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def _near(peak: float, bound: float) -> bool:
    """Show a bound on an axis when the data reach at least 40 % of it."""
    return bound is not None and peak >= 0.4 * abs(bound)


def response_figure(runs: dict, *, title: str = "", cart_limits=None, input_bounds=None,
                    events=(), window_start: float = 0.0, regions=None, marks=()):
    """Cart, θ1, θ2 and u of each controller over time, and the explicit MPC's region.

    Parameters
    ----------
    runs : dict name -> SimulationResult
    title : str
    cart_limits, input_bounds : (float, float), optional
        Drawn (and the axis stretched to them) when the data come near them.
    events : sequence of float
        Disturbance times, s (dashed verticals).
    window_start : float
        Start of the metrics' window (the last disturbance): the 2 % settling bands start there.
    regions : ndarray of int (n,), optional
        The explicit MPC's region index per step (-1 where the fallback acted): a strip under u.
    marks : sequence of dict
        The study's values: ``{"panel": 0..3, "y": value or None, "t": time or None,
        "label": str, "controller": name}``; a value is a dotted line, a time a dotted vertical.
    """
    plt = _pyplot()
    from matplotlib.patches import Patch

    rows = 5 if regions is not None else 4
    ratios = [1, 1, 1, 1, 0.4][:rows]
    fig, axes = plt.subplots(rows, 1, figsize=(7.5, 1.75 * sum(ratios) + 1.2), sharex=True,
                             layout="constrained", gridspec_kw={"height_ratios": ratios})
    signals = [("cart (m)", lambda r: r.x[:, 0], 0),
               ("θ1 (deg)", lambda r: np.degrees(r.x[:, 1]), 1),
               ("θ2 (deg)", lambda r: np.degrees(r.x[:, 2]), 2)]
    handles = []
    for name, run in runs.items():
        kw = dict(LINE_STYLES.get(name, {"color": "#009E73", "lw": 1.3, "ls": "-"}))
        kw["label"] = LABELS.get(name, name)
        w = run.t >= window_start - 1e-12
        for ax, (_, fn, _k) in zip(axes[:3], signals, strict=True):
            y = fn(run)
            ax.plot(run.t, y, **kw)
            # The 2 % band of this controller's own peak after the window start (the
            # settling metric's definition), and the settling time on the zero line.
            peak = np.abs(y[w]).max(initial=0.0)
            band = SETTLING_FRACTION * peak
            ax.fill_between(run.t[w], -band, band, color=kw["color"], alpha=0.15, lw=0,
                            zorder=1)
            outside = np.flatnonzero(np.abs(y[w]) > band)
            if peak > 0 and outside.size and outside[-1] < w.sum() - 1:
                ax.plot(run.t[w][outside[-1]], 0, marker="v", ms=5, color=kw["color"],
                        zorder=5, ls="none")
        line = axes[3].step(run.t[:-1], run.u, where="post", **kw)[0]
        handles.append(line)
        for flags, colour, hatch, label in ((run.fallback, "#BBBBBB", "", "fallback"),
                                            (run.infeasible, "#CC3311", "////", "infeasible")):
            if flags is None or not np.any(flags):
                continue
            for a, b in _spans(flags):
                for ax in axes:
                    ax.axvspan(run.t[a], run.t[b], facecolor=colour if not hatch else "none",
                               edgecolor=colour, hatch=hatch, alpha=0.35, lw=0, zorder=0)
            handles.append(Patch(facecolor=colour if not hatch else "none", edgecolor=colour,
                                 hatch=hatch, alpha=0.5,
                                 label=f"{LABELS.get(name, name)}: {label} "
                                       f"({int(np.sum(flags))} steps)"))
    # Bounds, only when the data come near (else the data would be a flat line).
    notes = {}
    cart_peak = max(np.abs(r.x[:, 0]).max() for r in runs.values())
    if cart_limits is not None:
        if _near(cart_peak, max(abs(v) for v in cart_limits)):
            for y in cart_limits:
                axes[0].axhline(y, color="black", ls=":", lw=1.0)
            handles.append(plt.Line2D([], [], color="black", ls=":", label="bounds (track, "
                                      "input)"))
        else:
            notes[0] = f"track ±{max(abs(v) for v in cart_limits):g} off scale"
    u_peak = max(np.abs(r.u).max(initial=0.0) for r in runs.values())
    if input_bounds is not None:
        if _near(u_peak, max(abs(v) for v in input_bounds)):
            for y in input_bounds:
                axes[3].axhline(y, color="black", ls=":", lw=1.0)
            if not any(h.get_label().startswith("bounds") for h in handles):
                handles.append(plt.Line2D([], [], color="black", ls=":",
                                          label="bounds (track, input)"))
        else:
            notes[3] = f"bounds ±{max(abs(v) for v in input_bounds):g} off scale"
    for ax in axes[:4]:
        ax.axhline(0.0, color="#555555", lw=0.6, zorder=1)  # the set-point
        ax.grid(True, alpha=0.3)
    for t_event in events:
        for ax in axes:
            ax.axvline(t_event, color="#555555", ls="--", lw=1.0)
        axes[0].annotate("push", (t_event, 1.0), xycoords=("data", "axes fraction"),
                         xytext=(2, -10), textcoords="offset points", fontsize=7)
    if events:
        handles.append(plt.Line2D([], [], color="#555555", ls="--", label="disturbance"))
    handles.append(Patch(facecolor="#777777", alpha=0.3, label="2 % settling band (▼ settled)"))
    handles.append(plt.Line2D([], [], color="#555555", lw=0.6, label="set-point 0"))
    box = {"fc": "white", "ec": "none", "alpha": 0.8, "pad": 0.5}
    for n_mark, m in enumerate(marks):
        ax = axes[int(m["panel"])]
        colour = LINE_STYLES.get(m.get("controller"), {}).get("color", "#009E73")
        if m.get("y") is not None:
            ax.axhline(m["y"], color=colour, ls=(0, (1, 2)), lw=1.2)
            ax.annotate(m["label"], (1.0, m["y"]), xycoords=("axes fraction", "data"),
                        xytext=(-3, 2), textcoords="offset points", ha="right", fontsize=7,
                        color=colour, bbox=box)
        if m.get("t") is not None:
            ax.axvline(m["t"], color=colour, ls=(0, (1, 2)), lw=1.2)
            # Staggered, so two times close together keep legible labels.
            ax.annotate(m["label"], (m["t"], 0.03 + 0.1 * (n_mark // 2 % 3)),
                        xycoords=("data", "axes fraction"), xytext=(2, 0),
                        textcoords="offset points", fontsize=7, color=colour, bbox=box)
    if marks:
        handles.append(plt.Line2D([], [], color="#555555", ls=(0, (1, 2)),
                                  label="the study's values"))
    for k, (ax, label) in enumerate(zip(axes, [s[0] for s in signals] + ["u (N)"],
                                        strict=False)):
        ax.set_ylabel(label + (f"\n({notes[k]})" if k in notes else ""),
                      fontsize=None if k not in notes else 8)
    if regions is not None:
        run = runs.get("empc")
        t = run.t if run is not None else np.arange(len(regions) + 1.0)
        _region_strip(axes[4], t, np.asarray(regions))
    axes[-1].set_xlabel("t (s)")
    fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 4),
               fontsize=7, frameon=False)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def _region_strip(ax, t, regions):
    """The explicit MPC's region over time as a bar code: one bar per stay in a region, its
    index written where the bar is wide enough; hatched red where no region held the state."""
    span = t[-1] - t[0] if t.size > 1 else 1.0
    change = np.flatnonzero(np.diff(regions)) + 1
    starts = np.r_[0, change]
    ends = np.r_[change, regions.size]
    for a, b in zip(starts, ends, strict=True):
        r = int(regions[a])
        x0, width = t[a], t[b] - t[a]
        if r < 0:
            ax.broken_barh([(x0, width)], (0, 1), facecolor="white", edgecolor=EDGE_COLOUR,
                           hatch="////", lw=0)
        else:
            # Coloured by region index, so a region keeps its colour from figure to figure.
            ax.broken_barh([(x0, width)], (0, 1), facecolor=FILLS[r % len(FILLS)],
                           edgecolor="white", lw=0.4)
        if width >= 0.04 * span:
            ax.text(x0 + width / 2, 0.5, "none" if r < 0 else str(r), ha="center",
                    va="center", fontsize=7)
    ax.set_ylim(0, 1)
    ax.set_yticks([])
    ax.set_ylabel("eMPC\nregion", fontsize=8)
    n_stays, n_regions = len(starts), len(set(regions[regions >= 0].tolist()))
    ax.set_title(f"{n_stays} stay{'s' * (n_stays != 1)} in {n_regions} "
                 f"region{'s' * (n_regions != 1)}"
                 + (f", {int((regions < 0).sum())} steps in none" if (regions < 0).any()
                    else ""), fontsize=7, loc="left", pad=2)


# --------------------------------------------------------------------------------------------
# Sweeps


def _edges(centres) -> np.ndarray:
    c = np.asarray(centres, float)
    if c.size == 1:
        return np.array([c[0] - 0.5, c[0] + 0.5])
    mid = 0.5 * (c[1:] + c[:-1])
    return np.r_[c[0] - (mid[0] - c[0]), mid, c[-1] + (c[-1] - mid[-1])]


def _sweep_axis(name) -> str:
    """An axis label for a sweep's component name (``theta1_deg`` -> ``θ1 (deg)``)."""
    if not name:
        return ""
    from dipctl.plant import STATE_NAMES

    base = name.removesuffix("_deg")
    if base in STATE_NAMES:
        label = AXIS_LABELS[STATE_NAMES.index(base)]
        return label if name.endswith("_deg") or "deg" not in label else \
            label.replace("deg", "rad")
    return name


def sweep_figure(doc: dict):
    """A sweep's region of attraction per controller side by side, and for a parameter spread
    the peaks' spread over the stabilised trajectories.

    Parameters
    ----------
    doc : dict
        :meth:`dipctl.sweep.SweepResult.to_dict` (the ``dipctl sweep --json`` document).
    """
    plt = _pyplot()
    roa = doc["map"]
    names = list(roa["share"])
    spread = bool(doc.get("settings", {}).get("param_spread_pct"))
    rows = 2 if spread else 1
    fig = plt.figure(figsize=(max(4.2 * max(len(names), 1) + 1.0, 9.0), 3.9 * rows),
                     layout="constrained")
    top, bottom = fig.subfigures(2, 1, height_ratios=[1.3, 1]) if spread else (fig, None)
    grid = top.add_gridspec(1, max(len(names), 1))
    x = np.asarray(roa["x_values"], float)
    y = np.asarray(roa["y_values"], float) if roa.get("y") else np.zeros(1)
    mesh = None
    for k, name in enumerate(names):
        ax = top.add_subplot(grid[0, k])
        share = np.array(roa["share"][name], dtype=float).reshape(len(y), len(x))
        cmap = plt.get_cmap("cividis").with_extremes(bad="#BBBBBB")
        mesh = ax.pcolormesh(_edges(x), _edges(y), np.ma.masked_invalid(share), cmap=cmap,
                             vmin=0, vmax=1)
        ax.plot([0], [0], marker="+", color="white", ms=8)
        summary = doc["controllers"].get(name, {})
        ax.set_title(f"{LABELS.get(name, name)}: {summary.get('stabilized', '?')} of "
                     f"{summary.get('trajectories', '?')} stabilised", fontsize=9)
        ax.set_xlabel(_sweep_axis(roa["x"]))
        ax.set_ylabel(_sweep_axis(roa.get("y")))
    if mesh is not None:
        top.colorbar(mesh, ax=top.axes, shrink=0.9,
                     label="share stabilised (|x| < 1e-3 at the end)\n"
                           "0: fell or unsettled; grey: empty")
    if spread:
        _peak_spread(bottom, doc, names)
    sets = doc.get("settings", {})
    fig.suptitle(f"{doc.get('scenario', '')}: {doc.get('trajectories_per_controller', '?')} "
                 f"trajectories of {doc.get('duration_s', '?')} s per controller"
                 + (f", plant ±{sets['param_spread_pct']:g} % ({sets.get('param_sets')} draws)"
                    if spread else ""), fontsize=10)
    return fig


# --------------------------------------------------------------------------------------------
# From a scenario (what the command line and the report call)


def scenario_response_figure(scenario, runs: dict, law=None, marks=(), title: str | None = None):
    """:func:`response_figure` with the scenario's bounds, disturbances and (given the
    explicit law) the explicit MPC's region per step."""
    from dipctl.explicit import loop_parameters
    from dipctl.io import explicit_trace

    events = sorted(float(d.time) for d in scenario.simulation.disturbances)
    regions = None
    if law is not None and "empc" in runs:
        # (the law's parameters at the states it was evaluated at: with an estimator, the
        # estimates; with the setpoint and previous input where the law has them)
        regions = explicit_trace(law, loop_parameters(law.problem, runs["empc"]))[0]
    return response_figure(
        runs, title=title or f"{scenario.name}: closed loop on the nonlinear plant",
        cart_limits=tuple(scenario.mpc.cart_bounds or (-0.5, 0.5)),
        input_bounds=scenario.input_bounds(), events=events,
        window_start=scenario.last_disturbance_time(), regions=regions, marks=marks)


def robustness_figure(scenario, runs: dict, nominal: dict, title: str | None = None):
    """What the scenario's noise, estimator and model mismatch do to each controller.

    Parameters
    ----------
    scenario : Scenario
        The scenario run (its pushes are shaded).
    runs : dict name -> SimulationResult
        The scenario's runs (true states solid).
    nominal : dict name -> SimulationResult
        The same scenario with the true state fed back and the true plant equal to the model
        (the pushes alone): thin dotted lines in the same colours.
    title : str, optional

    Returns
    -------
    matplotlib Figure
        Cart (m), θ1, θ2 (deg), u (N), and the estimate's error in θ1 (deg) per controller
        (``x_est - x``; absent without an estimator).
    """
    plt = _pyplot()
    from matplotlib.patches import Patch

    fig, axes = plt.subplots(5, 1, figsize=(7.5, 9.5), sharex=True, layout="constrained")
    labels = ("cart (m)", "θ1 (deg)", "θ2 (deg)", "u (N)", "θ1 estimate\nerror (deg)")
    handles = []
    for name, run in runs.items():
        style = LINE_STYLES.get(name, {"color": "#009E73", "lw": 1.3, "ls": "-"})
        colour = style["color"]
        # Thin solid lines here (not the response figure's wide/dashed pair): the runs with
        # noise differ visibly, and the explicit and online MPC still lie on each other.
        kw = {"color": colour, "lw": 1.1 if name != "mpc" else 2.6,
              "alpha": 0.55 if name == "mpc" else 1.0, "ls": style.get("ls", "-")}
        for k in range(3):
            axes[k].plot(run.t, run.x[:, k] * DISPLAY[k], **kw)
        axes[3].step(run.t[:-1], run.u, where="post", **kw)
        if run.x_est is not None:
            axes[4].plot(run.t[:-1], np.degrees(run.x_est[:, 1] - run.x[:-1, 1]), **kw)
        handles.append(plt.Line2D([], [], label=f"{LABELS.get(name, name)}", **kw))
        ref = nominal.get(name)
        if ref is not None:
            for k in range(3):
                axes[k].plot(ref.t, ref.x[:, k] * DISPLAY[k], color=colour, lw=1.0,
                             ls=(0, (1, 1.5)), zorder=5)
    if nominal:
        handles.append(plt.Line2D([], [], color="#555555", lw=1.0, ls=(0, (1, 1.5)),
                                  label="the push alone (true state, model = plant)"))
    for load in scenario.disturbance_loads():
        for ax in axes:
            ax.axvspan(load.start, load.end, color="#CC3311", alpha=0.15, lw=0, zorder=0)
    if scenario.disturbance_loads():
        handles.append(Patch(facecolor="#CC3311", alpha=0.3, label="push (force/torque)"))
    for t_event, _ in scenario.disturbance_events():
        for ax in axes:
            ax.axvline(t_event, color="#555555", ls="--", lw=1.0)
    meas = scenario.measurement
    std = dict(zip(meas.measured_indices(), meas.noise_std(), strict=True))
    if std.get(1):
        band = math.degrees(std[1])
        axes[4].axhspan(-band, band, color="#777777", alpha=0.2, lw=0, zorder=0)
        handles.append(Patch(facecolor="#777777", alpha=0.3,
                             label=f"±1σ of the θ1 measurement ({band:.2g}°)"))
    for ax, label in zip(axes, labels, strict=True):
        ax.axhline(0.0, color="#555555", lw=0.6, zorder=1)
        ax.grid(True, alpha=0.3)
        ax.set_ylabel(label)
    axes[-1].set_xlabel("t (s)")
    what = []
    if meas.estimator != "true_state":
        what.append(f"{meas.estimator} estimate from " + ", ".join(meas.states))
    if scenario.true_plant is not None and scenario.true_plant.given():
        what.append("true plant: " + ", ".join(f"{k} {v:g}" if not isinstance(v, str)
                                               else f"{k} {v}"
                                               for k, v in scenario.true_plant.given().items()))
    fig.legend(handles=handles, loc="outside lower center", ncols=3, fontsize=7,
               frameon=False)
    fig.suptitle(title or f"{scenario.name}: robustness" + (f"\n({'; '.join(what)})"
                                                            if what else ""), fontsize=9)
    return fig


def tracking_figure(runs: dict, *, title: str = "", rate_bound=None, cart_limits=None):
    """Setpoint tracking: the cart and its setpoint, the tracking error, and the input's step
    |u_k - u_(k-1)| against the rate limit, for each controller.

    Parameters
    ----------
    runs : dict name -> SimulationResult
        Each with ``setpoint`` (n+1,), m.
    title : str
    rate_bound : float, optional
        du_max, N per step (dotted line).
    cart_limits : (float, float), optional
        Drawn when the cart comes near them.
    """
    from dipctl.metrics import input_steps

    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 6.5), sharex=True, layout="constrained")
    ref = next(iter(runs.values()))
    axes[0].step(ref.t, ref.setpoint, where="post", color="#BBBBBB", lw=2.5, label="setpoint",
                 zorder=1)
    for name, run in runs.items():
        kw = dict(LINE_STYLES.get(name, {"color": "#009E73", "lw": 1.3, "ls": "-"}))
        kw["label"] = LABELS.get(name, name)
        axes[0].plot(run.t, run.x[:, 0], **kw)
        axes[1].plot(run.t, 1e3 * (run.x[:, 0] - run.setpoint), **kw)
        axes[2].plot(run.t[:-1], input_steps(run.u), **kw)
    if cart_limits is not None:
        peak = max(np.abs(r.x[:, 0]).max() for r in runs.values())
        for lim in cart_limits:
            if _near(peak, abs(lim)):
                axes[0].axhline(lim, color=EDGE_COLOUR, ls=":", lw=1)
    if rate_bound is not None:
        axes[2].axhline(rate_bound, color=EDGE_COLOUR, ls=":", lw=1,
                        label=f"rate limit {rate_bound:g} N/step")
    axes[0].set_ylabel("cart (m)")
    axes[1].set_ylabel("cart − setpoint (mm)")
    axes[2].set_ylabel("|u_k − u_k−1| (N)")
    axes[2].set_xlabel("t (s)")
    axes[0].legend(loc="best", fontsize=8)
    axes[2].legend(loc="upper right", fontsize=8)
    if title:
        fig.suptitle(title)
    return fig


def scenario_tracking_figure(scenario, runs: dict, title: str | None = None):
    """:func:`tracking_figure` with the scenario's rate limit and cart bounds."""
    return tracking_figure(runs, title=title or f"{scenario.name}: cart setpoint tracking",
                           rate_bound=scenario.mpc.input_rate_bound,
                           cart_limits=tuple(scenario.mpc.cart_bounds or (-0.5, 0.5)))


def scenario_partition_figure(name: str, partition, problem, planes=((0, 1),), at=None,
                              color: str = "active", scenario=None):
    """:func:`partition_figure` of the sections of ``partition`` in ``planes`` through ``at``."""
    from dipctl.sections import partition_section

    sections = [partition_section(partition, plane, at) for plane in planes]
    bounds = scenario.input_bounds() if scenario is not None else None
    return partition_figure(sections, problem.row_labels, color=color, law=partition,
                            input_bounds=bounds,
                            parameter_names=getattr(problem, "parameter_names", None),
                            suptitle=f"{name}: exact sections of the {partition.n_regions}-region "
                                     "partition")


def _peak_spread(fig, doc, names) -> None:
    """One small panel per peak metric: each controller's median, 95th percentile and max over
    its stabilised trajectories (what a sweep's JSON keeps of the distribution)."""
    keys = [("cart_peak_m", "cart peak (m)"), ("theta1_peak_deg", "θ1 peak (deg)"),
            ("theta2_peak_deg", "θ2 peak (deg)"), ("u_peak", "peak |u| (N)")]
    axes = fig.subplots(1, len(keys))
    for ax, (key, label) in zip(axes, keys, strict=True):
        for c, name in enumerate(names):
            row = doc["controllers"].get(name, {})
            colour = LINE_STYLES.get(name, {}).get("color", "#009E73")
            v = row.get(key)
            if not v:
                ax.text(c, 0.02, "none\nstabilised", ha="center", va="bottom", fontsize=7,
                        transform=ax.get_xaxis_transform(), color=colour)
                continue
            ax.plot([c, c], [v["median"], v["max"]], color=colour, lw=1.5)
            ax.plot(c, v["median"], "o", color=colour)
            ax.plot(c, v["p95"], "s", mfc="white", color=colour)
            ax.plot(c, v["max"], "^", color=colour)
        ax.set_xticks(range(len(names)), [LABELS.get(n, n) for n in names], fontsize=7)
        ax.set_xlim(-0.6, len(names) - 0.4)
        ax.set_ylim(bottom=0)
        ax.set_title(label, fontsize=8)
        ax.grid(True, axis="y", alpha=0.3)
    fig.suptitle("peaks over the stabilised trajectories of every plant variation: "
                 "● median, □ 95th percentile, ▲ max", fontsize=8)
