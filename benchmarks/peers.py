"""Partition build time and region count: dipctl against PPOPT, on the study's problems and on
two random benchmark mpQPs.

For each problem one table: regions, build seconds (median of ``--repeats``; a build over 60 s
runs once), the ratio peer / dipctl measured in the same run, and a check of each partition at
``--states`` uniform states of the box (seeded): coverage, the share of the QP-feasible states
the partition locates, and the largest |z error| (every component of the optimiser) over the
located ones, against an accurate QP solve (dipctl's online solver on the problem as given:
daqp's active set, re-solved in extended precision). Membership is strict: a state is in a
region when every ``b - A θ`` of its rows is >= 0, no tolerance band (PPOPT's own ``is_inside``
accepts 1e-5 outside, dipctl's locator 1e-9); the same compiled brute-force search over all
regions locates the states in both partitions. dipctl's build time includes its self-check
(``solve_mpqp``'s default ``check_samples=1000``), whose time is shown; the summary, one row per
problem and peer algorithm with the load average at the start and end of the run, gives the
ratio without it too.

Problems:

- the study's (``dipctl.design.mpc_problem`` of scenarios made with ``parse_scenario``): N = 150,
  Nu = 3, hold, |u| <= 12, box |cart| <= 0.5, |theta| <= 0.5, |rates| <= 2, 5, 5; Nu = 5; Nu = 8;
  the cart bound |cart_k| <= 0.5 on the first 20 steps. ``--both`` adds the cart bound on every
  step (the both-constraints problem: PPOPT does not finish it, so it takes the whole timeout per
  algorithm; off by default).
- the random benchmark mpQPs R_nθ_nU_m of the study's notes (``r4620``: R_4_6_20, ``r5830``:
  R_5_8_30): ``rng = numpy.random.default_rng(1000*nθ + 100*nU + m)``, then in this order
  ``M = rng.standard_normal((nU, nU))``, ``H = M Mᵀ + 0.1 nU I``, ``F = rng.standard_normal((nU,
  nθ))``, ``G = rng.standard_normal((m, nU))``, ``W = rng.uniform(0.5, 1.5, m)``,
  ``S = rng.standard_normal((m, nθ))``; θ in [-1, 1]^nθ, min ½zᵀHz + (Fθ)ᵀz s.t. Gz <= W + Sθ.
  dipctl builds them at tol 1e-9 (as the input-bound study problems): a random, well-conditioned
  problem has no slivers to drop, so every full-dimensional region is kept (the candidates
  dropped as thinner than 1e-9 are lower-dimensional ones).

Peers: PPOPT (``pip install -e '.[bench]'``, which installs ``ppopt`` and ``cvxopt``; skipped,
saying so and what to install, when either is missing: PPOPT's glpk LP solver lives in cvxopt,
which PPOPT itself does not require, and without it fails with a bare ``NameError: name
'cvxopt' is not defined``). Note that ``ppopt`` 1.6 requires ``gurobipy`` (Gurobi's Python
package, ~100 MB; no licence is needed here since Gurobi is never called) and ``plotly``, so the
bench extra pulls those in too. PPOPT's LP and QP sub-solvers are given explicitly: glpk (cvxopt)
and DAQP (it otherwise defaults to Gurobi, which needs a licence),
algorithms ``combinatorial``, ``combinatorial_graph``, ``graph`` and ``geometric``; each run in a
subprocess with a time limit (``--timeout``, default 300 s): a run that does not finish is
reported as "> timeout", with the regions PPOPT had found by then and their coverage.
pdaqp cannot run offline (it downloads a Julia runtime on import) and MPT3 needs MATLAB: neither
is measured.

BLAS is limited to one thread everywhere (threadpoolctl); other processes on the machine skew
absolute times (ratios from the same run are fairer). dipctl runs on ``--workers`` processes
(default: the engine's, the CPUs it may use); PPOPT on one.

Usage::

    python benchmarks/peers.py [--repeats 3] [--timeout 300] [--only study,nu5,r4620] [--both]
        [--states 20000] [--workers N] [--dipctl-limit S]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from types import SimpleNamespace

import numpy as np

#: key: (title, problem, dipctl's thinness tolerance); the problem is a scenario's YAML or
#: (nθ, nU, m) of a random benchmark mpQP. The input-bound problems use 1e-9, where dipctl keeps
#: every region (19 / 53 / 135, PPOPT combinatorial's counts), as do the random ones; the
#: cart-bound ones are sliver-dominated, and their tolerance is the one the shipped scenarios use
#: (1e-3).
PROBLEMS = {
    "study": ("study (N=150, Nu=3, |u|<=12)", "name: study\n", 1e-9),
    "nu5": ("Nu = 5", "name: nu5\nmpc: {control_horizon: 5}\n", 1e-9),
    "nu8": ("Nu = 8", "name: nu8\nmpc: {control_horizon: 8}\n", 1e-9),
    "cart20": ("cart bound on steps 1..20",
               "name: cart20\nmpc: {cart_bounds: [-0.5, 0.5], cart_bound_steps: 20}\n", 1e-3),
    "r4620": ("random R_4_6_20 (ntheta=4, nU=6, m=20)", (4, 6, 20), 1e-9),
    "r5830": ("random R_5_8_30 (ntheta=5, nU=8, m=30)", (5, 8, 30), 1e-9),
    "both": ("cart bound on every step (both constraints)",
             "name: both\nmpc: {cart_bounds: [-0.5, 0.5]}\n", 1e-3),
}
PPOPT_ALGORITHMS = ("combinatorial", "combinatorial_graph", "graph", "geometric")
#: A build slower than this (s) is run once, whatever ``--repeats`` says.
ONCE_OVER = 60.0


def random_mpqp(n_theta, n_u, m):
    """The random benchmark mpQP R_nθ_nU_m (see the module docstring), as a problem with the
    attributes of ``dipctl.design.mpc_problem``'s (H, F, G, W, S, c, lower, upper)."""
    rng = np.random.default_rng(1000 * n_theta + 100 * n_u + m)
    M = rng.standard_normal((n_u, n_u))
    H = M @ M.T + 0.1 * n_u * np.eye(n_u)
    F = rng.standard_normal((n_u, n_theta))
    G = rng.standard_normal((m, n_u))
    W = rng.uniform(0.5, 1.5, m)
    S = rng.standard_normal((m, n_theta))
    return SimpleNamespace(H=H, F=F, G=G, W=W, S=S, c=np.zeros(n_u),
                           lower=-np.ones(n_theta), upper=np.ones(n_theta))


