"""Nonlinear model of the double inverted pendulum on a cart (DIPC).

The model is derived by Lagrange's equations (see ``docs/model.md``) and written in the
mass-matrix form of the reference study,

.. math::

    D_1(q)\\,\\ddot q + D_2(q, \\dot q)\\,\\dot q + D_3(q) = H u,
    \\qquad q = [\\varphi, \\theta_1, \\theta_2]^T, \\quad H = [1, 0, 0]^T,

with state ``x = [cart (m), theta1 (rad), theta2 (rad), cart_velocity (m/s), theta1_rate (rad/s),
theta2_rate (rad/s)]``. Both angles are absolute (measured from the upward vertical, positive
in the direction that moves the link's top towards positive cart position) and the input ``u`` is
the horizontal force on the cart in N.

The links are uniform rods: centre of mass at ``L/2`` and inertia ``m L^2 / 12`` about the centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

__all__ = [
    "STATE_NAMES",
    "PlantParameters",
    "mass_matrix",
    "velocity_matrix",
    "gravity_vector",
    "dynamics",
    "energy",
    "linearize",
    "discretize",
    "rk4_step",
    "ExternalLoad",
    "integrate_sample",
]

STATE_NAMES = ("cart", "theta1", "theta2", "cart_velocity", "theta1_rate", "theta2_rate")

_DAMPING_MODELS = ("absolute", "relative")


@dataclass(frozen=True)
class PlantParameters:
    """Physical parameters of the cart and the two links (Table 1 of the study).

    Parameters
    ----------
    cart_mass : float
        Cart mass ``m`` in kg.
    link1_mass, link2_mass : float
        Masses ``m1`` (lower link) and ``m2`` (upper link) in kg.
    link1_length, link2_length : float
        Lengths ``L1`` and ``L2`` in m. Centres of mass are at ``L/2``.
    cart_friction : float
        Viscous cart friction ``v1`` in N s/m: generalised force ``-v1 * cart_velocity``.
    link1_damping, link2_damping : float
        Damping constants ``v2``, ``v3`` in N m s/rad. With ``damping="absolute"`` the
        generalised forces are ``-v2 * theta1_rate`` and ``-v3 * theta2_rate`` (the study's
        model, confirmed by its eq. 18). With ``damping="relative"`` they act on the joint rates:
        ``-v2 * theta1_rate`` at the cart pivot and ``-v3 * (theta2_rate - theta1_rate)`` at the
        joint between the links.
    gravity : float
        Gravitational acceleration ``g`` in m/s^2.
    damping : str
        ``"absolute"`` or ``"relative"``, see above.
    """

    cart_mass: float = 0.4
    link1_mass: float = 0.2
    link2_mass: float = 0.2
    link1_length: float = 0.5
    link2_length: float = 0.5
    cart_friction: float = 0.003
    link1_damping: float = 0.002
    link2_damping: float = 0.002
    gravity: float = 9.81
    damping: str = "absolute"

    def __post_init__(self) -> None:
        positive = ("cart_mass", "link1_mass", "link2_mass", "link1_length", "link2_length")
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        for name in ("cart_friction", "link1_damping", "link2_damping", "gravity"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)!r}")
        if self.damping not in _DAMPING_MODELS:
            raise ValueError(f"damping must be one of {_DAMPING_MODELS}, got {self.damping!r}")


def _alphas(p: PlantParameters) -> tuple[float, ...]:
    """The study's constants alpha1..alpha8 (its definitions, with alpha2 without "+J1")."""
    m, m1, m2 = p.cart_mass, p.link1_mass, p.link2_mass
    big_l1, big_l2 = p.link1_length, p.link2_length
    l1, l2 = big_l1 / 2.0, big_l2 / 2.0
    j1, j2 = m1 * big_l1**2 / 12.0, m2 * big_l2**2 / 12.0
    a1 = m + m1 + m2
    a2 = m1 * l1 + m2 * big_l1
    a3 = m2 * l2
    a4 = m1 * l1**2 + m2 * big_l1**2 + j1
    a5 = m2 * big_l1 * l2
    a6 = m2 * l2**2 + j2
    a7 = (m1 * l1 + m2 * big_l1) * p.gravity
    a8 = m2 * l2 * p.gravity
    return a1, a2, a3, a4, a5, a6, a7, a8


