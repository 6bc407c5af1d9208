"""Benchmark of the Dask executor (dipctl.executor) against the local one, in one run.

Prints a table: the same sampled sweep (``dipctl.sweep.sweep``, LQR and the explicit MPC of
paper-case1, the nominal plant and ``--param-sets`` variations of ±10 %) with the local
executor, on 1 and on 2 Dask workers (a ``LocalCluster`` on 127.0.0.1, started before the clock
runs), the ratios, and the per-task overhead (round trips of an empty task through the
scheduler); then the build of a region problem (default both-constraints-case1) on 2 Dask
workers against the forked pool of 2 processes. Every Dask result is checked against the
local one (the sweep's metrics to the bit, the partition's arrays to the bit).

Usage::

    python benchmarks/distributed.py                        # 5,000 states x 3 plants
    python benchmarks/distributed.py --samples 100000 --param-sets 8   # the issue's size
    python benchmarks/distributed.py --skip-build           # the sweep only

Timings on a shared machine are noisy: read the ratios, which come from one run.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

# This file has the name of the dask package: run as a script, its folder would come first
# on the import path and `import distributed` would find this file.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import numpy as np  # noqa: E402

from dipctl import executor as dx  # noqa: E402
from dipctl.explicit import build_partition  # noqa: E402
from dipctl.scenario import load_scenario  # noqa: E402
from dipctl.sweep import SWEEP_METRICS, sweep  # noqa: E402


def _noop(i):
    return i


def task_overhead(session, tasks: int) -> float:
    """Seconds per task of ``tasks`` empty tasks streamed through the scheduler."""
    start = time.perf_counter()
    session.stream(_noop, [(i,) for i in range(tasks)], lambda i, r: None, str)
    return (time.perf_counter() - start) / tasks


def _same(a, b) -> bool:
    return all(np.array_equal(a.metrics[c][k], b.metrics[c][k], equal_nan=True)
               for c in a.controllers for k in SWEEP_METRICS)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-case1")
    ap.add_argument("--samples", type=int, default=5000)
    ap.add_argument("--param-sets", type=int, default=2)
    ap.add_argument("--duration", type=float, default=None, help="s (default: the scenario's)")
    ap.add_argument("--controllers", default="lqr,empc")
    ap.add_argument("--build", default="both-constraints-case1")
    ap.add_argument("--skip-build", action="store_true")
    ap.add_argument("--overhead-tasks", type=int, default=200)
    ap.add_argument("--cache-dir", default=None)
    args = ap.parse_args(argv)

    sc = load_scenario(args.scenario)
    names = tuple(args.controllers.split(","))
    kw = dict(samples=args.samples, seed=0, param_spread=10.0, param_sets=args.param_sets,
              duration=args.duration, cache_dir=args.cache_dir)
    if "empc" in names:
        build_partition(sc, args.cache_dir)  # built (or loaded) before any clock runs
    rows = []

    def note(row):  # as it goes (a long run shows where it is), and in the table at the end
        rows.append(row)
        print(f"  ... {row[0]}: {row[1]:.4g}", file=sys.stderr, flush=True)

    t = time.perf_counter()
    local = sweep(sc, names, **kw)
    t_local = time.perf_counter() - t
    trajectories = args.samples * (args.param_sets + 1)
    note(("sweep, local executor", t_local, "", ""))
    timing = {}
    for workers in (1, 2):
        with dx.dask_session(dx.DaskExecutor(workers=workers)) as session:
            overhead = task_overhead(session, args.overhead_tasks)
            t = time.perf_counter()
            res = sweep(sc, names, executor=session, **kw)
            timing[workers] = time.perf_counter() - t
            same = "identical" if _same(local, res) else "DIFFERENT"
            note((f"sweep, dask {workers} worker{'s' * (workers > 1)}", timing[workers],
                         f"{t_local / timing[workers]:.2f}x local", same))
            note((f"  per-task overhead ({workers} worker{'s' * (workers > 1)})",
                         overhead, "", f"{args.overhead_tasks} empty tasks"))
    note(("  dask 2 workers vs 1", timing[1] / timing[2], "speed-up", ""))

    if not args.skip_build:
        import tempfile

        bsc = load_scenario(args.build)
        with tempfile.TemporaryDirectory() as a, tempfile.TemporaryDirectory() as b:
            from dipctl.mpqp import solve as solve_module

            saved = solve_module._default_workers
            solve_module._default_workers = lambda: 2  # the forked pool of 2 processes
            try:
                t = time.perf_counter()
                forked = build_partition(bsc, a, force=True)
                t_forked = time.perf_counter() - t
            finally:
                solve_module._default_workers = saved
            with dx.dask_session(dx.DaskExecutor(workers=2)) as session:
                t = time.perf_counter()
                on_dask = build_partition(bsc, b, force=True, executor=session)
                t_dask = time.perf_counter() - t
        pa, pb = forked.partition.to_arrays(), on_dask.partition.to_arrays()
        # the regions, laws and active sets (not the build's statistics: its times, workers)
        same = all(np.array_equal(np.asarray(pa[k]), np.asarray(pb[k])) for k in pa
                   if not k.startswith("stats"))
        n = forked.partition.n_regions
        note((f"build {args.build} ({n} regions), forked pool of 2", t_forked, "", ""))
        note((f"build {args.build}, dask 2 workers", t_dask,
                     f"{t_forked / t_dask:.2f}x forked", "identical" if same else "DIFFERENT"))

    print(f"sweep: {args.scenario}, {trajectories} trajectories per controller "
          f"({', '.join(names)}), {local.duration:g} s each")
    width = max(len(r[0]) for r in rows)
    print(f"{'':{width}}  {'seconds':>10}  {'ratio':>16}  check")
    for label, seconds, ratio, note in rows:
        unit = f"{seconds * 1e3:9.2f}ms" if "overhead" in label else (
            f"{seconds:9.2f}x" if "vs 1" in label else f"{seconds:10.2f}")
        print(f"{label:{width}}  {unit:>10}  {ratio:>16}  {note}")


if __name__ == "__main__":
    main()
