"""How the explicit MPC grows with the cart bound: regions, build time, LPs, file size, µs/step.

Run on demand (not by the tests)::

    .venv/bin/python benchmarks/complexity.py [--steps 5,10,20,40,80,150] [--nu 3,5,8]
                                              [--modes hard,soft] [--tol 1e-3] [--time-limit 300]

For each row: the study's problem (N = 150, tail hold, |u| <= 12, Bryson weights, box
|cart| <= 0.5, |θ| <= 0.5, |rates| <= 2, 5, 5, thinness tolerance --tol) with the cart bound
|cart_k| <= 0.5 on the predicted steps k = 1..K, hard or soft, and a control horizon Nu. The
partition is built from scratch (a temporary cache), written to HDF5 (the file size is the
cache file's), and the law is timed per state from Python (one state at a time, median over
random states in the box where the law is defined) and batched.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import numpy as np
from rich.console import Console
from rich.table import Table
from threadpoolctl import threadpool_limits

from dipctl.explicit import build_partition
from dipctl.scenario import parse_scenario


def scenario(steps: int, nu: int, mode: str, time_limit: float, tol: float):
    cart = "" if steps == 0 else (f"cart_bounds: [-0.5, 0.5], cart_bound_steps: {steps}, "
                                  f"cart_constraint: {mode}, ")
    return parse_scenario(f"name: complexity-{steps}-{nu}-{mode}\n"
                          f"mpc: {{{cart}control_horizon: {nu}}}\n"
                          f"regions: {{time_limit: {time_limit}, max_regions: 200000, "
                          f"tolerance: {tol}}}\n")


def time_law(res, n=2000, seed=0):
    """Median µs per single-state evaluation, and µs per state batched."""
    rng = np.random.default_rng(seed)
    part = res.partition
    X = rng.uniform(part.lower, part.upper, size=(n, part.ntheta))
    inside = X[part.locate(X) >= 0]
    if inside.shape[0] == 0:
        return None, None
    try:
        from dipctl.fastlaw import FastLaw

        law = FastLaw.from_partition(part)
        single, batch = law.u0, law.u0_batch
    except ImportError:  # before the fast path existed
        single, batch = part.evaluate, part.evaluate
    times = []
    for x in inside[:500]:
        t0 = time.perf_counter()
        single(x)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    batch(inside)
    per_state = (time.perf_counter() - t0) / inside.shape[0]
    return statistics.median(times) * 1e6, per_state * 1e6


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", default="5,10,20,40,80,150")
    ap.add_argument("--nu", default="3")
    ap.add_argument("--modes", default="hard")
    ap.add_argument("--tol", type=float, default=1e-3)
    ap.add_argument("--time-limit", type=float, default=300.0)
    args = ap.parse_args()
    rows = [(int(s), int(nu), mode) for mode in args.modes.split(",")
            for nu in args.nu.split(",") for s in args.steps.split(",")]
    console = Console(width=150)
    table = Table(title="explicit MPC complexity (N = 150, box |cart|,|θ| <= 0.5, "
                        f"|rates| <= 2, 5, 5; tol {args.tol:g})", title_justify="left")
    for col in ("cart bound steps", "Nu", "mode", "constraints", "regions", "thinner dropped",
                "build (s)", "LPs",
                "file (MB)", "µs/step (1 state)", "µs/state (batch)"):
        table.add_column(col, justify="right")
    with threadpool_limits(1), tempfile.TemporaryDirectory() as tmp:
        for steps, nu, mode in rows:
            sc = scenario(steps, nu, mode, args.time_limit, args.tol)
            t0 = time.perf_counter()
            try:
                res = build_partition(sc, tmp)
            except Exception as exc:  # a limit reached: report it and go on
                table.add_row(str(steps), str(nu), mode, "", f"stopped: {exc}"[:60], "",
                              f"{time.perf_counter() - t0:.1f}", "", "", "", "")
                console.print(f"{steps} {nu} {mode}: {exc}", style="dim")
                continue
            build = res.partition.stats.get("build_seconds", time.perf_counter() - t0)
            single, batch = time_law(res)
            table.add_row(str(steps), str(nu), mode, str(res.problem.n_constraints),
                          str(res.partition.n_regions),
                          str(res.partition.stats.get("thin", "")), f"{build:.2f}",
                          str(res.partition.stats.get("lps", "")),
                          f"{res.path.stat().st_size / 1e6:.2f}",
                          "—" if single is None else f"{single:.1f}",
                          "—" if batch is None else f"{batch:.3f}")
            console.print(f"{steps} {nu} {mode}: {res.partition.n_regions} regions, "
                          f"{build:.1f} s", style="dim")
    console.print(table)


if __name__ == "__main__":
    main()
