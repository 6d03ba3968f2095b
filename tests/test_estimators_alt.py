"""Tests of the IEKF, UKF and particle filter (estimators registry) against closed forms,
FilterPy's UKF, scipy's optimizer on the same posterior, and a grid-based Bayesian posterior."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from scipy import optimize

from _models import tdoa_model
from foxhunt import estimators
from foxhunt.models.transition import RandomWalk

C = 299_792_458.0


# ----------------------------------------------------------------- independent model (SPEC 1)


def ref_h(x, s, z_uav, z_e=0.0):
    """[r1 - rj]_j for one position x (2,) and UAVs s (N, 2); plain math, not foxhunt's."""
    r = [math.sqrt((x[0] - a) ** 2 + (x[1] - b) ** 2 + (zu - z_e) ** 2) for (a, b), zu in zip(s, z_uav)]
    return np.array([r[0] - rj for rj in r[1:]])


def ref_jac(x, s, z_uav, z_e=0.0):
    u = []
    for (a, b), zu in zip(s, z_uav):
        r = math.sqrt((x[0] - a) ** 2 + (x[1] - b) ** 2 + (zu - z_e) ** 2)
        u.append(np.array([(x[0] - a) / r, (x[1] - b) / r]))
    return np.array([u[0] - uj for uj in u[1:]])


def ref_r(n, sigma_toa):
    return (C * sigma_toa) ** 2 * (np.eye(n - 1) + np.ones((n - 1, n - 1)))


S3 = np.array([[0.0, 0.0], [2500.0, -300.0], [-1500.0, 1200.0]])
Z3 = np.array([1000.0, 1300.0, 800.0])


def measurements(truth, s_seq, z_uav, sigma_toa, rng):
    """Noisy range differences z_k (K, N-1) at UAV positions s_seq (K, N, 2)."""
    out = []
    for s in s_seq:
        n = rng.normal(0.0, sigma_toa, size=len(z_uav))
        out.append(ref_h(truth, s, z_uav) + C * (n[0] - n[1:]))
    return np.array(out)


# ----------------------------------------------------------------- IEKF


def test_iekf_one_iteration_is_the_ekf():
    rng = np.random.default_rng(500)
    m = 6
    mean = rng.normal([5000.0, 5000.0], 2000.0, size=(m, 2))
    cov = np.broadcast_to(np.array([[9e6, 1e6], [1e6, 4e6]]), (m, 2, 2)).copy()
    s = np.broadcast_to(S3, (m, 3, 2)).copy()
    z = rng.normal(0.0, 800.0, size=(m, 2))
    r = ref_r(3, 1e-8)
    ekf = estimators.ekf_update(mean, cov, z, s, tdoa_model(Z3, 0.0, r))
    one = estimators.iekf_update(mean, cov, z, s, tdoa_model(Z3, 0.0, r), iterations=1, line_search=False)
    for a, b in zip(one, ekf):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)
    # and more iterations do move it (the test above is not vacuous)
    many = estimators.iekf_update(mean, cov, z, s, tdoa_model(Z3, 0.0, r), iterations=20)
    assert np.max(np.linalg.norm(many.mean - ekf.mean, axis=-1)) > 10.0


