"""Estimators of the emitter position (SPEC section 2).

Pure functions over batches: means (M, 2) [m], covariances (M, 2, 2) [m^2].
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import measurement
from .linalg import joseph_update, psd_solve, symmetrize


class Update(NamedTuple):
    """Result of one measurement update."""

    mean: np.ndarray  # (M, 2) [m]
    cov: np.ndarray  # (M, 2, 2) [m^2]
    innovation: np.ndarray  # (M, N-1) [m]
    innovation_cov: np.ndarray  # (M, N-1, N-1) [m^2]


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


def ekf_update(
    mean: np.ndarray,
    cov: np.ndarray,
    z: np.ndarray,
    s: np.ndarray,
    z_uav: np.ndarray,
    z_e: float,
    r: np.ndarray,
) -> Update:
    """EKF update with range differences z (M, N-1) [m] taken at UAV positions s (M, N, 2).

    nu = z - h(p_hat), S = H P H^T + R, K = P H^T S^-1 (by solving with S),
    p_hat += K nu, P = (I - K H) P (I - K H)^T + K R K^T, symmetrized.
    """
    h = measurement.jacobian(mean, s, z_uav, z_e)
    nu = z - measurement.predict(mean, s, z_uav, z_e)
    hp = h @ cov
    s_cov = hp @ np.swapaxes(h, -1, -2) + r
    gain = np.swapaxes(psd_solve(s_cov, hp), -1, -2)  # K = (S^-1 H P)^T since S, P symmetric
    new_mean = mean + (gain @ nu[..., None])[..., 0]
    new_cov = joseph_update(cov, gain, h, r)
    return Update(new_mean, new_cov, nu, s_cov)


def normalized_innovation_squared(nu: np.ndarray, s_cov: np.ndarray) -> np.ndarray:
    """nu^T S^-1 nu per run; nu (M, m), s_cov (M, m, m) -> (M,)."""
    return np.sum(nu * psd_solve(s_cov, nu[..., None])[..., 0], axis=-1)
