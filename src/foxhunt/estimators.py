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
    u, ranges = measurement.unit_vectors(mean, s, z_uav, z_e)  # one pass for H and h(p_hat)
    h = measurement.jacobian_from_units(u)
    nu = z - measurement.range_differences(ranges)
    if h.shape[-2] == 1 and cov.shape[-1] == 2:
        gain, s_cov = _gain_2x1(cov, h, r)
        new_mean = mean + gain[..., 0] * nu  # K nu with K (M, 2, 1), nu (M, 1)
    else:
        hp = h @ cov
        s_cov = hp @ np.swapaxes(h, -1, -2) + r
        gain = np.swapaxes(psd_solve(s_cov, hp), -1, -2)  # K = (S^-1 H P)^T since S, P symmetric
        new_mean = mean + (gain @ nu[..., None])[..., 0]
    new_cov = joseph_update(cov, gain, h, r)
    return Update(new_mean, new_cov, nu, s_cov)


def _gain_2x1(cov: np.ndarray, h: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K (M, 2, 1) and S (M, 1, 1) for one measurement (N = 2): g = P h^T, S = h g + r, K = g / S."""
    a, b, d = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    h0, h1 = h[..., 0, 0], h[..., 0, 1]
    g0, g1 = a * h0 + b * h1, b * h0 + d * h1
    s = h0 * g0 + h1 * g1 + r[..., 0, 0]
    gain = np.empty(s.shape + (2, 1))
    gain[..., 0, 0] = g0 / s
    gain[..., 1, 0] = g1 / s
    return gain, s[..., None, None]


def normalized_innovation_squared(nu: np.ndarray, s_cov: np.ndarray) -> np.ndarray:
    """nu^T S^-1 nu per run; nu (M, m), s_cov (M, m, m) -> (M,)."""
    return np.sum(nu * psd_solve(s_cov, nu[..., None])[..., 0], axis=-1)
