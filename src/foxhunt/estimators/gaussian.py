"""The Gaussian state (mean and covariance) and its prediction, shared by the Gaussian filters
and the default of `register_estimator`."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from foxhunt.linalg import symmetrize
from foxhunt.models.transition import TransitionModel, predict_gaussian


class GaussianState(NamedTuple):
    """State of a Gaussian filter (EKF, IEKF, UKF)."""

    mean: np.ndarray  # (M, n), position [m] first (n = 2: the static emitter)
    cov: np.ndarray  # (M, n, n)


def ekf_predict(cov: np.ndarray, q: np.ndarray | float = 0.0) -> np.ndarray:
    """Prediction for a stationary emitter: the mean is unchanged, P^- = P + Q.

    cov (M, 2, 2) [m^2]; q a scalar (Q = q I) or (2, 2) or (M, 2, 2) [m^2].
    """
    q = np.asarray(q, dtype=float)
    if q.ndim == 0:
        if q == 0.0:
            return cov
        q = q * np.eye(2)
    return symmetrize(cov + q)


def gaussian_init(prior_mean, prior_cov, run_indices, seed, params) -> GaussianState:
    m, n = len(run_indices), np.shape(prior_mean)[-1]
    return GaussianState(np.broadcast_to(prior_mean, (m, n)).copy(), np.broadcast_to(prior_cov, (m, n, n)).copy())


def gaussian_predict(state: GaussianState, transition: TransitionModel, dt: float, params) -> GaussianState:
    """The Kalman prediction over dt [s] (models.transition.predict_gaussian): f(mean), F P F^T + Q(dt)."""
    mean, cov = predict_gaussian(state.mean, state.cov, transition, dt)
    return state._replace(mean=mean, cov=cov)


def gaussian_reset(state: GaussianState, idx, prior_mean, prior_cov, params) -> GaussianState:
    mean, cov = state.mean.copy(), state.cov.copy()
    mean[idx], cov[idx] = prior_mean, prior_cov
    return GaussianState(mean, cov)
