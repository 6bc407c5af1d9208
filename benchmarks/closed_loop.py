"""Closed-loop cost: one 10 s case (2000 steps) per controller, and a batched sweep.

Prints the wall time of ``dipctl.simulate`` on the scenario (default ``paper-case1``) for each
controller (the partition is built or loaded first and not counted), the mean and largest
controller call, and the wall time of ``dipctl.sweep.sweep`` over ``--trajectories`` random
initial states (10 s each) with ``lqr`` and ``empc``, in trajectories per second.

BLAS is limited to one thread. Other processes on the machine skew the absolute times.

Usage::

    python benchmarks/closed_loop.py [--trajectories 10000] [--no-mpc] [--cache-dir DIR]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
from threadpoolctl import threadpool_limits


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="paper-case1")
    ap.add_argument("--trajectories", type=int, default=10000, help="0: no sweep")
    ap.add_argument("--no-mpc", action="store_true", help="skip the online MPC closed loop")
    ap.add_argument("--cache-dir", default=None)
    args = ap.parse_args(argv)
    threadpool_limits(1)

    from dipctl.explicit import build_partition
    from dipctl.scenario import load_scenario
    from dipctl.simulation import simulate
    from dipctl.sweep import sweep

    sc = load_scenario(args.scenario)
    build_partition(sc, args.cache_dir)  # build or load once, outside the timings
    print(f"# Closed loop: {sc.name}, {sc.simulation.duration:g} s, "
          f"{int(round(sc.simulation.duration / sc.sample_time))} steps")
    print(f"# machine: {platform.node()} {platform.machine()}, {os.cpu_count()} CPUs, "
          f"numpy {np.__version__}, BLAS threads 1")
    print(f"| {'controller':14s} | {'wall s':>8s} | {'median call µs':>14s} | "
          f"{'mean call µs':>12s} | {'max call µs':>11s} | stabilised")
    print(f"|{'-' * 16}|{'-' * 10}|{'-' * 16}|{'-' * 14}|{'-' * 13}|-----------")
    from dipctl.explicit import explicit_controller

    names = ["lqr", "empc"] + ([] if args.no_mpc else ["mpc"])
    for name in names:
        # (the explicit law's point location is set up before the clock starts)
        ctrl = explicit_controller(sc, args.cache_dir) if name == "empc" else name
        t0 = time.perf_counter()
        res = simulate(sc, ctrl)
        wall = time.perf_counter() - t0
        m = res.metrics
        med = float(np.median(res.step_times)) * 1e6
        print(f"| {name:14s} | {wall:8.3f} | {med:14.2f} | {m['step_time_mean_us']:12.2f} | "
              f"{m['step_time_max_us']:11.1f} | {m['stabilized']}")

    n = args.trajectories
    if n <= 0:
        return
    print(f"\n# Batched sweep: {n} random initial states in the partition's box scaled by 0.2 "
          f"(cart, angles, rates), {sc.simulation.duration:g} s each")
    lower, upper = sc.box_bounds()
    names6 = ("cart", "theta1", "theta2", "cart_velocity", "theta1_rate", "theta2_rate")
    ranges = {k: (0.2 * lower[i], 0.2 * upper[i]) for i, k in enumerate(names6)}
    print(f"| {'controller':10s} | {'wall s':>8s} | {'trajectories/s':>14s} | stabilised share")
    print(f"|{'-' * 12}|{'-' * 10}|{'-' * 16}|-----------------")
    res = sweep(sc, ("lqr", "empc"), samples=n, ranges=ranges, seed=0, cache_dir=args.cache_dir)
    for name in ("lqr", "empc"):
        s = res.seconds[name]
        print(f"| {name:10s} | {s:8.2f} | {n / s:14.0f} | {res.share_stabilized[name]:.3f}")


if __name__ == "__main__":
    main()
