"""Controllers: anything with ``evaluate(x, reference=0.0, u_prev=0.0)`` -> input.

A controller's ``evaluate`` takes one state of shape (6,) and returns the input of shape (1,), or a
batch of states (n, 6) and returns (n, 1). ``reference`` is the cart setpoint (m) and ``u_prev``
the input applied at the previous sample (N), each a float or one per state; their defaults give
the regulation problem. The simulation applies the actuator's saturation (the scenario's input
bounds) to whatever a controller returns, so every controller meets the same plant.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dipctl.design import MPCProblem, lqr_design, mpc_problem, parameters, soft_problem
from dipctl.qp import QPSolver, qp_solver

CONTROLLER_NAMES = ("lqr", "mpc", "empc")


def _batch(x):
    """(6,) -> ((1, 6), True); (n, 6) -> ((n, 6), False)."""
    x = np.asarray(x, float)
    if x.ndim == 1:
        return x[None, :], True
    if x.ndim != 2:
        raise ValueError(f"state must have shape (6,) or (n, 6), got {x.shape}")
    return x, False


@dataclass(frozen=True)
class LQRController:
    """``u = -K (x - r e_cart)`` (unsaturated; the plant's actuator saturates it): any cart
    position with the links upright at rest is an equilibrium, so the LQR tracks a cart
    setpoint r by shifting its state. It knows no rate limit (``u_prev`` is ignored)."""

    K: np.ndarray
    name: str = "lqr"

    def evaluate(self, x, reference=0.0, u_prev=0.0) -> np.ndarray:
        X, single = _batch(x)
        if np.any(np.asarray(reference) != 0):
            X = parameters(X, reference)
        u = -X @ self.K.T
        return u[0] if single else u


@dataclass
class OnlineMPC:
    """The MPC quadratic program solved at every call (see :mod:`dipctl.qp`: daqp's active set
    re-solved in extended precision; proxsuite and daqp with polishing where that fails).

    Where the hard QP is infeasible (a hard cart bound the state can no longer meet), the
    soft-constrained QP of the same formulation (:func:`dipctl.design.soft_problem`, an exact
    penalty) is solved instead and the step is counted in ``infeasible``.

    Attributes
    ----------
    problem : MPCProblem
    solver : QPSolver
    soft_solver : QPSolver or None
        The soft QP's solver (None when the problem has no hard cart bound: then it is feasible
        everywhere).
    infeasible : int
        Calls where the hard QP was infeasible and the soft solution was applied (also as
        ``infeasible_steps``).
    unsolved : int
        Calls where no QP could be solved (a solver failure, or infeasible without a soft
        problem); the saturated LQR input is returned then.
    """

    problem: MPCProblem
    solver: QPSolver
    soft_solver: QPSolver | None = None
    name: str = "mpc"
    infeasible: int = 0
    unsolved: int = 0
    solver_calls: dict = field(default_factory=dict)

    def solve_u0(self, theta) -> float:
        """u0 at one parameter (n_theta,) (:meth:`MPCProblem.parameter`; the state itself
        without setpoint or rate limit): the hard QP's, else the soft QP's, else the LQR's
        (counted)."""
        sol = self.solver.solve(theta)
        self.solver_calls[sol.solver] = self.solver_calls.get(sol.solver, 0) + 1
        if sol.status == "solved":
            return float(sol.z[0])
        if sol.status == "infeasible" and self.soft_solver is not None:
            soft = self.soft_solver.solve(theta)
            if soft.status == "solved":
                self.infeasible += 1
                return float(soft.z[0])
        self.unsolved += 1
        return float(-(self.problem.lqr.K @ np.asarray(theta)[:6])[0])

    @property
    def infeasible_steps(self) -> int:
        return self.infeasible

    @property
    def terminal_facets(self) -> int | None:
        """Facets of the QP's terminal set (``mpc.terminal_set``), None without one."""
        return self.problem.terminal_facets

    def evaluate(self, x, reference=0.0, u_prev=0.0) -> np.ndarray:
        X, single = _batch(x)
        Theta = self.problem.parameter(X, reference, u_prev)
        u = np.array([[self.solve_u0(th)] for th in Theta]).reshape(-1, 1)
        return u[0] if single else u

    def reset(self) -> None:
        self.infeasible = 0
        self.unsolved = 0
        self.solver_calls = {}


def lqr_controller(scenario) -> LQRController:
    """The scenario's LQR as a controller."""
    return LQRController(K=lqr_design(scenario).K)


def online_mpc(scenario, backend: str = "proxsuite") -> OnlineMPC:
    """The scenario's MPC solved online at each call (the soft QP where the hard one is
    infeasible)."""
    problem = mpc_problem(scenario)
    soft = soft_problem(scenario, problem.model)
    return OnlineMPC(problem=problem, solver=qp_solver(problem, backend),
                     soft_solver=None if soft is None else qp_solver(soft, backend))