def problem_of(key):
    spec = PROBLEMS[key][1]
    if isinstance(spec, tuple):
        return random_mpqp(*spec)
    from dipctl.design import mpc_problem
    from dipctl.scenario import parse_scenario

    return mpc_problem(parse_scenario(spec))


def reference_states(problem, n=20000, seed=0):
    """Uniform states in the box and the accurate QP optimiser z* there (NaN rows where the QP
    is infeasible or unresolved), from dipctl's online solver on the problem as given (daqp's
    active set, re-solved in extended precision; see :mod:`dipctl.qp`), and how many states it
    could not resolve (neither solved nor certified infeasible: left out of the check)."""
    from dipctl.qp import qp_solver

    X = np.random.default_rng(seed).uniform(problem.lower, problem.upper,
                                            (n, len(problem.lower)))
    solver = qp_solver(problem, "daqp")
    Z = np.full((n, problem.H.shape[0]), np.nan)
    unresolved = 0
    for i, x in enumerate(X):
        sol = solver.solve(x)
        if sol.status == "solved":
            Z[i] = sol.z
        elif sol.status != "infeasible":
            unresolved += 1
    return X, Z, unresolved


def _locate_strict_kernel():
    import numba

    @numba.njit(cache=False)
    def locate(A, b, offsets, X):
        """First region r with b - A θ >= 0 on all its rows (strict: no band), -1 if none."""
        n, d = X.shape
        out = np.full(n, -1, dtype=np.int64)
        for k in range(n):
            for r in range(offsets.shape[0] - 1):
                inside = True
                for i in range(offsets[r], offsets[r + 1]):
                    s = b[i]
                    for j in range(d):
                        s -= A[i, j] * X[k, j]
                    if s < 0.0:
                        inside = False
                        break
                if inside:
                    out[k] = r
                    break
        return out

    return locate


