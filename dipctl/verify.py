"""Proving an explicit MPC right: the law and the controller against an exact solve, state by state.

The states (:func:`verification_states`): every region's Chebyshev centre, ``samples`` uniform
states in the box (seeded), and, from :func:`verify_scenario`, every closed-loop state of the
scenario's controllers (past the box too: that is where the fallback acts). A "state" is the QP's
parameter: with a cart setpoint as a parameter (setpoints and a cart bound) or an input-rate
limit, the setpoint and the previous input are sampled in their box ranges like the state. At
each state the reference is the QP solved exactly (:meth:`dipctl.qp.QPSolver.solve`: daqp's
active set, its KKT system re-solved with ``F x``, ``W + S x`` and the refinement residuals in
extended precision; a double-precision solve alone is off by ~5e-7 in u0 on these problems,
cond(H) ≈ 5e9).

A check fails (``ok`` false, ``dipctl verify`` exits 3) when

- a located state's u0 differs from the reference by more than ``du_tol`` (1e-6), or is NaN;
- a state where the QP is infeasible is located (the hard law has no value there);
- the controller's output (the law, or its fallback where no region holds the state) differs
  from the reference by more than ``du_tol`` where the QP is feasible, or is NaN; and, with the
  ``mpc`` fallback, where the hard QP is infeasible, from the soft QP's (the input the online
  MPC applies there);
- a state lies inside two regions by more than ``OVERLAP_MARGIN`` (an overlap);
- a region's active set differs from the QP's where the QP's is unambiguous (every active
  multiplier and every inactive slack larger than ``CLEAR_MARGIN``, the active rows linearly
  independent);
- the two locators (:meth:`Partition.locate`, numpy, and :class:`~dipctl.fastlaw.FastLaw`,
  compiled) disagree (at ``LOCATOR_SAMPLE`` of the states: the numpy one is slow);
- the reference could not be solved at a state (then nothing is proved there).

Every comparison is written so that NaN fails it (``not err <= tol``). Reported besides: the
coverage (the share of the uniform box states where the QP is feasible that the partition
locates), the fallback count and its worst error, and the worst state.
"""

from __future__ import annotations

import numpy as np

from dipctl.fastlaw import FastLaw, partition_tree
from dipctl.qp import qp_solver
from dipctl.regions import pair_worst_slack

DU_TOL = 1e-6
#: An active set is unambiguous when active multipliers and inactive slacks exceed this.
CLEAR_MARGIN = 1e-6
#: A state deeper than this (scaled slack) inside two regions is an overlap. Neighbours' copies
#: of a shared facet agree to ~1e-10; a real overlap is at least a kept region's thickness.
OVERLAP_MARGIN = 1e-7
#: States at which the two locators are compared (see verify_law).
LOCATOR_SAMPLE = 500
#: Random states of ``dipctl verify`` by default.
DEFAULT_SAMPLES = 20_000


def verification_states(partition, problem, samples: int, seed: int, extra=None):
    """The states to check and what each is: (X (n, nθ), kind (n,) of str).

    Kinds: ``"centre"`` (Chebyshev centres), ``"uniform"`` (seeded, in the box),
    ``"closed_loop"`` (``extra``)."""
    rng = np.random.default_rng(seed)
    n = problem.lower.size
    parts = [partition.chebyshev_centre.reshape(-1, n),
             rng.uniform(problem.lower, problem.upper, size=(samples, n))]
    kinds = ["centre"] * parts[0].shape[0] + ["uniform"] * samples
    if extra is not None and len(extra):
        parts.append(np.asarray(extra, float).reshape(-1, n))
        kinds += ["closed_loop"] * parts[-1].shape[0]
    return np.vstack(parts), np.array(kinds)


