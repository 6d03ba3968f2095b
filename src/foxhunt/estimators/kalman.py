"""Gaussian filters: the EKF (SPEC section 2), the iterated EKF and the unscented KF.

Pure functions over batches: means (M, 2) [m], covariances (M, 2, 2) [m^2]; the
measurement enters through a `MeasurementModel` evaluated at the UAV positions
s (M, N, 2) [m] of the step.
"""

from __future__ import annotations

from typing import Annotated

import numpy as np
from pydantic import Field

from foxhunt import scalar2
from foxhunt.estimators.base import EstimatorParams, NoParams, Update, register_estimator
from foxhunt.estimators.gaussian import GaussianState
from foxhunt.linalg import inv2, joseph_update, psd_solve, symmetrize
from foxhunt.models.base import MeasurementModel

# =============================================================================== EKF


def ekf_update(mean: np.ndarray, cov: np.ndarray, z: np.ndarray, s: np.ndarray, model: MeasurementModel) -> Update:
    """EKF update with measurements z (M, m) taken at UAV positions s (M, N, 2).

    nu = z - h(p_hat), S = H P H^T + R, K = P H^T S^-1 (by solving with S),
    p_hat += K nu, P = (I - K H) P (I - K H)^T + K R K^T, symmetrized.
    """
    lin = model.linearize(mean, s)  # one pass for H and h(p_hat)
    h, r = lin.jac, lin.noise
    nu = model.residual(z, lin.h)
    if h.shape[-2] == 1 and cov.shape[-1] == 2:
        gain, s_cov = _gain_2x1(cov, h, r)
        new_mean = mean + gain[..., 0] * nu  # K nu with K (M, 2, 1), nu (M, 1)
    else:
        hp = h @ cov
        s_cov = hp @ np.swapaxes(h, -1, -2) + r
        gain = np.swapaxes(psd_solve(s_cov, hp), -1, -2)  # K = (S^-1 H P)^T since S, P symmetric
        new_mean = mean + (gain @ nu[..., None])[..., 0]
    new_cov = joseph_update(cov, gain, h, r)
    return Update(new_mean, new_cov, nu, s_cov)