def _damping_matrix(p: PlantParameters) -> np.ndarray:
    """Constant matrix ``Dv`` (3, 3) with generalised damping forces ``Q = -Dv qdot``.

    It is the Hessian of the Rayleigh dissipation function ``R = 1/2 qdot^T Dv qdot``.
    """
    v1, v2, v3 = p.cart_friction, p.link1_damping, p.link2_damping
    if p.damping == "absolute":
        return np.diag([v1, v2, v3])
    # R = 1/2 v1 phidot^2 + 1/2 v2 th1dot^2 + 1/2 v3 (th2dot - th1dot)^2.
    return np.array([[v1, 0.0, 0.0], [0.0, v2 + v3, -v3], [0.0, -v3, v3]])


def mass_matrix(q: np.ndarray, p: PlantParameters) -> np.ndarray:
    """Mass matrix ``D1(q)``.

    Parameters
    ----------
    q : array_like, shape (..., 3)
        Generalised coordinates ``[cart (m), theta1 (rad), theta2 (rad)]``.
    p : PlantParameters

    Returns
    -------
    ndarray, shape (..., 3, 3)
        Symmetric positive definite ``D1(q)``; entries in kg, kg m and kg m^2.
    """
    q = np.asarray(q, dtype=float)
    a1, a2, a3, a4, a5, a6, _, _ = _alphas(p)
    th1, th2 = q[..., 1], q[..., 2]
    d1 = np.empty(q.shape[:-1] + (3, 3))
    d1[..., 0, 0] = a1
    d1[..., 0, 1] = d1[..., 1, 0] = a2 * np.cos(th1)
    d1[..., 0, 2] = d1[..., 2, 0] = a3 * np.cos(th2)
    d1[..., 1, 1] = a4
    d1[..., 1, 2] = d1[..., 2, 1] = a5 * np.cos(th1 - th2)
    d1[..., 2, 2] = a6
    return d1


def velocity_matrix(q: np.ndarray, qdot: np.ndarray, p: PlantParameters) -> np.ndarray:
    """Matrix ``D2(q, qdot)`` of centrifugal terms plus damping.

    Parameters
    ----------
    q, qdot : array_like, shape (..., 3)
        Coordinates ``[m, rad, rad]`` and their rates ``[m/s, rad/s, rad/s]``.
    p : PlantParameters

    Returns
    -------
    ndarray, shape (..., 3, 3)
        ``D2`` such that ``D2 @ qdot`` is the velocity-dependent generalised force (N, N m, N m)
        on the left-hand side of the equations of motion.
    """
    q = np.asarray(q, dtype=float)
    qdot = np.asarray(qdot, dtype=float)
    _, a2, a3, _, a5, _, _, _ = _alphas(p)
    th1, th2 = q[..., 1], q[..., 2]
    w1, w2 = qdot[..., 1], qdot[..., 2]
    d2 = np.zeros(np.broadcast_shapes(q.shape, qdot.shape)[:-1] + (3, 3))
    d2[..., 0, 1] = -a2 * np.sin(th1) * w1
    d2[..., 0, 2] = -a3 * np.sin(th2) * w2
    d2[..., 1, 2] = a5 * np.sin(th1 - th2) * w2
    d2[..., 2, 1] = -a5 * np.sin(th1 - th2) * w1
    return d2 + _damping_matrix(p)