def _membership_counts(partition, X, margin):
    """Number of regions holding each state with every scaled slack >= margin: (n,) int."""
    p = partition
    counts = np.zeros(X.shape[0], dtype=np.int64)
    if p.n_regions == 0 or X.shape[0] == 0:
        return counts
    with np.errstate(invalid="ignore", over="ignore"):
        if p.n_regions < 64:  # every region
            for s in range(0, X.shape[0], 256):
                slack = p.b[:, None] - p.A @ X[s:s + 256].T
                worst = np.minimum.reduceat(slack, p.offsets[:-1], axis=0)
                counts[s:s + 256] = (worst >= margin).sum(axis=0)
            return counts
        tree = partition_tree(p)  # candidates: a superset of the regions within tol of a state
        for s in range(0, X.shape[0], 4096):
            Xc = X[s:s + 4096]
            point, region = tree.candidates(Xc @ tree.directions.T)
            worst = pair_worst_slack(p.A, p.b, p.offsets, Xc, point, region)
            np.add.at(counts, s + point[worst >= margin], 1)
    return counts


def _worse(err, best):
    """True when err (maybe NaN) is worse than best: NaN is the worst of all."""
    return (err != err and best == best) or err > best


def verify_law(partition, problem, samples: int = DEFAULT_SAMPLES, seed: int = 0,
               du_tol: float = DU_TOL, progress=None, controller=None, extra_states=None,
               soft=None, input_bounds=None) -> dict:
    """Check the explicit law (and the controller using it) against exact solves of its QP.

    Parameters
    ----------
    partition : Partition
    problem : MPCProblem
        The problem the partition solves (its QP is the reference).
    samples : int
        Uniform states in the box, besides the Chebyshev centres.
    seed : int
    du_tol : float
        Largest accepted |u0 - u0_ref| (N).
    progress : callable, optional
        ``progress(done, total)``.
    controller : ExplicitMPC, optional
        The ``empc`` controller whose outputs (fallback included) are checked; by default one
        over ``partition`` with the exact ``mpc`` fallback.
    extra_states : array_like (k, nθ), optional
        More states to check (the closed loops' states).
    soft : MPCProblem, optional
        The soft-constrained QP (:func:`dipctl.design.soft_problem`): the reference where the
        hard QP is infeasible.
    input_bounds : (float, float), optional
        The actuator's range: the controller's output is compared as applied, saturated to
        it (an LQR fallback's -Kx can be far outside).

    Returns
    -------
    dict
        The findings (see the module docstring); JSON-ready.
    """
    from dipctl.explicit import ExplicitLaw, ExplicitMPC, online_fallback

    if controller is None:  # the default controller: the exact fallback (soft where given)
        controller = ExplicitMPC(law=ExplicitLaw(partition=partition, problem=problem),
                                 online=online_fallback(problem, soft))
    X, kinds = verification_states(partition, problem, samples, seed, extra_states)
    fast = controller.law.fast if controller.law.partition is partition else FastLaw(partition)
    idx, u_law = fast.locate_u0_batch(X)
    # The numpy locator (Partition.locate) against the compiled one, on a seeded subsample:
    # it costs ~5 ms a state on the 1,677-region partition.
    sub = np.random.default_rng(seed + 1).permutation(X.shape[0])[:LOCATOR_SAMPLE]
    locator_mismatches = int((np.atleast_1d(partition.locate(X[sub])) != idx[sub]).sum())
    Z = np.full((X.shape[0], partition.nz), np.nan)
    ok_idx = idx >= 0
    Z[ok_idx] = (np.einsum("nij,nj->ni", partition.law_F[idx[ok_idx]], X[ok_idx])
                 + partition.law_g[idx[ok_idx]])
    solver = qp_solver(problem)
    soft_solver = None if soft is None else qp_solver(soft)
    gate_soft = soft_solver is not None and controller.fallback == "mpc"
    nm = problem.n_moves
    # The states X are the QP's parameters (with the setpoint and the previous input where the
    # law has them): an ExplicitMPC takes them as they are.
    evaluate = getattr(controller, "evaluate_parameter", controller.evaluate)
    controller.reset()
    f = {"max_du": 0.0, "max_dz": 0.0, "controller_max_du": 0.0, "fallback_max_du": 0.0,
         "infeasible_max_du": 0.0, "kkt": 0.0}
    worst_state = worst_controller_state = None
    worst_kind = worst_controller_kind = None
    n_feasible = {"uniform": 0, "centre": 0, "closed_loop": 0}
    n_located = dict(n_feasible)
    gaps = unsolved = active_mismatch = located_errors = 0
    controller_mismatches = fallback_states = soft_mismatches = 0
    infeasible = []
    solvers: dict[str, int] = {}
    total = X.shape[0]
    for i, x in enumerate(X):
        if progress is not None and i % 500 == 0:
            progress(i, total)
        sol = solver.solve(x)
        solvers[sol.solver] = solvers.get(sol.solver, 0) + 1
        before = controller.outside_partition_steps
        u_ctrl = float(np.asarray(evaluate(x)).reshape(-1)[0])
        if input_bounds is not None:
            u_ctrl = min(max(u_ctrl, input_bounds[0]), input_bounds[1])  # (NaN stays NaN)
        used_fallback = controller.outside_partition_steps > before
        fallback_states += used_fallback
        r = idx[i]
        if sol.status != "solved":
            if sol.status == "infeasible":
                infeasible.append(i)
                if gate_soft and r < 0:
                    ref = soft_solver.solve(x)
                    if ref.status == "solved":
                        du = abs(u_ctrl - ref.z[0])
                        if _worse(du, f["infeasible_max_du"]):
                            f["infeasible_max_du"] = float(du)
                        soft_mismatches += not du <= du_tol
            else:
                unsolved += 1
            continue
        f["kkt"] = max(f["kkt"], sol.kkt_residual)
        n_feasible[kinds[i]] += 1
        # The controller's output, law or fallback.
        du_c = abs(u_ctrl - sol.z[0])
        if not du_c <= du_tol:
            controller_mismatches += 1
        if _worse(du_c, f["controller_max_du"]):
            f["controller_max_du"] = float(du_c)
            worst_controller_state, worst_controller_kind = x.tolist(), str(kinds[i])
        if used_fallback and _worse(du_c, f["fallback_max_du"]):
            f["fallback_max_du"] = float(du_c)
        if r < 0:
            gaps += 1
            continue
        n_located[kinds[i]] += 1
        # The law in its region.
        du = abs(u_law[i] - sol.z[0])
        dz = float(np.abs(Z[i, :nm] - sol.z[:nm]).max())
        located_errors += not du <= du_tol
        if _worse(du, f["max_du"]):
            f["max_du"], worst_state, worst_kind = float(du), x.tolist(), str(kinds[i])
        if _worse(dz, f["max_dz"]):
            f["max_dz"] = dz
        # Unambiguous active set: clear multipliers, clear slacks, and independent active rows
        # (at a degenerate vertex, more rows than variables are active and the multipliers
        # are not unique: either active set describes the same solution).
        slack = (problem.W + problem.S @ x) - problem.G @ sol.z
        lam = sol.multipliers
        act = lam > CLEAR_MARGIN
        clear = np.all(act | (slack > CLEAR_MARGIN))
        if (clear and not np.array_equal(partition.active[r], act)
                and np.linalg.matrix_rank(problem.G[act]) == act.sum()):
            active_mismatch += 1
    if progress is not None:
        progress(total, total)
    overlaps = int((_membership_counts(partition, X, OVERLAP_MARGIN) > 1).sum())
    infeasible_located = int((idx[infeasible] >= 0).sum()) if infeasible else 0
    feasible_total = sum(n_feasible.values())
    ok = (located_errors == 0 and infeasible_located == 0 and controller_mismatches == 0
          and soft_mismatches == 0 and overlaps == 0 and active_mismatch == 0
          and unsolved == 0 and locator_mismatches == 0)
    cov = (n_located["uniform"] / n_feasible["uniform"]) if n_feasible["uniform"] else None
    loop = (n_located["closed_loop"] / n_feasible["closed_loop"]
            if n_feasible["closed_loop"] else None)
    return {
        "ok": bool(ok),
        "states": int(total),
        "chebyshev_centres": int((kinds == "centre").sum()),
        "random_states": int(samples),
        "closed_loop_states": int((kinds == "closed_loop").sum()),
        "seed": int(seed),
        "du_tol": du_tol,
        "feasible_states": int(feasible_total),
        "infeasible_states": len(infeasible),
        "coverage": cov,
        "closed_loop_coverage": loop,
        "max_du": f["max_du"],
        "max_dz": f["max_dz"],
        "worst_state": worst_state,
        "worst_state_kind": worst_kind,
        "located_errors": int(located_errors),
        "gaps": int(gaps),
        "overlaps": overlaps,
        "active_set_mismatches": int(active_mismatch),
        "infeasible_but_located": infeasible_located,
        "locator_mismatches": locator_mismatches,
        "fallback": controller.fallback,
        "fallback_states": int(fallback_states),
        "fallback_max_du": f["fallback_max_du"],
        "controller_mismatches": int(controller_mismatches),
        "controller_max_du": f["controller_max_du"],
        "worst_controller_state": worst_controller_state,
        "worst_controller_state_kind": worst_controller_kind,
        "infeasible_soft_mismatches": int(soft_mismatches),
        "infeasible_max_du": f["infeasible_max_du"],
        "reference_unsolved": int(unsolved),
        "reference_max_kkt_residual": f["kkt"],
        "reference_solvers": solvers,
    }


