"""Online cost per call of the explicit law and of online QP solvers, same states, same run.

Two tables.

1. **Methods**, for one scenario (default ``paper-case1``, the study's problem: N = 150,
   Nu = 3, hold, |u| <= 12, box |cart| <= 0.5, |theta| <= 0.5, |rates| <= 2, 5, 5):
   microseconds per state for

   - dipctl ``empc`` from Python, one state per call (``ExplicitMPC.evaluate``), and the raw
     ``FastLaw.u0`` underneath it; the generic ``Partition.evaluate`` for reference;
   - dipctl batched (``FastLaw.u0_batch`` over all states, per state; on all of numba's
     threads, and on one);
   - the exported C law (``dipctl.export_c``, compiled with ``cc -O2``; its own timing loop);
   - PPOPT's ``Solution.evaluate`` and its numba point location, if ppopt is installed
     (``pip install -e '.[bench]'``);
   - daqp (raw ``daqp.solve`` on the condensed QP) and dipctl's online QP (proxsuite with
     polishing, daqp as fallback: the ``mpc`` controller), on a subset of the states.

2. **FastLaw by partition size**: the scenario's partition, ``study-like`` (195 regions: wedges
   that all meet near the origin) and the cart-bounded problem (|cart_k| <= 0.5 on the first K
   predicted steps, hard, Nu = 3, tol 1e-6: K = 20 gives ~800 regions, K = 40 ~4500, most of
   them slivers), built once and kept in the region cache: the time to precompute the law
   (search tree and packed rows) and of the first call (loading the compiled kernel), one
   state per call (median and mean) and batched (``--batch-states`` states per call, best of
   5, on all of numba's threads and on one).

Every state is drawn uniformly in the partition's box (seed 0). BLAS is limited to one thread.

Usage::

    python benchmarks/online.py [--states 10000] [--qp-states 2000] [--scenario paper-case1]
                                [--large-steps 20,40] [--batch-states 200000] [--markdown]
"""

from __future__ import annotations

import argparse
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table
from threadpoolctl import threadpool_limits


def per_call(fn, states, warm=50):
    """Median and mean microseconds of fn(x) over the states (one timed call each)."""
    for x in states[:warm]:
        fn(x)
    ts = np.empty(len(states))
    clock = time.perf_counter
    for i, x in enumerate(states):
        t0 = clock()
        fn(x)
        ts[i] = clock() - t0
    return float(np.median(ts) * 1e6), float(ts.mean() * 1e6)


def batched(fn, X, repeats=7):
    """Best-of-``repeats`` microseconds per state of fn(X)."""
    fn(X)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(X)
        best = min(best, time.perf_counter() - t0)
    return best / len(X) * 1e6


def c_law(partition, X, key, name, precision="double", flags=("-O2",)):
    """ns per evaluation of the exported C law (None if no compiler), and max |u - python|."""
    from dipctl.export_c import export_c

    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None, None, "no C compiler"
    with tempfile.TemporaryDirectory() as tmp:
        paths = export_c(partition, tmp, scenario_name=name, key=key, precision=precision)
        exe = Path(tmp) / "law"
        subprocess.run([cc, "-std=c99", *flags, "-o", str(exe), str(paths[1]), str(paths[2])],
                       check=True, capture_output=True)
        text = "\n".join(" ".join(repr(float(v)) for v in x) for x in X) + "\n"
        out = subprocess.run([str(exe)], input=text, check=True, capture_output=True,
                             text=True).stdout.split()
        u = np.array([float(v) for v in out[1::2]])
        err = float(np.nanmax(np.abs(u - partition.evaluate(X)[:, 0])))
        bench = subprocess.run([str(exe), "bench", "200"], input=text, check=True,
                               capture_output=True, text=True).stdout
        ns = float(bench.split()[0])
    return ns / 1000.0, err, f"{Path(cc).name} {' '.join(flags)}, {precision}"


def ppopt_online(problem, X):
    """PPOPT's evaluate and numba point location on its own partition (None if missing)."""
    try:
        from ppopt.mp_solvers.solve_mpqp import mpqp_algorithm, solve_mpqp
        from ppopt.mpqp_program import MPQP_Program
    except ImportError:
        return None
    from peers import ppopt_program  # same folder

    prog = ppopt_program(problem)
    sol = solve_mpqp(prog, mpqp_algorithm.combinatorial)
    rows = {}
    med, mean = per_call(lambda x: sol.evaluate(x.reshape(-1, 1)), X[:1000])
    rows["PPOPT Solution.evaluate"] = (med, mean, f"{len(sol.critical_regions)} regions")
    try:
        from ppopt.upop.point_location import PointLocation

        pl = PointLocation(sol)
        pl.is_inside(X[0].reshape(-1, 1))  # compile
        med, mean = per_call(lambda x: pl.locate(x.reshape(-1, 1)), X)
        rows["PPOPT numba PointLocation.locate"] = (med, mean, "region index only")
        med, mean = per_call(lambda x: pl.evaluate(x.reshape(-1, 1)), X[:5000])
        rows["PPOPT numba PointLocation.evaluate"] = (med, mean, "index + law (Python)")
    except Exception as exc:  # noqa: BLE001 - report and go on
        rows["PPOPT numba point location"] = (None, None, f"failed: {exc}")
    del MPQP_Program
    return rows


