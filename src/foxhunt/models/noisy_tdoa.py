"""TDOA with geometry-dependent noise: range-dependent TOA noise and UAV position errors.

Both error sources give each UAV i an error variance a_i, in m^2 of range, that depends on its
own slant range r^i only (z^i - z_e fixed):

- Range-dependent TOA noise. The TOA error of a matched-filter (or cross-correlation) receiver
  has sigma_i = 1 / (2 pi B_rms sqrt(SNR_i)) (the Cramer-Rao bound of a delay), and with a
  path loss SNR_i = SNR_ref (r_ref / r^i)^n (n = 2 in free space) this is
    sigma_i = sigma_toa (r^i / r_ref)^(n/2),   v_i = (c sigma_i)^2 = (c sigma_toa)^2 (r^i / r_ref)^n,
  sigma_toa the TOA error at the reference range r_ref.
- UAV position errors. A UAV that reports s^i while it is at s^i - e^i (horizontal GNSS error
  e^i ~ N(0, sigma_s,i^2 I_2)) measures h(p; s - e) = h(p; s) - J_s e to first order, with
  J_s = dh/ds: dh_j/ds^1 = -u^1, dh_j/ds^j = u^j (u^i the horizontal part of the unit
  line-of-sight vector). Projected into the measurement covariance (Ho, Lu & Kovavisaruch,
  IEEE TSP 55(2), 2007): R_eff = R + J_s Sigma_s J_s^T, and J_s Sigma_s J_s^T has the same
  structure as the TOA noise's, with per-UAV variance sigma_s,i^2 |u^i|^2 = sigma_s,i^2 (1 - dz_i^2 / r_i^2).

So a_i(r) = (c sigma_toa)^2 (r / r_ref)^n + sigma_s,i^2 (1 - dz_i^2 / r^2) and
  R = a_1 1 1^T + diag(a_2, ..., a_N)   ((N-1) x (N-1): every difference shares UAV 1's error),
  da_i/dr = n v_i / r + 2 sigma_s,i^2 dz_i^2 / r^3,  dr^i/dp = u^i,  dr^i/ds^i = -u^i.
With n = 0 and sigma_s = 0 this is TdoaModel's constant R.

Shapes as models.tdoa: p (..., 2) [m], s (..., N, 2) [m]; R (..., N-1, N-1) [m^2].
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from foxhunt.models.base import Linearization, register_model
from foxhunt.models.tdoa import (
    TdoaModel,
    impossible_range_differences,
    jacobian_from_units,
    measure,
    range_differences,
    slant_ranges,
    unit_vectors,
)

MIN_RANGE = 1.0  # m: the ranges are floored here in the noise (a UAV on top of the emitter does not get R = 0)
# impossible(): the largest range at which the noise is evaluated for the plausibility margin (the
# emitter's position is not known there); beyond it a range difference is implausible anyway.
IMPOSSIBLE_RANGE = 1e5  # m


def uav_variances(
    r: np.ndarray,
    dz2: np.ndarray | float,
    sigma_toa: float,
    c: float,
    reference_range: float,
    path_loss_exponent: float,
    position_var: np.ndarray | float,
) -> tuple[np.ndarray, np.ndarray]:
    """Each UAV's error variance a_i and da_i/dr (module doc).

    r (..., N) slant ranges [m], dz2 (N,) or (..., N) (z^i - z_e)^2 [m^2], sigma_toa [s] at
    reference_range [m], c [m/s], path_loss_exponent n [1], position_var (N,) or scalar: the
    per-axis variance of each UAV's horizontal position error [m^2]. -> a (..., N) [m^2],
    da/dr (..., N) [m]."""
    rr = np.maximum(r, MIN_RANGE)
    v = (c * sigma_toa) ** 2 * (rr / reference_range) ** path_loss_exponent
    dv = np.where(r > MIN_RANGE, path_loss_exponent * v / rr, 0.0)
    q = np.asarray(position_var, dtype=float)
    if not np.any(q):
        return v, dv
    return v + q * (1.0 - dz2 / (rr * rr)), dv + np.where(r > MIN_RANGE, 2.0 * q * dz2 / rr**3, 0.0)


def covariance_from_variances(a: np.ndarray) -> np.ndarray:
    """R = a_1 1 1^T + diag(a_2..a_N); a (..., N) [m^2] -> (..., N-1, N-1) [m^2]."""
    m = a.shape[-1] - 1
    r = np.broadcast_to(a[..., :1, None], a.shape[:-1] + (m, m)).copy()
    idx = np.arange(m)
    r[..., idx, idx] += a[..., 1:]
    return r


def variance_gradient(g_noise: np.ndarray) -> np.ndarray:
    """dF/da (..., N) from dF/dR = g_noise (..., N-1, N-1) for R = covariance_from_variances(a):
    dF/da_1 = sum of all entries, dF/da_j = (dF/dR)_jj."""
    return np.concatenate(
        [np.sum(g_noise, axis=(-2, -1))[..., None], np.diagonal(g_noise, axis1=-2, axis2=-1)], axis=-1
    )


def sensor_jacobian(u: np.ndarray) -> np.ndarray:
    """J_s = dh/ds (..., N-1, N, 2) from the unit vectors u (..., N, 2): dh_j/ds^1 = -u^1, dh_j/ds^j = u^j."""
    m = u.shape[-2] - 1
    js = np.zeros(u.shape[:-2] + (m, m + 1, 2))
    js[..., :, 0, :] = -u[..., None, 0, :]
    idx = np.arange(m)
    js[..., idx, idx + 1, :] = u[..., 1:, :]
    return js


@register_model("noisy_tdoa")
@dataclass(frozen=True)
class NoisyTdoaModel(TdoaModel):
    """TdoaModel whose R depends on the geometry (module doc): a `MeasurementModel` with
    constant_noise False. reference_range r_ref [m] and path_loss_exponent n give the TOA noise
    sigma_toa (r / r_ref)^(n/2); position_var (N,) [m^2] is the per-axis variance of each UAV's
    reported horizontal position (0: exact positions), projected into R."""

    reference_range: float = 1000.0  # r_ref [m]
    path_loss_exponent: float = 0.0  # n [1]
    position_var: np.ndarray | float = 0.0  # (N,) or scalar [m^2]

    def __post_init__(self) -> None:
        super().__post_init__()
        q = np.asarray(
            self.position_var, dtype=float
        )  # (N,), or per measurement (L, N) as the altitudes (fit.TdoaHistory)
        object.__setattr__(
            self, "position_var", np.broadcast_to(q, self.altitudes.shape[-1:] if q.ndim < 2 else q.shape).copy()
        )

    @property
    def constant_noise(self) -> bool:
        return False

    @property
    def plain(self) -> bool:
        return False

    def position_variance(self) -> np.ndarray:
        """position_var (N,) or (..., N) [m^2]."""
        return np.asarray(self.position_var)

    def _dz2(self) -> np.ndarray:
        return (self.altitudes - self.emitter_altitude) ** 2

    def variances(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """a_i and da_i/dr at the slant ranges r (..., N) (uav_variances)."""
        return uav_variances(
            r, self._dz2(), self.sigma_toa, self.c, self.reference_range, self.path_loss_exponent, self.position_var
        )

    def linearize(self, p: np.ndarray, s: np.ndarray) -> Linearization:
        """h, H and R (..., N-1, N-1) at (p, s); aux (u, r, da/dr)."""
        u, r = unit_vectors(p, s, self.altitudes, self.emitter_altitude)
        a, da = self.variances(r)
        return Linearization(range_differences(r), jacobian_from_units(u), covariance_from_variances(a), (u, r, da))

    def noise_cov(self, p: np.ndarray | None = None, s: np.ndarray | None = None) -> np.ndarray:
        """R (..., N-1, N-1) [m^2] at (p, s) (both needed: R depends on them)."""
        if p is None or s is None:
            raise TypeError("NoisyTdoaModel.noise_cov needs the emitter and sensor positions: R depends on them")
        return covariance_from_variances(self.variances(slant_ranges(p, s, self.altitudes, self.emitter_altitude))[0])

    def noise_jacobian(self, lin: Linearization) -> np.ndarray:
        """dR/dp (..., 2, N-1, N-1) [m] at lin's (p, s): dR/dp_x and dR/dp_y (da_i/dp = a_i'(r) u^i)."""
        u, _, da = lin.aux
        return np.stack([covariance_from_variances(da * u[..., 0]), covariance_from_variances(da * u[..., 1])], axis=-3)

    def height_noise_jacobian(self, lin: Linearization) -> np.ndarray:
        """dR/dz_e (..., N-1, N-1) [m] at lin's (p, s): da_i/dz_e = -a_i'(r) w^i with w^i = (z^i - z_e) / r^i
        (0 where r^i = 0); exact for position_var = 0 (the scenario refuses position errors with an
        unknown height)."""
        r, da = lin.aux[1], lin.aux[2]
        dz = self.altitudes - self.emitter_altitude
        w = np.divide(dz, r, out=np.zeros(np.broadcast_shapes(r.shape, np.shape(dz))), where=r > 0.0)
        return covariance_from_variances(-da * w)

    def impossible(self, z: np.ndarray, s: np.ndarray) -> np.ndarray:
        """TdoaModel's test with each UAV's error std at IMPOSSIBLE_RANGE (the emitter's range is
        unknown here; the position error enters at its largest, |u| = 1)."""
        a, _ = uav_variances(
            np.full(self.altitudes.shape[-1:], IMPOSSIBLE_RANGE),
            0.0,
            self.sigma_toa,
            self.c,
            self.reference_range,
            self.path_loss_exponent,
            self.position_var,
        )
        a = np.maximum(a, (self.c * self.sigma_toa) ** 2 + self.position_var)
        return impossible_range_differences(z, s, self.altitudes, np.sqrt(a[0] + a[1:]))

    def position_vjp(self, lin: Linearization, g_jac: np.ndarray, g_noise: np.ndarray | None = None) -> np.ndarray:
        """dF/ds (..., N, 2): TdoaModel's through H, plus through R: dF/ds^i = -(dF/da_i) a_i'(r^i) u^i."""
        u, r, da = lin.aux
        out = super().position_vjp(Linearization(lin.h, lin.jac, lin.noise, (u, r)), g_jac)
        if g_noise is None:
            return out
        ga = variance_gradient(np.broadcast_to(g_noise, lin.h.shape[:-1] + g_noise.shape[-2:]))
        return out - (ga * da)[..., None] * u

    def sensors(self, idx: np.ndarray) -> NoisyTdoaModel:
        return NoisyTdoaModel(
            self.altitudes[..., idx],
            self.sigma_toa,
            self.emitter_altitude,
            self.c,
            self.reference_range,
            self.path_loss_exponent,
            np.asarray(self.position_var)[..., idx],
        )

    def runs(self, idx: np.ndarray) -> NoisyTdoaModel:
        """Runs idx of the per-run altitudes (M, N) and, per run too, position_var (M, N) (fit.TdoaHistory's)."""
        if self.altitudes.ndim < 2:
            return self
        return NoisyTdoaModel(
            self.altitudes[idx],
            self.sigma_toa,
            self.emitter_altitude,
            self.c,
            self.reference_range,
            self.path_loss_exponent,
            self._runs_var(idx),
        )

    def _runs_var(self, idx: np.ndarray) -> np.ndarray:
        var = np.asarray(self.position_var)
        return var[idx] if var.ndim >= 2 else var

    def at_altitudes(self, altitudes: np.ndarray) -> NoisyTdoaModel:
        """The same model with the sensors at other altitudes (N,) or (M, N) [m] (e.g. as reported)."""
        return NoisyTdoaModel(
            altitudes,
            self.sigma_toa,
            self.emitter_altitude,
            self.c,
            self.reference_range,
            self.path_loss_exponent,
            self.position_var,
        )

    def with_position_var(self, position_var: np.ndarray | float) -> NoisyTdoaModel:
        """The same model with another position_var [m^2] (e.g. the truth's, for the bound)."""
        return NoisyTdoaModel(
            self.altitudes,
            self.sigma_toa,
            self.emitter_altitude,
            self.c,
            self.reference_range,
            self.path_loss_exponent,
            position_var,
        )

    def error_std(self, p: np.ndarray | None = None, s: np.ndarray | None = None) -> np.ndarray:
        """Each UAV's TOA error std sigma_toa (r^i / r_ref)^(n/2) (..., N) [s] at (p, s) (the position
        errors are not TOA errors: the simulation moves the UAVs instead)."""
        if p is None or s is None:
            raise TypeError("NoisyTdoaModel.error_std needs the emitter and sensor positions")
        r = np.maximum(slant_ranges(p, s, self.altitudes, self.emitter_altitude), MIN_RANGE)
        return self.sigma_toa * (r / self.reference_range) ** (0.5 * self.path_loss_exponent)

    def measure(self, p: np.ndarray, s: np.ndarray, errors: np.ndarray) -> tuple[np.ndarray, Linearization]:
        lin = self.linearize(p, s)
        return measure(lin.aux[1], errors, self.c), lin


def as_noisy(
    model: TdoaModel,
    reference_range: float = 1000.0,
    path_loss_exponent: float = 0.0,
    position_var: np.ndarray | float = 0.0,
) -> NoisyTdoaModel:
    """A TdoaModel's geometry and sigma_toa with the given noise options."""
    return NoisyTdoaModel(
        model.altitudes,
        model.sigma_toa,
        model.emitter_altitude,
        model.c,
        reference_range,
        path_loss_exponent,
        position_var,
    )


@register_model("calibrated_tdoa")
@dataclass(frozen=True)
class CalibratedTdoaModel(NoisyTdoaModel):
    """Range differences calibrated against a reference emitter at a known position (clock
    offsets): a `MeasurementModel` whose measurement is the differential z_cal, with a 2-D state.

    Receiver i's clock is off by b_i, so each TOA is late by b_i and the range differences get
    d_j = c (b_1 - b_j). The UAVs also take the TOAs of a reference emitter at p_ref (altitude
    z_ref), which carry the same offsets: z = h(p; s) + d + v, z_ref = h(p_ref; s) + d + v_ref. So
    z_cal = z - (z_ref - h(p_ref; s)) = h(p; s) + v - v_ref
    exactly (d cancels whatever it is, constant or drifting), white over the steps as v and v_ref,
    with covariance R_cal(p, s) = R(p, s) + R_ref(s): R NoisyTdoaModel's at the emitter's ranges,
    R_ref = covariance_from_variances(a_ref) with a_ref,i = (c sigma_ref)^2 (r_ref^i / r_ref0)^n at
    the reference's slant ranges r_ref^i = |(p_ref, z_ref) - (s^i, z^i)| (the same path-loss law,
    its own TOA error sigma_ref at the reference range r_ref0). R_ref depends on s only:
    dR_cal/dp = dR/dp, and dF/ds^i gains -(dF/da_ref,i) a_ref,i'(r_ref^i) u_ref^i.
    `calibrate` makes z_cal; every other method is that of the model of z_cal. UAV position errors
    are not in R_ref (they move h(p_ref; s) too, correlated with h(p; s)'s: the scenario refuses them
    together)."""

    reference_position: np.ndarray = field(default_factory=lambda: np.zeros(2))  # p_ref (2,) [m]
    reference_altitude: float = 0.0  # z_ref [m]
    reference_sigma_toa: float = 1e-8  # sigma_ref [s] at reference_range

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "reference_position", np.asarray(self.reference_position, dtype=float))

    @property
    def calibrated(self) -> bool:
        return True

    def reference_variances(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The reference's per-UAV variances a_ref (..., N) [m^2], da_ref/dr (..., N) [m] and unit
        vectors u_ref (..., N, 2) at the sensor positions s (..., N, 2)."""
        u, r = unit_vectors(self.reference_position, s, self.altitudes, self.reference_altitude)
        a, da = uav_variances(
            r, 0.0, self.reference_sigma_toa, self.c, self.reference_range, self.path_loss_exponent, 0.0
        )
        return a, da, u

    def reference_prediction(self, s: np.ndarray) -> np.ndarray:
        """h(p_ref; s) (..., N-1) [m]: the reference's range differences without errors."""
        return range_differences(slant_ranges(self.reference_position, s, self.altitudes, self.reference_altitude))

    def calibrate(self, z: np.ndarray, z_ref: np.ndarray, s: np.ndarray) -> np.ndarray:
        """z_cal = z - (z_ref - h(p_ref; s)) (..., N-1) [m] from the emitter's z and the reference's
        z_ref (..., N-1) [m], both measured at the reported s (..., N, 2) [m] (class doc)."""
        return z - (z_ref - self.reference_prediction(s))

    def linearize(self, p: np.ndarray, s: np.ndarray) -> Linearization:
        """h, H and R_cal (..., N-1, N-1) at (p, s); aux (u, r, da/dr, u_ref, da_ref/dr)."""
        lin = super().linearize(p, s)
        a_ref, da_ref, u_ref = self.reference_variances(s)
        return Linearization(lin.h, lin.jac, lin.noise + covariance_from_variances(a_ref), (*lin.aux, u_ref, da_ref))

    def noise_cov(self, p: np.ndarray | None = None, s: np.ndarray | None = None) -> np.ndarray:
        """R_cal = R(p, s) + R_ref(s) (..., N-1, N-1) [m^2]."""
        r = super().noise_cov(p, s)
        return r + covariance_from_variances(self.reference_variances(np.asarray(s))[0])

    @staticmethod
    def _emitter_part(lin: Linearization) -> Linearization:
        return Linearization(lin.h, lin.jac, lin.noise, lin.aux[:3])

    def noise_jacobian(self, lin: Linearization) -> np.ndarray:
        """dR_cal/dp = dR/dp (..., 2, N-1, N-1) [m]: R_ref does not depend on p."""
        return super().noise_jacobian(self._emitter_part(lin))

    def height_noise_jacobian(self, lin: Linearization) -> np.ndarray:
        """dR_cal/dz_e = dR/dz_e: R_ref does not depend on the emitter's height."""
        return super().height_noise_jacobian(self._emitter_part(lin))

    def position_vjp(self, lin: Linearization, g_jac: np.ndarray, g_noise: np.ndarray | None = None) -> np.ndarray:
        """dF/ds (..., N, 2): NoisyTdoaModel's, plus through R_ref: -(dF/da_ref,i) a_ref,i'(r_ref^i) u_ref^i."""
        out = super().position_vjp(self._emitter_part(lin), g_jac, g_noise)
        if g_noise is None:
            return out
        u_ref, da_ref = lin.aux[3:]
        ga = variance_gradient(np.broadcast_to(g_noise, lin.h.shape[:-1] + g_noise.shape[-2:]))
        return out - (ga * da_ref)[..., None] * u_ref

    def impossible(self, z: np.ndarray, s: np.ndarray) -> np.ndarray:
        """NoisyTdoaModel's test of z_cal (..., N-1) with the reference's variances added (its ranges are known at s)."""
        a, _ = uav_variances(
            np.full(self.altitudes.shape[-1:], IMPOSSIBLE_RANGE),
            0.0,
            self.sigma_toa,
            self.c,
            self.reference_range,
            self.path_loss_exponent,
            self.position_var,
        )
        a = np.maximum(a, (self.c * self.sigma_toa) ** 2 + self.position_var) + self.reference_variances(s)[0]
        return impossible_range_differences(z, s, self.altitudes, np.sqrt(a[..., :1] + a[..., 1:]))

    def sensors(self, idx: np.ndarray) -> CalibratedTdoaModel:
        return replace(self, altitudes=self.altitudes[..., idx], position_var=np.asarray(self.position_var)[..., idx])

    def runs(self, idx: np.ndarray) -> CalibratedTdoaModel:
        return (
            self
            if self.altitudes.ndim < 2
            else replace(self, altitudes=self.altitudes[idx], position_var=self._runs_var(idx))
        )

    def at_altitudes(self, altitudes: np.ndarray) -> CalibratedTdoaModel:
        return replace(self, altitudes=altitudes)

    def with_position_var(self, position_var: np.ndarray | float) -> CalibratedTdoaModel:
        return replace(self, position_var=position_var)


def as_calibrated(
    model: TdoaModel, reference_position: np.ndarray, reference_altitude: float, reference_sigma_toa: float
) -> CalibratedTdoaModel:
    """model (TdoaModel or NoisyTdoaModel: its noise options kept) calibrated against a reference
    emitter at reference_position (2,) [m], reference_altitude [m], TOA error reference_sigma_toa [s]."""
    noisy = model if isinstance(model, NoisyTdoaModel) else as_noisy(model)
    return CalibratedTdoaModel(
        noisy.altitudes,
        noisy.sigma_toa,
        noisy.emitter_altitude,
        noisy.c,
        noisy.reference_range,
        noisy.path_loss_exponent,
        noisy.position_var,
        np.asarray(reference_position, dtype=float),
        reference_altitude,
        reference_sigma_toa,
    )
