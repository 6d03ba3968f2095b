"""TDOA measurement model (SPEC section 1).

Shapes: M runs, N UAVs. Emitter positions p (M, 2) [m]; UAV horizontal
positions s (M, N, 2) [m]; UAV altitudes z_uav (N,) or (M, N) [m]; emitter
altitude z_e [m]. UAV 1 (index 0) is the TDOA reference.
"""

from __future__ import annotations

import numpy as np

SPEED_OF_LIGHT = 299_792_458.0  # m/s


def slant_ranges(p: np.ndarray, s: np.ndarray, z_uav: np.ndarray, z_e: float = 0.0) -> np.ndarray:
    """Slant ranges r^i = sqrt(|p - s^i|^2 + (z^i - z_e)^2); -> (M, N) [m].

    Altitudes enter exactly; z^i = z_e is the plain 2-D model.
    """
    return _norm3(p[..., None, :] - s, np.asarray(z_uav, dtype=float) - z_e)


def _norm3(d: np.ndarray, dz: np.ndarray) -> np.ndarray:
    """sqrt(dx^2 + dy^2 + dz^2); d (..., 2), dz broadcast to d[..., 0].

    Entry by entry, not np.sum over the last axis (a reduction over length 2 is slow).
    """
    dx, dy = d[..., 0], d[..., 1]
    return np.sqrt(dx * dx + dy * dy + dz * dz)


def range_differences(r: np.ndarray) -> np.ndarray:
    """Range differences against UAV 1, r^1 - r^j for j = 2..N; r (M, N) -> (M, N-1) [m]."""
    return r[..., :1] - r[..., 1:]


def predict(p: np.ndarray, s: np.ndarray, z_uav: np.ndarray, z_e: float = 0.0) -> np.ndarray:
    """Noise-free measurement h(p) = [r^1 - r^j]_{j=2..N}; -> (M, N-1) [m]."""
    return range_differences(slant_ranges(p, s, z_uav, z_e))


def unit_vectors(p: np.ndarray, s: np.ndarray, z_uav: np.ndarray, z_e: float = 0.0):
    """Horizontal part of the unit line-of-sight vectors u^i = (p - s^i) / r^i.

    Returns u (M, N, 2) [1] and the slant ranges r (M, N) [m].
    """
    d = p[..., None, :] - s
    r = _norm3(d, np.asarray(z_uav, dtype=float) - z_e)
    return d / r[..., None], r


def jacobian(p: np.ndarray, s: np.ndarray, z_uav: np.ndarray, z_e: float = 0.0) -> np.ndarray:
    """Jacobian of h with respect to p: row j is u^1 - u^j; -> H (M, N-1, 2) [1]."""
    u, _ = unit_vectors(p, s, z_uav, z_e)
    return jacobian_from_units(u)


def jacobian_from_units(u: np.ndarray) -> np.ndarray:
    """H from the unit vectors u (M, N, 2) of `unit_vectors`: row j is u^1 - u^j; -> (M, N-1, 2)."""
    return u[..., :1, :] - u[..., 1:, :]


def noise_covariance(n_uav: int, sigma_toa: float, c: float = SPEED_OF_LIGHT) -> np.ndarray:
    """R = (c sigma_toa)^2 (I + 1 1^T), (N-1, N-1) [m^2].

    Every range difference shares UAV 1's TOA noise, hence the all-ones term;
    for N = 2 this is the 1x1 matrix 2 (c sigma_toa)^2.
    """
    m = n_uav - 1
    return (c * sigma_toa) ** 2 * (np.eye(m) + np.ones((m, m)))


def measure(r_true: np.ndarray, toa_noise: np.ndarray, c: float = SPEED_OF_LIGHT) -> np.ndarray:
    """Range differences from noisy TOAs, in metres.

    The TOAs are t^i = t_0 + r^i / c + n^i; the unknown emission time t_0 cancels
    in c (t^1 - t^j) = (r^1 - r^j) + c (n^1 - n^j), which is evaluated in exactly
    this order (so another implementation can reproduce it to the last bit).
    r_true (M, N) [m], toa_noise (M, N) [s] -> z (M, N-1) [m].
    """
    return range_differences(r_true) + c * (toa_noise[..., :1] - toa_noise[..., 1:])


def toa_differences(toa: np.ndarray, c: float = SPEED_OF_LIGHT) -> np.ndarray:
    """Range differences from recorded TOAs: z_j = c (t^1 - t^j), the first TOA the reference.

    toa (..., n) [s], any common epoch -> z (..., n-1) [m].
    """
    toa = np.asarray(toa, dtype=float)
    return c * (toa[..., :1] - toa[..., 1:])
