"""Controller design from a scenario: the linear model, the LQR and the condensed MPC problem.

Everything a controller needs that can be computed offline lives here, as plain functions of a
:class:`~dipctl.scenario.Scenario` returning frozen dataclasses. The online MPC and the explicit MPC
both take their quadratic program from :func:`mpc_problem`, so they always solve the same problem.
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np

from dipctl import plant


@dataclass(frozen=True)
class LinearModel:
    """The plant linearised at the upright equilibrium and sampled with a zero-order hold.

    Attributes
    ----------
    Ac, Bc : ndarray, shapes (6, 6) and (6, 1)
        Continuous-time model ``xdot = Ac x + Bc u`` (SI units, u the cart force in N).
    A, B : ndarray, shapes (6, 6) and (6, 1)
        Discrete-time model ``x[k+1] = A x[k] + B u[k]``.
    Ts : float
        Sample time in s.
    """

    Ac: np.ndarray
    Bc: np.ndarray
    A: np.ndarray
    B: np.ndarray
    Ts: float


@dataclass(frozen=True)
class LQRDesign:
    """Discrete-time LQR: ``u = -K x`` minimising ``sum x'Qx + u'Ru``.

    Attributes
    ----------
    K : ndarray, shape (1, 6)
        State-feedback gain (``u = -K x``).
    P : ndarray, shape (6, 6)
        Stabilising solution of the DARE; the MPC's terminal weight.
    closed_loop_poles : ndarray, shape (6,)
        Eigenvalues of ``A - B K`` (all inside the unit circle).
    """

    K: np.ndarray
    P: np.ndarray
    closed_loop_poles: np.ndarray


def linear_model(scenario) -> LinearModel:
    """Linearise the scenario's plant at the upright equilibrium and discretise it (ZOH)."""
    params = scenario.plant_parameters()
    Ac, Bc = plant.linearize(params)
    A, B = plant.discretize(Ac, Bc, scenario.sample_time)
    return LinearModel(Ac=Ac, Bc=Bc, A=A, B=B, Ts=float(scenario.sample_time))


def lqr_design(scenario, model: LinearModel | None = None) -> LQRDesign:
    """Solve the DARE for the scenario's Q and R (python-control's ``dlqr``)."""
    model = model or linear_model(scenario)
    Q, R = scenario.weight_matrices()
    K, P, poles = control.dlqr(model.A, model.B, Q, R)
    return LQRDesign(K=np.asarray(K, float), P=np.asarray(P, float),
                     closed_loop_poles=np.asarray(poles))


def lqr_gain(scenario) -> np.ndarray:
    """The LQR gain ``K`` of shape (1, 6), for ``u = -K x``."""
    return lqr_design(scenario).K


@dataclass(frozen=True)
class MPCProblem:
    """The MPC problem of a scenario as a multi-parametric QP in the parameter θ.

    .. math::

        \\min_z \\tfrac12 z^T H z + (F θ + c)^T z \\quad \\text{s.t.}\\quad G z \\le W + S θ

    ``θ = x`` for the regulation problem; with a cart setpoint r, ``θ = x - r e_cart`` (the
    cart position does not enter the dynamics, so the predictions and the cost are the
    regulation ones in it), followed by r itself when a cart bound makes it matter, and by the
    previously applied input u_prev with an input-rate limit (:meth:`parameter`).
    ``z = [u_0, ..., u_{Nu-1}]`` (plus one slack ``eps >= 0`` when the cart bound is soft). The cost
    is ``sum_{k<N} x_k'Qx_k + u_k'Ru_k + x_N'Px_N`` (+ ``rho*eps + eps**2`` when soft) condensed
    over the prediction; the constant term in θ is dropped.

    Attributes
    ----------
    H : ndarray (nz, nz)
    F : ndarray (nz, n_theta)
    c : ndarray (nz,)
    G : ndarray (m, nz)
    W : ndarray (m,)
    S : ndarray (m, n_theta)
    lower, upper : ndarray (n_theta,)
        The parameter box over which the explicit solution is computed (the state box, then
        ``regions.box.setpoint`` and ``regions.box.previous_input`` where they are parameters).
    row_labels : tuple of str, length m
        What each constraint row is, e.g. ``"u[0] <= 12"``, ``"cart[5] >= -0.5"``,
        ``"u[0] - u[-1] <= 0.5"`` or ``"terminal[3]"``.
    n_moves : int
        Nu, the number of free input moves (the first ``n_moves`` entries of z).
    lqr : LQRDesign
    model : LinearModel
    has_setpoint, has_previous_input : bool
        Whether θ has the setpoint (index 6) and the previous input (last).
    terminal_facets : int or None
        Facets of the terminal set (``mpc.terminal_set``), None without one.
    """

    H: np.ndarray
    F: np.ndarray
    c: np.ndarray
    G: np.ndarray
    W: np.ndarray
    S: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    row_labels: tuple[str, ...]
    n_moves: int
    lqr: LQRDesign
    model: LinearModel
    has_setpoint: bool = False
    has_previous_input: bool = False
    terminal_facets: int | None = None

    @property
    def nz(self) -> int:
        return self.H.shape[0]

    @property
    def n_theta(self) -> int:
        """Parameter dimension: 6 (the state relative to the setpoint), + 1 with the setpoint
        as a parameter, + 1 with the previous input."""
        return self.F.shape[1]

    @property
    def parameter_names(self) -> tuple[str, ...]:
        from dipctl.plant import STATE_NAMES

        return (tuple(STATE_NAMES) + ("setpoint",) * self.has_setpoint
                + ("previous_input",) * self.has_previous_input)

    def parameter(self, x, reference=0.0, u_prev=0.0) -> np.ndarray:
        """The QP's parameter theta at state(s) x: ``[x - r e_cart, (r), (u_prev)]``.

        Parameters
        ----------
        x : array_like (6,) or (n, 6)
            Plant state(s), SI.
        reference : float or array_like (n,)
            Cart setpoint r (m).
        u_prev : float or array_like (n,)
            The input applied at the previous sample (N).

        Returns
        -------
        ndarray (n_theta,) or (n, n_theta)
        """
        return parameters(x, reference, u_prev, self.has_setpoint, self.has_previous_input)

    @property
    def n_constraints(self) -> int:
        return self.G.shape[0]


