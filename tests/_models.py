"""The measurement model of the tests' hand-made scenes."""

from __future__ import annotations

import math

import numpy as np

from foxhunt.models.tdoa import SPEED_OF_LIGHT, TdoaModel


def tdoa_model(z_uav, z_e: float, r: np.ndarray, c: float = SPEED_OF_LIGHT) -> TdoaModel:
    """The TdoaModel of UAV altitudes z_uav [m] and emitter altitude z_e [m] whose R is r.

    r must be a TDOA covariance (c sigma)^2 (I + 1 1^T) (the tests' independent ref_r); sigma
    is read off it, and the model's own R is checked against r.
    """
    r = np.asarray(r, dtype=float)
    model = TdoaModel(np.asarray(z_uav, dtype=float), math.sqrt(r[0, 0] / 2.0) / c, z_e, c)
    np.testing.assert_allclose(model.noise_cov(), r, rtol=1e-13, atol=0)
    return model
