"""Gaussian filters: the EKF (SPEC section 2), the iterated EKF and the unscented KF (iterated as the
posterior linearization filter).

Pure functions over batches: means (M, 2) [m], covariances (M, 2, 2) [m^2]; the
measurement enters through a `MeasurementModel` evaluated at the UAV positions
s (M, N, 2) [m] of the step.
"""

from __future__ import annotations

from typing import Annotated, NamedTuple

import numpy as np
from pydantic import Field

from foxhunt import closed_forms
from foxhunt.estimators.base import EstimatorParams, NoParams, Update, register_estimator
from foxhunt.estimators.gaussian import GaussianState
from foxhunt.linalg import cholesky_where, inv2, joseph_update, psd_solve, symmetrize
from foxhunt.models.base import Linearization, MeasurementModel

# =============================================================================== EKF


def ekf_update(mean: np.ndarray, cov: np.ndarray, z: np.ndarray, s: np.ndarray, model: MeasurementModel) -> Update:
    """EKF update with measurements z (M, m) taken at UAV positions s (M, N, 2).

    nu = z - h(p_hat), S = H P H^T + R, K = P H^T S^-1 (by solving with S),
    p_hat += K nu, P = (I - K H) P (I - K H)^T + K R K^T, symmetrized.
    """
    return ekf_update_linearized(mean, cov, z, model.linearize(mean, s), model)  # one pass for H and h(p_hat)


def ekf_update_linearized(
    mean: np.ndarray, cov: np.ndarray, z: np.ndarray, lin: Linearization, model: MeasurementModel
) -> Update:
    """ekf_update with h, H and R at the prior mean given (`lin`, as from model.linearize)."""
    nu = model.residual(z, lin.h)
    gain, s_cov, new_cov = ekf_gain(cov, lin, getattr(model, "considered", 0))
    return Update(ekf_correct(mean, gain, nu), new_cov, nu, s_cov)


def ekf_gain(cov: np.ndarray, lin: Linearization, considered: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the EKF update does not take from z: the gain K (M, n, m), S (M, m, m) and the Joseph
    covariance (M, n, n), for the prior covariance cov and the linearization lin at its mean.
    considered > 0: the last `considered` state components are consider parameters (Schmidt-Kalman):
    their rows of K are zero, so their mean and covariance stay, and the Joseph form (valid for any
    gain) gives the cross-covariance P_xb and P_xx with their uncertainty counted."""
    h, r = lin.jac, lin.noise
    if h.shape[-2] == 1 and cov.shape[-1] == 2:
        gain, s_cov = _gain_2x1(cov, h, r)
    else:
        hp = h @ cov
        s_cov = hp @ np.swapaxes(h, -1, -2) + r
        gain = np.swapaxes(psd_solve(s_cov, hp), -1, -2)  # K = (S^-1 H P)^T since S, P symmetric
    if considered:
        gain[..., cov.shape[-1] - considered :, :] = 0.0
    return gain, s_cov, joseph_update(cov, gain, h, r)


def ekf_correct(mean: np.ndarray, gain: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """p_hat + K nu; mean (M, 2), gain (M, 2, m), nu (M, m)."""
    if gain.shape[-1] == 1:
        return mean + gain[..., 0] * nu  # K (M, 2, 1), nu (M, 1)
    return mean + (gain @ nu[..., None])[..., 0]


def _gain_2x1(cov: np.ndarray, h: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K (M, 2, 1) and S (M, 1, 1) for one measurement (N = 2): g = P h^T, S = h g + r, K = g / S."""
    k0, k1, s = closed_forms.gain_2x1(
        cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1], h[..., 0, 0], h[..., 0, 1], r[..., 0, 0]
    )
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
    """Gauss-Newton iterations at most (1: the EKF)."""
    tolerance: Annotated[float, Field(gt=0)] = 1e-3  # m: stop when the iterate moves less
    """[m] Stop when the iterate moves less."""
    line_search: bool = True  # halve the Gauss-Newton step until the MAP cost decreases
    """Halve each step until its cost decreases (iekf: the Gauss-Newton step and the MAP cost; ukf: each linearization's after the first)."""


