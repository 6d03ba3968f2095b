"""Tests of the TDOA measurement model (SPEC section 1)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from foxhunt.models import tdoa
from foxhunt.models.tdoa import SPEED_OF_LIGHT as C


def _scene(rng: np.random.Generator, m: int, n: int):
    p = rng.uniform(2000.0, 9000.0, size=(m, 2))
    s = rng.uniform(-3000.0, 3000.0, size=(m, n, 2))
    z_uav = rng.uniform(300.0, 2500.0, size=n)
    return p, s, z_uav


def test_speed_of_light_default():
    assert C == 299_792_458.0


@pytest.mark.parametrize("per_run_altitude", [False, True])
def test_slant_ranges_against_direct_3d_distance(per_run_altitude):
    rng = np.random.default_rng(100)
    m, n, z_e = 4, 3, 137.0
    p, s, z_uav = _scene(rng, m, n)
    if per_run_altitude:
        z_uav = rng.uniform(300.0, 2500.0, size=(m, n))
    r = tdoa.slant_ranges(p, s, z_uav, z_e)
    assert r.shape == (m, n)
    for i in range(m):
        for j in range(n):
            zj = z_uav[i, j] if per_run_altitude else z_uav[j]
            expected = math.dist((p[i, 0], p[i, 1], z_e), (s[i, j, 0], s[i, j, 1], zj))
            assert r[i, j] == pytest.approx(expected, rel=1e-14)


def test_slant_ranges_equal_altitude_is_planar():
    p = np.array([[3.0, 4.0]])
    s = np.array([[[0.0, 0.0], [3.0, 0.0]]])
    r = tdoa.slant_ranges(p, s, np.array([50.0, 50.0]), z_e=50.0)
    np.testing.assert_allclose(r, [[5.0, 4.0]], rtol=1e-15)
    # altitude is never dropped: 3-4-12 -> 13
    r3 = tdoa.slant_ranges(p, s[:, :1], np.array([12.0]), z_e=0.0)
    np.testing.assert_allclose(r3, [[13.0]], rtol=1e-15)


def test_range_differences_sign_is_r1_minus_rj():
    r = np.array([[10.0, 3.0, 12.5, 1.0], [1.0, 2.0, 4.0, 8.0]])
    d = tdoa.range_differences(r)
    np.testing.assert_array_equal(d, [[7.0, -2.5, 9.0], [-1.0, -3.0, -7.0]])


def test_predict_is_range_difference_of_slant_ranges():
    rng = np.random.default_rng(101)
    p, s, z_uav = _scene(rng, 3, 3)
    h = tdoa.predict(p, s, z_uav, 20.0)
    for i in range(3):
        r = [math.dist((*p[i], 20.0), (*s[i, j], z_uav[j])) for j in range(3)]
        np.testing.assert_allclose(h[i], [r[0] - r[1], r[0] - r[2]], rtol=1e-12)


@pytest.mark.parametrize("n", [2, 3])
def test_jacobian_against_central_finite_differences(n):
    rng = np.random.default_rng(110 + n)
    m, z_e = 5, 250.0
    p, s, _ = _scene(rng, m, n)
    z_uav = np.linspace(400.0, 2000.0, n)  # different altitudes
    h = tdoa.jacobian(p, s, z_uav, z_e)
    assert h.shape == (m, n - 1, 2)
    # h is smooth on the scale of the ranges (km); with step 1 m the truncation error of a
    # central difference is ~ (1 m / 1 km)^2 ~ 1e-6 relative and rounding ~ 1e-16 * 1e4 m / 1 m.
    step = 1.0
    fd = np.empty_like(h)
    for k in range(2):
        dp = np.zeros(2)
        dp[k] = step
        fd[..., k] = (tdoa.predict(p + dp, s, z_uav, z_e) - tdoa.predict(p - dp, s, z_uav, z_e)) / (2 * step)
    np.testing.assert_allclose(h, fd, rtol=0, atol=1e-6)
    # the slant range (not the horizontal one) is in the denominator: the planar formula
    # differs from the 3-D one by far more than the tolerance
    planar = tdoa.jacobian(p, s, np.full(n, z_e), z_e)
    assert np.max(np.abs(planar - h)) > 1e-3


def test_unit_vectors_horizontal_part_over_slant_range():
    p = np.array([[3.0, 4.0]])
    s = np.array([[[0.0, 0.0]]])
    u, r = tdoa.unit_vectors(p, s, np.array([12.0]))
    np.testing.assert_allclose(r, [[13.0]])
    np.testing.assert_allclose(u, [[[3.0 / 13.0, 4.0 / 13.0]]], rtol=1e-15)


@pytest.mark.parametrize("n", [2, 3, 4, 6])
def test_noise_covariance_structure(n):
    sigma = 1e-8
    r = tdoa.noise_covariance(n, sigma)
    cs2 = (C * sigma) ** 2
    assert r.shape == (n - 1, n - 1)
    np.testing.assert_allclose(np.diag(r), 2.0 * cs2, rtol=1e-15)
    off = r[~np.eye(n - 1, dtype=bool)]
    np.testing.assert_allclose(off, cs2, rtol=1e-15)
    np.testing.assert_allclose(r, cs2 * (np.eye(n - 1) + np.ones((n - 1, n - 1))), rtol=1e-15)


def test_noise_covariance_two_uavs_is_scalar_two_c2_sigma2():
    r = tdoa.noise_covariance(2, 3e-9, c=2.0e8)
    assert r.shape == (1, 1)
    assert r[0, 0] == pytest.approx(2.0 * (2.0e8 * 3e-9) ** 2, rel=1e-15)


def test_measure_noise_sign_and_propagation_speed():
    r_true = np.array([[1000.0, 400.0, 2500.0]])
    noise = np.array([[1e-9, 0.0, 0.0]])
    z = tdoa.measure(r_true, noise, c=1e8)
    # c (t1 - tj) = r1 - rj + c (n1 - nj): noise on UAV 1 adds to every component
    np.testing.assert_allclose(z, [[600.0 + 0.1, -1500.0 + 0.1]], rtol=1e-14)
    noise = np.array([[0.0, 2e-9, -3e-9]])
    z = tdoa.measure(r_true, noise, c=1e8)
    np.testing.assert_allclose(z, [[600.0 - 0.2, -1500.0 + 0.3]], rtol=1e-14)


@pytest.mark.parametrize("n", [2, 3, 4])
def test_measure_sample_covariance_matches_r(n):
    rng = np.random.default_rng(120 + n)
    draws, sigma = 200_000, 1e-8
    r_true = rng.uniform(1000.0, 20000.0, size=(draws, n))
    toa_noise = rng.normal(0.0, sigma, size=(draws, n))  # independent per UAV
    z = tdoa.measure(r_true, toa_noise)
    e = z - tdoa.range_differences(r_true)
    cov = np.cov(e, rowvar=False).reshape(n - 1, n - 1)
    r = tdoa.noise_covariance(n, sigma)
    # Tolerance from the sampling error of a sample covariance of Gaussian data:
    # sd(cov_ij) = sqrt((R_ii R_jj + R_ij^2) / draws). Here R_ii = 2 c2s2, R_ij = c2s2, so
    # sd(diag) = sqrt(8/draws) c2s2 = 0.0063 c2s2 and sd(off) = sqrt(5/draws) c2s2 = 0.0050 c2s2.
    # We allow 5 sd of the diagonal, 5 * sqrt(8 / 2e5) c2s2 = 0.032 c2s2, for every entry
    # (a missing shared-noise term would be off by 1 c2s2, a wrong factor 2 by >= 1 c2s2).
    c2s2 = (C * sigma) ** 2
    tol = 5.0 * math.sqrt(8.0 / draws) * c2s2
    np.testing.assert_allclose(cov, r, rtol=0, atol=tol)
    # the mean is zero: sd(mean) = sqrt(2 c2s2 / draws); allow 5 sd
    np.testing.assert_allclose(e.mean(axis=0), 0.0, atol=5.0 * math.sqrt(2.0 * c2s2 / draws))


def test_emission_time_cancels():
    rng = np.random.default_rng(130)
    m, n, sigma = 50, 4, 1e-8
    r_true = rng.uniform(1000.0, 20000.0, size=(m, n))
    toa_noise = rng.normal(0.0, sigma, size=(m, n))
    t0 = rng.uniform(0.0, 1e-3, size=(m, 1))  # unknown emission time, one per run
    z = tdoa.measure(r_true, toa_noise)
    z_shifted = tdoa.measure(r_true, toa_noise + t0)
    # Adding t0 (<= 1e-3 s) rounds the TOA noise to ulp(1e-3 s) ~ 2e-19 s; times c that is
    # ~ 7e-11 m per entry, so 1e-8 m is a generous bound; the offset itself is c t0 ~ 3e5 m.
    np.testing.assert_allclose(z_shifted, z, rtol=0, atol=1e-8)
    # an offset on one UAV only does not cancel
    bad = toa_noise.copy()
    bad[:, 1] += 1e-6
    assert np.all(np.abs(tdoa.measure(r_true, bad)[:, 0] - z[:, 0]) > 100.0)
