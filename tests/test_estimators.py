"""Tests of the batched EKF (SPEC section 2): FilterPy reference and seeded statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from _models import tdoa_model
from foxhunt import estimators
from foxhunt.models import tdoa

C = 299_792_458.0


# ----------------------------------------------------------------- independent reference model
# Built from SPEC section 1 directly (not via foxhunt.measurement) so FilterPy's run is independent.


def ref_hx(x: np.ndarray, s: np.ndarray, z_uav: np.ndarray, z_e: float) -> np.ndarray:
    """h(x) = [r1 - rj]_j as a column (N-1, 1); x (2, 1), s (N, 2)."""
    px, py = float(x[0, 0]), float(x[1, 0])
    r = [math.sqrt((px - sx) ** 2 + (py - sy) ** 2 + (zu - z_e) ** 2) for (sx, sy), zu in zip(s, z_uav)]
    return np.array([[r[0] - rj] for rj in r[1:]])


def ref_jacobian(x: np.ndarray, s: np.ndarray, z_uav: np.ndarray, z_e: float) -> np.ndarray:
    """Row j: (p - s1)/r1 - (p - sj)/rj, horizontal part over the slant range; (N-1, 2)."""
    px, py = float(x[0, 0]), float(x[1, 0])
    u = []
    for (sx, sy), zu in zip(s, z_uav):
        r = math.sqrt((px - sx) ** 2 + (py - sy) ** 2 + (zu - z_e) ** 2)
        u.append(((px - sx) / r, (py - sy) / r))
    return np.array([[u[0][0] - uj[0], u[0][1] - uj[1]] for uj in u[1:]])


def ref_r(n: int, sigma_toa: float) -> np.ndarray:
    m = n - 1
    return (C * sigma_toa) ** 2 * (np.eye(m) + np.ones((m, m)))


def uav_track(n: int, steps: int) -> np.ndarray:
    """Moving UAV positions (steps, N, 2): straight legs with different headings, 40 m/s, 1 s."""
    start = np.array([[0.0, 0.0], [2000.0, 0.0], [-1500.0, 1000.0], [4000.0, -500.0]])[:n]
    heading = np.deg2rad(np.array([90.0, 75.0, 45.0, 120.0]))[:n]
    k = np.arange(1, steps + 1)[:, None, None]
    return start + 40.0 * 30.0 * k * np.stack([np.cos(heading), np.sin(heading)], axis=-1)  # 30 s legs


# ----------------------------------------------------------------- (a) FilterPy reference


@pytest.mark.parametrize("n", [2, 3])
def test_ekf_matches_filterpy(n):
    rng = np.random.default_rng(200 + n)
    m_runs, steps = 3, 8
    sigma_toa, z_e = 1e-8, 120.0
    z_uav = np.array([1000.0, 1400.0, 800.0, 1200.0])[:n]
    truth = np.array([6000.0, 8000.0])
    mean0 = np.array([5000.0, 5000.0])
    cov0 = np.array([[1500.0**2, 3.0e5], [3.0e5, 1000.0**2]])
    q = np.array([[25.0, 5.0], [5.0, 16.0]])
    r = ref_r(n, sigma_toa)
    track = uav_track(n, steps)
    # fixed seeded z sequence, different per run: true range differences plus TDOA noise
    z_seq = np.empty((steps, m_runs, n - 1))
    for k in range(steps):
        clean = ref_hx(truth[:, None], track[k], z_uav, z_e)[:, 0]
        noise = rng.normal(0.0, sigma_toa, size=(m_runs, n))
        z_seq[k] = clean + C * (noise[:, :1] - noise[:, 1:])

    # FilterPy, one filter per run
    fp_means = np.empty((steps, m_runs, 2))
    fp_covs = np.empty((steps, m_runs, 2, 2))
    fp_innov = np.empty((steps, m_runs, n - 1))
    fp_s = np.empty((steps, m_runs, n - 1, n - 1))
    for mm in range(m_runs):
        f = ExtendedKalmanFilter(dim_x=2, dim_z=n - 1)
        f.x = mean0.reshape(2, 1).copy()
        f.P = cov0.copy()
        f.F = np.eye(2)
        f.Q = q.copy()
        f.R = r.copy()
        for k in range(steps):
            f.predict()
            f.update(
                z_seq[k, mm].reshape(n - 1, 1),
                ref_jacobian,
                ref_hx,
                args=(track[k], z_uav, z_e),
                hx_args=(track[k], z_uav, z_e),
            )
            fp_means[k, mm] = f.x[:, 0]
            fp_covs[k, mm] = f.P
            fp_innov[k, mm] = f.y[:, 0]
            fp_s[k, mm] = f.S

    # foxhunt, all runs batched
    mean = np.broadcast_to(mean0, (m_runs, 2)).copy()
    cov = np.broadcast_to(cov0, (m_runs, 2, 2)).copy()
    for k in range(steps):
        cov = estimators.ekf_predict(cov, q)
        s = np.broadcast_to(track[k], (m_runs, n, 2))
        upd = estimators.ekf_update(mean, cov, z_seq[k], s, tdoa_model(z_uav, z_e, r))
        mean, cov = upd.mean, upd.cov
        assert mean.shape == (m_runs, 2) and cov.shape == (m_runs, 2, 2)
        np.testing.assert_allclose(mean, fp_means[k], rtol=1e-9)
        np.testing.assert_allclose(cov, fp_covs[k], rtol=1e-9)
        np.testing.assert_allclose(upd.innovation, fp_innov[k], rtol=1e-9, atol=1e-9 * np.abs(z_seq[k]).max())
        np.testing.assert_allclose(upd.innovation_cov, fp_s[k], rtol=1e-9)
    # the updates did real work (so the comparison covered a non-trivial trajectory):
    # the estimates moved far from the prior mean and the covariance shrank a lot
    assert np.all(np.linalg.norm(mean - mean0, axis=-1) > 500.0)
    assert np.all(np.trace(cov, axis1=-2, axis2=-1) < 0.1 * np.trace(cov0))


def test_ekf_update_single_run_equals_batch_row():
    rng = np.random.default_rng(210)
    n, m_runs = 3, 4
    mean = rng.normal([5000.0, 5000.0], 300.0, size=(m_runs, 2))
    cov = np.broadcast_to(np.diag([4e5, 2e5]), (m_runs, 2, 2)).copy()
    s = rng.uniform(-2000.0, 2000.0, size=(m_runs, n, 2))
    z_uav = np.array([900.0, 1100.0, 1300.0])
    z = rng.normal(0.0, 500.0, size=(m_runs, n - 1))
    r = ref_r(n, 1e-8)
    full = estimators.ekf_update(mean, cov, z, s, tdoa_model(z_uav, 0.0, r))
    for mm in range(m_runs):
        one = estimators.ekf_update(
            mean[mm : mm + 1], cov[mm : mm + 1], z[mm : mm + 1], s[mm : mm + 1], tdoa_model(z_uav, 0.0, r)
        )
        np.testing.assert_allclose(one.mean[0], full.mean[mm], rtol=1e-13)
        np.testing.assert_allclose(one.cov[0], full.cov[mm], rtol=1e-12)


# ----------------------------------------------------------------- (b) prediction


def test_ekf_predict_adds_q():
    rng = np.random.default_rng(220)
    a = rng.standard_normal((3, 2, 2))
    cov = a @ np.swapaxes(a, -1, -2) + np.eye(2)
    cov_in = cov.copy()
    # scalar q -> q I
    np.testing.assert_allclose(estimators.ekf_predict(cov, 4.0), cov + 4.0 * np.eye(2), rtol=1e-15)
    # (2, 2) q shared by all runs
    q = np.array([[3.0, 0.5], [0.5, 2.0]])
    np.testing.assert_allclose(estimators.ekf_predict(cov, q), cov + q, rtol=1e-15)
    # (M, 2, 2) q per run
    qm = np.stack([q, 2 * q, 3 * q])
    np.testing.assert_allclose(estimators.ekf_predict(cov, qm), cov + qm, rtol=1e-15)
    # Q = 0 (the default): covariance unchanged
    np.testing.assert_array_equal(estimators.ekf_predict(cov), cov)
    np.testing.assert_array_equal(estimators.ekf_predict(cov, 0.0), cov)
    # the input is not modified in place
    np.testing.assert_array_equal(cov, cov_in)


def test_predict_then_update_leaves_mean_to_the_update():
    # The prediction touches only the covariance (the emitter does not move): a zero
    # innovation after predicting with any Q leaves the mean where it was.
    mean = np.array([[5000.0, 4000.0]])
    cov = estimators.ekf_predict(np.diag([1e6, 2e6])[None], np.diag([100.0, 50.0]))
    s = np.array([[[0.0, 0.0], [2000.0, 0.0]]])
    z_uav = np.array([1000.0, 1000.0])
    z = tdoa.predict(mean, s, z_uav, 0.0)
    r = ref_r(2, 1e-8)
    upd = estimators.ekf_update(mean, cov, z, s, tdoa_model(z_uav, 0.0, r))
    np.testing.assert_allclose(upd.mean, mean, rtol=0, atol=1e-9)
    # and the covariance is the rank-one update P - P h h^T P / (h P h^T + r) with P = P^-
    # (N = 2: one range difference; h the reference model's Jacobian at the mean)
    h = ref_jacobian(mean[0][:, None], s[0], z_uav, 0.0)[0]
    ph = cov[0] @ h
    np.testing.assert_allclose(
        upd.cov[0], cov[0] - np.outer(ph, ph) / (h @ ph + r[0, 0]), rtol=1e-9, atol=1e-9 * np.abs(cov[0]).max()
    )


def test_normalized_innovation_squared_against_direct_formula():
    rng = np.random.default_rng(230)
    for m in (1, 3):
        nu = rng.standard_normal((5, m))
        a = rng.standard_normal((5, m, m))
        s = a @ np.swapaxes(a, -1, -2) + np.eye(m)
        nis = estimators.normalized_innovation_squared(nu, s)
        expected = [nu[i] @ np.linalg.inv(s[i]) @ nu[i] for i in range(5)]
        np.testing.assert_allclose(nis, expected, rtol=1e-12)


# ----------------------------------------------------------------- (c) seeded innovation statistics


def _innovation_statistics(n: int, seed: int, m_runs: int = 2000, steps: int = 20):
    """NIS and normalized innovations of a consistent filter: truth drawn from the prior per run."""
    rng = np.random.default_rng(seed)
    sigma_toa, z_e = 1e-8, 0.0
    z_uav = np.array([1000.0, 1200.0, 800.0])[:n]
    prior_mean = np.array([6000.0, 8000.0])
    prior_cov = np.diag([50.0**2, 50.0**2])  # small prior: the linearization error is negligible
    truth = prior_mean + rng.standard_normal((m_runs, 2)) @ np.linalg.cholesky(prior_cov).T
    r = tdoa.noise_covariance(n, sigma_toa)
    start = np.array([[0.0, 0.0], [2000.0, 0.0], [-2000.0, 1000.0]])[:n]
    velocity = 40.0 * np.array([[0.0, 1.0], [0.0, 1.0], [1.0, 0.0]])[:n]
    mean = np.broadcast_to(prior_mean, (m_runs, 2)).copy()
    cov = np.broadcast_to(prior_cov, (m_runs, 2, 2)).copy()
    nis = np.empty((steps, m_runs))
    nu_norm = np.empty((steps, m_runs))
    for k in range(steps):
        s = np.broadcast_to(start + (k + 1) * 10.0 * velocity, (m_runs, n, 2))  # 10 s steps
        r_true = tdoa.slant_ranges(truth, s, z_uav, z_e)
        toa_noise = rng.normal(0.0, sigma_toa, size=(m_runs, n))  # per UAV, independent
        z = tdoa.measure(r_true, toa_noise)
        cov = estimators.ekf_predict(cov)
        upd = estimators.ekf_update(mean, cov, z, s, tdoa_model(z_uav, z_e, r))
        mean, cov = upd.mean, upd.cov
        nis[k] = estimators.normalized_innovation_squared(upd.innovation, upd.innovation_cov)
        nu_norm[k] = upd.innovation[:, 0] / np.sqrt(upd.innovation_cov[:, 0, 0])
    return nis, nu_norm


@pytest.mark.parametrize("n", [2, 3])
def test_nis_mean_is_chi_square_dof(n):
    nis, _ = _innovation_statistics(n, seed=300 + n)
    dof = n - 1
    samples = nis.size  # M * steps = 40 000; innovations of a consistent filter are white
    # NIS ~ chi2(dof): mean dof, variance 2 dof. sd of the sample mean = sqrt(2 dof / samples)
    # = 0.0071 (dof 1) or 0.0100 (dof 2). Bound: 5 sd (+ nothing for linearization, which
    # with a 50 m prior at ~10 km is ~1e-4 relative).
    tol = 5.0 * math.sqrt(2.0 * dof / samples)
    assert abs(nis.mean() - dof) < tol, (nis.mean(), dof, tol)
    # per step too (M = 2000 samples per step): sd sqrt(2 dof / 2000), bound 5 sd
    tol_step = 5.0 * math.sqrt(2.0 * dof / nis.shape[1])
    assert np.all(np.abs(nis.mean(axis=1) - dof) < tol_step)


def test_normalized_innovation_n2_mean_zero_variance_one():
    _, nu = _innovation_statistics(2, seed=310)
    samples = nu.size  # 40 000 draws of N(0, 1) if the filter is consistent
    # mean: sd 1/sqrt(samples) = 0.0050, bound 5 sd = 0.025
    assert abs(nu.mean()) < 5.0 / math.sqrt(samples), nu.mean()
    # variance: sd of a sample variance of N(0,1) is sqrt(2/samples) = 0.0071, bound 5 sd = 0.035
    assert abs(nu.var() - 1.0) < 5.0 * math.sqrt(2.0 / samples), nu.var()
    # uncorrelated across steps (whiteness): lag-1 correlation sd 1/sqrt(M (steps-1)), bound 5 sd
    lag1 = np.mean(nu[1:] * nu[:-1])
    assert abs(lag1) < 5.0 / math.sqrt(nu.shape[1] * (nu.shape[0] - 1)), lag1