def gauss_newton_update(
    mean,
    cov,
    z,
    r,
    h_fn,
    jac_fn,
    iterations: int = 10,
    tolerance: float = 1e-3,
    line_search: bool = True,
    residual=np.subtract,
) -> Update:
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
    mean (M, 2), cov (M, 2, 2), z (M, m), r (m, m) or (M, m, m); h_fn(x (M, 2)) -> (M, m),
    jac_fn(x) -> (M, m, 2); residual(z, h) -> z - h in the measurement's space.
    """
    p_inv = inv2(cov) if cov.shape[-1] == 2 else np.linalg.inv(cov)  # closed form for the 2-D position
    r_b = np.broadcast_to(r, z.shape[:-1] + r.shape[-2:])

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


def iekf_update(
    mean, cov, z, s, model: MeasurementModel, iterations: int = 10, tolerance: float = 1e-3, line_search: bool = True
) -> Update:
    """Iterated EKF update with the model's h and H at s (gauss_newton_update), R at the prior mean;
    shapes as ekf_update."""
    return gauss_newton_update(
        mean,
        cov,
        z,
        model.noise_cov(mean, s),
        lambda x: model.predict(x, s),
        lambda x: model.jacobian(x, s),
        iterations,
        tolerance,
        line_search,
        model.residual,
    )


@register_estimator("iekf", IekfParams)
def _iekf(state: GaussianState, z, s, model, params: IekfParams):
    upd = iekf_update(state.mean, state.cov, z, s, model, params.iterations, params.tolerance, params.line_search)
    return GaussianState(upd.mean, upd.cov), upd


# =============================================================================== UKF


class UkfParams(EstimatorParams):
    """`[estimator]` keys of the unscented KF (Merwe scaled sigma points), iterated as the posterior
    linearization filter."""

    alpha: Annotated[float, Field(gt=0, le=1)] = 0.5  # sigma-point spread (why 0.5: ukf_update)
    """Merwe scaled sigma points' spread."""
    beta: Annotated[float, Field(ge=0)] = 2.0  # prior knowledge of the distribution (2 for Gaussian)
    """Prior knowledge of the distribution (2 for a Gaussian)."""
    kappa: Annotated[float, Field(gt=-2)] = 1.0  # secondary scaling (n + kappa > 0)
    """Secondary scaling (n + kappa > 0)."""
    # statistical linearizations per update at most, each w.r.t. the last posterior (1 = the plain UKF)
    linearizations: Annotated[int, Field(ge=1, le=1000)] = 10
    """Statistical linearizations per update at most (1: the plain UKF)."""
    linearization_tolerance: Annotated[float, Field(gt=0)] = 1e-3  # m: stop when the mean moves less
    """[m] Stop when the mean moves less."""
    line_search: bool = True  # halve each step after the first until its cost decreases
    """Halve each step until its cost decreases (iekf: the Gauss-Newton step and the MAP cost; ukf: each linearization's after the first)."""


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
    cols = np.swapaxes(np.linalg.cholesky((mean.shape[-1] + lam) * cov), -1, -2)  # row i = column i of L
    x = mean[..., None, :]
    return np.concatenate([x, x + cols, x - cols], axis=-2)


class SigmaLinearization(NamedTuple):
    """Statistical linear regression of h w.r.t. N(x, P) on sigma points x + offsets (one batch of runs)."""

    offsets: np.ndarray  # chi - x (M, 2n+1, n): 0 and +- the columns of chol((n + lambda) P)
    z_bar: np.ndarray  # sum Wm h(chi) (M, m)
    psi: np.ndarray  # sum Wc (chi - x)(h - z_bar)^T (M, n, m)
    phi: np.ndarray  # sum Wc (h - z_bar)(h - z_bar)^T (M, m, m)
    ok: np.ndarray  # (M,) bool: P is positive definite (else the moments are NaN)


def weighted_mean(h: np.ndarray, w: np.ndarray) -> np.ndarray:
    """sum_j w_j h_j over the sigma points: h (M, k, m), w (k,) -> (M, m); the mean of a vector-space
    measurement (a model's `measurement_mean` for another space)."""
    return np.einsum("j,mjk->mk", w, h)


