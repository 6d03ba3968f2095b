"""TDOA measurement model (SPEC section 1): the functions, and `TdoaModel`, the model object.

Shapes: M runs, N UAVs. Emitter positions p (M, 2) [m]; UAV horizontal
positions s (M, N, 2) [m]; UAV altitudes z_uav (N,) or (M, N) [m]; emitter
altitude z_e [m]. UAV 1 (index 0) is the TDOA reference.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from foxhunt import closed_forms
from foxhunt.models.base import Linearization, register_model

SPEED_OF_LIGHT = 299_792_458.0  # m/s
# A range difference beyond the sensors' baseline by more than this many of its standard
# deviations is physically impossible (a clock or unit fault), not an unlucky draw: a 5 sigma
# draw has probability 6e-7 per component, and it would also need the emitter on the
# baseline's extension, where |r^1 - r^j| reaches the baseline.
IMPOSSIBLE_SIGMAS = 5.0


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

    Returns u (M, N, 2) [1] and the slant ranges r (M, N) [m]. Where r^i = 0 (a UAV exactly at
    the point, at its altitude) the direction is undefined and u^i = 0, the subgradient of r^i
    there that changes nothing: that UAV's range says nothing about a displacement.
    """
    d = p[..., None, :] - s
    r = _norm3(d, np.asarray(z_uav, dtype=float) - z_e)
    if r.all():  # slant ranges are >= 0: all nonzero is all positive
        return d / r[..., None], r
    return np.divide(
        d, r[..., None], out=np.zeros(np.broadcast_shapes(d.shape, r[..., None].shape)), where=r[..., None] > 0.0
    ), r


def jacobian(p: np.ndarray, s: np.ndarray, z_uav: np.ndarray, z_e: float = 0.0) -> np.ndarray:
    """Jacobian of h with respect to p: row j is u^1 - u^j; -> H (M, N-1, 2) [1]."""
    u, _ = unit_vectors(p, s, z_uav, z_e)
    return jacobian_from_units(u)


def jacobian_from_units(u: np.ndarray) -> np.ndarray:
    """H from the unit vectors u (M, N, 2) of `unit_vectors`: row j is u^1 - u^j; -> (M, N-1, 2)."""
    return u[..., :1, :] - u[..., 1:, :]


def baselines(s: np.ndarray, z_uav: np.ndarray) -> np.ndarray:
    """3-D distances from UAV 1 to UAV j, |(s^1, z^1) - (s^j, z^j)| for j = 2..N; s (..., N, 2) [m],
    z_uav (N,) or (..., N) [m] -> (..., N-1) [m]. By the triangle inequality |r^1 - r^j| never
    exceeds it, wherever the emitter is."""
    z_uav = np.asarray(z_uav, dtype=float)
    return _norm3(s[..., :1, :] - s[..., 1:, :], z_uav[..., :1] - z_uav[..., 1:])


def impossible_range_differences(
    z: np.ndarray, s: np.ndarray, z_uav: np.ndarray, sigma: np.ndarray, sigmas: float = IMPOSSIBLE_SIGMAS
) -> np.ndarray:
    """(...,) bool: some |z_j| > baseline_1j + sigmas sigma_j (`baselines`), which no emitter
    position explains. z (..., N-1) [m], s (..., N, 2) [m], z_uav (N,) or (..., N) [m], sigma (N-1,)
    [m] the std of each z_j. NaN is never impossible, +-inf always."""
    return np.any(np.abs(z) > baselines(s, z_uav) + sigmas * np.asarray(sigma, dtype=float), axis=-1)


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