def cart_bounded(steps):
    """The cart-bounded problem: |cart_k| <= 0.5 on the first ``steps`` predicted steps."""
    from dipctl.scenario import parse_scenario

    return parse_scenario(f"name: cart-bounded-K{steps}\n"
                          f"mpc: {{cart_bounds: [-0.5, 0.5], cart_bound_steps: {steps}, "
                          f"cart_constraint: hard, control_horizon: 3}}\n"
                          "regions: {tolerance: 1.0e-6, max_regions: 200000, "
                          "time_limit: 3600}\n")


def batched_threads(fn, X, threads):
    """:func:`batched` with numba's batched search limited to ``threads`` threads."""
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    try:
        return batched(fn, X, repeats=5)
    finally:
        numba.set_num_threads(before)


def fastlaw_row(name, part, n_states, n_batch, load_seconds):
    """FastLaw's precompute time, one-state and batched cost on one partition (a dict)."""
    import numba

    from dipctl.fastlaw import FastLaw

    rng = np.random.default_rng(0)
    X = rng.uniform(part.lower, part.upper, (n_states, part.ntheta))
    Xb = rng.uniform(part.lower, part.upper, (n_batch, part.ntheta))
    t0 = time.perf_counter()
    law = FastLaw.from_partition(part)
    t_law = time.perf_counter() - t0
    t0 = time.perf_counter()
    law.u0_batch(Xb[:1])  # the first call loads (or compiles) the kernel
    t_first = time.perf_counter() - t0
    med, mean = per_call(law.u0, X, warm=200)
    inside = float(np.mean(law.locate_batch(X) >= 0))
    st = law.stats
    how = f"tree, {st['leaves']} leaves" if st["tree"] else "region by region"
    return {"partition": name, "regions": part.n_regions, "load_s": load_seconds,
            "law_s": t_law, "first_s": t_first, "median": med, "mean": mean,
            "batch": batched_threads(law.u0_batch, Xb, numba.config.NUMBA_NUM_THREADS),
            "batch1": batched_threads(law.u0_batch, Xb, 1), "inside": inside, "how": how}


def fastlaw_sizes(args, sc_part):
    """Rows of the partition-size table (building / loading the partitions)."""
    from dipctl.explicit import build_partition
    from dipctl.scenario import load_scenario

    rows = [fastlaw_row(sc_part[0], sc_part[1], args.states, args.batch_states, 0.0)]
    scenarios = [] if args.scenario == "study-like" else [load_scenario("study-like")]
    scenarios += [cart_bounded(int(k)) for k in args.large_steps.split(",") if k.strip()
                  and int(k) > 0]
    for sc in scenarios:
        print(f"building / loading {sc.name} ...", file=sys.stderr)
        t0 = time.perf_counter()
        res = build_partition(sc, args.cache_dir)
        rows.append(fastlaw_row(sc.name, res.partition, args.states, args.batch_states,
                                time.perf_counter() - t0))
    return rows