def statistical_linearization(
    mean, cov, h_fn, wm, wc, lam, idx=slice(None), mean_fn=weighted_mean, residual=np.subtract
) -> SigmaLinearization:
    """Statistical linear regression of h w.r.t. N(mean, cov) on Merwe sigma points chi (the
    unscented transform): h(x) ~ z_bar + A (x - mean) + e with A = Psi^T cov^-1 and e of covariance
    Omega = Phi - A cov A^T (h's spread about that line: the linearization error).
    mean (M, n), cov (M, n, n); h_fn(chi (M, 2n+1, n), idx) -> (M, 2n+1, m) for the runs idx of the batch;
    mean_fn(h, wm) -> z_bar and residual(h, z_bar) -> h - z_bar in the measurement's space."""
    chol, ok = cholesky_where((mean.shape[-1] + lam) * cov)
    cols = np.swapaxes(chol, -1, -2)  # row i = column i of L
    offsets = np.concatenate([np.zeros_like(mean)[..., None, :], cols, -cols], axis=-2)
    hs = h_fn(mean[..., None, :] + offsets, idx)
    z_bar = mean_fn(hs, wm)
    dz = residual(hs, z_bar[..., None, :])
    psi = np.einsum("j,mja,mjb->mab", wc, offsets, dz)
    phi = np.einsum("j,mja,mjb->mab", wc, dz, dz)
    if not ok.all():
        z_bar[~ok], psi[~ok], phi[~ok] = np.nan, np.nan, np.nan
    return SigmaLinearization(offsets, z_bar, psi, phi, ok)


# The line search halves a step that raises f_i by more than this fraction. Near a fixed point
# the steps are nearly neutral (f_i's slope there is the sigma-point quadrature's error), and a
# strict f_new > f_old would let the last bits of z decide a halving: the result would jump
# with them (1e-5 m for a 1e-14 relative change of z) instead of moving with them.
IPLF_COST_SLACK = 1e-6


def _iplf_cost(x, offsets, idx, m, p_inv, z, w, wm, h_fn, residual, h_bar=None, mean_fn=weighted_mean):
    """The line search's cost f_i(x) = (x - m)^T P^-1 (x - m) + (z - h_i(x))^T w^-1 (z - h_i(x)), w = R + Omega_i,
    h_i(x) = sum Wm h(x + offsets) (h averaged over N(x, P_i); h_bar if given) for the runs idx -> (M',)."""
    if h_bar is None:
        h_bar = mean_fn(h_fn(x[..., None, :] + offsets, idx), wm)
    e, d = (x - m)[..., None], residual(z, h_bar)[..., None]
    return np.sum(e * (p_inv @ e), axis=(-2, -1)) + np.sum(d * psd_solve(w, d), axis=(-2, -1))


def _halve_until_no_rise(
    x, step, offsets, idx, m, p_inv, z, w, z_bar, wm, h_fn, residual, mean_fn=weighted_mean
) -> np.ndarray:
    """Step lengths t (M',): 1, halved (up to 30 times) while f_i(x + t step) > f_i(x) (1 + IPLF_COST_SLACK);
    z_bar = h_i(x). The arguments as _iplf_cost's, for the runs idx."""
    f_old = _iplf_cost(x, offsets, idx, m, p_inv, z, w, wm, h_fn, residual, z_bar)
    f_new = _iplf_cost(x + step, offsets, idx, m, p_inv, z, w, wm, h_fn, residual, mean_fn=mean_fn)
    t = np.ones(len(x))
    for _ in range(30):
        worse = np.flatnonzero(f_new > f_old * (1.0 + IPLF_COST_SLACK))  # NaN compares False: caught by the caller
        if worse.size == 0:
            break
        t[worse] *= 0.5
        f_new[worse] = _iplf_cost(
            x[worse] + t[worse, None] * step[worse],
            offsets[worse],
            idx[worse],
            m[worse],
            p_inv[worse],
            z[worse],
            w[worse],
            wm,
            h_fn,
            residual,
            mean_fn=mean_fn,
        )
    return t


