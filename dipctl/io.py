"""Writing closed-loop trajectories to HDF5 or CSV."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import h5py
import numpy as np

from dipctl import __version__
from dipctl.plant import STATE_NAMES


def write_trajectories(path, results: dict) -> None:
    """Write ``{controller: SimulationResult}`` to ``path`` (.h5/.hdf5 or .csv), atomically.

    HDF5: one group per controller with datasets ``t`` (n+1,), ``x`` (n+1, 6), ``u`` (n,),
    ``step_times`` (n,) and the metrics as attributes. CSV: one row per sample and controller,
    columns ``controller, t, <state names>, u, step_time_s`` (u empty at the last sample).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        if path.suffix.lower() == ".csv":
            with open(tmp, "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(["controller", "t", *STATE_NAMES, "u", "step_time_s"])
                for name, r in results.items():
                    for k in range(r.t.size):
                        last = k == r.t.size - 1
                        w.writerow([name, f"{r.t[k]:.6g}", *(f"{v:.17g}" for v in r.x[k]),
                                    "" if last else f"{r.u[k]:.17g}",
                                    "" if last else f"{r.step_times[k]:.6g}"])
        else:
            with h5py.File(tmp, "w") as f:
                f.attrs["dipctl_version"] = __version__
                f.attrs["state_names"] = np.array(STATE_NAMES, dtype="S")
                for name, r in results.items():
                    g = f.create_group(name)
                    for key in ("t", "x", "u", "step_times"):
                        g.create_dataset(key, data=getattr(r, key))
                    for key, value in r.metrics.items():
                        g.attrs[key] = np.nan if value is None else value
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
