"""The Fisher information of one Gaussian measurement, for the bounds (sim.metrics, sim.sensor_errors,
estimators.height): the mean's term and, where R depends on the parameters, its spread's.

Shapes: leading axes broadcast (runs first); m measurements, d parameters (2: the position; 3 with
the emitter's height).
"""

from __future__ import annotations

import numpy as np


def gaussian_information(jac: np.ndarray, noise: np.ndarray, dnoise: np.ndarray | None = None) -> np.ndarray:
    """Fisher information about p of one measurement z ~ N(h(p), R(p)):
      J_ab = (dh/dp_a)^T R^-1 (dh/dp_b) + 1/2 tr(R^-1 dR/dp_a R^-1 dR/dp_b)
    (the second term is the information in the spread of z, present when R depends on p).
    jac (..., m, 2) = H, noise (..., m, m) = R [m^2], dnoise (..., 2, m, m) = dR/dp [m] or None
    (R does not depend on p). -> (..., 2, 2) [1/m^2]."""
    info = np.swapaxes(jac, -1, -2) @ np.linalg.solve(np.broadcast_to(noise, jac.shape[:-2] + noise.shape[-2:]), jac)
    if dnoise is None:
        return info
    a = np.linalg.solve(np.broadcast_to(noise[..., None, :, :], dnoise.shape), dnoise)  # R^-1 dR/dp_a
    return info + 0.5 * np.einsum("...aij,...bji->...ab", a, a)
