"""The batch MAP: the emitter position that best explains all measurements at once.

A filter takes the measurements one at a time and linearizes each at its estimate of the
moment; from a wide prior it can settle on a wrong mode of the likelihood and stay there.
The batch MAP minimizes over all of them together
  f(x) = (x - m0)^T P0^-1 (x - m0) + sum_l (z_l - h_l(x))^T R_l^-1 (z_l - h_l(x))
(prior N(m0, P0); the measurements in `fit.Batch`es), by damped Gauss-Newton from several
starts: each iteration solves (P0^-1 + sum H^T R^-1 H) d = P0^-1 (m0 - x) + sum H^T R^-1 e
(H, e = z - h at x; `fit.normal_terms`) and halves the step t d until f does not increase.
The starts are the caller's (e.g. the filter's estimate) and the lowest local minima of f on
a coarse grid over the prior's 3-sigma region; the lowest end wins. Its covariance is the
inverse Gauss-Newton Hessian (P0^-1 + sum H^T R^-1 H)^-1 at the MAP.

Positions x (S, 2) [m] (S starts, batched), m0 (2,) [m], P0 (2, 2) [m^2]. The sums over the
measurements go over chunks of about `chunk` entries (`fit.chunks`), so memory does not grow
with their number.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from foxhunt.estimators.fit import CHUNK, Batch, Fit, chi_square, fit_of, normal_terms
from foxhunt.linalg import inv2, psd_solve, quad_inv2, symmetrize

GRID_POINTS = 41  # per axis of the start grid over the prior's 3-sigma region
GRID_STARTS = 8  # grid local minima kept as starts, the lowest first
PRIOR_SIGMAS = 3.0  # the grid's half width in prior standard deviations


class BatchMap(NamedTuple):
    """The batch MAP and what led to it."""

    mean: np.ndarray  # (2,) [m], the lowest minimum found
    cov: np.ndarray  # (2, 2) [m^2], (P0^-1 + sum H^T R^-1 H)^-1 at mean
    cost: float  # f(mean)
    fit: Fit  # the measurements' goodness of fit at mean (the prior term not included)
    starts: np.ndarray  # (S, 2) [m], where Gauss-Newton started
    ends: np.ndarray  # (S, 2) [m], where each start ended
    costs: np.ndarray  # (S,) f at the ends


def map_cost(
    x: np.ndarray, prior_mean: np.ndarray, prior_cov: np.ndarray, batches: Sequence[Batch], chunk: int = CHUNK
) -> np.ndarray:
    """f(x) (...) of the module doc at x (..., 2) [m]."""
    x = np.asarray(x, dtype=float)
    return quad_inv2(np.asarray(prior_cov, dtype=float), x - prior_mean) + chi_square(x, batches, chunk)


def gauss_newton(
    starts: np.ndarray,
    prior_mean: np.ndarray,
    prior_cov: np.ndarray,
    batches: Sequence[Batch],
    iterations: int = 100,
    tolerance: float = 1e-9,
    chunk: int = CHUNK,
) -> tuple[np.ndarray, np.ndarray]:
    """Damped Gauss-Newton on f from each start (S, 2) [m] (module doc), batched over the starts.

    The step t d is halved (up to 40 times) until f(x + t d) <= f(x) (+ 1e-12 |f(x)| of
    rounding); a start stops (frozen, so it does not depend on the others) when its step is
    below `tolerance` [m], or when no halving decreases f, or after `iterations`.
    -> (ends (S, 2) [m], f at the ends (S,)).
    """
    prior_mean, prior_cov = np.asarray(prior_mean, dtype=float), np.asarray(prior_cov, dtype=float)
    prior_info = inv2(prior_cov)
    x = np.array(starts, dtype=float)
    f = map_cost(x, prior_mean, prior_cov, batches, chunk)
    active = np.isfinite(f)
    for _ in range(iterations):
        if not active.any():
            break
        xa = x[active]
        terms = normal_terms(xa, batches, chunk)
        rhs = (prior_info @ (prior_mean - xa)[..., None])[..., 0] + terms.grad
        step = psd_solve(prior_info + terms.info, rhs[..., None])[..., 0]  # (A, 2)
        fa, t = f[active], np.ones(len(xa))
        f_new = map_cost(xa + step, prior_mean, prior_cov, batches, chunk)
        for _ in range(40):
            worse = ~(f_new <= fa + 1e-12 * np.abs(fa))  # NaN counts as worse
            if not worse.any():
                break
            t = np.where(worse, 0.5 * t, t)
            f_new = np.where(worse, map_cost(xa + t[:, None] * step, prior_mean, prior_cov, batches, chunk), f_new)
        better = f_new <= fa + 1e-12 * np.abs(fa)
        moved = np.where(better, t * np.linalg.norm(step, axis=-1), 0.0)
        idx = np.flatnonzero(active)
        x[idx[better]] = xa[better] + t[better, None] * step[better]
        f[idx[better]] = f_new[better]
        active[idx] = better & (moved >= tolerance)
    return x, f


def grid_starts(
    prior_mean: np.ndarray,
    prior_cov: np.ndarray,
    batches: Sequence[Batch],
    points: int = GRID_POINTS,
    keep: int = GRID_STARTS,
    sigmas: float = PRIOR_SIGMAS,
    chunk: int = CHUNK,
) -> np.ndarray:
    """Starts for gauss_newton: the `keep` lowest local minima of f (over the 8 neighbours) on a
    points x points grid spanning +-sigmas prior standard deviations along the prior's principal
    axes around its mean. -> (S, 2) [m], S <= keep, the lowest first."""
    prior_mean, prior_cov = np.asarray(prior_mean, dtype=float), np.asarray(prior_cov, dtype=float)
    lam, vec = np.linalg.eigh(symmetrize(prior_cov))
    u = np.linspace(-sigmas, sigmas, points)
    a, b = np.meshgrid(u, u, indexing="ij")
    offsets = np.stack([a, b], axis=-1) * np.sqrt(np.maximum(lam, 0.0))  # (G, G, 2) in the principal axes
    grid = prior_mean + offsets @ vec.T
    cost = map_cost(grid, prior_mean, prior_cov, batches, chunk)  # (G, G)
    cost = np.where(np.isfinite(cost), cost, np.inf)
    padded = np.pad(cost, 1, constant_values=np.inf)
    lowest = np.ones(cost.shape, dtype=bool)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di or dj:
                lowest &= cost <= padded[1 + di : 1 + di + points, 1 + dj : 1 + dj + points]
    lowest &= np.isfinite(cost)
    idx = np.flatnonzero(lowest)
    idx = idx[np.argsort(cost.ravel()[idx], kind="stable")][:keep]
    return grid.reshape(-1, 2)[idx]


def batch_map(
    prior_mean: np.ndarray,
    prior_cov: np.ndarray,
    batches: Sequence[Batch],
    starts: np.ndarray | None = None,
    grid: bool = True,
    chunk: int = CHUNK,
    **options,
) -> BatchMap:
    """The batch MAP of prior N(prior_mean (2,), prior_cov (2, 2)) and the measurements in `batches`:
    gauss_newton from `starts` (S0, 2) [m] (e.g. a filter's estimate), the prior mean and, with
    `grid`, grid_starts; the lowest end, with its covariance and fit (module doc), every sum over
    the measurements in chunks of about `chunk` entries. `options` go to gauss_newton (iterations,
    tolerance)."""
    prior_mean, prior_cov = np.asarray(prior_mean, dtype=float), np.asarray(prior_cov, dtype=float)
    given = np.zeros((0, 2)) if starts is None else np.asarray(starts, dtype=float).reshape(-1, 2)
    extra = grid_starts(prior_mean, prior_cov, batches, chunk=chunk) if grid else np.zeros((0, 2))
    all_starts = np.concatenate([given, prior_mean[None], extra])
    ends, costs = gauss_newton(all_starts, prior_mean, prior_cov, batches, chunk=chunk, **options)
    best = int(np.argmin(np.where(np.isfinite(costs), costs, np.inf)))
    mean = ends[best]
    info = inv2(prior_cov) + normal_terms(mean, batches, chunk).info
    return BatchMap(
        mean, symmetrize(inv2(info)), float(costs[best]), fit_of(mean, batches, chunk), all_starts, ends, costs
    )
