"""The Gaussian state (mean and covariance) and its prediction, shared by the Gaussian filters
and the default of `register_estimator`."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from foxhunt.linalg import symmetrize


class GaussianState(NamedTuple):
    """State of a Gaussian filter (EKF, IEKF, UKF)."""

    mean: np.ndarray  # (M, 2) [m]
    cov: np.ndarray  # (M, 2, 2) [m^2]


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
    m = len(run_indices)
    return GaussianState(np.broadcast_to(prior_mean, (m, 2)).copy(), np.broadcast_to(prior_cov, (m, 2, 2)).copy())


def gaussian_predict(state: GaussianState, q, params) -> GaussianState:
    return state._replace(cov=ekf_predict(state.cov, q))


def gaussian_reset(state: GaussianState, idx, prior_mean, prior_cov, params) -> GaussianState:
    mean, cov = state.mean.copy(), state.cov.copy()
    mean[idx], cov[idx] = prior_mean, prior_cov
    return GaussianState(mean, cov)
