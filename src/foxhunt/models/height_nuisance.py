"""The planners' measurement model when the emitter's height is unknown: the filter's model with
R_eff = R + var_z g g^T, g = dh/dz_e (estimators.height: the bank of filters over the height, its bound
and the math)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from foxhunt.models.base import Linearization, register_model
from foxhunt.models.tdoa import TdoaModel, slant_ranges


def height_jacobian(p: np.ndarray, s: np.ndarray, z_uav: np.ndarray, z_e) -> np.ndarray:
    """g = dh/dz_e (..., N-1) [1]: g_j = w^j - w^1, w^i = (z^i - z_e) / r^i (0 where r^i = 0).
    p (..., 2), s (..., N, 2), z_uav (N,) or (..., N) [m], z_e [m] (scalar or broadcast to (..., 1))."""
    return _height_rows(_slopes(slant_ranges(p, s, z_uav, z_e), np.asarray(z_uav, dtype=float) - z_e))


def _slopes(r: np.ndarray, dz: np.ndarray) -> np.ndarray:
    """w^i = dz_i / r^i (..., N), 0 where r^i = 0."""
    return np.divide(dz, r, out=np.zeros(np.broadcast_shapes(r.shape, np.shape(dz))), where=r > 0.0)


def _height_rows(w: np.ndarray) -> np.ndarray:
    return w[..., 1:] - w[..., :1]


@register_model("height_nuisance")
@dataclass(frozen=True)
class HeightNuisanceModel:
    """The planners' model with the height unknown: `base` (the filter's model, the emitter at the
    height posterior's mean) with R_eff = R + var_z g g^T (module doc), var_z (M,) [m^2] the height's
    posterior variance per run (the first axis of every argument is the run axis).

    position_vjp: through R_eff, dF/dg = 2 var_z (dF/dR_eff) g, and g_j = w^j - w^1 with
    dw^i/ds^i = (w^i / r^i) u^i (r^i the slant range, u^i the horizontal unit vector), so
    dF/ds^i gains (dF/dw^i) (w^i / r^i) u^i with dF/dw^1 = -sum_j (dF/dg)_j, dF/dw^j = (dF/dg)_j."""

    base: TdoaModel
    height_var: np.ndarray  # (M,) or () [m^2]

    @classmethod
    def over(cls, model, height_var) -> HeightNuisanceModel:
        """The nuisance model over `model`'s filter model (model itself, or the base of a nuisance
        model: the height's variance replaces, never adds to, an earlier one)."""
        return cls(model.base if isinstance(model, cls) else model, height_var)

    @property
    def n_sensors(self) -> int:
        return self.base.n_sensors

    @property
    def dim(self) -> int:
        return self.base.dim

    @property
    def constant_noise(self) -> bool:
        return False

    def _var(self, lead: tuple) -> np.ndarray:
        v = np.asarray(self.height_var, dtype=float)
        return v.reshape(v.shape + (1,) * (len(lead) - v.ndim)) if lead else v

    def predict(self, p, s):
        return self.base.predict(p, s)

    def jacobian(self, p, s):
        return self.base.jacobian(p, s)

    def linearize(self, p: np.ndarray, s: np.ndarray) -> Linearization:
        """h, H and R_eff (..., m, m); aux (base's linearization, w (..., N), var_z broadcast)."""
        lin = self.base.linearize(p, s)
        u, r = lin.aux[0], lin.aux[1]
        w = _slopes(r, self.base.altitudes - self.base.emitter_altitude)
        g = _height_rows(w)
        var = self._var(lin.h.shape[:-1])
        noise = lin.noise + var[..., None, None] * g[..., :, None] * g[..., None, :]
        return Linearization(lin.h, lin.jac, noise, (lin, w, var, u, r))

    def noise_cov(self, p, s):
        return self.linearize(p, s).noise

    def residual(self, z, h):
        return self.base.residual(z, h)

    def measurement_mean(self, h, weights):
        return self.base.measurement_mean(h, weights)

    def impossible(self, z, s):
        return self.base.impossible(z, s)

    def error_std(self, p=None, s=None):
        return self.base.error_std(p, s)

    def measure(self, p, s, errors):
        return self.base.measure(p, s, errors)

    def position_vjp(self, lin: Linearization, g_jac: np.ndarray, g_noise: np.ndarray | None = None) -> np.ndarray:
        """dF/ds (..., N, 2) from dF/dH and dF/dR_eff (class doc)."""
        base_lin, w, var, u, r = lin.aux
        out = self.base.position_vjp(base_lin, g_jac, None if self.base.constant_noise else g_noise)
        if g_noise is None:
            return out
        g = _height_rows(w)
        gg = np.broadcast_to(g_noise, g.shape + g.shape[-1:])
        dg = 2.0 * var[..., None] * np.sum(0.5 * (gg + np.swapaxes(gg, -1, -2)) * g[..., None, :], axis=-1)
        dw = np.concatenate([-np.sum(dg, axis=-1, keepdims=True), dg], axis=-1)  # (..., N)
        scale = np.divide(w, r, out=np.zeros_like(w * r), where=r > 0.0)
        return out + (dw * scale)[..., None] * u

    @property
    def plain(self) -> bool:
        return False

    @property
    def calibrated(self) -> bool:
        return self.base.calibrated

    def from_readings(self, readings):
        return self.base.from_readings(readings)

    def calibrate(self, z, z_ref, s):
        return self.base.calibrate(z, z_ref, s)

    def at_altitudes(self, altitudes):
        return HeightNuisanceModel(self.base.at_altitudes(altitudes), self.height_var)

    def with_position_var(self, position_var):
        return HeightNuisanceModel(self.base.with_position_var(position_var), self.height_var)

    def position_variance(self):
        return self.base.position_variance()

    def noise_jacobian(self, lin: Linearization) -> np.ndarray:
        """dR_eff/dp (..., 2, m, m) [m]: base's dR/dp (if any) + var_z (dg g^T + g dg^T), with
        dg/dp from dw^i/dp = -(w^i / r^i) u^i."""
        base_lin, w, var, u, r = lin.aux
        scale = np.divide(w, r, out=np.zeros_like(w * r), where=r > 0.0)
        dw = -scale[..., None, :] * np.moveaxis(u, -1, -2)  # (..., 2, N): d w^i / d p_a
        dg = _height_rows(dw)  # (..., 2, m)
        g = _height_rows(w)[..., None, :]  # (..., 1, m)
        outer = dg[..., :, None] * g[..., None, :] + g[..., :, None] * dg[..., None, :]  # (..., 2, m, m)
        out = var[..., None, None, None] * outer
        base = self.base.noise_jacobian(base_lin)
        return out if base is None else out + base

    def height_noise_jacobian(self, lin: Linearization) -> np.ndarray:
        raise TypeError(
            "HeightNuisanceModel: the emitter's height is integrated out here (the planners' model), "
            "not a parameter: take the base model's"
        )

    def sensors(self, idx):
        return HeightNuisanceModel(self.base.sensors(idx), self.height_var)

    def runs(self, idx):
        v = np.asarray(self.height_var)
        return HeightNuisanceModel(self.base.runs(idx), v if v.ndim == 0 else v[idx])


# Planners that evaluate the model on axes other than the runs first (mission's and clairvoyant's
# multistart: one run's starts as the batch): they get the prior's height variance, the same for every run.