def _gain_2x1(cov: np.ndarray, h: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K (M, 2, 1) and S (M, 1, 1) for one measurement (N = 2): g = P h^T, S = h g + r, K = g / S."""
    k0, k1, s = scalar2.gain_2x1(cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1], h[..., 0, 0], h[..., 0, 1],
                                 r[..., 0, 0])
    gain = np.empty(s.shape + (2, 1))
    gain[..., 0, 0] = k0
    gain[..., 1, 0] = k1
    return gain, s[..., None, None]


@register_estimator("ekf", NoParams)
def _ekf(state: GaussianState, z, s, model, params):
    upd = ekf_update(state.mean, state.cov, z, s, model)
    return GaussianState(upd.mean, upd.cov), upd


# =============================================================================== IEKF


class IekfParams(EstimatorParams):
    """`[estimator]` keys of the iterated EKF."""

    iterations: Annotated[int, Field(ge=1, le=1000)] = 10  # Gauss-Newton iterations at most (1 = the EKF)
    tolerance: Annotated[float, Field(gt=0)] = 1e-3  # m: stop when the iterate moves less
    line_search: bool = True  # halve the Gauss-Newton step until the MAP cost decreases


def gauss_newton_update(
    mean, cov, z, r, h_fn, jac_fn, iterations: int = 10, tolerance: float = 1e-3, line_search: bool = True,
    residual=np.subtract,
) -> Update:  # fmt: skip
    """Iterated EKF update: Gauss-Newton on the MAP of prior N(mean, cov) x likelihood N(z; h(p), R),
    i.e. the minimum of f(x) = (x - mean)^T P^-1 (x - mean) + (z - h(x))^T R^-1 (z - h(x)).

    From x_0 = mean, with H_i = H(x_i), K_i = P H_i^T (H_i P H_i^T + R)^-1, the Gauss-Newton point
      g_i = mean + K_i (z - h(x_i) - H_i (mean - x_i)),
    and x_{i+1} = x_i + t (g_i - x_i), where with `line_search` t is halved (up to 30 times)
    until f(x_{i+1}) <= f(x_i) (damped Gauss-Newton: from a wide prior the full step can
    overshoot far along the range-difference band), else t = 1. Stops when
    |x_{i+1} - x_i| < tolerance [m] (per run; a converged run is frozen, so a run's result
    does not depend on the batch) or after `iterations` steps. The covariance is the Joseph
    form with the last K_i, H_i. One iteration without the line search is the EKF; for a
    linear h the first step is the Kalman filter's. The innovation returned is the EKF's
    (at the prior mean).
    mean (M, 2), cov (M, 2, 2), z (M, m), r (m, m); h_fn(x (M, 2)) -> (M, m),
    jac_fn(x) -> (M, m, 2); residual(z, h) -> z - h in the measurement's space.
    """
    p_inv = inv2(cov)
    r_b = np.broadcast_to(r, z.shape[:-1] + r.shape)

    def cost(x, hx):
        e, d = (x - mean)[..., None], residual(z, hx)[..., None]
        return np.sum(e * (p_inv @ e), axis=(-2, -1)) + np.sum(d * psd_solve(r_b, d), axis=(-2, -1))

    x = mean
    active = np.ones(mean.shape[0], dtype=bool)
    for i in range(iterations):
        h = jac_fn(x)
        hx = h_fn(x)
        hp = h @ cov
        s_cov = hp @ np.swapaxes(h, -1, -2) + r
        gain = np.swapaxes(psd_solve(s_cov, hp), -1, -2)
        resid = residual(z, hx) - (h @ (mean - x)[..., None])[..., 0]
        x_new = mean + (gain @ resid[..., None])[..., 0]
        if line_search:
            f_old, step, t = cost(x, hx), x_new - x, np.ones(len(x))
            f_new = cost(x_new, h_fn(x_new))
            for _ in range(30):
                worse = f_new > f_old
                if not worse.any():
                    break
                t = np.where(worse, 0.5 * t, t)
                x_try = x + t[:, None] * step
                f_new = np.where(worse, cost(x_try, h_fn(x_try)), f_new)
            x_new = x + t[:, None] * step
        if i == 0:
            nu0, s0, h_last, k_last = residual(z, hx), s_cov, h, gain
        else:
            a = active[:, None, None]
            h_last, k_last = np.where(a, h, h_last), np.where(a, gain, k_last)
        moved = np.linalg.norm(x_new - x, axis=-1)
        x = np.where(active[:, None], x_new, x)
        active = active & (moved >= tolerance)
        if not active.any():
            break
    return Update(x, joseph_update(cov, k_last, h_last, r), nu0, s0)


def iekf_update(mean, cov, z, s, model: MeasurementModel, iterations: int = 10, tolerance: float = 1e-3,
                line_search: bool = True) -> Update:  # fmt: skip
    """Iterated EKF update with the model's h and H at s (gauss_newton_update), R at the prior mean;
    shapes as ekf_update."""
    return gauss_newton_update(
        mean, cov, z, model.noise_cov(mean, s), lambda x: model.predict(x, s), lambda x: model.jacobian(x, s),
        iterations, tolerance, line_search, model.residual,
    )  # fmt: skip


@register_estimator("iekf", IekfParams)
def _iekf(state: GaussianState, z, s, model, params: IekfParams):
    upd = iekf_update(state.mean, state.cov, z, s, model, params.iterations, params.tolerance, params.line_search)
    return GaussianState(upd.mean, upd.cov), upd


# =============================================================================== UKF


class UkfParams(EstimatorParams):
    """`[estimator]` keys of the unscented KF (Merwe scaled sigma points)."""

    alpha: Annotated[float, Field(gt=0, le=1)] = 1.0  # sigma-point spread
    beta: Annotated[float, Field(ge=0)] = 2.0  # prior knowledge of the distribution (2 for Gaussian)
    kappa: Annotated[float, Field(gt=-2)] = 1.0  # secondary scaling (n + kappa > 0)


def merwe_weights(n: int, alpha: float, beta: float, kappa: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Van der Merwe's scaled sigma-point weights: lambda = alpha^2 (n + kappa) - n;
    Wm_0 = lambda / (n + lambda), Wc_0 = Wm_0 + 1 - alpha^2 + beta, W_i = 1 / (2 (n + lambda)).
    Returns wm (2n+1,), wc (2n+1,), lambda."""
    lam = alpha**2 * (n + kappa) - n
    wm = np.full(2 * n + 1, 0.5 / (n + lam))
    wc = wm.copy()
    wm[0] = lam / (n + lam)
    wc[0] = wm[0] + 1.0 - alpha**2 + beta
    return wm, wc, lam


def sigma_points(mean: np.ndarray, cov: np.ndarray, lam: float) -> np.ndarray:
    """chi_0 = x, chi_{1..n} = x + L_i, chi_{n+1..2n} = x - L_i, with L_i the columns of
    the Cholesky factor of (n + lambda) P. mean (M, n), cov (M, n, n) -> (M, 2n+1, n)."""
    n = mean.shape[-1]
    cols = np.swapaxes(np.linalg.cholesky((n + lam) * cov), -1, -2)  # row i = column i of L
    x = mean[..., None, :]
    return np.concatenate([x, x + cols, x - cols], axis=-2)


def ukf_update(mean, cov, z, s, model: MeasurementModel, alpha=1.0, beta=2.0, kappa=1.0) -> Update:
    """Unscented update with Merwe scaled sigma points of N(mean, cov):
    z_hat = sum Wm h(chi), S = sum Wc (h - z_hat)(h - z_hat)^T + R,
    C = sum Wc (chi - x)(h - z_hat)^T, K = C S^-1, x += K (z - z_hat), P -= K S K^T.
    R is the model's at the prior mean. Shapes as ekf_update."""
    wm, wc, lam = merwe_weights(mean.shape[-1], alpha, beta, kappa)
    chi = sigma_points(mean, cov, lam)  # (M, 5, 2)
    hs = model.predict(chi, s[..., None, :, :])  # (M, 5, m)
    z_hat = np.einsum("j,mjk->mk", wm, hs)
    dz = hs - z_hat[..., None, :]
    dx = chi - mean[..., None, :]
    s_cov = np.einsum("j,mja,mjb->mab", wc, dz, dz) + model.noise_cov(mean, s)
    cross = np.einsum("j,mja,mjb->mab", wc, dx, dz)  # (M, 2, m)
    gain = np.swapaxes(psd_solve(s_cov, np.swapaxes(cross, -1, -2)), -1, -2)
    nu = model.residual(z, z_hat)
    new_mean = mean + (gain @ nu[..., None])[..., 0]
    new_cov = symmetrize(cov - gain @ s_cov @ np.swapaxes(gain, -1, -2))
    return Update(new_mean, new_cov, nu, s_cov)


@register_estimator("ukf", UkfParams)
def _ukf(state: GaussianState, z, s, model, params: UkfParams):
    upd = ukf_update(state.mean, state.cov, z, s, model, params.alpha, params.beta, params.kappa)
    return GaussianState(upd.mean, upd.cov), upd
