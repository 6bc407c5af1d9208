"""Where dipctl's partition build spends its time: cProfile of one in-process build
(``workers=1``) of a problem of ``benchmarks/peers.py``, stopped at ``--limit`` seconds if given.

Prints the walk's counts (candidates and their outcome: kept, thin, empty, LICQ failures,
lexicographic rejections; LPs, QPs, facet steps) and the cost per candidate and per kept region,
then the top functions by cumulative and by own time. The counts are read from the walk's own
state even when the build stops at the limit (``BuildLimitError``): the script wraps
``dipctl.mpqp.solve._explore`` to keep a reference to it (nothing in dipctl is changed).
cProfile's overhead inflates the times (most on many small calls); the unprofiled build time is
printed for scale when ``--plain`` is given.

Usage::

    python benchmarks/profile_mpqp.py r5830 --limit 60 [--top 25] [--plain] [--out FILE.prof]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import time

import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])  # peers.py, same folder
from peers import PROBLEMS, problem_of  # noqa: E402


def build(p, key, limit, seen):
    """One build with workers=1; returns (partition or None, seconds, the limit's message).

    ``seen`` receives the walk's counter, state and regions, and per candidate status the
    count, seconds, LPs and QPs of :func:`dipctl.mpqp.candidate._candidate` (the decision
    alone; a kept candidate's clean-up, law and neighbours come after it, in ``_task``)."""
    import dipctl.mpqp.solve as solve_module
    import dipctl.mpqp.walk as walk_module
    from dipctl.mpqp import solve_mpqp
    from dipctl.mpqp.candidate import _STATUS_NAME
    from dipctl.mpqp.partition import BuildLimitError

    explore, candidate = solve_module._explore, walk_module._candidate
    by_status = {name: [0, 0.0, 0, 0] for name in _STATUS_NAME.values()}
    seen["by_status"] = by_status

    def recording_explore(nrm, tol, counter, limits, t0, seeds, state, fin, pool):
        seen.update(counter=counter, state=state, fin=fin)
        return explore(nrm, tol, counter, limits, t0, seeds, state, fin, pool)

    def timed_candidate(nrm, mask, tol, counter):
        lps, qps = counter.lps, counter.qps
        t = time.perf_counter()
        status, data = candidate(nrm, mask, tol, counter)
        row = by_status[_STATUS_NAME[status]]
        row[0] += 1
        row[1] += time.perf_counter() - t
        row[2] += counter.lps - lps
        row[3] += counter.qps - qps
        return status, data

    solve_module._explore, walk_module._candidate = recording_explore, timed_candidate
    t0 = time.perf_counter()
    try:
        part = solve_mpqp(p.H, p.F, p.G, p.W, p.S, p.lower, p.upper, p.c, tol=PROBLEMS[key][2],
                          workers=1, time_limit=limit)
        return part, time.perf_counter() - t0, None
    except BuildLimitError as exc:
        return None, time.perf_counter() - t0, str(exc)
    finally:
        solve_module._explore, walk_module._candidate = explore, candidate


def _visible_daqp():
    """daqp.solve (compiled: cProfile charges it to its caller) behind a Python function of
    its own, so that the profile shows its calls and time, by caller."""
    import daqp

    solve = daqp.solve

    def daqp_solve(*args, **kwargs):
        return solve(*args, **kwargs)

    daqp.solve = daqp_solve
    return daqp_solve


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("key", choices=sorted(PROBLEMS))
    ap.add_argument("--limit", type=float, default=None, help="time limit of the build (s)")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--plain", action="store_true", help="also one build without the profiler")
    ap.add_argument("--out", default=None, help="write the raw profile here")
    args = ap.parse_args(argv)

    from peers import random_mpqp

    from dipctl.mpqp import solve_mpqp

    problem = problem_of(args.key)
    w = random_mpqp(2, 3, 6)  # warm-up: imports and numba compilation outside the profile
    solve_mpqp(w.H, w.F, w.G, w.W, w.S, w.lower, w.upper, w.c, tol=1e-9, workers=1)

    if args.plain:
        seen = {}
        part, t, stopped = build(problem, args.key, args.limit, seen)
        print(f"# unprofiled build: {t:.2f} s, {len(seen['fin'].r)} regions"
              + (f" (stopped: {stopped})" if stopped else ""))

    wrapper = _visible_daqp()
    seen = {}
    prof = cProfile.Profile()
    prof.enable()
    part, t, stopped = build(problem, args.key, args.limit, seen)
    prof.disable()
    if args.out:
        prof.dump_stats(args.out)
    st, c = seen["state"], seen["counter"]
    regions = len(seen["fin"].r)
    print(f"# {PROBLEMS[args.key][0]}, tol {PROBLEMS[args.key][2]:g}, workers 1, profiled: "
          f"{t:.2f} s, {regions} regions" + (f" (stopped: {stopped})" if stopped else ""))
    if part is not None:
        print(f"# stages: rows {part.stats.get('rows_seconds', float('nan')):.2f} s, explore "
              f"{part.stats.get('explore_seconds', float('nan')):.2f} s, build "
              f"{part.stats['build_seconds']:.2f} s (finalise and check: the rest)")
    n_cand = st["candidates"]
    print("| count | value | per candidate | per kept region |")
    print("|---|---:|---:|---:|")
    kept = max(1, st["kept"])
    for name, v in (("candidates", n_cand), ("kept", st["kept"]), ("thin", st["thin"]),
                    ("empty", st["empty"]), ("licq_failures", st["licq_failures"]),
                    ("lex_rejected", st["lex"]), ("facet_steps", st["steps"]),
                    ("repairs", st["repairs"]), ("LPs", c.lps), ("QPs", c.qps)):
        print(f"| {name} | {v} | {v / max(1, n_cand):.3f} | {v / kept:.3f} |")
    print(f"| seconds (profiled) | {t:.2f} | {1e3 * t / max(1, n_cand):.3f} ms | "
          f"{1e3 * t / kept:.3f} ms |")
    print("\n## the candidate decision (_candidate, timed around each call; profiled), by "
          "outcome\n")
    print("| outcome | candidates | seconds | ms each | LPs each | QPs each |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, (k, sec, lps, qps) in seen["by_status"].items():
        if k:
            print(f"| {name} | {k} | {sec:.2f} | {1e3 * sec / k:.3f} | {lps / k:.2f} | "
                  f"{qps / k:.2f} |")
    ps = pstats.Stats(prof)
    key = next(k for k in ps.stats if k[2] == wrapper.__name__ and k[0] == __file__)
    print(f"\n## daqp.solve by caller: {ps.stats[key][1]} calls, {ps.stats[key][3]:.2f} s "
          "(cumulative, profiled)\n")
    print("| caller | calls | seconds | µs each |")
    print("|---|---:|---:|---:|")
    callers = sorted(ps.stats[key][4].items(), key=lambda kv: -kv[1][3])
    for (fn, line, name), (_, nc, _, ct) in callers:
        print(f"| {fn.rsplit('/', 1)[-1]}:{line}({name}) | {nc} | {ct:.2f} | "
              f"{1e6 * ct / max(1, nc):.1f} |")
    for order in ("cumulative", "tottime"):
        s = io.StringIO()
        ps = pstats.Stats(prof, stream=s)
        ps.sort_stats(order).print_stats(args.top)
        text = s.getvalue()
        print(f"\n## top {args.top} by {order}\n")
        print(text[text.index("ncalls"):].rstrip() if "ncalls" in text else text)
    return np.nan if part is None else part.n_regions


if __name__ == "__main__":
    main()
