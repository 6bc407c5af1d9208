"""Benchmark of the mpQP region engine on the study's problem and its cart-bounded variants.

Prints one row per problem: constraint rows, regions, LPs, QPs, candidates, build seconds, and
(with ``--verify N``) the largest |z_explicit - z_QP| over N random states against daqp on the
least-distance form (see tests/test_mpqp.py for the reference), plus the number of feasible
states that no region contains.

Usage::

    python benchmarks/engine.py            # the study (Nu = 3, 5, 8), cart bound on 5..80 steps
    python benchmarks/engine.py --big      # also the cart bound on steps 1..149 (304 rows)
    python benchmarks/engine.py --only 20 --verify 5000
    # shipped scenarios, this engine with a coverage target against another checkout's (the
    # "before" column), both run at once so that they see the same load:
    python benchmarks/engine.py --scenario both-constraints-case1 --scenario cart-push \
        --coverage 0.9999 --before /work/main --check 40000

The problems are ``dipctl.mpc_problem`` of scenarios made with ``parse_scenario`` (the study's
formulation: N = 150, hold tail, |u| <= 12, Bryson weights, the study's plant), so the benchmark
measures the same QP that ``dipctl build-regions`` builds. Box: |cart| <= 0.5, |theta1|,
|theta2| <= 0.5, |cart vel| <= 2, |theta1 rate|, |theta2 rate| <= 5; tol = 1e-6 (scaled box).
BLAS is limited to one thread inside the engine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import daqp
import numpy as np
import scipy.linalg as sla

import dipctl
from dipctl.mpqp import BuildLimitError, solve_mpqp
from dipctl.scenario import parse_scenario


def study_problem(Nu=3, cart_steps=0):
    """The study's condensed MPC QP (dipctl.mpc_problem) with Nu free moves and the cart bound
    |cart_k| <= 0.5 on the predicted steps k = 1..cart_steps (none for 0)."""
    mpc = [f"control_horizon: {Nu}"]
    if cart_steps:
        mpc += ["cart_bounds: [-0.5, 0.5]", f"cart_bound_steps: {cart_steps}"]
    p = dipctl.mpc_problem(parse_scenario(f"name: engine\nmpc: {{{', '.join(mpc)}}}\n"))
    return p.H, p.F, p.G, p.W, p.S, p.lower, p.upper, p.c


def verify(part, n, seed=0):
    """(max |Δz| over feasible states, feasible states in no region, infeasible ones in one)."""
    rng = np.random.default_rng(seed)
    th = rng.uniform(part.lower, part.upper, size=(n, part.ntheta))
    H, F, G, W, S = part.H, part.F, part.G, part.W, part.S
    L = np.linalg.cholesky(H)
    Mi = sla.solve_triangular(L, G.T, lower=True).T
    nr = np.linalg.norm(Mi, axis=1)
    nz = H.shape[0]
    ze = part.evaluate(th)
    worst, missed, extra = 0.0, 0, 0
    for k in range(n):
        q = F @ th[k] + part.c
        Lq = sla.solve_triangular(L, q, lower=True)
        bb = (W + S @ th[k] + Mi @ Lq) / nr
        x, _, flag, info = daqp.solve(
            np.eye(nz),
            np.zeros(nz),
            Mi / nr[:, None],
            bb,
            np.full(len(bb), -1e30),
            np.zeros(len(bb), dtype=np.int32),
            primal_tol=1e-12,
        )
        if flag != 1:
            extra += int(not np.isnan(ze[k, 0]))
            continue
        if np.isnan(ze[k, 0]):
            missed += 1
            continue
        # z from daqp's active set by a null-space KKT solve (accurate on this ill-conditioned H).
        act = np.flatnonzero(np.asarray(info["lam"]) > 0)
        kk = len(act)
        if kk == 0:
            z = -np.linalg.solve(H, q)
        else:
            Qm, Rm = np.linalg.qr(G[act].T, mode="complete")
            Y, Nn = Qm[:, :kk], Qm[:, kk:]
            zY = Y @ np.linalg.solve(Rm[:kk, :kk].T, W[act] + S[act] @ th[k])
            z = zY if kk == nz else zY - Nn @ np.linalg.solve(Nn.T @ H @ Nn, Nn.T @ (H @ zY + q))
        worst = max(worst, float(np.abs(z - ze[k]).max()))
    return worst, missed, extra


def _child(root, scenario, kwargs, check):
    """One build of a shipped scenario with the engine on ``sys.path`` (this checkout or the
    ``--before`` one): one JSON line (regions, LPs, seconds, CPU, peak memory, cache file size,
    coverage of a fixed sample of ``check`` box states, seed 777, and the refinement's trace)."""
    import resource

    from dipctl import cache
    from dipctl.explicit import problem_arrays
    from dipctl.mpqp.check import check_partition
    from dipctl.scenario import load_scenario

    sc = load_scenario(Path(root) / "scenarios" / f"{scenario}.yaml")
    p = dipctl.mpc_problem(sc)
    kwargs = {"tol": float(sc.regions.tolerance), **kwargs}
    # The refinement's trace (estimate against time) is not a stat (solve drops it): kept from
    # the refinement's own return value, where the engine has one.
    import dipctl.mpqp.solve as solve_module

    refined = {}
    if hasattr(solve_module, "_refine"):
        real = solve_module._refine

        def keep_trace(*args, **kw):
            out = real(*args, **kw)
            refined.update(out)
            return out

        solve_module._refine = keep_trace
    t0 = time.perf_counter()
    part = solve_mpqp(p.H, p.F, p.G, p.W, p.S, p.lower, p.upper, p.c, **kwargs)
    seconds = time.perf_counter() - t0
    cpu = sum(resource.getrusage(w).ru_utime + resource.getrusage(w).ru_stime
              for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "p.h5"
        # (the file as the cache writes it, less the provenance's few hundred bytes)
        arrays = {k: v for k, v in part.to_arrays().items() if not k.startswith("stats.")}
        cache._write(path, "bench", arrays, problem_arrays(p), {})
        size = path.stat().st_size
    ck = check_partition(part, check, seed=777) if check else {}
    print(json.dumps({
        "regions": part.n_regions, "lps": part.stats["lps"], "seconds": seconds, "cpu": cpu,
        "peak_mb": peak, "file_mb": size / 2**20, "coverage": ck.get("coverage"),
        "check_failed": ck.get("check_failed"),
        "estimate": part.stats.get("coverage_estimate"),
        "trace": refined.get("refine_trace", []),
        "refine": {k: part.stats[k] for k in ("refine_added", "refine_neighbours_added",
                                              "refine_samples", "refine_qp_samples",
                                              "refine_confirmations", "coverage_lower", "qps")
                   if k in part.stats},
    }), flush=True)


def _scenarios(args):
    """The shipped scenarios: the ``--before`` checkout's engine and this one (without and with
    ``--coverage``), all started at once (the machine's load is shared, so the ratios hold)."""
    here = Path(__file__).resolve().parents[1]
    runs = []
    for sc in args.scenario:
        variants = []
        if args.before:
            variants.append(("before", Path(args.before), {}))
        if not args.coverage:  # (without a target this engine's walk is the same code path)
            variants.append(("this engine", here, {}))
        variants += [(f"coverage {c:g}", here, {"coverage": c, "time_limit": args.time_limit})
                     for c in args.coverage]
        for label, root, kw in variants:
            env = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"}
            cmd = [sys.executable, __file__, "--child", str(root), sc, json.dumps(kw),
                   str(args.check)]
            runs.append((sc, label, subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE,
                                                     text=True)))
    print(f"{'scenario':<24}{'engine':<18}{'regions':>8}{'LPs':>10}{'build s':>9}{'CPU s':>8}"
          f"{'ratio':>7}{'coverage':>10}{'peak MB':>9}{'file MB':>9}")
    base = {}
    for sc, label, proc in runs:
        out, _ = proc.communicate()
        r = json.loads(out.strip().splitlines()[-1])
        base.setdefault(sc, r["seconds"])
        cov = "—" if r["coverage"] is None else f"{100 * r['coverage']:.3f}%"
        print(f"{sc:<24}{label:<18}{r['regions']:>8}{r['lps']:>10}{r['seconds']:>9.1f}"
              f"{r['cpu']:>8.1f}{r['seconds'] / base[sc]:>7.2f}{cov:>10}{r['peak_mb']:>9.0f}"
              f"{r['file_mb']:>9.1f}", flush=True)
        for t, est, nf, nr in r["trace"][:: max(1, len(r["trace"]) // 12)] + r["trace"][-1:]:
            if est is not None:
                print(f"{'':<42}  refinement at {t:7.1f} s: {100 * est:.3f} % of {nf} "
                      f"sampled feasible states, {nr} regions")
    return 0


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--child":
        _child(argv[1], argv[2], json.loads(argv[3]), int(argv[4]))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--big", action="store_true", help="include the 304-row problem")
    ap.add_argument("--only", type=int, default=None, help="only the cart bound on K steps")
    ap.add_argument("--verify", type=int, default=0, help="random states to verify (0: none)")
    ap.add_argument("--tol", type=float, default=1e-6)
    ap.add_argument("--time-limit", type=float, default=1800.0)
    ap.add_argument("--scenario", action="append", default=[],
                    help="a shipped scenario, built at its own tolerance (repeatable)")
    ap.add_argument("--coverage", type=float, action="append", default=[],
                    help="with --scenario: also build with this coverage target (repeatable)")
    ap.add_argument("--before", default=None,
                    help="with --scenario: another checkout whose engine gives the first column")
    ap.add_argument("--check", type=int, default=40000,
                    help="with --scenario: box states of the fixed coverage sample (seed 777)")
    args = ap.parse_args(argv)
    if args.scenario:
        return _scenarios(args)
    cases = []
    if args.only is None:
        cases += [(f"study Nu={nu}", nu, 0) for nu in (3, 5, 8)]
        steps = [5, 10, 20, 40, 80] + ([149] if args.big else [])
    else:
        steps = [args.only]
    cases += [(f"Nu=3, cart 1..{k}", 3, k) for k in steps]
    print(f"dipctl.mpc_problem of the study's formulation; tol {args.tol:g} (scaled box); N = 150")
    head = (
        f"{'problem':<22}{'rows':>6}{'regions':>9}{'LPs':>10}{'QPs':>6}{'cands':>9}{'build s':>9}"
    )
    if args.verify:
        head += f"{'max|dz|':>11}{'missed':>8}"
    print(head)
    for name, nu, k in cases:
        H, F, G, W, S, lo, hi, c = study_problem(Nu=nu, cart_steps=k)
        t0 = time.perf_counter()
        try:
            part = solve_mpqp(H, F, G, W, S, lo, hi, c, tol=args.tol,
                              time_limit=args.time_limit)
        except BuildLimitError as exc:
            print(f"{name:<22}{G.shape[0]:>6}  {exc}")
            continue
        dt = time.perf_counter() - t0
        st = part.stats
        line = (
            f"{name:<22}{G.shape[0]:>6}{part.n_regions:>9}{st['lps']:>10}{st['qps']:>6}"
            f"{st['candidates']:>9}{dt:>9.2f}"
        )
        if args.verify:
            worst, missed, extra = verify(part, args.verify)
            line += f"{worst:>11.2e}{missed + extra:>8}"
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