def parameters(x, reference=0.0, u_prev=0.0, has_setpoint=False, has_previous_input=False):
    """``[x - r e_cart, (r), (u_prev)]`` for one state (6,) or a batch (n, 6).

    The cart position does not enter the linear dynamics (column 0 of A is e_cart), so the
    state relative to the setpoint, x - r e_cart, obeys the same model and the tracking cost
    is the regulation cost in it; r is a parameter only where a cart bound makes it matter.
    """
    x = np.asarray(x, float)
    single = x.ndim == 1
    X = np.atleast_2d(x)
    n = X.shape[0]
    r = np.broadcast_to(np.asarray(reference, float), (n,))
    cols = [X - r[:, None] * np.eye(X.shape[1])[0]]
    if has_setpoint:
        cols.append(r[:, None])
    if has_previous_input:
        cols.append(np.broadcast_to(np.asarray(u_prev, float), (n,))[:, None])
    theta = np.hstack(cols) if len(cols) > 1 else cols[0]
    return theta[0] if single else theta


def prediction_matrices(A, B, K, N: int, Nu: int, tail: str):
    """Express predicted states and inputs as affine functions of the state and the free moves.

    Parameters
    ----------
    A, B : ndarray (6, 6), (6, 1)
    K : ndarray (1, 6)
        LQR gain, used by the ``lqr`` tail (``u_k = -K x_k`` for k >= Nu).
    N, Nu : int
        Prediction and control horizons.
    tail : {"hold", "zero", "lqr"}
        What the inputs after the control horizon are.

    Returns
    -------
    Px : ndarray (N+1, 6, 6) and Pu : ndarray (N+1, 6, Nu)
        ``x_k = Px[k] x + Pu[k] U``.
    Qx : ndarray (N, 1, 6) and Qu : ndarray (N, 1, Nu)
        ``u_k = Qx[k] x + Qu[k] U``.
    """
    n = A.shape[0]
    Px = np.zeros((N + 1, n, n))
    Pu = np.zeros((N + 1, n, Nu))
    Qx = np.zeros((N, 1, n))
    Qu = np.zeros((N, 1, Nu))
    Px[0] = np.eye(n)
    for k in range(N):
        if k < Nu:
            Qu[k, 0, k] = 1.0
        elif tail == "hold":
            Qu[k, 0, Nu - 1] = 1.0
        elif tail == "lqr":
            Qx[k] = -K @ Px[k]
            Qu[k] = -K @ Pu[k]
        elif tail != "zero":
            raise ValueError(f"unknown tail convention {tail!r}")
        Px[k + 1] = A @ Px[k] + B @ Qx[k]
        Pu[k + 1] = A @ Pu[k] + B @ Qu[k]
    return Px, Pu, Qx, Qu