@register_model("tdoa")
@dataclass(frozen=True)
class TdoaModel:
    """Range differences z_j = r^1 - r^j (j = 2..N) from N sensors' TOAs: a `MeasurementModel`.

    altitudes (N,) or (M, N) [m] are the sensors' (UAVs') altitudes, emitter_altitude
    z_e [m] the emitter's (known); sigma_toa [s] the TOA noise per sensor and c [m/s] the
    propagation speed, so R = (c sigma_toa)^2 (I + 1 1^T) (every difference shares UAV 1's
    noise). UAV 1 (index 0) is the reference.

    Jacobian and its motion with the sensors: row j of H is u^1 - u^j with the horizontal
    part of the unit line-of-sight vectors u^i = (p - s^i) / r^i, and
    du^i/ds^i = -(I - u^i u^i^T) / r^i =: -G^i, so for F with dF/dH = g (rows g_j),
    dF/ds^1 = -G^1 sum_j g_j and dF/ds^j = G^j g_j.
    """

    altitudes: np.ndarray  # (N,) or (M, N) [m]
    sigma_toa: float  # [s]
    emitter_altitude: float = 0.0  # z_e [m]
    c: float = SPEED_OF_LIGHT  # [m/s]
    _r: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        alt = np.asarray(self.altitudes, dtype=float)
        object.__setattr__(self, "altitudes", alt)
        object.__setattr__(self, "_r", noise_covariance(alt.shape[-1], self.sigma_toa, self.c))

    @property
    def n_sensors(self) -> int:
        return int(self.altitudes.shape[-1])

    @property
    def dim(self) -> int:
        return self.n_sensors - 1

    @property
    def constant_noise(self) -> bool:
        return True

    def predict(self, p: np.ndarray, s: np.ndarray) -> np.ndarray:
        """h(p) = [r^1 - r^j]_{j=2..N} (..., N-1) [m]."""
        return predict(p, s, self.altitudes, self.emitter_altitude)

    def jacobian(self, p: np.ndarray, s: np.ndarray) -> np.ndarray:
        """H (..., N-1, 2) [1]."""
        return jacobian(p, s, self.altitudes, self.emitter_altitude)

    def linearize(self, p: np.ndarray, s: np.ndarray) -> Linearization:
        """h and H from one pass of unit vectors u (..., N, 2) and slant ranges r (..., N) (kept as aux)."""
        u, r = unit_vectors(p, s, self.altitudes, self.emitter_altitude)
        return Linearization(range_differences(r), jacobian_from_units(u), self._r, (u, r))

    def noise_cov(self, p: np.ndarray | None = None, s: np.ndarray | None = None) -> np.ndarray:
        """R (N-1, N-1) [m^2], the same everywhere (p and s are not needed)."""
        return self._r

    def residual(self, z: np.ndarray, h: np.ndarray) -> np.ndarray:
        return z - h

    def measurement_mean(self, h: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """sum_j w_j h_j: range differences are a vector space. h (..., P, N-1), weights (P,)."""
        return np.einsum("j,...jk->...k", weights, h)

    def impossible(self, z: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(...,) bool: some |z_j| (z (..., N-1) [m]) beyond the 3-D distance of UAVs 1 and j at s
        (..., N, 2) [m] and their altitudes by more than IMPOSSIBLE_SIGMAS sqrt(R_jj)
        (`impossible_range_differences`): e.g. a TOA 1 s off, or TOAs in ns instead of s."""
        return impossible_range_differences(z, s, self.altitudes, np.sqrt(np.diagonal(self._r)))

    def position_vjp(self, lin: Linearization, g_jac: np.ndarray, g_noise: np.ndarray | None = None) -> np.ndarray:
        """dF/ds (..., N, 2) [per m] from dF/dH = g_jac (..., N-1, 2) (class doc); entry by entry.
        R is constant, so dF/dR (g_noise) contributes nothing."""
        u, rng = lin.aux
        c = np.concatenate([-np.sum(g_jac, axis=-2, keepdims=True), g_jac], axis=-2)  # (..., N, 2)
        if not rng.all():  # at r = 0 (unit_vectors' u = 0) the UAV's range gives no gradient
            rng = np.where(rng > 0.0, rng, np.inf)
        return np.stack(closed_forms.los_projection(u[..., 0], u[..., 1], rng, c[..., 0], c[..., 1]), axis=-1)

    def pair_jacobians(self, p: np.ndarray, pos: np.ndarray) -> np.ndarray:
        """H (M, G, G, 1, 2) at p (M, 2) for two UAVs at every pair of candidate waypoints pos (M, 2, G, 2)
        (UAV 1's j1 x UAV 2's j2): the unit vectors once per UAV and candidate, then their differences."""
        u, _ = unit_vectors(p[:, None, :], pos.swapaxes(1, 2), self.altitudes, self.emitter_altitude)  # (M, G, 2, 2)
        return (u[:, :, None, 0, :] - u[:, None, :, 1, :])[..., None, :]

    def sensors(self, idx: np.ndarray) -> TdoaModel:
        """The sensors idx only (the first of them the reference)."""
        return TdoaModel(self.altitudes[..., idx], self.sigma_toa, self.emitter_altitude, self.c)

    def runs(self, idx: np.ndarray) -> TdoaModel:
        """Runs idx: per-run altitudes (M, N) are taken; shared ones (N,) pass through."""
        if self.altitudes.ndim < 2:
            return self
        return TdoaModel(self.altitudes[idx], self.sigma_toa, self.emitter_altitude, self.c)

    @property
    def plain(self) -> bool:
        """True: this is SPEC section 1's model (its subclasses, with other noise, say False)."""
        return True

    @property
    def calibrated(self) -> bool:
        return False

    def from_readings(self, readings: np.ndarray) -> np.ndarray:
        """Range differences z (..., N-1) [m] from the TOAs (..., N) [s] (`toa_differences`)."""
        return toa_differences(readings, self.c)

    def calibrate(self, z: np.ndarray, z_ref: np.ndarray, s: np.ndarray) -> np.ndarray:
        raise TypeError(f"{type(self).__name__} is not calibrated against a reference emitter")

    def at_altitudes(self, altitudes: np.ndarray) -> TdoaModel:
        """The same model with the sensors at other altitudes (N,) or (M, N) [m] (e.g. as reported)."""
        return TdoaModel(altitudes, self.sigma_toa, self.emitter_altitude, self.c)

    def with_position_var(self, position_var: np.ndarray | float) -> TdoaModel:
        """The NoisyTdoaModel of this geometry and sigma_toa with the position variances (N,) [m^2] in R."""
        from foxhunt.models.noisy_tdoa import as_noisy  # noisy_tdoa builds on this module

        return as_noisy(self, position_var=position_var)

    def position_variance(self) -> np.ndarray | None:
        """None: the sensors' positions are exact."""
        return None

    def noise_jacobian(self, lin: Linearization) -> np.ndarray | None:
        """None: R is constant."""
        return None

    def height_noise_jacobian(self, lin: Linearization) -> np.ndarray | None:
        """None: R does not depend on the emitter's height."""
        return None

    def error_std(self, p: np.ndarray | None = None, s: np.ndarray | None = None) -> np.ndarray | float:
        """sigma_toa [s], every UAV's TOA error, the same everywhere."""
        return self.sigma_toa

    def measure(self, p: np.ndarray, s: np.ndarray, errors: np.ndarray) -> tuple[np.ndarray, Linearization]:
        """Range differences z (M, N-1) [m] measured at s (M, N, 2) of an emitter at p (M, 2) with
        TOA errors (M, N) [s] (`measure`), and the linearization at the truth (for the bound)."""
        lin = self.linearize(p, s)
        return measure(lin.aux[1], errors, self.c), lin


@dataclass(frozen=True)
class RowSigmaTdoaModel(TdoaModel):
    """TdoaModel with each sensor's own TOA sigma (a flight log's `sigma_toa` per row, as `foxhunt toa`
    reports it): R = c^2 (diag(s_2^2, ..., s_N^2) + s_1^2 1 1^T) [m^2], s (N,) [s] toa_sigmas (the
    first the reference's; `foxhunt toa`'s GCC rows give it 0 and each pair's whole error to UAV j).
    `sigma_toa` stays the scalar others read (the fit summary's); the update uses these."""

    toa_sigmas: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        super().__post_init__()
        s = np.asarray(self.toa_sigmas, dtype=float)
        if s.shape != (self.n_sensors,):
            raise ValueError(f"toa_sigmas must be ({self.n_sensors},), got {s.shape}")
        object.__setattr__(self, "toa_sigmas", s)
        object.__setattr__(self, "_r", self.c**2 * (np.diag(s[1:] ** 2) + s[0] ** 2))

    def sensors(self, idx: np.ndarray) -> RowSigmaTdoaModel:
        return RowSigmaTdoaModel(
            self.altitudes[..., idx], self.sigma_toa, self.emitter_altitude, self.c, self.toa_sigmas[idx]
        )

    def runs(self, idx: np.ndarray) -> RowSigmaTdoaModel:
        if self.altitudes.ndim < 2:
            return self
        return RowSigmaTdoaModel(self.altitudes[idx], self.sigma_toa, self.emitter_altitude, self.c, self.toa_sigmas)

    def at_altitudes(self, altitudes: np.ndarray) -> RowSigmaTdoaModel:
        return RowSigmaTdoaModel(altitudes, self.sigma_toa, self.emitter_altitude, self.c, self.toa_sigmas)

    @property
    def plain(self) -> bool:
        return False

    def error_std(self, p: np.ndarray | None = None, s: np.ndarray | None = None) -> np.ndarray | float:
        """Each sensor's sigma (N,) [s]."""
        return self.toa_sigmas
