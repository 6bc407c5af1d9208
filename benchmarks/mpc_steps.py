"""The online MPC's cost per step on every shipped scenario: one closed loop each (the
scenario's own duration), the controller call timed at every step.

Prints per scenario the steps, the mean, 99th percentile and largest call, and the sample time
they must stay below. BLAS is limited to one thread. Other processes on the machine show up in
the largest call (a preempted step costs a scheduler time slice, ~4 ms), so run it on a quiet
machine.

Usage::

    python benchmarks/mpc_steps.py [--scenario NAME ...]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", action="append", default=None,
                    help="a shipped scenario's name (repeatable; default: all of them)")
    args = ap.parse_args(argv)
    from dipctl.scenario import load_scenario
    from dipctl.simulation import simulate

    here = Path(__file__).resolve().parents[1] / "scenarios"
    names = args.scenario or sorted(p.stem for p in here.glob("*.yaml"))
    print(f"# load average {os.getloadavg()[0]:.2f}")
    print("| scenario | steps | mean µs | p99 µs | max µs | sample time ms |")
    print("|---|---:|---:|---:|---:|---:|")
    with threadpool_limits(1):
        for name in names:
            sc = load_scenario(here / f"{name}.yaml")
            st = np.asarray(simulate(sc, "mpc").step_times) * 1e6
            print(f"| {sc.name} | {st.size} | {st.mean():.0f} | {np.percentile(st, 99):.0f} | "
                  f"{st.max():.0f} | {1e3 * sc.sample_time:g} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