def mpc_problem(scenario, model: LinearModel | None = None) -> MPCProblem:
    """Build the condensed MPC QP of a scenario (one builder for the online and explicit MPC).

    Constraints, in this row order: input bounds on the free moves (upper then lower, per move);
    input bounds on the tail inputs k = Nu..N-1 when ``tail_input_bounds`` is set and the tail is
    ``lqr`` (for ``hold`` they repeat the last move's bounds and for ``zero`` they are trivial, so
    they are not added); cart-position bounds on the predicted states k = 1..K (K =
    ``cart_bound_steps`` or N), upper then lower per step; with a soft cart bound, ``eps >= 0``.
    """
    model = model or linear_model(scenario)
    lqr = lqr_design(scenario, model)
    Q, R = scenario.weight_matrices()
    mpc = scenario.mpc
    N, Nu, tail = mpc.horizon, mpc.control_horizon, mpc.tail
    Px, Pu, Qx, Qu = prediction_matrices(model.A, model.B, lqr.K, N, Nu, tail)
    P = lqr.P if mpc.terminal_weight == "dare" else Q
    # The parameter theta = [x - r e_cart (6), r (with a cart bound), u_prev (with a rate
    # limit)]: extra columns of F and S after the state's (zero in F: the cost is the
    # regulation cost of x - r e_cart; see parameters()).
    has_r = scenario.tracks_setpoints() and mpc.cart_bounds is not None
    has_up = mpc.input_rate_bound is not None
    n_extra = int(has_r) + int(has_up)

    # Cost: sum_k (Px x + Pu U)'Q(...) + (Qx x + Qu U)'R(...) + terminal; 1/2 z'Hz => factor 2.
    H = 2.0 * (np.einsum("kia,ij,kjb->ab", Pu[:N], Q, Pu[:N])
               + np.einsum("kia,ij,kjb->ab", Qu, R, Qu)
               + Pu[N].T @ P @ Pu[N])
    F = 2.0 * (np.einsum("kia,ij,kjb->ab", Pu[:N], Q, Px[:N])
               + np.einsum("kia,ij,kjb->ab", Qu, R, Qx)
               + Pu[N].T @ P @ Px[N])
    H = 0.5 * (H + H.T)
    if n_extra:
        F = np.hstack([F, np.zeros((Nu, n_extra))])

    rows_G, rows_W, rows_S, labels = [], [], [], []

    def add(g, w, s, label):
        rows_G.append(np.asarray(g, float).ravel())
        rows_W.append(float(w))
        rows_S.append(np.asarray(s, float).ravel())
        labels.append(label)

    def s_row(sx, sr=0.0, sp=0.0):
        """The S row over theta: state part, then setpoint, then previous input."""
        return np.r_[sx, [sr] * has_r, [sp] * has_up]

    u_lo, u_hi = scenario.input_bounds()
    zero_x = np.zeros(6)
    for k in range(Nu):
        e = np.eye(Nu)[k]
        add(e, u_hi, s_row(zero_x), f"u[{k}] <= {u_hi:g}")
        add(-e, -u_lo, s_row(zero_x), f"u[{k}] >= {u_lo:g}")
    if mpc.tail_input_bounds and tail == "lqr":
        for k in range(Nu, N):
            add(Qu[k, 0], u_hi, s_row(-Qx[k, 0]), f"u[{k}] <= {u_hi:g}")
            add(-Qu[k, 0], -u_lo, s_row(Qx[k, 0]), f"u[{k}] >= {u_lo:g}")
    if mpc.cart_bounds is not None:
        # cart_k = (x_k - r e_cart)[0] + r: the setpoint moves the bound's right-hand side.
        c_lo, c_hi = mpc.cart_bounds
        steps = mpc.cart_bound_steps or N
        for k in range(1, steps + 1):
            add(Pu[k, 0], c_hi, s_row(-Px[k, 0], -1.0), f"cart[{k}] <= {c_hi:g}")
            add(-Pu[k, 0], -c_lo, s_row(Px[k, 0], 1.0), f"cart[{k}] >= {c_lo:g}")
    if has_up:
        # |u_k - u_{k-1}| <= du on the free moves; u_{-1} = u_prev, the last applied input.
        # (Past Nu a hold tail does not move; a zero or lqr tail's steps are not bounded.)
        du = float(mpc.input_rate_bound)
        for k in range(Nu):
            d = np.eye(Nu)[k] - (np.eye(Nu)[k - 1] if k else 0.0)
            sp = 0.0 if k else 1.0
            add(d, du, s_row(zero_x, 0.0, sp), f"u[{k}] - u[{k - 1}] <= {du:g}")
            add(-d, du, s_row(zero_x, 0.0, -sp), f"u[{k}] - u[{k - 1}] >= {-du:g}")
    terminal_facets = None
    if mpc.terminal_set == "lqr_admissible":
        from dipctl.terminal import lqr_admissible_set

        tset = lqr_admissible_set(scenario, model, lqr, has_r)
        terminal_facets = tset.n_facets
        # C_x x_N + C_r r <= d with x_N = Px[N] x + Pu[N] U.
        for i in range(tset.n_facets):
            cx, cr = tset.C[i, :6], (tset.C[i, 6] if has_r else 0.0)
            add(cx @ Pu[N], tset.d[i], s_row(-cx @ Px[N], -cr), f"terminal[{i}]")

    G = np.array(rows_G).reshape(-1, Nu)
    W = np.array(rows_W)
    S = np.array(rows_S).reshape(-1, 6 + n_extra)
    c = np.zeros(Nu)
    soft = mpc.cart_bounds is not None and mpc.cart_constraint == "soft"
    if soft:
        # One slack shared by every cart row: cart rows get -eps, plus eps >= 0. The linear
        # penalty rho*eps is exact (the law equals the hard one wherever that is feasible) when
        # rho exceeds the sum of the cart rows' multipliers; eps**2 keeps H positive definite.
        is_cart = np.array([lab.startswith("cart[") for lab in labels])
        G = np.hstack([G, -is_cart[:, None].astype(float)])
        G = np.vstack([G, np.r_[np.zeros(Nu), -1.0]])
        W = np.r_[W, 0.0]
        S = np.vstack([S, s_row(zero_x)])
        labels.append("eps >= 0")
        H = np.block([[H, np.zeros((Nu, 1))], [np.zeros((1, Nu)), np.full((1, 1), 2.0)]])
        F = np.vstack([F, np.zeros((1, F.shape[1]))])
        c = np.r_[c, float(mpc.soft_penalty)]

    lower, upper = scenario.box_bounds()
    if has_r:
        lower, upper = np.r_[lower, scenario.setpoint_range()[0]], np.r_[
            upper, scenario.setpoint_range()[1]]
    if has_up:
        lower, upper = np.r_[lower, scenario.previous_input_range()[0]], np.r_[
            upper, scenario.previous_input_range()[1]]
    return MPCProblem(H=H, F=F, c=c, G=G, W=W, S=S, lower=lower, upper=upper,
                      row_labels=tuple(labels), n_moves=Nu, lqr=lqr, model=model,
                      has_setpoint=has_r, has_previous_input=has_up,
                      terminal_facets=terminal_facets)


