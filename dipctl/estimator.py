"""State estimation: what the controllers see of the plant.

A scenario's ``measurement`` section says which state components are measured, with what
Gaussian noise, and how the controllers' state is formed from the measurements:

- ``true_state``: the controllers get the true state (full-state feedback; the default, and
  the measurements are not used);
- ``kalman``: a steady-state Kalman filter on the controllers' design model (the ZOH
  discretisation of the linearisation of ``plant``, not of ``true_plant``).

The filter is designed offline (python-control's ``dlqe``), for the model

.. math::

    x_{k+1} = A x_k + B (u_k + w_k), \\qquad y_k = C x_k + v_k,

with ``w_k`` a force noise on the cart (standard deviation ``process_noise`` N, held over a
sample: it stands for the pushes and the model errors the filter does not know) and ``v_k`` the
measurement noise (covariance ``diag(noise^2)`` of the measured components). Each sample it
predicts with the model and the input it applied, then corrects with the new measurement
(the "current" or filtered form, so the estimate the controller uses at sample k includes y_k):

.. math::

    \\hat x_k^- = A \\hat x_{k-1} + B u_{k-1}, \\qquad
    \\hat x_k = \\hat x_k^- + M (y_k - C \\hat x_k^-), \\qquad M = P C^T (C P C^T + R)^{-1},

where ``P`` is the steady-state prior covariance from the Riccati equation. python-control's
gain is that of the one-step predictor, ``L = A M``.
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np

__all__ = ["KalmanFilter", "kalman_filter", "scenario_kalman", "measurement_noise"]


@dataclass(frozen=True)
class KalmanFilter:
    """A steady-state Kalman filter in the filtered (current-estimate) form.

    Attributes
    ----------
    A : ndarray, shape (6, 6)
        Discrete state matrix of the design model.
    B : ndarray, shape (6, 1)
        Discrete input matrix (the cart force, N).
    measured : tuple of int
        Indices of the measured state components, ``C = I[measured]``.
    M : ndarray, shape (6, m)
        Filter gain: ``x_hat = prior + M (y - prior[measured])``.
    L : ndarray, shape (6, m)
        python-control's predictor gain (``A M``), kept for reference.
    P : ndarray, shape (6, 6)
        Steady-state covariance of the prior estimate's error (SI units squared).
    poles : ndarray, shape (6,)
        Eigenvalues of the error dynamics ``A - L C`` (inside the unit circle).
    """

    A: np.ndarray
    B: np.ndarray
    measured: tuple[int, ...]
    M: np.ndarray
    L: np.ndarray
    P: np.ndarray
    poles: np.ndarray

    def __post_init__(self) -> None:
        # An index array made once: a list built per call doubled the cost of correct().
        object.__setattr__(self, "_index", np.array(self.measured, dtype=np.intp))

    def predict(self, x_est: np.ndarray, u: float) -> np.ndarray:
        """The prior for the next sample, ``A x_est + B u``; shape (6,)."""
        return self.A @ x_est + self.B[:, 0] * u

    def correct(self, prior: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The estimate given the measurement ``y`` (m,) of the measured components; (6,)."""
        return prior + self.M @ (y - prior[self._index])


def kalman_filter(A, B, measured, noise_std, process_noise) -> KalmanFilter:
    """Design the steady-state Kalman filter of a linear model with a force noise.

    Parameters
    ----------
    A : array_like, shape (6, 6)
    B : array_like, shape (6, 1)
        Discrete-time model; the process noise enters through ``B``.
    measured : sequence of int
        Measured state components (``C`` is those rows of the identity).
    noise_std : array_like, shape (m,)
        Standard deviation of each measurement's noise (SI units), all > 0.
    process_noise : float
        Standard deviation of the force noise ``w_k`` on the cart, N, > 0.

    Returns
    -------
    KalmanFilter
    """
    A = np.asarray(A, float)
    B = np.asarray(B, float).reshape(A.shape[0], -1)
    measured = tuple(int(i) for i in measured)
    C = np.eye(A.shape[0])[list(measured)]
    R = np.diag(np.asarray(noise_std, float) ** 2)
    QN = np.array([[float(process_noise) ** 2]])
    L, P, poles = control.dlqe(A, B, C, QN, R)
    P = np.asarray(P, float)
    M = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
    return KalmanFilter(A=A, B=B, measured=measured, M=M, L=np.asarray(L, float), P=P,
                        poles=np.asarray(poles))


def scenario_kalman(scenario) -> KalmanFilter | None:
    """The scenario's Kalman filter (on its design model), or ``None`` for ``true_state``."""
    meas = scenario.measurement
    if meas.estimator != "kalman":
        return None
    from dipctl.design import linear_model

    model = linear_model(scenario)
    return kalman_filter(model.A, model.B, meas.measured_indices(), meas.noise_std(),
                         meas.process_noise)


def measurement_noise(scenario, samples: int) -> np.ndarray:
    """The noise added to the measurements of each sample, shape (samples, m), SI units.

    Drawn from ``measurement.seed`` alone, so every controller of a scenario sees the same noise
    (``numpy.random.default_rng(seed).standard_normal((samples, m))`` times the deviations).
    """
    meas = scenario.measurement
    rng = np.random.default_rng(meas.seed)
    return rng.standard_normal((samples, len(meas.states))) * meas.noise_std()
