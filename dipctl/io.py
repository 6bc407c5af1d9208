"""Writing closed-loop trajectories to HDF5 or CSV (layout: docs/trajectory-format.md)."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import h5py
import numpy as np

from dipctl import __version__
from dipctl.plant import STATE_NAMES

#: Bumped when the layout changes (2: per-step region, active set, fallback and infeasible).
FORMAT_VERSION = 2
STATE_UNITS = ("m", "rad", "rad", "m/s", "rad/s", "rad/s")


def explicit_trace(law, x) -> tuple[np.ndarray, np.ndarray]:
    """Region index and active set of the explicit law at each state.

    Recomputed after the run from the states the controller saw (the same point location as
    the controller's, so a state in no region, where the fallback acted, gets -1 and no
    active row).

    Parameters
    ----------
    law : ExplicitLaw
    x : ndarray (n, n_theta)
        The law's parameters at which the controller was called
        (:func:`dipctl.explicit.loop_parameters`: the states it was given, the estimates with an
        estimator, with the setpoint and previous input where the law has them).

    Returns
    -------
    region : ndarray of int64 (n,)
    active : ndarray of bool (n, m)
        ``law.partition.active[region]``; all False where region is -1.
    """
    region = np.asarray(law.locate(np.asarray(x, float)), dtype=np.int64).reshape(-1)
    table = np.asarray(law.partition.active, bool)
    active = np.zeros((region.size, table.shape[1]), dtype=bool)
    inside = region >= 0
    active[inside] = table[region[inside]]
    return region, active


def _flags(r, key) -> np.ndarray:
    v = getattr(r, key, None)
    return np.zeros(r.u.size, dtype=bool) if v is None else np.asarray(v, bool)


def write_trajectories(path, results: dict, laws: dict | None = None) -> None:
    """Write ``{controller: SimulationResult}`` to ``path`` (.h5/.hdf5 or .csv), atomically.

    Every step carries its input, the controller's time, whether the explicit law's fallback
    acted (``fallback``) and whether the hard QP was infeasible (``infeasible``); a controller
    with a law in ``laws`` (``{"empc": ExplicitLaw}``) also gets the region index and the
    active set at each step (:func:`explicit_trace`). The layout, with units, is in
    docs/trajectory-format.md.

    HDF5: one group per controller with datasets ``t`` (n+1,), ``x`` (n+1, 6), ``u`` (n,),
    ``step_times`` (n,), ``fallback`` (n,), ``infeasible`` (n,) and, with a law, ``region``
    (n,) and ``active`` (n, m); a ``units`` attribute on each; the metrics as group
    attributes. CSV: one row per sample and controller, columns ``controller, t, <state
    names>, u, step_time_s, fallback, infeasible, region, active`` (the per-step columns empty
    at the last sample; ``region``, ``active`` empty without a law).
    """
    path = Path(path)
    laws = laws or {}
    from dipctl.explicit import loop_parameters

    # (the law's parameter: the state, with the setpoint and previous input where it has them)
    traces = {name: explicit_trace(laws[name], loop_parameters(laws[name].problem, r))
              for name, r in results.items() if name in laws}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        if path.suffix.lower() == ".csv":
            _write_csv(tmp, results, traces, laws)
        else:
            _write_h5(tmp, results, traces, laws)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _write_h5(tmp, results, traces, laws) -> None:
    with h5py.File(tmp, "w") as f:
        f.attrs["format"] = "dipctl-trajectories"
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["dipctl_version"] = __version__
        f.attrs["state_names"] = np.array(STATE_NAMES, dtype="S")
        f.attrs["state_units"] = np.array(STATE_UNITS, dtype="S")
        for name, r in results.items():
            g = f.create_group(name)
            units = {"t": "s", "x": ", ".join(STATE_UNITS), "u": "N", "step_times": "s"}
            for key, unit in units.items():
                g.create_dataset(key, data=getattr(r, key)).attrs["units"] = unit
            for key in ("fallback", "infeasible"):
                g.create_dataset(key, data=_flags(r, key)).attrs["units"] = "bool"
            if name in traces:
                region, active = traces[name]
                g.create_dataset("region", data=region).attrs["units"] = "index, -1: none"
                d = g.create_dataset("active", data=active)
                d.attrs["units"] = "bool"
                d.attrs["row_labels"] = np.array(laws[name].problem.row_labels, dtype="S")
            for key, value in r.metrics.items():
                g.attrs[key] = np.nan if value is None else value


def _write_csv(tmp, results, traces, laws) -> None:
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["controller", "t", *STATE_NAMES, "u", "step_time_s", "fallback",
                    "infeasible", "region", "active"])
        for name, r in results.items():
            fallback, infeasible = _flags(r, "fallback"), _flags(r, "infeasible")
            region, active = traces.get(name, (None, None))
            labels = laws[name].problem.row_labels if name in traces else ()
            for k in range(r.t.size):
                last = k == r.t.size - 1
                row = [name, f"{r.t[k]:.6g}", *(f"{v:.17g}" for v in r.x[k])]
                if last:
                    row += ["", "", "", "", "", ""]
                else:
                    row += [f"{r.u[k]:.17g}", f"{r.step_times[k]:.6g}", int(fallback[k]),
                            int(infeasible[k])]
                    if region is None:
                        row += ["", ""]
                    else:
                        names = [labels[j] for j in np.flatnonzero(active[k])]
                        row += [int(region[k]),
                                "; ".join(names) if names else
                                ("unconstrained" if region[k] >= 0 else "")]
                w.writerow(row)