def soft_scenario(scenario):
    """The scenario with its cart bound soft (the same penalty), or None without a hard one."""
    mpc = scenario.mpc
    if mpc.cart_bounds is None or mpc.cart_constraint == "soft":
        return None
    return scenario.model_copy(update={"mpc": mpc.model_copy(update={"cart_constraint": "soft"})})


def soft_problem(scenario, model: LinearModel | None = None) -> MPCProblem | None:
    """The exact-penalty (soft cart bound) version of a scenario's hard QP, or None.

    Where the hard QP is infeasible, the online and the explicit MPC both apply this problem's
    first move (and count the step as infeasible): it equals the hard solution wherever that
    exists, and stays defined where it does not. None when the scenario's QP has no hard cart
    bound (input bounds alone are feasible at every state; a soft bound already is the soft
    problem).
    """
    soft = soft_scenario(scenario)
    return None if soft is None else mpc_problem(soft, model)


def unconstrained_mpc_gain(problem: MPCProblem) -> np.ndarray:
    """The MPC's first move where no constraint is active, ``u0 = -K x``: (1, 6).

    ``K`` is the first row of ``H⁻¹F`` (solved with refinement: cond(H) ~ 5e9 on the study's
    problem). Where the input bound is inactive the explicit law *is* this linear law.
    """
    from dipctl.qp import spd_solve

    return spd_solve(problem.H, problem.F)[:1]


def closed_loop_pole_moduli(problem: MPCProblem) -> dict:
    """|eigenvalues| of the discrete closed loop, sorted descending: ``lqr`` (A - B K_lqr) and
    ``mpc_unconstrained`` (A - B K of :func:`unconstrained_mpc_gain`)."""
    A, B = problem.model.A, problem.model.B
    out = {}
    # (the state's columns: the setpoint and previous input columns are not feedback)
    for name, K in (("lqr", problem.lqr.K),
                    ("mpc_unconstrained", unconstrained_mpc_gain(problem)[:, :6])):
        out[name] = sorted(np.abs(np.linalg.eigvals(A - B @ K)).tolist(), reverse=True)
    return out