def gravity_vector(q: np.ndarray, p: PlantParameters) -> np.ndarray:
    """Gravity term ``D3(q) = dV/dq``.

    Parameters
    ----------
    q : array_like, shape (..., 3)
        Coordinates ``[m, rad, rad]``.
    p : PlantParameters

    Returns
    -------
    ndarray, shape (..., 3)
        ``[0, -alpha7 sin(theta1), -alpha8 sin(theta2)]`` in N, N m, N m.
    """
    q = np.asarray(q, dtype=float)
    a7, a8 = _alphas(p)[6:]
    d3 = np.zeros(q.shape)
    d3[..., 1] = -a7 * np.sin(q[..., 1])
    d3[..., 2] = -a8 * np.sin(q[..., 2])
    return d3


def _force_column(u: np.ndarray | float, batch_shape: tuple[int, ...]) -> np.ndarray:
    """Bring ``u`` to shape ``batch_shape`` (one force per state), refusing mismatches."""
    u = np.asarray(u, dtype=float)
    if u.ndim >= 1 and u.shape[-1] == 1 and u.shape[:-1] == batch_shape:
        u = u[..., 0]  # (n, 1) -> (n,) and (1,) -> ()
    if u.shape not in ((), batch_shape):
        raise ValueError(f"u has shape {u.shape}; expected a scalar, {batch_shape} or (..., 1)")
    return np.broadcast_to(u, batch_shape)