def test_iekf_line_search_never_increases_the_map_cost():
    # the hard case of the closed loop: a prior that is a long thin band (an EKF update from a
    # 3 km prior), then a second, nearly parallel range difference
    rng = np.random.default_rng(503)
    m = 60
    prior_mean, prior_cov = np.array([5000.0, 5000.0]), 3000.0**2 * np.eye(2)
    truth = rng.normal(prior_mean, 3000.0, size=(m, 2))
    s1, s2 = S3[:2], S3[:2] + np.array([[0.0, 400.0], [0.0, 400.0]])
    r = ref_r(2, 1e-8)
    z1 = np.array([measurements(t, [s1], Z3[:2], 1e-8, rng)[0] for t in truth])
    z2 = np.array([measurements(t, [s2], Z3[:2], 1e-8, rng)[0] for t in truth])
    first = estimators.ekf_update(
        np.broadcast_to(prior_mean, (m, 2)),
        np.broadcast_to(prior_cov, (m, 2, 2)),
        z1,
        np.broadcast_to(s1, (m, 2, 2)),
        tdoa_model(Z3[:2], 0.0, r),
    )
    mean, cov, s = first.mean, first.cov, np.broadcast_to(s2, (m, 2, 2))

    def cost(x):
        out = []
        for i, xi in enumerate(x):
            e, d = xi - mean[i], z2[i] - ref_h(xi, s2, Z3[:2])
            out.append(e @ np.linalg.solve(cov[i], e) + d @ np.linalg.solve(r, d))
        return np.array(out)

    def costs(line_search):
        return np.array(
            [cost(mean)]
            + [
                cost(estimators.iekf_update(mean, cov, z2, s, tdoa_model(Z3[:2], 0.0, r), n, 1e-12, line_search).mean)
                for n in range(1, 8)
            ]
        )

    damped = costs(True)
    assert np.all(damped[1:] <= damped[:-1] * (1 + 1e-12))
    # plain Gauss-Newton does overshoot here: its cost goes up in some run at some iteration
    plain = costs(False)
    assert np.any(plain[1:] > plain[:-1] * (1 + 1e-6))