def posterior_linearization_update(
    mean,
    cov,
    z,
    r,
    h_fn,
    alpha=0.5,
    beta=2.0,
    kappa=1.0,
    iterations: int = 10,
    tolerance: float = 1e-3,
    line_search: bool = True,
    residual=np.subtract,
    mean_fn=weighted_mean,
) -> Update:
    """Iterated posterior linearization (IPLF; Garcia-Fernandez, Svensson, Morelande and Sarkka,
    "Posterior linearization filter: principles and implementation using sigma points", IEEE
    TSP 63(20), 2015) on Merwe scaled sigma points, damped by a line search.

    Iteration i linearizes h statistically (statistical_linearization) w.r.t. the current
    posterior approximation N(x_i, P_i), from (x_0, P_0) = the prior N(mean, cov) =: N(m, P):
    h(x) ~ z_bar_i + A_i (x - x_i) + e, e ~ N(0, Omega_i), and updates the prior with that
    linear model:
      S_i = A_i P A_i^T + Omega_i + R,  K_i = P A_i^T S_i^-1,
      g_i = m + K_i (z - z_bar_i - A_i (m - x_i)),  G_i = P - K_i S_i K_i^T.
    So the sigma points are spread by the posterior, not by the wide prior (whose sigma points
    straddle a curved range-difference band). The first iteration is the unscented update
    (S_0 = Phi_0 + R, K_0 = Psi_0 S_0^-1, computed so) and is taken whole:
    x_1, P_1 = g_0, G_0. Later ones move x_{i+1} = x_i + t (g_i - x_i), P_{i+1} = P_i + t (G_i - P_i)
    (a convex combination, so positive definite), t = 1, or with `line_search` halved (up to 30
    times) while the cost that g_i is the Gauss-Newton step for rises (by more than IPLF_COST_SLACK),
      f_i(x) = (x - m)^T P^-1 (x - m) + (z - h_i(x))^T (R + Omega_i)^-1 (z - h_i(x)),
    h_i(x) = sum Wm h(x + chi_i - x_i) (h averaged over N(x, P_i)). That keeps an iterate stopped
    early from being an overshoot: in the closed loop of the default scenario, 3 or 5
    linearizations without it ended 1-2 runs in 1000 far off on 3-4 of 8 seeds, with it none. A
    fixed point is one of the undamped iteration either way; for a linear h every g_i, G_i is
    the Kalman filter's. Stops when |x_{i+1} - x_i| < tolerance [m] (per run: a converged run is frozen
    and only the others are evaluated again, so a run's result does not depend on its batch)
    or after `iterations` linearizations; a run whose next linearization fails (P_i not positive
    definite, a step not finite) keeps its last iterate. The innovation returned is the unscented
    one (z - z_bar_0, S_0), predicted from the prior.
    mean (M, n), cov (M, n, n), z (M, m), r (m, m) or (M, m, m); h_fn(chi (M', k, n), idx) ->
    (M', k, m) for the runs idx (an index array, or slice(None) for all); residual(z, h) -> z - h and
    mean_fn(h (M', k, m), wm (k,)) -> (M', m) the weighted mean, in the measurement's space.
    """
    wm, wc, lam = merwe_weights(mean.shape[-1], alpha, beta, kappa)
    r_b = np.broadcast_to(r, z.shape[:-1] + r.shape[-2:])
    lin = statistical_linearization(mean, cov, h_fn, wm, wc, lam, mean_fn=mean_fn, residual=residual)
    s0 = lin.phi + r_b
    nu0 = residual(z, lin.z_bar)
    gain = np.swapaxes(psd_solve(s0, np.swapaxes(lin.psi, -1, -2)), -1, -2)  # K = Psi S^-1
    x = mean + (gain @ nu0[..., None])[..., 0]
    p = symmetrize(cov - gain @ s0 @ np.swapaxes(gain, -1, -2))
    active = np.flatnonzero(lin.ok & np.all(np.isfinite(x), axis=-1))
    p_inv = np.full_like(cov, np.nan)
    if line_search and iterations > 1:
        p_inv[active] = np.linalg.inv(cov[active])  # positive definite there
    for _ in range(iterations - 1):
        if active.size == 0:
            break
        lin = statistical_linearization(x[active], p[active], h_fn, wm, wc, lam, active, mean_fn, residual)
        if not lin.ok.all():  # P_i not positive definite (rounding): the run keeps its iterate
            active, lin = active[lin.ok], SigmaLinearization(*(f[lin.ok] for f in lin))
            if active.size == 0:
                break
        xa, pa, m0, c0 = x[active], p[active], mean[active], cov[active]
        a = np.swapaxes(psd_solve(pa, lin.psi), -1, -2)  # A = Psi^T P_i^-1 (P_i symmetric)
        w = lin.phi - a @ lin.psi + r_b[active]  # Omega + R, Omega = Phi - A P_i A^T
        pat = c0 @ np.swapaxes(a, -1, -2)  # P A^T
        s_cov = a @ pat + w
        gain = np.swapaxes(psd_solve(s_cov, np.swapaxes(pat, -1, -2)), -1, -2)
        resid = residual(z[active], lin.z_bar) - (a @ (m0 - xa)[..., None])[..., 0]
        step = m0 + (gain @ resid[..., None])[..., 0] - xa  # g_i - x_i
        p_step = symmetrize(c0 - gain @ s_cov @ np.swapaxes(gain, -1, -2)) - pa  # G_i - P_i
        t = np.ones(len(active))
        # the line search, for the runs whose whole step would not already end their iteration
        rows = np.flatnonzero(np.linalg.norm(step, axis=-1) >= tolerance) if line_search else np.empty(0, int)
        if rows.size:
            idx = active[rows]
            t[rows] = _halve_until_no_rise(
                xa[rows],
                step[rows],
                lin.offsets[rows],
                idx,
                mean[idx],
                p_inv[idx],
                z[idx],
                w[rows],
                lin.z_bar[rows],
                wm,
                h_fn,
                residual,
                mean_fn,
            )
        x_new = xa + t[:, None] * step
        p_new = pa + t[:, None, None] * p_step
        good = np.all(np.isfinite(x_new), axis=-1) & np.all(np.isfinite(p_new), axis=(-2, -1))
        x[active[good]], p[active[good]] = x_new[good], p_new[good]
        moved = np.linalg.norm(x_new - xa, axis=-1)
        active = active[good & (moved >= tolerance)]
    return Update(x, p, nu0, s0)


