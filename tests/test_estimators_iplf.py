"""The UKF iterated as the posterior linearization filter (`[estimator] method = "ukf"`):
the exact Kalman filter for a linear h, a fixed point of the posterior linearization, runs
independent of their batch, and in the closed loop no run that ends far off (the plain UKF,
whose sigma points spread by the 3 km prior straddle the range-difference band, ends 6.5 km
off on run 323 of the default scenario). One linearization is the plain UKF: test_estimators_alt
checks that against FilterPy."""

from __future__ import annotations

import numpy as np
import pytest

from _models import tdoa_model
from foxhunt import estimators
from foxhunt.estimators.kalman import posterior_linearization_update, statistical_linearization
from foxhunt.scenario import load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import Problem, metrics, simulate

C = 299_792_458.0
S2 = np.array([[0.0, 0.0], [2000.0, 0.0]])
Z_UAV = np.array([1000.0, 1000.0])
R1 = 2.0 * (C * 1e-8) ** 2 * np.eye(1)  # (c sigma_toa)^2 (I + 1 1^T) for two UAVs


def linear_case(m_runs: int, dim: int, rng):
    """Per-run linear h(x) = H x + b with H (M, m, 2), b (M, m); priors, R (m, m) and z."""
    h = rng.normal(size=(m_runs, dim, 2))
    b = rng.normal(0.0, 100.0, size=(m_runs, dim))
    a = rng.normal(size=(m_runs, 2, 2))
    cov = a @ np.swapaxes(a, -1, -2) * 1e6 + 1e4 * np.eye(2)
    mean = rng.normal(5000.0, 1000.0, size=(m_runs, 2))
    q = rng.normal(size=(dim, dim))
    r = q @ q.T + np.eye(dim)
    z = rng.normal(0.0, 1000.0, size=(m_runs, dim))

    def h_fn(chi, idx):
        return np.einsum("mab,mkb->mka", h[idx], chi) + b[idx][:, None, :]

    return mean, cov, z, r, h_fn, h, b