def test_gauss_newton_on_a_linear_measurement_is_the_kalman_filter():
    rng = np.random.default_rng(501)
    m = 5
    a_mat = np.array([[0.6, -0.8], [0.3, 0.9], [1.0, 0.2]])
    b = np.array([10.0, -4.0, 2.0])
    mean = rng.normal(0.0, 100.0, size=(m, 2))
    cov = np.broadcast_to(np.array([[400.0, 50.0], [50.0, 900.0]]), (m, 2, 2)).copy()
    r = np.array([[25.0, 5.0, 0.0], [5.0, 16.0, 2.0], [0.0, 2.0, 9.0]])
    z = rng.normal(0.0, 50.0, size=(m, 3))
    upd = estimators.gauss_newton_update(
        mean, cov, z, r, lambda x: x @ a_mat.T + b, lambda x: np.broadcast_to(a_mat, (len(x), 3, 2)), 10, 1e-9
    )
    for i in range(m):  # the Kalman filter in information form, written out
        info = np.linalg.inv(cov[i]) + a_mat.T @ np.linalg.inv(r) @ a_mat
        p_post = np.linalg.inv(info)
        x_post = p_post @ (np.linalg.inv(cov[i]) @ mean[i] + a_mat.T @ np.linalg.inv(r) @ (z[i] - b))
        np.testing.assert_allclose(upd.mean[i], x_post, rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(upd.cov[i], p_post, rtol=1e-10)


def test_iekf_converges_to_the_map_of_the_same_posterior():
    rng = np.random.default_rng(502)
    truth = np.array([6000.0, 7000.0])
    prior_mean, prior_cov = np.array([5200.0, 5800.0]), np.array([[1.2e6, 2e5], [2e5, 8e5]])
    r = ref_r(3, 3e-8)
    z = measurements(truth, [S3], Z3, 3e-8, rng)[0]
    p_inv, r_inv = np.linalg.inv(prior_cov), np.linalg.inv(r)

    def neg_log_post(x):
        e, d = x - prior_mean, z - ref_h(x, S3, Z3)
        return 0.5 * e @ p_inv @ e + 0.5 * d @ r_inv @ d

    def grad(x):
        return p_inv @ (x - prior_mean) - ref_jac(x, S3, Z3).T @ r_inv @ (z - ref_h(x, S3, Z3))

    upd = estimators.iekf_update(
        prior_mean[None], prior_cov[None], z[None], S3[None], tdoa_model(Z3, 0.0, r), 100, 1e-9
    )
    x_map = upd.mean[0]
    ref = optimize.minimize(neg_log_post, prior_mean, jac=grad, method="BFGS", options={"gtol": 1e-12})
    assert np.linalg.norm(x_map - ref.x) < 1e-3, (x_map, ref.x)
    # stationarity: the gradient at the IEKF mean vanishes relative to its two parts
    # (to 1e-6 relative: near the minimum rounding in f stops the halved steps first)
    assert np.linalg.norm(grad(x_map)) < 1e-6 * np.linalg.norm(p_inv @ (x_map - prior_mean))
    # the EKF stops far from the MAP here (the test can tell them apart)
    ekf = estimators.ekf_update(prior_mean[None], prior_cov[None], z[None], S3[None], tdoa_model(Z3, 0.0, r))
    assert np.linalg.norm(ekf.mean[0] - ref.x) > 20.0
    # covariance: the Joseph form with H at the MAP, i.e. (P^-1 + H^T R^-1 H)^-1 there
    h = ref_jac(x_map, S3, Z3)
    np.testing.assert_allclose(upd.cov[0], np.linalg.inv(p_inv + h.T @ r_inv @ h), rtol=1e-6)


# ----------------------------------------------------------------- UKF against FilterPy


@pytest.mark.parametrize("n,alpha,beta,kappa", [(2, 1.0, 2.0, 1.0), (3, 0.5, 2.0, 0.0), (3, 0.1, 2.0, 1.0)])
def test_ukf_matches_filterpy(n, alpha, beta, kappa):
    rng = np.random.default_rng(510 + n)
    m_runs, steps, sigma_toa = 3, 8, 1e-8
    s_all = np.array([[0.0, 0.0], [2000.0, 0.0], [-1500.0, 1000.0]])[:n]
    z_uav = Z3[:n]
    velocity = 40.0 * 30.0 * np.array([[0.0, 1.0], [0.3, 0.95], [0.7, 0.7]])[:n]
    track = np.array([s_all + (k + 1) * velocity for k in range(steps)])
    truth = np.array([6000.0, 8000.0])
    mean0, cov0 = np.array([5000.0, 5000.0]), np.array([[1500.0**2, 3e5], [3e5, 1000.0**2]])
    q = np.array([[25.0, 5.0], [5.0, 16.0]])
    r = ref_r(n, sigma_toa)
    z_seq = np.stack([measurements(truth, track, z_uav, sigma_toa, rng) for _ in range(m_runs)], axis=1)

    fp_mean = np.empty((steps, m_runs, 2))
    fp_cov = np.empty((steps, m_runs, 2, 2))
    fp_s = np.empty((steps, m_runs, n - 1, n - 1))
    for mm in range(m_runs):
        pts = MerweScaledSigmaPoints(2, alpha=alpha, beta=beta, kappa=kappa)
        f = UnscentedKalmanFilter(dim_x=2, dim_z=n - 1, dt=1.0, hx=ref_h, fx=lambda x, dt: x, points=pts)
        f.x, f.P, f.Q, f.R = mean0.copy(), cov0.copy(), q.copy(), r.copy()
        for k in range(steps):
            f.predict()
            # FilterPy reuses the sigma points of P_{k-1}; draw them from P^- = P_{k-1} + Q as we do
            f.sigmas_f = f.points_fn.sigma_points(f.x, f.P)
            f.update(z_seq[k, mm], s=track[k], z_uav=z_uav)
            fp_mean[k, mm], fp_cov[k, mm], fp_s[k, mm] = f.x, f.P, f.S

    params = estimators.UkfParams(alpha=alpha, beta=beta, kappa=kappa, linearizations=1)  # one: the plain UKF
    ukf = estimators.get_estimator("ukf")
    state = ukf.init(mean0, cov0, np.arange(m_runs), 0, params)
    for k in range(steps):
        state = ukf.predict(state, RandomWalk(q), 1.0, params)
        state, upd = ukf.update(
            state, z_seq[k], np.broadcast_to(track[k], (m_runs, n, 2)), tdoa_model(z_uav, 0.0, r), params
        )
        np.testing.assert_allclose(state.mean, fp_mean[k], rtol=1e-9)
        np.testing.assert_allclose(state.cov, fp_cov[k], rtol=1e-9, atol=1e-9 * np.abs(fp_cov[k]).max())
        np.testing.assert_allclose(upd.innovation_cov, fp_s[k], rtol=1e-9)
    assert np.all(np.trace(state.cov, axis1=-2, axis2=-1) < 0.01 * np.trace(cov0))


def test_merwe_weights_sum_to_one_and_reproduce_the_covariance():
    for alpha, beta, kappa in [(1.0, 2.0, 1.0), (0.3, 2.0, 0.0)]:
        wm, _, lam = estimators.merwe_weights(2, alpha, beta, kappa)
        assert abs(wm.sum() - 1.0) < 1e-12
        cov = np.array([[[4.0, 1.0], [1.0, 3.0]]])
        chi = estimators.sigma_points(np.array([[1.0, -2.0]]), cov, lam)
        d = chi[0] - np.array([1.0, -2.0])
        np.testing.assert_allclose(np.einsum("j,ja,jb->ab", wm, d, d), cov[0], rtol=1e-12)


# ----------------------------------------------------------------- particle filter


def grid_posterior(prior_mean, prior_cov, z_seq, s_seq, z_uav, r, half_width, n=801, center=None):
    """Mean and covariance of prior x likelihoods by numerical integration on an n x n grid."""
    c = prior_mean if center is None else center
    xs = np.linspace(c[0] - half_width, c[0] + half_width, n)
    ys = np.linspace(c[1] - half_width, c[1] + half_width, n)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel()], axis=-1)
    e = pts - prior_mean
    logp = -0.5 * np.einsum("pa,ab,pb->p", e, np.linalg.inv(prior_cov), e)
    r_inv = np.linalg.inv(r)
    for z, s in zip(z_seq, s_seq):
        rng = np.sqrt(np.sum((pts[:, None, :] - s) ** 2, axis=-1) + z_uav**2)  # plain, not foxhunt's
        d = z - (rng[:, :1] - rng[:, 1:])
        logp += -0.5 * np.einsum("pa,ab,pb->p", d, r_inv, d)
    w = np.exp(logp - logp.max())
    w /= w.sum()
    mean = w @ pts
    d = pts - mean
    return mean, (w[:, None] * d).T @ d