def ukf_update(
    mean,
    cov,
    z,
    s,
    model: MeasurementModel,
    alpha=0.5,
    beta=2.0,
    kappa=1.0,
    iterations: int = 10,
    tolerance: float = 1e-3,
    line_search: bool = True,
) -> Update:
    """Unscented update with Merwe scaled sigma points of N(mean, cov), iterated as the posterior
    linearization filter (posterior_linearization_update). Its first linearization is the
    plain UKF: z_hat = sum Wm h(chi), S = sum Wc (h - z_hat)(h - z_hat)^T + R,
    C = sum Wc (chi - x)(h - z_hat)^T, K = C S^-1, x += K (z - z_hat), P -= K S K^T.
    R is the model's at the prior mean. Shapes as ekf_update.

    The default alpha is 0.5 rather than 1: from the 3 km prior the first posteriors are a
    band a few tens of metres across and kilometres along, curved; with alpha = 1 the sigma
    points 1.7 standard deviations out reach 5 km along it, where the band has curved away,
    the iteration cycles between two approximations (e.g. 280 and 600 m across the band)
    instead of converging, and where damped to convergence its fixed point lost 4 runs in
    1000 of the default scenario; alpha 0.3..0.6 converge and lost none in 8 x 1000."""

    def h_fn(chi, idx):
        runs = model if isinstance(idx, slice) else model.runs(idx)
        return runs.predict(chi, s[idx][..., None, :, :])

    return posterior_linearization_update(
        mean,
        cov,
        z,
        model.noise_cov(mean, s),
        h_fn,
        alpha,
        beta,
        kappa,
        iterations,
        tolerance,
        line_search,
        model.residual,
        model.measurement_mean,
    )


@register_estimator("ukf", UkfParams)
def _ukf(state: GaussianState, z, s, model, params: UkfParams):
    upd = ukf_update(
        state.mean,
        state.cov,
        z,
        s,
        model,
        params.alpha,
        params.beta,
        params.kappa,
        params.linearizations,
        params.linearization_tolerance,
        params.line_search,
    )
    return GaussianState(upd.mean, upd.cov), upd
