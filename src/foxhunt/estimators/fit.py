"""Goodness of fit: how well an estimate explains every measurement taken so far.

At an estimate x the normalized residuals of the L measurements taken so far give
  chi2(x) = sum_l (z_l - h_l(x))^T R_l^-1 (z_l - h_l(x)),
which, for data from the model and x fitted to them, is chi-square distributed with
dof = n - 2 degrees of freedom (n scalar measurements, two fitted coordinates). Its p-value
P(chi2_dof >= chi2) is small when the data do not fit the model: a wrong sigma_toa, TOAs
shifted by a clock offset, or an estimate on a wrong mode of the likelihood. `FIT_WARNING_P`
is where `locate` warns.

Measurements come in `Batch`es: L measurement vectors of one size m, stacked with the
measurement axis first, with a model whose per-measurement fields (e.g. TDOA altitudes
(L, n)) carry that axis too; flight logs, whose emissions may be heard by fewer UAVs, give
one batch per number of UAVs. Estimates x (..., 2) [m] broadcast against every batch: the
results have x's leading shape.

The sums over the measurements are taken over chunks of a batch's rows, so that no temporary
holds more than about `chunk` (default CHUNK) entries of (estimates x measurements x sensors):
a long flight log's batch MAP evaluates a 41 x 41 grid against every emission, which at once
would need 64 bytes per (point, emission). A batch that fits in one chunk is summed as one
array, as before; more chunks change the sums by rounding only.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from foxhunt.linalg import psd_solve
from foxhunt.models.base import MeasurementModel
from foxhunt.models.tdoa import SPEED_OF_LIGHT, TdoaModel

FIT_WARNING_P = 1e-3  # below this p-value the data do not fit the model (locate warns)
# Entries (estimates x measurements x sensors) per chunk of the sums (module doc): the largest
# temporaries are a few float64 arrays of this many entries, ~8 MiB each.
CHUNK = 2**20


class Batch(NamedTuple):
    """L measurement vectors of one size m and where they were taken."""

    z: np.ndarray  # (L, m) [m]
    s: np.ndarray  # (L, n, 2) [m], the sensors' positions
    model: MeasurementModel  # of these measurements; its per-measurement fields have the L axis first

    @property
    def size(self) -> int:
        """The number of scalar measurements, L m."""
        return int(self.z.size)


class Fit(NamedTuple):
    """The goodness of fit of estimates x (...)."""

    chi2: np.ndarray  # (...) sum of the squared normalized residuals
    dof: int  # n - 2 degrees of freedom (may be <= 0 with fewer than three scalar measurements)
    p_value: np.ndarray  # (...) P(chi2_dof >= chi2), NaN where dof <= 0


class NormalTerms(NamedTuple):
    """The least-squares terms of the measurements at x (...), for Gauss-Newton and its covariance."""

    chi2: np.ndarray  # (...) sum_l e_l^T R_l^-1 e_l, e_l = z_l - h_l(x)
    info: np.ndarray  # (..., 2, 2) [1/m^2] sum_l H_l^T R_l^-1 H_l
    grad: np.ndarray  # (..., 2) [1/m] sum_l H_l^T R_l^-1 e_l (minus half the gradient of chi2)


def measurement_count(batches: Sequence[Batch]) -> int:
    """n, the scalar measurements in all batches."""
    return sum(b.size for b in batches)


def chunks(batch: Batch, points: int, chunk: int = CHUNK) -> list[Batch]:
    """`batch` split along its L axis into consecutive Batches of at most max(1, chunk // (points n))
    measurements each (n sensors), for sums over `points` estimates; [batch] itself when it fits."""
    rows = max(1, int(chunk) // max(1, points * batch.model.n_sensors))
    length = len(batch.z)
    if length <= rows:
        return [batch]
    return [
        Batch(batch.z[i : i + rows], batch.s[i : i + rows], batch.model.runs(np.arange(i, min(i + rows, length))))
        for i in range(0, length, rows)
    ]


def chi_square(x: np.ndarray, batches: Sequence[Batch], chunk: int = CHUNK) -> np.ndarray:
    """chi2(x) (...) of the measurements in `batches` at estimates x (..., 2) [m], summed over
    `chunks` of at most ~`chunk` entries (see the module doc)."""
    x = np.asarray(x, dtype=float)
    total = np.zeros(x.shape[:-1])
    xb = x[..., None, :]  # (..., 1, 2) against the L axis
    for whole in batches:
        for b in chunks(whole, total.size, chunk):
            e = b.model.residual(b.z, b.model.predict(xb, b.s))  # (..., L, m)
            total = total + _weighted_sum(e, b.model.noise_cov(xb, b.s))
    return total


def normal_terms(x: np.ndarray, batches: Sequence[Batch], chunk: int = CHUNK) -> NormalTerms:
    """chi2, sum H^T R^-1 H and sum H^T R^-1 e at estimates x (..., 2) [m], H and R at x, summed
    over `chunks` of at most ~`chunk` entries (module doc)."""
    x = np.asarray(x, dtype=float)
    chi2, info, grad = np.zeros(x.shape[:-1]), np.zeros(x.shape[:-1] + (2, 2)), np.zeros(x.shape)
    for b in (part for whole in batches for part in chunks(whole, chi2.size, chunk)):
        lin = b.model.linearize(x[..., None, :], b.s)  # h (..., L, m), jac (..., L, m, 2)
        e = b.model.residual(b.z, lin.h)
        r = np.broadcast_to(lin.noise, e.shape + e.shape[-1:])
        r_inv_e = psd_solve(r, e[..., None])  # (..., L, m, 1)
        r_inv_h = psd_solve(r, lin.jac)  # (..., L, m, 2)
        ht = np.swapaxes(lin.jac, -1, -2)  # (..., L, 2, m)
        chi2 = chi2 + np.sum(e * r_inv_e[..., 0], axis=(-2, -1))
        info = info + np.sum(ht @ r_inv_h, axis=-3)
        grad = grad + np.sum((ht @ r_inv_e)[..., 0], axis=-2)
    return NormalTerms(chi2, info, grad)


def _weighted_sum(e: np.ndarray, r: np.ndarray) -> np.ndarray:
    """sum over the last two axes of e R^-1 e: e (..., L, m), r (m, m) or (..., L, m, m) -> (...)."""
    r = np.broadcast_to(r, e.shape + e.shape[-1:])
    return np.sum(e * psd_solve(r, e[..., None])[..., 0], axis=(-2, -1))


def goodness_of_fit(chi2: np.ndarray | float, count: int, fitted: int = 2) -> Fit:
    """The Fit of chi2 (...) over `count` scalar measurements with `fitted` coordinates estimated
    from them: dof = count - fitted, p = P(chi2_dof >= chi2) (scipy.stats.chi2.sf), NaN where dof <= 0."""
    chi2 = np.asarray(chi2, dtype=float)
    dof = int(count) - fitted
    if dof <= 0:
        return Fit(chi2, dof, np.full(chi2.shape, np.nan))
    from scipy import special  # chdtrc is what scipy.stats.chi2.sf evaluates, without stats' import time

    return Fit(chi2, dof, np.asarray(special.chdtrc(dof, chi2), dtype=float))


def fit_of(x: np.ndarray, batches: Sequence[Batch], chunk: int = CHUNK) -> Fit:
    """goodness_of_fit of chi_square(x, batches, chunk) over the batches' scalar measurements; x (..., 2) [m]."""
    return goodness_of_fit(chi_square(x, batches, chunk), measurement_count(batches))


def poor_fit(fit: Fit, level: float = FIT_WARNING_P) -> np.ndarray:
    """(...) bool: the p-value is below `level` (the data do not fit the model at the estimate)."""
    return np.asarray(fit.p_value < level)


class TdoaHistory:
    """TDOA measurements taken one at a time, kept as one `Batch` per number of UAVs that heard
    them (flight data: a UAV may miss an emission), with each measurement's own UAV altitudes.

    add(z (n-1,) [m], s (n, 2) [m], altitudes (n,) [m], optionally position_var (n,) [m^2]) keeps one (the
    first of its UAVs the reference); batches() gives the Batches (stacked, L measurements each,
    TdoaModel with altitudes (L, n); with `model`, the filter's (e.g. with range-dependent noise,
    position errors, a reference emitter's calibration), that model at the altitudes (L, n) and, where
    it has position variances, each measurement's UAVs' (L, n), so that R is the filter's).
    Rows are appended into arrays of doubling capacity, so a step costs O(1) amortized, and
    batches(pending=...) includes one more measurement without keeping it.
    """

    def __init__(self, sigma_toa: float, emitter_altitude: float = 0.0, c: float | None = None, model=None):
        self.sigma_toa, self.emitter_altitude = float(sigma_toa), float(emitter_altitude)
        self.c = SPEED_OF_LIGHT if c is None else float(c)
        self.model = model
        self._rows: dict[int, list] = {}  # n -> [z (cap, n-1), s (cap, n, 2), alt (cap, n), var (cap, n), count]

    def _put(self, z, s, alt, position_var=None) -> int:
        """Write a measurement into the next free slot of its group (not counted); -> n."""
        z, s, alt = np.asarray(z, dtype=float), np.asarray(s, dtype=float), np.asarray(alt, dtype=float)
        n = alt.shape[-1]
        if z.shape != (n - 1,) or s.shape != (n, 2):
            raise ValueError(f"TdoaHistory: z {z.shape}, s {s.shape} do not fit {n} altitudes")
        group = self._rows.get(n)
        if group is None:
            group = self._rows[n] = [np.empty((8, n - 1)), np.empty((8, n, 2)), np.empty((8, n)), np.empty((8, n)), 0]
        count = group[4]
        if count == len(group[0]):
            for j in range(4):
                grown = np.empty((2 * count,) + group[j].shape[1:])
                grown[:count] = group[j]
                group[j] = grown
        group[0][count], group[1][count], group[2][count] = z, s, alt
        group[3][count] = 0.0 if position_var is None else position_var
        return n

    def add(self, z, s, altitudes, position_var=None) -> None:
        """Keep a measurement: z (n-1,) [m], s (n, 2) [m], altitudes (n,) [m], the UAVs' position_var (n,) [m^2]."""
        n = self._put(z, s, altitudes, position_var)
        self._rows[n][4] += 1

    def batches(self, pending: tuple | None = None) -> list[Batch]:
        """The kept measurements as Batches (one per UAV count), and `pending` (add's arguments)
        among them if given (written into a free slot, not kept)."""
        extra = None if pending is None else self._put(*pending)
        out = []
        for n, (z, s, alt, var, count) in sorted(self._rows.items()):
            count += n == extra
            if count:
                if self.model is None:
                    model = TdoaModel(alt[:count], self.sigma_toa, self.emitter_altitude, self.c)
                else:  # the filter's model at these altitudes, with these position variances where it has them
                    model = self.model  # (variances first: the full fleet's would not fit fewer UAVs' altitudes)
                    if model.position_variance() is not None:
                        model = model.with_position_var(var[:count])
                    model = model.at_altitudes(alt[:count])
                out.append(Batch(z[:count], s[:count], model))
        return out