@pytest.mark.slow
def test_pf_matches_the_grid_posterior_from_a_wide_prior():
    rng = np.random.default_rng(520)
    truth = np.array([6000.0, 7000.0])
    prior_mean, prior_cov = np.array([5000.0, 5500.0]), np.diag([1500.0**2, 1500.0**2])
    sigma_toa = 5e-8  # 15 m TOA noise: each likelihood band is ~100x narrower than the prior
    r = ref_r(3, sigma_toa)
    s_seq = np.array([S3 + k * np.array([[0.0, 400.0], [300.0, 300.0], [400.0, 0.0]]) for k in range(3)])
    z_seq = measurements(truth, s_seq, Z3, sigma_toa, rng)
    coarse_mean, coarse_cov = grid_posterior(prior_mean, prior_cov, z_seq, s_seq, Z3, r, 6000.0, 1201)
    half = 8.0 * math.sqrt(np.max(np.linalg.eigvalsh(coarse_cov)))
    g_mean, g_cov = grid_posterior(prior_mean, prior_cov, z_seq, s_seq, Z3, r, half, 801, coarse_mean)
    g_sd = np.sqrt(np.diag(g_cov))
    assert g_sd.max() < 0.25 * 1500.0  # a posterior far narrower than the prior: the hard case

    m_runs, params = 8, estimators.PfParams(particles=4000)
    pf = estimators.get_estimator("pf")
    state = pf.init(prior_mean, prior_cov, np.arange(m_runs), 7, params)
    for k in range(3):
        state, _ = pf.update(
            state,
            np.broadcast_to(z_seq[k], (m_runs, 2)),
            np.broadcast_to(s_seq[k], (m_runs, 3, 2)),
            tdoa_model(Z3, 0.0, r),
            params,
        )
    # Per run the PF mean's Monte Carlo error is about sd / sqrt(ESS) ~ 0.02 sd; allow 0.25 sd
    # per run (regularization adds a little bias) and 0.1 sd for the mean over the 8 runs.
    err = (state.mean - g_mean) / g_sd
    assert np.all(np.abs(err) < 0.25), err
    assert np.all(np.abs(err.mean(axis=0)) < 0.1), err.mean(axis=0)
    # covariance: standard deviations within 15 % per run, correlation within 0.1
    sd = np.sqrt(np.diagonal(state.cov, axis1=-2, axis2=-1))
    assert np.all(np.abs(sd / g_sd - 1.0) < 0.15), sd / g_sd
    corr, g_corr = state.cov[:, 0, 1] / (sd[:, 0] * sd[:, 1]), g_cov[0, 1] / (g_sd[0] * g_sd[1])
    assert np.all(np.abs(corr - g_corr) < 0.1), (corr, g_corr)
    # the EKF on the same data is far off (the comparison can fail)
    ekf = (prior_mean[None], prior_cov[None])
    for k in range(3):
        u = estimators.ekf_update(ekf[0], ekf[1], z_seq[k][None], s_seq[k][None], tdoa_model(Z3, 0.0, r))
        ekf = (u.mean, u.cov)
    ekf_err, ekf_sd = (ekf[0][0] - g_mean) / g_sd, np.sqrt(np.diag(ekf[1][0]))
    assert np.max(np.abs(ekf_err)) > 0.25 or np.max(np.abs(ekf_sd / g_sd - 1.0)) > 0.15, (ekf_err, ekf_sd / g_sd)