def check(A, b, offsets, law_F, law_g, X, Z_ref):
    """Strict membership check of a partition (regions ``A[o[r]:o[r+1]] θ <= b[...]``, laws
    ``z = law_F[r] θ + law_g[r]``) at states X against the reference optimisers Z_ref (NaN rows:
    infeasible). Returns coverage (located share of the feasible states), max |z - z_ref| over
    the located feasible ones, and how many infeasible states it locates (should be none)."""
    idx = _locate_strict_kernel()(np.ascontiguousarray(A, dtype=float),
                                  np.ascontiguousarray(b, dtype=float).ravel(),
                                  np.asarray(offsets, dtype=np.int64),
                                  np.ascontiguousarray(X, dtype=float))
    feas = ~np.isnan(Z_ref[:, 0])
    found = feas & (idx >= 0)
    if found.any():
        r = idx[found]
        z = np.einsum("nij,nj->ni", law_F[r], X[found]) + law_g[r]
        err = float(np.abs(z - Z_ref[found]).max())
    else:
        err = float("nan")
    return {"located": float(found.sum() / max(1, feas.sum())), "max_err": err,
            "feasible": int(feas.sum()), "located_infeasible": int((~feas & (idx >= 0)).sum())}


def ppopt_program(problem):
    """The problem as a PPOPT MPQP_Program with DAQP as its LP and QP solver.

    PPOPT's form: min ½xᵀQx + θᵀHᵀx + cᵀx  s.t. Ax <= b + Fθ, A_t θ <= b_t.
    """
    from ppopt.mpqp_program import MPQP_Program
    from ppopt.solver import Solver

    nth = problem.F.shape[1]
    A_t = np.vstack([np.eye(nth), -np.eye(nth)])
    b_t = np.concatenate([problem.upper, -problem.lower]).reshape(-1, 1)
    return MPQP_Program(
        problem.G, problem.W.reshape(-1, 1), problem.c.reshape(-1, 1), problem.F, problem.H,
        A_t, b_t, problem.S, solver=Solver({"lp": "glpk", "qp": "daqp"}))


class _PeerTimeout(Exception):
    pass