@pytest.mark.parametrize("dim", [1, 2])
@pytest.mark.parametrize(
    "iterations,tolerance,line_search", [(1, 1e-3, True), (10, 1e-3, True), (10, 1e-12, False), (50, 1e-12, True)]
)
@pytest.mark.parametrize("alpha", [1.0, 0.5, 0.1])
def test_a_linear_h_gives_the_kalman_filter(dim, iterations, tolerance, line_search, alpha):
    rng = np.random.default_rng(700 + dim)
    mean, cov, z, r, h_fn, h, b = linear_case(5, dim, rng)
    upd = posterior_linearization_update(mean, cov, z, r, h_fn, alpha, 2.0, 1.0, iterations, tolerance, line_search)
    # the Kalman filter in closed form, with inverses (independent of the solves above)
    ht = np.swapaxes(h, -1, -2)
    s = h @ cov @ ht + r
    k = cov @ ht @ np.linalg.inv(s)
    nu = z - (h @ mean[..., None])[..., 0] - b
    want_mean = mean + (k @ nu[..., None])[..., 0]
    want_cov = cov - k @ s @ np.swapaxes(k, -1, -2)
    np.testing.assert_allclose(upd.mean, want_mean, rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(upd.cov, want_cov, rtol=1e-8, atol=1e-8 * np.abs(want_cov).max())
    np.testing.assert_allclose(upd.innovation, nu, rtol=1e-10, atol=1e-8)  # the prior's innovation
    np.testing.assert_allclose(upd.innovation_cov, s, rtol=1e-10)


def _undamped_step(mean, cov, z, r, h_fn, x, p, alpha=0.5, beta=2.0, kappa=1.0):
    """One posterior-linearization step from the iterate N(x, p), written out in inverse form:
    the SLR w.r.t. N(x, p), then the prior N(mean, cov) updated with that linear model."""
    wm, wc, lam = estimators.merwe_weights(2, alpha, beta, kappa)
    lin = statistical_linearization(x, p, h_fn, wm, wc, lam)
    a = np.swapaxes(lin.psi, -1, -2) @ np.linalg.inv(p)
    omega = lin.phi - a @ p @ np.swapaxes(a, -1, -2)
    at = np.swapaxes(a, -1, -2)
    # information form: P+^-1 = P^-1 + A^T (R + Omega)^-1 A, x+ = P+ (P^-1 m + A^T (R + Omega)^-1 (z - b))
    w_inv = np.linalg.inv(r + omega)
    info = np.linalg.inv(cov) + at @ w_inv @ a
    p_new = np.linalg.inv(info)
    b = lin.z_bar - (a @ x[..., None])[..., 0]
    x_new = (p_new @ (np.linalg.inv(cov) @ mean[..., None] + at @ w_inv @ (z - b)[..., None]))[..., 0]
    return x_new, p_new


def tdoa_scene(m_runs: int, rng, prior_std=3000.0):
    """Wide priors about (5000, 5000) and a measurement of an emitter at (6000, 8000) by two UAVs."""
    mean = np.broadcast_to([5000.0, 5000.0], (m_runs, 2)).copy()
    cov = np.broadcast_to(prior_std**2 * np.eye(2), (m_runs, 2, 2)).copy()
    model = tdoa_model(Z_UAV, 0.0, R1)
    s = np.broadcast_to(S2, (m_runs, 2, 2)).copy()
    z = model.predict(np.array([[6000.0, 8000.0]]), s[:1]) + rng.normal(0.0, np.sqrt(R1[0, 0]), size=(m_runs, 1))
    return mean, cov, z, s, model


def test_the_iteration_converges_to_a_fixed_point_of_the_posterior_linearization():
    rng = np.random.default_rng(710)
    mean, cov, z, s, model = tdoa_scene(4, rng)
    upd = estimators.ukf_update(mean, cov, z, s, model, iterations=200, tolerance=1e-9)
    ukf = estimators.ukf_update(mean, cov, z, s, model, iterations=1)

    def h_fn(chi, idx):
        return model.predict(chi, s[idx][..., None, :, :])

    x_next, p_next = _undamped_step(mean, cov, z, R1, h_fn, upd.mean, upd.cov)
    # linearizing again w.r.t. the result gives the result (to 1e-6 m and 1e-6 relative, against
    # a 40 m spread across the band and 3 km along it)
    np.testing.assert_allclose(x_next, upd.mean, rtol=0, atol=1e-6)
    np.testing.assert_allclose(p_next, upd.cov, rtol=1e-6, atol=1e-6 * np.abs(upd.cov).max())
    # ... and it is not the plain UKF (whose spread across the band is 1.1 km, not 40 m)
    assert np.all(np.linalg.norm(ukf.mean - upd.mean, axis=-1) > 100.0)
    across = np.sqrt(np.linalg.eigvalsh(upd.cov)[:, 0])
    assert np.all((20.0 < across) & (across < 80.0)), across
    assert np.all(np.sqrt(np.linalg.eigvalsh(ukf.cov)[:, 0]) > 1000.0)
    # the default stop (1 mm, 10 linearizations) is close to it already
    default = estimators.ukf_update(mean, cov, z, s, model)
    assert np.all(np.linalg.norm(default.mean - upd.mean, axis=-1) < 10.0)
    # the innovation and its covariance are the plain UKF's, whatever the number of iterations
    np.testing.assert_array_equal(upd.innovation, ukf.innovation)
    np.testing.assert_array_equal(upd.innovation_cov, ukf.innovation_cov)


def test_the_line_search_cannot_make_the_first_iteration_differ_from_the_ukf():
    rng = np.random.default_rng(711)
    mean, cov, z, s, model = tdoa_scene(3, rng)
    for line_search in (True, False):
        one = estimators.ukf_update(mean, cov, z, s, model, alpha=1.0, iterations=1, line_search=line_search)
        # the plain UKF by hand (the old implementation's formulas)
        wm, wc, lam = estimators.merwe_weights(2, 1.0, 2.0, 1.0)
        chi = estimators.sigma_points(mean, cov, lam)
        hs = model.predict(chi, s[:, None])
        z_hat = np.einsum("j,mjk->mk", wm, hs)
        dz, dx = hs - z_hat[:, None], chi - mean[:, None]
        s_cov = np.einsum("j,mja,mjb->mab", wc, dz, dz) + R1
        k = np.einsum("j,mja,mjb->mab", wc, dx, dz) / s_cov
        np.testing.assert_allclose(one.mean, mean + k[..., 0] * (z - z_hat), rtol=1e-12)
        np.testing.assert_allclose(one.cov, cov - k @ s_cov @ np.swapaxes(k, -1, -2), rtol=1e-9, atol=1e-9 * cov.max())


def test_a_run_is_the_same_alone_and_in_a_batch():
    rng = np.random.default_rng(712)
    # runs that stop after different numbers of linearizations, with and without halved steps:
    # wide and narrow priors, means on and off the band
    m_runs = 6
    mean, cov, z, s, model = tdoa_scene(m_runs, rng)
    cov[1] = 50.0**2 * np.eye(2)
    cov[2] = np.array([[4e6, 1.5e6], [1.5e6, 1e6]])
    mean[3] = [6050.0, 8100.0]
    cov[3] = 100.0**2 * np.eye(2)
    mean[4] = [1000.0, 9000.0]
    s[5] += 300.0
    for kw in ({}, {"alpha": 1.0}, {"line_search": False}, {"iterations": 3}):
        batch = estimators.ukf_update(mean, cov, z, s, model, **kw)
        for m in range(m_runs):
            one = estimators.ukf_update(mean[m : m + 1], cov[m : m + 1], z[m : m + 1], s[m : m + 1], model, **kw)
            for a, b in zip(one, batch):
                assert np.array_equal(a[0], b[m]), (kw, m)
    assert len({tuple(x) for x in batch.mean}) == m_runs  # the runs do differ


def test_a_run_whose_covariance_is_not_positive_definite_degenerates_alone():
    rng = np.random.default_rng(713)
    mean, cov, z, s, model = tdoa_scene(3, rng)
    cov[1] = np.array([[1e6, 2e6], [2e6, 1e6]])  # indefinite: no sigma points
    upd = estimators.ukf_update(mean, cov, z, s, model)
    assert np.all(np.isnan(upd.mean[1]))  # the gate flags it degenerate and keeps the prior
    for m in (0, 2):
        one = estimators.ukf_update(mean[m : m + 1], cov[m : m + 1], z[m : m + 1], s[m : m + 1], model)
        assert np.array_equal(one.mean[0], upd.mean[m]) and np.array_equal(one.cov[0], upd.cov[m])
    # through the gate: no NaN enters the state
    ukf, params = estimators.get_estimator("ukf"), estimators.UkfParams()
    res = estimators.gated_update(ukf, estimators.GaussianState(mean, cov), z, s, model, params)
    assert list(res.degenerate) == [False, True, False] and np.all(np.isfinite(res.state.mean))


def _default_problem(**estimator) -> Problem:
    return problem_from_scenario(load_scenario("default").with_overrides(estimator={"method": "ukf", **estimator}))


def test_the_runs_the_plain_ukf_loses_end_near_the_emitter():
    # runs 323 and 760 of the default scenario are the 2 in 1000 where the plain UKF locks onto
    # a wrong place (1548 and 209 times the bound off at the end)
    for estimator, far in (({}, False), ({"linearizations": 1, "alpha": 1.0}, True)):
        pr = _default_problem(**estimator)
        tr = simulate(pr, "gradient", "D", [323, 760]).kept_trajectories()
        ratio = np.linalg.norm(tr.est[:, -1] - pr.world.truth, axis=-1) / tr.bound[:, -1]
        assert np.all(ratio > 100.0) if far else np.all(ratio < 5.0), (estimator, ratio)


def test_no_run_of_the_default_scenario_ends_far_off():
    # 300 closed-loop runs (gradient, D) on the default scenario with the default UKF: every run
    # ends within 10 times its own bound (the largest is 3.8 in 1000 runs; a diverged run is
    # hundreds of times off), the RMSE is within 1.1 x the bound from step 100 on (measured 1.03
    # on 1000 runs, 1.02..1.08 on 8 seeds of 1000), and the covariance is consistent: the ANEES,
    # averaged over k >= 100, within 0.1 of 1 (the per-step 95 % interval for 300 runs is
    # 0.90..1.12; measured 0.97..1.04 over those seeds).
    pr = _default_problem()
    res = simulate(pr, "gradient", "D", np.arange(300))
    tr = res.kept_trajectories()
    ratio = np.linalg.norm(tr.est[:, -1] - pr.world.truth, axis=-1) / tr.bound[:, -1]
    assert ratio.max() < 10.0, (np.argmax(ratio), ratio.max())
    tab = res.sums.table(pr.dt)
    late = slice(100, None)
    assert np.max(tab["rmse"][late] / tab["bound"][late]) <= 1.1
    assert abs(tab["anees"][late].mean() - 1.0) < 0.1, tab["anees"][late].mean()
    lo, hi = metrics.anees_interval(300)
    assert lo < 0.91 and hi > 1.11  # what the comment above says of the interval