@pytest.mark.parametrize("p,d", [(2000, 2), (3000, 2), (500, 1), (10_000, 3)])
def test_kernel_bandwidth_is_the_gaussian_optimum(p, d):
    # Silverman's rule for a Gaussian kernel, h = (4 / ((d + 2) P))^(1 / (d + 4)), written out
    assert estimators.kernel_bandwidth(p, d) == pytest.approx((4.0 / ((d + 2) * p)) ** (1.0 / (d + 4)), rel=1e-14)


def test_pf_move_jitters_by_the_bandwidth_and_keeps_the_moments():
    """One Liu-West move inside pf_update, x' = a x + (1 - a) mu + h L eps with
    a = sqrt(1 - h^2), h = (4 / (4 P))^(1/6) for d = 2 (closed form here, not the package's).

    Set-up: every third particle carries the weight (ESS = P/3 < P/2) and the measurement
    carries no information (R = 1e300 I: the log-likelihood, ~1e-294, leaves the weights
    as they are to the last bit), so the update resamples once (systematic: each weighted
    particle exactly three times, in place: output j comes from particle 3 (j // 3)) and
    moves once, then takes the rest of the flat likelihood without resampling again.

    Whitened by the cloud's (mu, Sigma), the jitter r = x' - a x - (1 - a) mu is h eps:
    T = mean |r|^2 / (2 h^2) ~ chi2_2n / 2n over n = M P = 12000 draws, sd 1/sqrt(n) =
    0.0091; we allow 5 sd (0.046). A bandwidth 1.3x off either way gives T = 1.69 or 0.59.
    The moved cloud keeps mu and Sigma: its whitened mean is h mean(eps), sd h/sqrt(n) =
    0.0024, and its whitened covariance a^2 I + a h (Y'E + E'Y)/n + h^2 E'E/n has entries
    within sd sqrt((4 a^2 h^2 + 2 h^4)/n) = 0.0047 of I; 5 sd each. (Seeds 0-39 gave sds
    0.0089, 0.0025 and 0.0050: as stated.) This catches a wrong shrinkage a (e.g. 1 - h^2:
    the covariance 6 % low) or a missing (1 - a) mu."""
    m_runs, p = 4, 3000
    h = (4.0 / (4 * p)) ** (1.0 / 6.0)
    a = math.sqrt(1.0 - h * h)
    n = m_runs * p
    params, pf = estimators.PfParams(particles=p), estimators.get_estimator("pf")
    state = pf.init(
        np.array([5000.0, 5000.0]), np.array([[4.0e4, 1.2e4], [1.2e4, 2.5e4]]), np.arange(m_runs), 11, params
    )
    src = state.particles.copy()
    heavy = src[:, ::3]  # the weighted particles
    mu = heavy.mean(axis=1)
    dev = heavy - mu[:, None]
    sigma = np.einsum("mpa,mpb->mab", dev, dev) / heavy.shape[1]
    log_w = np.full((m_runs, p), -np.inf)
    log_w[:, ::3] = -math.log(p // 3)
    state = state._replace(mean=mu, cov=sigma, log_weights=log_w)
    flat = tdoa_model(Z3, 0.0, 1e300 * (np.eye(2) + np.ones((2, 2))))  # R so wide that z carries nothing
    new, _ = pf.update(state, np.zeros((m_runs, 2)), np.broadcast_to(S3, (m_runs, 3, 2)), flat, params)
    np.testing.assert_allclose(np.exp(new.log_weights), 1.0 / p, rtol=1e-12)  # it resampled

    white = np.linalg.inv(np.linalg.cholesky(sigma))  # W Sigma W^T = I
    x_from = src[:, (np.arange(p) // 3) * 3]
    r = np.einsum("mab,mpb->mpa", white, new.particles - a * x_from - (1.0 - a) * mu[:, None])
    t = np.mean(np.sum(r**2, axis=-1)) / (2.0 * h * h)
    assert abs(t - 1.0) < 5.0 / math.sqrt(n), t

    y = np.einsum("mab,mpb->mpa", white, new.particles - mu[:, None])
    assert np.all(np.abs(y.mean(axis=(0, 1))) < 5.0 * h / math.sqrt(n)), y.mean(axis=(0, 1))
    cov_sd = math.sqrt((4.0 * a * a * h * h + 2.0 * h**4) / n)
    c = np.einsum("mpa,mpb->ab", y, y) / n
    assert np.all(np.abs(c - np.eye(2)) < 5.0 * cov_sd), c


def test_pf_runs_are_the_same_alone_and_in_a_batch():
    rng = np.random.default_rng(521)
    prior_mean, prior_cov = np.array([5000.0, 5000.0]), 3000.0**2 * np.eye(2)
    r = ref_r(2, 1e-8)
    s2 = S3[:2]
    z = measurements(np.array([6000.0, 8000.0]), [s2, s2 + 200.0], Z3[:2], 1e-8, rng)
    params, pf = estimators.PfParams(particles=300), estimators.get_estimator("pf")

    def run(indices):
        st = pf.init(prior_mean, prior_cov, np.array(indices), 3, params)
        for k in range(2):
            st = pf.predict(st, RandomWalk(4.0), 1.0, params)
            st, _ = pf.update(
                st,
                np.broadcast_to(z[k], (len(indices), 1)),
                np.broadcast_to(s2 + 200.0 * k, (len(indices), 2, 2)),
                tdoa_model(Z3[:2], 0.0, r),
                params,
            )
        return st

    batch = run([0, 1, 2, 3])
    for j, m in enumerate([0, 1, 2, 3]):
        one = run([m])
        assert np.array_equal(one.particles[0], batch.particles[j]) and np.array_equal(one.mean[0], batch.mean[j])
        assert np.array_equal(one.cov[0], batch.cov[j])
    assert not np.array_equal(batch.mean[0], batch.mean[1])  # the runs do differ


def test_systematic_resample_counts():
    # each index appears floor(P w) or ceil(P w) times
    w = np.array([0.5, 0.25, 0.125, 0.0625, 0.0625])
    for u in (0.0, 0.3, 0.999):
        idx = estimators.systematic_resample(np.log(w), u)
        counts = np.bincount(idx, minlength=5)
        assert np.all(counts >= np.floor(5 * w)) and np.all(counts <= np.ceil(5 * w)), counts


@pytest.mark.parametrize("method", ["ekf", "gsf"])
def test_the_gate_has_one_degree_of_freedom_per_range_difference(method):
    """Three UAVs, two range differences: the gate's threshold is chi2(2)'s 99.9 % quantile (13.82),
    not chi2(1)'s (10.83). An innovation with NIS 12 passes, one with NIS 15 is rejected; with two
    UAVs NIS 12 is rejected. The NIS is made exactly: nu = sqrt(target) L e, S = L L^T, |e| = 1."""
    est = estimators.get_estimator(method)
    params = est.params()
    for n, target, rejected in ((3, 12.0, False), (3, 15.0, True), (2, 12.0, True)):
        mean, cov = np.array([6000.0, 8000.0]), 100.0 * np.eye(2)
        s = S3[None, :n]
        model = tdoa_model(Z3[:n], 0.0, ref_r(n, 1e-8))
        state = est.init(mean, cov, np.arange(1), 0, params)
        clean = ref_h(mean, S3[:n], Z3[:n])[None]
        _, upd = est.update(state, clean, s, model, params)  # S at this state, whatever the z
        e = np.ones(n - 1) / math.sqrt(n - 1)
        z = clean - upd.innovation + math.sqrt(target) * (np.linalg.cholesky(upd.innovation_cov[0]) @ e)
        gate = estimators.Gate.make(0.999, 0, mean, cov, 1)
        res = gate.update(est, state, z, s, model, params)
        np.testing.assert_allclose(res.nis, target, rtol=1e-9)
        assert bool(res.rejected[0]) is rejected, (n, target)


def test_gate_rejects_and_keeps_the_predicted_state():
    m = 4
    mean = np.array([[6000.0, 8000.0]] * m)
    cov = np.broadcast_to(100.0 * np.eye(2), (m, 2, 2)).copy()
    s = np.broadcast_to(S3[:2], (m, 2, 2)).copy()
    r = ref_r(2, 1e-8)
    clean = np.array([ref_h(mean[0], S3[:2], Z3[:2])] * m)
    z = clean + np.array([[0.0], [300.0], [2.0], [-300.0]])  # runs 1 and 3: +-300 m outliers
    ekf = estimators.get_estimator("ekf")
    state = ekf.init(mean[0], cov[0], np.arange(m), 0, estimators.NoParams())
    thr = estimators.gate_threshold(0.999, 1)
    assert abs(thr - 10.827566170662733) < 1e-9  # chi2(1) 99.9 % quantile
    new, upd, nis, rejected, _, _, _ = estimators.gated_update(
        ekf, state, z, s, tdoa_model(Z3[:2], 0.0, r), estimators.NoParams(), thr
    )
    np.testing.assert_array_equal(rejected, [False, True, False, True])
    np.testing.assert_array_equal(new.mean[[1, 3]], mean[[1, 3]])
    np.testing.assert_array_equal(new.cov[[1, 3]], cov[[1, 3]])
    np.testing.assert_allclose(new.mean[[0, 2]], upd.mean[[0, 2]], rtol=0)
    np.testing.assert_allclose(
        nis, [float(n @ np.linalg.solve(sc, n)) for n, sc in zip(upd.innovation, upd.innovation_cov)], rtol=1e-12
    )
    # no gate: nothing rejected
    assert not estimators.gated_update(
        ekf, state, z, s, tdoa_model(Z3[:2], 0.0, r), estimators.NoParams()
    ).rejected.any()