def ppopt_worker(key, algorithm, repeats, timeout, states_file):
    """Run in a subprocess: build with PPOPT (each run stopped after ``timeout`` s, keeping the
    regions found by then), check the last partition, print one JSON line."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    from ppopt.mp_solvers.solve_mpqp import mpqp_algorithm, solve_mpqp
    from ppopt.solution import Solution

    found = []  # every region PPOPT adds, so that a run stopped at the timeout still has them
    add_region = Solution.add_region

    def recording_add_region(self, region):
        found.append(region)
        add_region(self, region)

    Solution.add_region = recording_add_region

    def on_alarm(signum, frame):
        raise _PeerTimeout

    signal.signal(signal.SIGALRM, on_alarm)
    problem = problem_of(key)
    times, timed_out = [], False
    for _ in range(repeats):
        found.clear()
        t0 = time.perf_counter()
        signal.setitimer(signal.ITIMER_REAL, timeout)
        try:
            prog = ppopt_program(problem)  # set-up included (PPOPT pre-processes the constraints)
            solve_mpqp(prog, getattr(mpqp_algorithm, algorithm))
        except _PeerTimeout:
            timed_out = True
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
        times.append(time.perf_counter() - t0)
        if timed_out or times[-1] > ONCE_OVER:
            break
    regions = list(found)
    data = np.load(states_file)
    nth = problem.F.shape[1]
    if regions:
        rows = [np.asarray(cr.E, dtype=float).reshape(-1, nth) for cr in regions]
        offsets = np.concatenate([[0], np.cumsum([len(r) for r in rows])])
        A = np.vstack(rows)
        b = np.concatenate([np.asarray(cr.f, dtype=float).ravel() for cr in regions])
        law_F = np.stack([np.asarray(cr.A, dtype=float) for cr in regions])
        law_g = np.stack([np.asarray(cr.b, dtype=float).ravel() for cr in regions])
        result = check(A, b, offsets, law_F, law_g, data["X"], data["Z"])
    else:
        result = {"located": 0.0, "max_err": float("nan")}
    result.update(regions=len(regions), times=times)
    if timed_out:
        result["timeout"] = timeout
    print(json.dumps(result))


def run_ppopt(key, algorithm, repeats, timeout, states_file):
    cmd = [sys.executable, __file__, "--ppopt-worker", key, algorithm, str(repeats),
           str(timeout), states_file]
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    try:
        # The worker stops its own runs at the timeout; this one is a safety net.
        out = subprocess.run(cmd, capture_output=True, text=True, env=env,
                             timeout=timeout + max(ONCE_OVER, timeout) + 300)
    except subprocess.TimeoutExpired:
        return {"timeout": timeout, "regions": None}
    if out.returncode != 0:
        return {"error": (out.stderr.strip().splitlines() or ["?"])[-1][:120]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def run_dipctl(key, repeats, X, Z_ref, workers=None, time_limit=None):
    from threadpoolctl import threadpool_limits

    from dipctl.mpqp import solve_mpqp
    from dipctl.mpqp.partition import BuildLimitError

    problem = problem_of(key)
    times, checks, part = [], [], None
    with threadpool_limits(1):
        for _ in range(repeats):
            t0 = time.perf_counter()
            try:
                part = solve_mpqp(problem.H, problem.F, problem.G, problem.W, problem.S,
                                  problem.lower, problem.upper, problem.c, tol=PROBLEMS[key][2],
                                  workers=workers, time_limit=time_limit)
            except BuildLimitError:
                return {"timeout": time_limit, "regions": None,
                        "times": [time.perf_counter() - t0]}
            times.append(time.perf_counter() - t0)
            checks.append(part.stats.get("check_seconds", 0.0))
            if times[-1] > ONCE_OVER:
                break
    result = check(part.A, part.b, part.offsets, part.law_F, part.law_g, X, Z_ref)
    result.update(regions=part.n_regions, times=times, check_seconds=checks,
                  **{k: part.stats.get(k) for k in ("thin", "candidates", "empty", "lps", "qps",
                                                    "workers")})
    return result


def _warm_up():
    """One untimed build of a tiny random mpQP, so that the first timed build pays no import or
    numba compilation."""
    from dipctl.mpqp import solve_mpqp

    p = random_mpqp(2, 3, 6)
    solve_mpqp(p.H, p.F, p.G, p.W, p.S, p.lower, p.upper, p.c, tol=1e-9, workers=1)


def _missing_peer_packages() -> list[str]:
    """What PPOPT needs here and is not installed: ppopt, and cvxopt for its glpk LP solver
    (PPOPT imports cvxopt only if present, then fails on use with a bare NameError)."""
    import importlib.util

    return [name for name in ("ppopt", "cvxopt") if importlib.util.find_spec(name) is None]


def _load():
    return "load average " + ", ".join(f"{v:.2f}" for v in os.getloadavg())


def _seconds(r):
    """The build time of a result as text, and as a number for ratios (None if it failed)."""
    if "timeout" in r:
        return f"> {r['timeout']:g}", float(r["timeout"])
    t = float(np.median(r["times"]))
    return f"{t:.3f} ({len(r['times'])}x)", t


def _regions(r):
    n = r.get("regions")
    if n is None:
        return "?"
    return f">= {n}" if "timeout" in r else f"{n}"


def _coverage(r):
    return "" if r.get("regions") is None else f"{r['located']:.3%}"


def _err(r):
    return "" if r.get("regions") is None else f"{r['max_err']:.1e}"


def _ratio(r, t_ours, ours_timed_out):
    _, t = _seconds(r)
    if ours_timed_out:
        return "?"
    return f"> {t / t_ours:.1f}" if "timeout" in r else f"{t / t_ours:.1f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=300.0, help="PPOPT's limit per run (s)")
    ap.add_argument("--only", default=None, help="comma-separated: " + ",".join(PROBLEMS))
    ap.add_argument("--both", action="store_true", help="also the both-constraints problem")
    ap.add_argument("--algorithms", default=",".join(PPOPT_ALGORITHMS))
    ap.add_argument("--states", type=int, default=20000, help="uniform states of the check")
    ap.add_argument("--workers", type=int, default=None, help="dipctl's processes")
    ap.add_argument("--dipctl-limit", type=float, default=None, help="dipctl's time limit (s)")
    args = ap.parse_args(argv)
    keys = args.only.split(",") if args.only else [k for k in PROBLEMS if k != "both"]
    if args.both and "both" not in keys:
        keys.append("both")
    missing = _missing_peer_packages()
    have_ppopt = not missing
    if missing:
        print(f"PPOPT: not measured, {' and '.join(missing)} not installed (pip install "
              f"{' '.join(missing)}, or pip install -e '.[bench]'); only dipctl is measured",
              file=sys.stderr)
    print(f"# machine: {platform.node()} {platform.machine()}, {os.cpu_count()} CPUs, "
          f"python {platform.python_version()}, numpy {np.__version__}, BLAS threads 1")
    print(f"# start: {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}, {_load()}")
    print("# PPOPT sub-solvers: glpk (cvxopt) for LPs, daqp for QPs, given explicitly")
    print("# pdaqp: not measured (downloads a Julia runtime on import: cannot run offline); "
          "MPT3: not measured (needs MATLAB)")
    print(f"# check: {args.states} uniform states of the box (seed 0), strict membership "
          "(b - A theta >= 0, no band), against the exact QP (daqp+kkt); coverage = located "
          "share of the QP-feasible states, max |z err| over all of z at the located ones")
    _warm_up()
    results, summary = {}, []
    algorithms = args.algorithms.split(",") if have_ppopt else []
    for key in keys:
        problem = problem_of(key)
        X, Z_ref, unresolved = reference_states(problem, args.states)
        ours = run_dipctl(key, args.repeats, X, Z_ref, args.workers, args.dipctl_limit)
        ours_timed_out = "timeout" in ours
        _, t_ours = _seconds(ours)
        rows = [("dipctl", ours)]
        if algorithms:
            with tempfile.TemporaryDirectory() as tmp:
                states_file = os.path.join(tmp, "states.npz")
                np.savez(states_file, X=X, Z=Z_ref)
                for alg in algorithms:
                    rows.append((f"PPOPT {alg}", run_ppopt(key, alg, args.repeats,
                                                           args.timeout, states_file)))
        box = "" if isinstance(PROBLEMS[key][1], tuple) else \
            "box |cart|<=0.5, |theta|<=0.5, |rates|<=2,5,5; "
        dropped = "" if ours_timed_out else (
            f", {ours['thin']} thinner candidates dropped of {ours['candidates']}, "
            f"{ours['workers']} workers, its self-check "
            f"{float(np.median(ours['check_seconds'])):.3f} s of the build")
        print(f"\n## {PROBLEMS[key][0]} ({box}dipctl tol {PROBLEMS[key][2]:g}{dropped}; "
              f"{int((~np.isnan(Z_ref[:, 0])).sum())} of {len(X)} states QP-feasible, {unresolved} "
              f"unresolved by the reference; {_load()})")
        print(f"| {'method':32s} | {'regions':>8s} | {'build s (median)':>16s} | "
              f"{'ratio peer/dipctl':>17s} | {'coverage':>8s} | max abs z err")
        print(f"|{'-' * 34}|{'-' * 10}|{'-' * 18}|{'-' * 19}|{'-' * 10}|---------------")
        for name, r in rows:
            if "error" in r:
                print(f"| {name:32s} | failed: {r['error']}")
                continue
            ratio = "1" if name == "dipctl" else _ratio(r, t_ours, ours_timed_out)
            print(f"| {name:32s} | {_regions(r):>8s} | {_seconds(r)[0]:>16s} | {ratio:>17s} | "
                  f"{_coverage(r):>8s} | {_err(r)}")
            if r.get("located_infeasible"):
                print(f"|   ({r['located_infeasible']} QP-infeasible states located)")
        for name, r in rows[1:] or [("PPOPT", {"error": "not measured"})]:
            summary.append((key, ours, name, r, ours_timed_out, t_ours))
        results[key] = rows
    print(f"\n## Summary (same run; end: {time.strftime('%H:%M:%S UTC', time.gmtime())}, "
          f"{_load()})")
    print("| problem | dipctl regions | dipctl s | dipctl coverage | dipctl max err | peer | "
          "peer regions | peer s | peer coverage | peer max err | ratio peer/dipctl | "
          "ratio without dipctl's self-check |")
    print("|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|")
    for key, ours, name, r, ours_timed_out, t_ours in summary:
        if "error" in r:
            peer = f"{name} | failed: {r['error']} | | | |"
            ratio = ""
        else:
            peer = (f"{name} | {_regions(r)} | {_seconds(r)[0]} | {_coverage(r)} | "
                    f"{_err(r)}")
            ratio = _ratio(r, t_ours, ours_timed_out)
        bare = "?" if ours_timed_out or "error" in r else _ratio(
            r, t_ours - float(np.median(ours["check_seconds"])), False)
        print(f"| {key} | {_regions(ours)} | {_seconds(ours)[0]} | {_coverage(ours)} | "
              f"{_err(ours)} | {peer} | {ratio} | {bare} |")
    return results


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--ppopt-worker":
        ppopt_worker(sys.argv[2], sys.argv[3], int(sys.argv[4]), float(sys.argv[5]),
                     sys.argv[6])
    else:
        main()
