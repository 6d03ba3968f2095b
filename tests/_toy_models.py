"""Measurement and transition models that are not TDOA, for the contract suite (tests/test_contract.py):
a linear one (the Kalman filter is exact), a bearing one (angles: a wrapped residual and a circular
mean) and a constant-velocity transition (a 4-D state [x, y, vx, vy])."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from foxhunt.linalg import wrap_angle
from foxhunt.models.base import Linearization, register_model


class _ReportMixin:
    """The report path's members (models.base) of a toy without altitudes, position errors or calibration:
    the readings are the measurement itself."""

    @property
    def plain(self) -> bool:
        return False

    @property
    def calibrated(self) -> bool:
        return False

    def from_readings(self, readings):
        return np.asarray(readings, dtype=float)

    def calibrate(self, z, z_ref, s):
        raise TypeError("not calibrated")

    def at_altitudes(self, altitudes):
        return self

    def with_position_var(self, position_var):
        raise TypeError("no position errors")

    def position_variance(self):
        return None

    def noise_jacobian(self, lin):
        return None

    def height_noise_jacobian(self, lin):
        return None


@register_model("toy_linear")
@dataclass(frozen=True)
class LinearModel(_ReportMixin):
    """Each sensor i measures the emitter's offset p - s^i [m] with per-axis variance var_i [m^2]:
    h (..., 2N) linear in p (H = the stacked identities), R = diag(var_i I_2)."""

    var: np.ndarray  # (N,) [m^2]

    @property
    def n_sensors(self) -> int:
        return len(self.var)

    @property
    def dim(self) -> int:
        return 2 * len(self.var)

    @property
    def constant_noise(self) -> bool:
        return True

    def predict(self, p, s):
        return (p[..., None, :] - s).reshape(np.broadcast_shapes(p[..., None, :].shape, s.shape)[:-2] + (self.dim,))

    def jacobian(self, p, s):
        lead = np.broadcast_shapes(p.shape[:-1], s.shape[:-2])
        return np.broadcast_to(np.tile(np.eye(2), (self.n_sensors, 1)), lead + (self.dim, 2))

    def noise_cov(self, p=None, s=None):
        return np.diag(np.repeat(np.asarray(self.var, dtype=float), 2))

    def linearize(self, p, s):
        return Linearization(self.predict(p, s), self.jacobian(p, s), self.noise_cov(), None)

    def error_std(self, p=None, s=None):
        return np.sqrt(np.asarray(self.var, dtype=float))

    def measure(self, p, s, errors):
        """errors (..., N, 2) [m]: each sensor's error on each axis."""
        return self.predict(p, s) + errors.reshape(errors.shape[:-2] + (self.dim,)), self.linearize(p, s)

    def residual(self, z, h):
        return z - h

    def measurement_mean(self, h, weights):
        return np.einsum("j,...jk->...k", weights, h)

    def impossible(self, z, s):
        return np.zeros(z.shape[:-1], dtype=bool)

    def position_vjp(self, lin, g_jac, g_noise=None):
        return np.zeros(lin.h.shape[:-1] + (self.n_sensors, 2))  # H and R do not move with s

    def sensors(self, idx):
        return LinearModel(np.asarray(self.var)[idx])

    def runs(self, idx):
        return self


@register_model("toy_bearing")
@dataclass(frozen=True)
class BearingModel(_ReportMixin):
    """Each sensor i measures the bearing atan2(dy, dx) [rad] of d = p - s^i with std sigma_i [rad];
    the residual is wrapped to [-pi, pi) and the mean is the circular one. With rho = |d|:
    H_i = [-dy, dx] / rho^2, and F = g . H_i has dF/ds^i = -dF/dd."""

    sigma: np.ndarray  # (N,) [rad]

    @property
    def n_sensors(self) -> int:
        return len(self.sigma)

    @property
    def dim(self) -> int:
        return len(self.sigma)

    @property
    def constant_noise(self) -> bool:
        return True

    def predict(self, p, s):
        d = p[..., None, :] - s
        return np.arctan2(d[..., 1], d[..., 0])

    def jacobian(self, p, s):
        d = p[..., None, :] - s
        rho2 = np.sum(d * d, axis=-1)[..., None]
        return np.stack([-d[..., 1], d[..., 0]], axis=-1) / rho2

    def noise_cov(self, p=None, s=None):
        return np.diag(np.asarray(self.sigma, dtype=float) ** 2)

    def linearize(self, p, s):
        return Linearization(self.predict(p, s), self.jacobian(p, s), self.noise_cov(), p[..., None, :] - s)

    def error_std(self, p=None, s=None):
        return np.asarray(self.sigma, dtype=float)

    def measure(self, p, s, errors):
        return wrap_angle(self.predict(p, s) + errors), self.linearize(p, s)

    def residual(self, z, h):
        return wrap_angle(z - h)

    def measurement_mean(self, h, weights):
        return np.arctan2(
            np.einsum("j,...jk->...k", weights, np.sin(h)), np.einsum("j,...jk->...k", weights, np.cos(h))
        )

    def impossible(self, z, s):
        return np.zeros(z.shape[:-1], dtype=bool)

    def position_vjp(self, lin, g_jac, g_noise=None):
        d = lin.aux
        dx, dy = d[..., 0], d[..., 1]
        rho2 = dx * dx + dy * dy
        num = -g_jac[..., 0] * dy + g_jac[..., 1] * dx
        dfx = g_jac[..., 1] / rho2 - 2.0 * dx * num / rho2**2
        dfy = -g_jac[..., 0] / rho2 - 2.0 * dy * num / rho2**2
        return -np.stack([dfx, dfy], axis=-1)

    def sensors(self, idx):
        return BearingModel(np.asarray(self.sigma)[idx])

    def runs(self, idx):
        return self


@dataclass(frozen=True)
class ConstantVelocity:
    """State [x, y, vx, vy] [m, m/s]: x += v dt; a white acceleration of std accel_std [m/s^2] held over
    each interval, Q = sigma_a^2 G G^T with G = [dt^2/2 I; dt I] (the SPEC's moving-emitter model)."""

    accel_std: float
    ndim: int = 4

    @property
    def static(self) -> bool:
        return False

    def matrix(self, dt):
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        return f

    def function(self, state_mean, dt):
        return state_mean @ self.matrix(dt).T

    def covar(self, dt):
        g = np.vstack([0.5 * dt * dt * np.eye(2), dt * np.eye(2)])
        return self.accel_std**2 * g @ g.T