def dynamics(x: np.ndarray, u: np.ndarray | float, p: PlantParameters,
             torque: tuple[float, float] | None = None) -> np.ndarray:
    """Right-hand side ``xdot = f(x, u)`` of the nonlinear model.

    Parameters
    ----------
    x : array_like, shape (6,) or (n, 6)
        State(s) ``[m, rad, rad, m/s, rad/s, rad/s]``.
    u : float or array_like, shape (1,), (n,) or (n, 1)
        Horizontal force on the cart in N, one per state (a scalar is applied to all).
    p : PlantParameters
    torque : (float, float), optional
        External couples on the lower and upper link in N m, ``(tau1, tau2)``: the generalised
        forces on ``theta1`` and ``theta2`` (see :class:`ExternalLoad`). ``None``: none.

    Returns
    -------
    ndarray, same shape as ``x``
        ``[qdot, qddot]`` with ``qddot = D1^-1 (H u + [0, tau1, tau2] - D2 qdot - D3)``.

    Notes
    -----
    Vectorised over the leading axis. The symmetric 3x3 system ``D1 qddot = r`` is solved in
    closed form (adjugate over determinant; ``det D1 > 0`` because ``D1`` is positive definite)
    with elementwise array arithmetic: this is the same for one state or 10,000, and avoids the
    per-call overhead of building ``D1``, ``D2`` and a batched ``np.linalg.solve``, which matters in
    closed-loop simulation where ``dynamics`` is called four times per RK4 step.
    ``velocity_matrix`` and ``gravity_vector`` give the same terms in the study's matrix form.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim not in (1, 2) or x.shape[-1] != 6:
        raise ValueError(f"x must have shape (6,) or (n, 6), got {x.shape}")
    force = _force_column(u, x.shape[:-1])
    v, w1, w2 = x[..., 3], x[..., 4], x[..., 5]
    acc0, acc1, acc2 = _accelerations(x[..., 1], x[..., 2], v, w1, w2, force,
                                      _scalar_constants(p), np.sin, np.cos, torque)
    return np.stack([v, w1, w2, acc0, acc1, acc2], axis=-1)


def energy(x: np.ndarray, p: PlantParameters) -> np.ndarray | float:
    """Total mechanical energy ``T + V`` in J.

    Parameters
    ----------
    x : array_like, shape (6,) or (n, 6)
        State(s) ``[m, rad, rad, m/s, rad/s, rad/s]``.
    p : PlantParameters

    Returns
    -------
    float or ndarray, shape (n,)
        Kinetic energy ``1/2 qdot^T D1(q) qdot`` plus the potential energy
        ``(m1 l1 + m2 L1) g cos(theta1) + m2 l2 g cos(theta2)`` (zero at the pivot height).
    """
    x = np.asarray(x, dtype=float)
    q, qdot = x[..., :3], x[..., 3:]
    a7, a8 = _alphas(p)[6:]
    kinetic = 0.5 * np.einsum("...i,...ij,...j->...", qdot, mass_matrix(q, p), qdot)
    potential = a7 * np.cos(q[..., 1]) + a8 * np.cos(q[..., 2])
    total = kinetic + potential
    return float(total) if total.ndim == 0 else total


def linearize(p: PlantParameters) -> tuple[np.ndarray, np.ndarray]:
    """Analytic linearisation at the upright equilibrium ``x = 0, u = 0``.

    Parameters
    ----------
    p : PlantParameters

    Returns
    -------
    Ac : ndarray, shape (6, 6)
        ``[[0, I], [-D1(0)^-1 dD3/dq(0), -D1(0)^-1 D2(0)]]`` in SI units (1/s, 1/s^2).
    Bc : ndarray, shape (6, 1)
        ``[0; +D1(0)^-1 H]`` in (m/s^2)/N and (rad/s^2)/N.

    Notes
    -----
    The centrifugal part of ``D2`` is quadratic in the rates, so only the damping survives at
    the equilibrium: ``D2(0) = Dv``.
    """
    a7, a8 = _alphas(p)[6:]
    d1_inv = np.linalg.inv(mass_matrix(np.zeros(3), p))
    dd3_dq = np.diag([0.0, -a7, -a8])
    ac = np.zeros((6, 6))
    ac[:3, 3:] = np.eye(3)
    ac[3:, :3] = -d1_inv @ dd3_dq
    ac[3:, 3:] = -d1_inv @ _damping_matrix(p)
    bc = np.zeros((6, 1))
    bc[3:, 0] = d1_inv[:, 0]  # D1(0)^-1 H with H = [1, 0, 0]^T
    return ac, bc


def discretize(Ac: np.ndarray, Bc: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation.

    Parameters
    ----------
    Ac : array_like, shape (nx, nx)
        Continuous state matrix.
    Bc : array_like, shape (nx, nu)
        Continuous input matrix.
    Ts : float
        Sampling period in s.

    Returns
    -------
    A : ndarray, shape (nx, nx)
        ``expm(Ac Ts)``.
    B : ndarray, shape (nx, nu)
        ``int_0^Ts expm(Ac s) ds Bc``.

    Notes
    -----
    Both come from one exponential of the augmented matrix
    ``expm([[Ac, Bc], [0, 0]] Ts) = [[A, B], [0, I]]``, which needs no inverse of ``Ac``.
    """
    # Names follow the control literature (Ac, Bc, Ts), as in the rest of the API.
    ac = np.asarray(Ac, dtype=float)
    bc = np.asarray(Bc, dtype=float)
    if not Ts > 0.0:
        raise ValueError(f"Ts must be positive, got {Ts!r}")
    nx, nu = bc.shape
    augmented = np.zeros((nx + nu, nx + nu))
    augmented[:nx, :nx] = ac
    augmented[:nx, nx:] = bc
    phi = scipy.linalg.expm(augmented * Ts)
    return phi[:nx, :nx], phi[:nx, nx:]


def rk4_step(
    x: np.ndarray,
    u: np.ndarray | float,
    dt: float,
    p: PlantParameters,
    substeps: int = 1,
    torque: tuple[float, float] | None = None,
) -> np.ndarray:
    """Advance the nonlinear model by ``dt`` with ``u`` held constant (zero-order hold).

    Parameters
    ----------
    x : array_like, shape (6,) or (n, 6)
        State(s) at the start of the interval.
    u : float or array_like, shape (1,), (n,) or (n, 1)
        Cart force in N, constant over the interval.
    dt : float
        Interval length in s.
    p : PlantParameters
    substeps : int
        Number of equal classical RK4 steps of length ``dt / substeps``.
    torque : (float, float), optional
        External couples on the lower and upper link (N m), held over the interval, applied to
        every state (see :func:`dynamics`). ``None``: none.

    Returns
    -------
    ndarray, same shape as ``x``
        State(s) at the end of the interval.
    """
    if substeps < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps!r}")
    x = np.array(x, dtype=float)
    force = _force_column(u, x.shape[:-1])
    h = dt / substeps
    if x.shape == (6,):
        # One state (the closed loop's case): plain floats, about 10x faster than the arrays.
        return np.array(_rk4_scalar(tuple(x.tolist()), float(force), h, substeps,
                                    _scalar_constants(p), torque))
    for _ in range(substeps):
        k1 = dynamics(x, force, p, torque)
        k2 = dynamics(x + 0.5 * h * k1, force, p, torque)
        k3 = dynamics(x + 0.5 * h * k2, force, p, torque)
        k4 = dynamics(x + h * k3, force, p, torque)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