def fmt(v, spec):
    return "n/a" if v is None else format(v, spec)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="paper-case1")
    ap.add_argument("--states", type=int, default=10000)
    ap.add_argument("--qp-states", type=int, default=2000)
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--large-steps", default="20",
                    help="cart-bounded partitions to time (K, comma separated; 0: none)")
    ap.add_argument("--batch-states", type=int, default=200_000)
    ap.add_argument("--markdown", action="store_true", help="markdown tables (for docs)")
    ap.add_argument("--no-c", action="store_true",
                    help="skip the exported C law (its search is slow on sliver partitions)")
    ap.add_argument("--no-ppopt", action="store_true",
                    help="skip PPOPT (it cannot build the cart-bounded scenarios' partitions)")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    threadpool_limits(1)

    import daqp

    from dipctl.controllers import online_mpc
    from dipctl.explicit import explicit_controller
    from dipctl.fastlaw import FastLaw
    from dipctl.scenario import load_scenario

    sc = load_scenario(args.scenario)
    ctrl = explicit_controller(sc, args.cache_dir)
    part, problem = ctrl.law.partition, ctrl.law.problem
    fast = FastLaw.from_partition(part)
    X = np.random.default_rng(0).uniform(part.lower, part.upper, (args.states, part.ntheta))
    rows = {}
    rows["dipctl empc (ExplicitMPC.evaluate)"] = (*per_call(ctrl.evaluate, X), "one state")
    rows["dipctl FastLaw.u0"] = (*per_call(fast.u0, X), "one state")
    rows["dipctl Partition.evaluate (generic)"] = (*per_call(part.evaluate, X[:2000]),
                                                   "one state")
    import numba

    nthreads = numba.config.NUMBA_NUM_THREADS
    b = batched_threads(fast.u0_batch, X, nthreads)
    rows[f"dipctl FastLaw.u0_batch ({nthreads} threads)"] = (b, b, f"{1 / b:.2f} M states/s")
    b = batched_threads(fast.u0_batch, X, 1)
    rows["dipctl FastLaw.u0_batch (1 thread)"] = (b, b, f"{1 / b:.2f} M states/s")
    if not args.no_c:
        c_us, c_err, c_note = c_law(part, X, ctrl.law.build.key if ctrl.law.build else "",
                                    sc.name)
        rows["dipctl exported C"] = (c_us, c_us, f"{c_note}; max |du| {c_err:.1e}"
                                     if c_err is not None else c_note)
        cn, en, nn = c_law(part, X, "", sc.name, flags=("-O2", "-march=native"))
        rows["dipctl exported C (-march=native)"] = (cn, cn, f"{nn}; max |du| {en:.1e}"
                                                     if en is not None else nn)
        c32, e32, n32 = c_law(part, X, "", sc.name, precision="float")
        rows["dipctl exported C (float)"] = (c32, c32, f"{n32}; max |du| {e32:.1e}"
                                             if e32 is not None else n32)
    pp = None if args.no_ppopt else ppopt_online(problem, X)
    if pp is not None:
        rows.update(pp)
    elif not args.no_ppopt:
        print("PPOPT: not installed (pip install -e '.[bench]'); skipped", file=sys.stderr)
    Xq = X[: args.qp_states]
    H, F, G, W, S = problem.H, problem.F, problem.G, problem.W, problem.S
    lo = np.full(len(W), -1e30)
    sense = np.zeros(len(W), dtype=np.int32)

    def daqp_raw(x):
        return daqp.solve(H, F @ x, G, W + S @ x, lo, sense)

    rows["daqp.solve (raw, condensed QP)"] = (*per_call(daqp_raw, Xq), "cold start")
    mpc = online_mpc(sc)
    rows["dipctl mpc (proxsuite + polish)"] = (*per_call(mpc.evaluate, Xq), "accurate solve")

    sizes = fastlaw_sizes(args, (sc.name, part))
    machine = (f"{platform.node()} {platform.machine()} {platform.processor() or ''} "
               f"python {platform.python_version()}, numpy {np.__version__}, BLAS threads 1")
    title = (f"Online cost per state: {sc.name}, {part.n_regions} regions, "
             f"{args.states} random states in the box")
    size_title = (f"FastLaw by partition size (one state: {args.states} states; batched: "
                  f"{args.batch_states} states per call)")
    if args.markdown:
        print(f"# {title}\n# machine: {machine}")
        print(f"| {'method':42s} | {'median µs':>10s} | {'mean µs':>9s} | note")
        print(f"|{'-' * 44}|{'-' * 12}|{'-' * 11}|-----")
        for name, (med, mean, note) in rows.items():
            print(f"| {name:42s} | {fmt(med, '10.3f'):>10s} | {fmt(mean, '9.3f'):>9s} | {note}")
        print(f"\n# {size_title}")
        print("| partition | regions | in a region | precompute s (law, first call) | one state "
              "median µs | mean µs | batched µs/state | M states/s | batched, 1 thread | "
              "search |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---|")
        for r in sizes:
            print(f"| {r['partition']} | {r['regions']} | {r['inside']:.3f} | "
                  f"{r['law_s']:.2f}, {r['first_s']:.2f} | {r['median']:.2f} | "
                  f"{r['mean']:.2f} | {r['batch']:.3f} | {1 / r['batch']:.2f} | "
                  f"{r['batch1']:.3f} | {r['how']} |")
        return rows, sizes
    console = Console(width=None if sys.stdout.isatty() else 150)
    table = Table(title=title, caption=machine)
    table.add_column("method")
    table.add_column("median µs", justify="right")
    table.add_column("mean µs", justify="right")
    table.add_column("note")
    for name, (med, mean, note) in rows.items():
        table.add_row(name, fmt(med, ".3f"), fmt(mean, ".3f"), note)
    console.print(table)
    table = Table(title=size_title, caption=machine)
    for col, just in (("partition", "left"), ("regions", "right"), ("in a region", "right"),
                      ("precompute s\n(law, first call)", "right"),
                      ("one state\nmedian µs", "right"), ("one state\nmean µs", "right"),
                      ("batched\nµs/state", "right"), ("M states/s", "right"),
                      ("batched, 1 thread\nµs/state", "right"), ("search", "left")):
        table.add_column(col, justify=just)
    for r in sizes:
        table.add_row(r["partition"], str(r["regions"]), f"{r['inside']:.3f}",
                      f"{r['law_s']:.2f}, {r['first_s']:.2f}", f"{r['median']:.2f}",
                      f"{r['mean']:.2f}", f"{r['batch']:.3f}", f"{1 / r['batch']:.2f}",
                      f"{r['batch1']:.3f}", r["how"])
    console.print(table)
    return rows, sizes


if __name__ == "__main__":
    main()