def closed_loop_states(scenario, empc=None, cache_dir=None, problem=None):
    """Every state the scenario's controllers are evaluated at in its closed loop (the true
    states, or with an estimator the estimates), as the QP's parameter
    (:func:`dipctl.explicit.loop_parameters`: with the setpoint and the previous input of each
    step where the law has them): (k, n_theta)."""
    from dipctl.design import mpc_problem
    from dipctl.explicit import loop_parameters
    from dipctl.simulation import simulate

    problem = problem if problem is not None else mpc_problem(scenario)
    out = []
    for name in scenario.controllers:
        ctrl = empc if name == "empc" and empc is not None else name
        kwargs = {"cache_dir": cache_dir} if ctrl == "empc" else {}
        out.append(loop_parameters(problem, simulate(scenario, ctrl, **kwargs)))
    return np.vstack(out) if out else np.zeros((0, problem.n_theta))


def verify_scenario(scenario, cache_dir=None, samples: int = DEFAULT_SAMPLES, seed: int = 0,
                    du_tol: float = DU_TOL, progress=None, build_progress=None,
                    on_wait=None) -> dict:
    """:func:`verify_law` of a scenario's explicit MPC controller, at the box's states and at
    every closed-loop state of the scenario's controllers; adds ``regions``, ``tolerance``,
    ``cache_file``."""
    from dipctl.design import soft_problem
    from dipctl.explicit import build_partition, controller_from_build

    res = build_partition(scenario, cache_dir, progress=build_progress, on_wait=on_wait)
    ctrl = controller_from_build(scenario, res, cache_dir)
    loop = closed_loop_states(scenario, empc=ctrl, cache_dir=cache_dir, problem=res.problem)
    report = verify_law(res.partition, res.problem, samples=samples, seed=seed, du_tol=du_tol,
                        progress=progress, controller=ctrl, extra_states=loop,
                        soft=soft_problem(scenario, res.problem.model),
                        input_bounds=scenario.input_bounds())
    return {"regions": int(res.partition.n_regions), "tolerance": float(res.partition.tol),
            "cache_file": str(res.path), **report}