@dataclass(frozen=True)
class ExternalLoad:
    """A disturbance force on the cart and couples on the links, held over ``[start, end)``.

    Parameters
    ----------
    start, end : float
        When the load switches on and off, s (``end > start``).
    force : float
        Horizontal force on the cart, N (positive towards +cart): it adds to the input ``u``
        (generalised force on the cart coordinate, ``H = [1, 0, 0]^T``).
    torque1, torque2 : float
        External couples on the lower and upper link, N m. A couple does virtual work
        ``tau_i d(theta_i)`` on the *absolute* angle of its own link, so its generalised force is
        ``[0, tau1, tau2]``, positive in the direction of positive ``theta`` (the link's top
        towards +cart). A motor between the links would instead act as ``[0, -tau, +tau]``
        (equal and opposite); these are couples from outside (a tap, a gust), reacted by no other
        body.
    """

    start: float
    end: float
    force: float = 0.0
    torque1: float = 0.0
    torque2: float = 0.0

    def __post_init__(self) -> None:
        for name in ("start", "end", "force", "torque1", "torque2"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)!r}")
        if not self.end > self.start:
            raise ValueError(f"end ({self.end!r}) must be after start ({self.start!r})")


#: Switching instants closer than this share of a sub-step to a sub-step boundary are moved onto
#: it (a split off by rounding would be a step of 1e-19 s, harmless but wasted).
_SNAP = 1e-9


def integrate_sample(
    x: np.ndarray,
    u: np.ndarray | float,
    t0: float,
    dt: float,
    p: PlantParameters,
    substeps: int = 1,
    loads: tuple[ExternalLoad, ...] = (),
) -> np.ndarray:
    """Advance over ``[t0, t0 + dt]`` with ``u`` held and the external loads switched exactly.

    Parameters
    ----------
    x : array_like, shape (6,) or (n, 6)
        State(s) at ``t0``.
    u : float or array_like, shape (1,), (n,) or (n, 1)
        Cart force from the controller, N, held over the interval.
    t0, dt : float
        Start and length of the interval, s.
    p : PlantParameters
    substeps : int
        RK4 sub-steps of length ``dt / substeps``, as in :func:`rk4_step`.
    loads : tuple of ExternalLoad
        Disturbance loads (the same on every state of a batch); several may overlap (they add).

    Returns
    -------
    ndarray, same shape as ``x``
        State(s) at ``t0 + dt``.

    Notes
    -----
    Without a load acting in the interval this is exactly ``rk4_step(x, u, dt, p, substeps)``
    (the same floating-point operations). Otherwise the sub-step grid is split at every instant
    where a load switches, so each RK4 step sees a constant right-hand side: RK4 keeps its
    fourth order on each piece, which it would lose on a step across a jump of the force (one
    sample of 5 ms is 5 % of a 0.1 s push).
    """
    t1 = t0 + dt
    active = [load for load in loads if load.start < t1 and load.end > t0]
    if not active:
        return rk4_step(x, u, dt, p, substeps)
    h = dt / substeps
    cuts = [t0 + j * h for j in range(substeps)] + [t1]
    for load in active:
        for s in (load.start, load.end):
            if t0 < s < t1 and min(abs(s - c) for c in cuts) > _SNAP * h:
                cuts.append(s)
    cuts.sort()
    x = np.array(x, dtype=float)
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        mid = 0.5 * (a + b)
        on = [load for load in active if load.start <= mid < load.end]
        if not on:
            x = rk4_step(x, u, b - a, p)
            continue
        force = sum(load.force for load in on)
        torque = (sum(load.torque1 for load in on), sum(load.torque2 for load in on))
        x = rk4_step(x, np.asarray(u, dtype=float) + force, b - a, p, 1, torque)
    return x


