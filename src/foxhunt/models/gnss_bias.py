"""UAV GNSS biases as filter states: the transition and the measurement over [x, b^1..b^N].

UAV i reports s^i while it is at s^i - e^i, e^i = w^i + b^i (sim.sensor_errors): w^i white,
b^i a first-order Gauss-Markov bias, b_k = phi b_{k-1} + sigma_b sqrt(1 - phi^2) xi_k with
phi = exp(-T / tau), stationary std sigma_b per horizontal axis. A filter that folds b into R
(R + J_s Sigma_b J_s^T, independent from step to step) is overconfident: b does not average out.
Here b is part of the state, after the emitter's (position first, `transition.POSITION_MAPPING`):
x = [p (2), ..., b^1 (2), ..., b^N (2)], n = n_0 + 2N.

- `GnssBiasTransition`: the emitter's transition on the first n_0 components, and per bias
  component F = phi, Q = (1 - phi^2) sigma_b^2 (so the bias's variance stays sigma_b^2 a priori).
- `GnssBiasMeasurement`: h(x; s) = h_0(p; s - B) (B the N x 2 biases: the UAVs are where they
  report minus their bias), Jacobian [H_0, 0, -J_s] with J_s = dh/ds at the corrected positions
  (models.noisy_tdoa.sensor_jacobian), and R the white part only: R_0 + J_s Sigma_w J_s^T.
  `consider` makes it a Schmidt-Kalman (consider) measurement: the gain's rows of b are zero, so
  b's mean and covariance are not updated while P_xb carries their correlation (kalman.ekf_gain).

Planners plan on the position marginal with the 2-D model `planning` (R + J_s (Sigma_w + Sigma_b)
J_s^T, the bias's prior variance folded in); the split and collapse tests of the Gaussian-sum filter
use it too (`position_model`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import block_diag

from foxhunt.models.base import Linearization
from foxhunt.models.noisy_tdoa import NoisyTdoaModel, sensor_jacobian
from foxhunt.models.transition import TransitionModel


def bias_components(bias_std: np.ndarray, bias_tau: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Per bias component (2N,), UAV by UAV, x then y: phi = exp(-dt / tau) and the driving noise's
    variance (1 - phi^2) sigma_b^2 [m^2]; bias_std, bias_tau (N,) [m], [s]."""
    phi = np.repeat(np.exp(-dt / np.asarray(bias_tau, dtype=float)), 2)
    return phi, (1.0 - phi * phi) * np.repeat(np.asarray(bias_std, dtype=float) ** 2, 2)


@dataclass(frozen=True)
class GnssBiasTransition:
    """`base` (the emitter's transition, n_0 components) followed by the N UAVs' Gauss-Markov biases
    (module doc); bias_std, bias_tau (N,) [m], [s] (tau inf: a constant bias)."""

    base: TransitionModel
    bias_std: np.ndarray
    bias_tau: np.ndarray

    @property
    def ndim(self) -> int:
        return self.base.ndim + 2 * len(self.bias_std)

    @property
    def static(self) -> bool:
        return False

    def function(self, state_mean: np.ndarray, dt: float) -> np.ndarray:
        n0 = self.base.ndim
        phi, _ = bias_components(self.bias_std, self.bias_tau, dt)
        return np.concatenate([self.base.function(state_mean[..., :n0], dt), state_mean[..., n0:] * phi], axis=-1)

    def matrix(self, dt: float) -> np.ndarray:
        return block_diag(self.base.matrix(dt), np.diag(bias_components(self.bias_std, self.bias_tau, dt)[0]))

    def covar(self, dt: float) -> np.ndarray:
        return block_diag(self.base.covar(dt), np.diag(bias_components(self.bias_std, self.bias_tau, dt)[1]))


@dataclass(frozen=True)
class GnssBiasMeasurement:
    """The measurement of states [x, b] (module doc). `base`: the white part's model (position_var =
    sigma_w^2); `planning`: the 2-D model with the bias's variance folded into R (what the planners
    and the mixture's split tests see); ndim: n, the state's size (the biases are its last 2N);
    consider: a Schmidt-Kalman measurement (the biases are not updated)."""

    base: NoisyTdoaModel
    planning: NoisyTdoaModel
    ndim: int
    consider: bool = False

    @property
    def n_sensors(self) -> int:
        return self.base.n_sensors

    @property
    def dim(self) -> int:
        return self.base.dim

    @property
    def constant_noise(self) -> bool:
        return False

    @property
    def plain(self) -> bool:
        return False

    @property
    def considered(self) -> int:
        """The number of trailing state components the update leaves alone (2N when consider, else 0)."""
        return 2 * self.n_sensors if self.consider else 0

    def position_model(self) -> NoisyTdoaModel:
        return self.planning

    def _split(self, x: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The position (..., 2) and the corrected sensor positions s - B (..., N, 2) of states x (..., n)."""
        n = self.n_sensors
        b = x[..., self.ndim - 2 * n :].reshape(x.shape[:-1] + (n, 2))
        return x[..., :2], s - b

    def linearize(self, x: np.ndarray, s: np.ndarray) -> Linearization:
        """h, [H_0, 0, -J_s] (..., m, n) and R at the corrected positions; aux the base's Linearization."""
        p, s_true = self._split(x, s)
        lin = self.base.linearize(p, s_true)
        aux: Any = lin.aux  # NoisyTdoaModel's (u, r, da/dr)
        js = sensor_jacobian(aux[0])  # (..., m, N, 2)
        js = js.reshape(js.shape[:-2] + (-1,))
        gap = np.zeros(lin.jac.shape[:-1] + (self.ndim - 2 - 2 * self.n_sensors,))
        return Linearization(lin.h, np.concatenate([lin.jac, gap, -js], axis=-1), lin.noise, lin)

    def predict(self, x: np.ndarray, s: np.ndarray) -> np.ndarray:
        return self.base.predict(*self._split(x, s))

    def jacobian(self, x: np.ndarray, s: np.ndarray) -> np.ndarray:
        return self.linearize(x, s).jac

    def noise_cov(self, x: np.ndarray, s: np.ndarray) -> np.ndarray:
        return self.base.noise_cov(*self._split(x, s))

    def error_std(self, x: np.ndarray, s: np.ndarray) -> np.ndarray:
        return self.base.error_std(*self._split(x, s))

    def residual(self, z: np.ndarray, h: np.ndarray) -> np.ndarray:
        return self.base.residual(z, h)

    def measurement_mean(self, h: np.ndarray, weights: np.ndarray) -> np.ndarray:
        return self.base.measurement_mean(h, weights)

    def impossible(self, z: np.ndarray, s: np.ndarray) -> np.ndarray:
        """The planning model's test (its margin holds the bias's variance: s is as reported)."""
        return self.planning.impossible(z, s)

    def runs(self, idx: np.ndarray) -> GnssBiasMeasurement:
        base, planning = self.base.runs(idx), self.planning.runs(idx)
        if base is self.base and planning is self.planning:
            return self
        return GnssBiasMeasurement(base, planning, self.ndim, self.consider)


def bias_prior(prior_mean: np.ndarray, prior_cov: np.ndarray, bias_std: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The prior over [x, b]: the emitter's (n_0,), (n_0, n_0), and b ~ N(0, sigma_b^2 I) independent of it
    (the bias's stationary law); bias_std (N,) [m]."""
    var = np.repeat(np.asarray(bias_std, dtype=float) ** 2, 2)
    return np.r_[np.asarray(prior_mean, dtype=float), np.zeros(len(var))], block_diag(prior_cov, np.diag(var))
