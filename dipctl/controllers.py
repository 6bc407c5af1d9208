"""Controllers: anything with ``evaluate(x)`` mapping a state to an input.

A controller's ``evaluate`` takes one state of shape (6,) and returns the input of shape (1,), or a
batch of states (n, 6) and returns (n, 1). The simulation applies the actuator's saturation (the
scenario's input bounds) to whatever a controller returns, so every controller meets the same plant.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dipctl.design import MPCProblem, lqr_design, mpc_problem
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
    """``u = -K x`` (unsaturated; the plant's actuator saturates it)."""

    K: np.ndarray
    name: str = "lqr"

    def evaluate(self, x) -> np.ndarray:
        X, single = _batch(x)
        u = -X @ self.K.T
        return u[0] if single else u


@dataclass
class OnlineMPC:
    """The MPC quadratic program solved at every call (proxsuite, polished; daqp as fallback).

    Attributes
    ----------
    problem : MPCProblem
    solver : QPSolver
    unsolved : int
        Calls whose QP could not be solved (infeasible or failed); the controller then returns the
        saturated LQR input for that state and counts it here.
    """

    problem: MPCProblem
    solver: QPSolver
    name: str = "mpc"
    unsolved: int = 0
    solver_calls: dict = field(default_factory=dict)

    def evaluate(self, x) -> np.ndarray:
        X, single = _batch(x)
        u = np.empty((X.shape[0], 1))
        for i, xi in enumerate(X):
            sol = self.solver.solve(xi)
            self.solver_calls[sol.solver] = self.solver_calls.get(sol.solver, 0) + 1
            if sol.status == "solved":
                u[i, 0] = sol.z[0]
            else:
                self.unsolved += 1
                u[i, 0] = float(-(self.problem.lqr.K @ xi)[0])
        return u[0] if single else u

    def reset(self) -> None:
        self.unsolved = 0
        self.solver_calls = {}


def lqr_controller(scenario) -> LQRController:
    """The scenario's LQR as a controller."""
    return LQRController(K=lqr_design(scenario).K)


def online_mpc(scenario, backend: str = "proxsuite") -> OnlineMPC:
    """The scenario's MPC solved online at each call."""
    problem = mpc_problem(scenario)
    return OnlineMPC(problem=problem, solver=qp_solver(problem, backend))