def _scalar_constants(p: PlantParameters) -> tuple:
    return (*_alphas(p), p.cart_friction, p.link1_damping, p.link2_damping,
            p.damping == "relative")


def _accelerations(th1, th2, v, w1, w2, force, k, sin, cos, torque=None):
    """qddot = D1^-1 (H u + Q_damping - centrifugal - D3), for arrays or plain floats.

    ``k`` is :func:`_scalar_constants`; ``sin``/``cos`` are numpy's or math's, so the one-state
    RK4 (plain floats, ~6x faster) and the batched one share every formula. The symmetric 3x3
    system is solved in closed form (cofactors over the determinant; D1 is positive definite).
    """
    a1, a2, a3, a4, a5, a6, a7, a8, v1, v2, v3, relative = k
    s1, c1 = sin(th1), cos(th1)
    s2, c2 = sin(th2), cos(th2)
    s12, c12 = sin(th1 - th2), cos(th1 - th2)
    # Generalised damping forces Q = -dR/dqdot of the Rayleigh dissipation function R.
    if relative:
        q1_damp = -v2 * w1 + v3 * (w2 - w1)
        q2_damp = -v3 * (w2 - w1)
    else:
        q1_damp = -v2 * w1
        q2_damp = -v3 * w2
    # r = H u + Q - (centrifugal part of D2) qdot - D3.
    r0 = force - v1 * v + a2 * s1 * w1**2 + a3 * s2 * w2**2
    r1 = q1_damp - a5 * s12 * w2**2 + a7 * s1
    r2 = q2_damp + a5 * s12 * w1**2 + a8 * s2
    if torque is not None:  # (not added as zeros: the unloaded path stays bit for bit as it was)
        r1 = r1 + torque[0]
        r2 = r2 + torque[1]
    # D1 = [[a1, b, c], [b, a4, e], [c, e, a6]]: cofactors of the symmetric matrix.
    b, c, e = a2 * c1, a3 * c2, a5 * c12
    k00 = a4 * a6 - e * e
    k01 = c * e - b * a6
    k02 = b * e - c * a4
    k11 = a1 * a6 - c * c
    k12 = b * c - a1 * e
    k22 = a1 * a4 - b * b
    det = a1 * k00 + b * k01 + c * k02
    return ((k00 * r0 + k01 * r1 + k02 * r2) / det, (k01 * r0 + k11 * r1 + k12 * r2) / det,
            (k02 * r0 + k12 * r1 + k22 * r2) / det)


def _rhs_scalar(x, force, k, torque=None):
    """:func:`dynamics` for one state as a tuple of plain floats."""
    _, th1, th2, v, w1, w2 = x
    return (v, w1, w2, *_accelerations(th1, th2, v, w1, w2, force, k, math.sin, math.cos,
                                       torque))


def _rk4_scalar(x, force, h, substeps, k, torque=None):
    for _ in range(substeps):
        k1 = _rhs_scalar(x, force, k, torque)
        k2 = _rhs_scalar(tuple(xi + 0.5 * h * d for xi, d in zip(x, k1, strict=True)), force, k,
                         torque)
        k3 = _rhs_scalar(tuple(xi + 0.5 * h * d for xi, d in zip(x, k2, strict=True)), force, k,
                         torque)
        k4 = _rhs_scalar(tuple(xi + h * d for xi, d in zip(x, k3, strict=True)), force, k,
                         torque)
        x = tuple(xi + (h / 6.0) * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
                  for xi, d1, d2, d3, d4 in zip(x, k1, k2, k3, k4, strict=True))
    return x
