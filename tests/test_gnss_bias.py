"""The UAVs' GNSS biases as filter states (models.gnss_bias, estimators.gnss_bias): the closed loop is
consistent with a modelled bias, one update is the Kalman (or Schmidt-Kalman) update of the stacked
state, a zero bias is the white-noise filter, and the estimators and commands that carry no bias
states refuse it."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from foxhunt.estimators import get_estimator
from foxhunt.estimators.gnss_bias import BIAS_ESTIMATORS, with_gnss_bias
from foxhunt.estimators.kalman import ekf_update
from foxhunt.models.gnss_bias import GnssBiasMeasurement, GnssBiasTransition, bias_prior
from foxhunt.models.noisy_tdoa import NoisyTdoaModel
from foxhunt.models.transition import RandomWalk, predict_gaussian
from foxhunt.scenario import ScenarioError, load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import montecarlo, simulate
from foxhunt.sim.sensor_errors import PositionErrors

ANEES_TOL = 1.5  # final ANEES (the 2-D position's NEES / 2), 100 runs: a consistent filter's chi2(200)/200 is below 1.42 at 99.99 %
RMSE_TO_BOUND = 1.2  # final RMSE / final bound
RMSE_TO_SQRT_P = (0.8, 1.25)  # final RMSE / mean sqrt trace P: the reported uncertainty is the error's


def biased(sc, bias_std, tau, position_std=0.0, **over):
    return sc.with_overrides(
        uav=[
            {**u.model_dump(), "position_std": position_std, "position_bias_std": bias_std, "position_bias_tau": tau}
            for u in sc.uav
        ],
        **over,
    )


def test_a_modelled_bias_leaves_the_default_filter_consistent():
    """docs/realism.md's cell (bias 10 m, tau 60 s on both UAVs), 100 runs: the filter that folded the bias
    into R as white noise had ANEES 61 and reported sqrt trace P a seventh of its error."""
    sc = biased(load_scenario("default"), 10.0, 60.0)
    pr = problem_from_scenario(sc)
    tab = montecarlo(pr, [("gradient", "D")], 100)[0].sums.table(pr.dt)
    rmse, bound, sqrt_p, anees = (float(tab[k][-1]) for k in ("rmse", "bound", "mean_sqrt_trace_p", "anees"))
    assert anees <= ANEES_TOL, anees
    assert rmse <= RMSE_TO_BOUND * bound, (rmse, bound)
    assert RMSE_TO_SQRT_P[0] <= rmse / sqrt_p <= RMSE_TO_SQRT_P[1], (rmse, sqrt_p)


def _model(n=2):
    alt = np.array([1000.0, 1200.0, 800.0][:n])
    told = NoisyTdoaModel(alt, 1e-8, 0.0, 299792458.0, 8000.0, 2.0, np.full(n, 4.0 + 25.0))
    return told.with_position_var(np.full(n, 4.0)), told


def _stacked_by_hand(x, s, base):
    """h(x) and [H, -J_s] at x = [p, b]: H from the model at the corrected positions s - b, and J_s = dh/ds
    from the geometry: h_j = r^1 - r^{j+1}, dr^i/ds^i = -(p - s^i) / r^i (horizontal part)."""
    n = s.shape[-2]
    p, st = x[:2], s - x[2:].reshape(n, 2)
    d = np.c_[p - st, base.emitter_altitude - base.altitudes]
    r = np.linalg.norm(d, axis=-1)
    dr_ds = -d[:, :2] / r[:, None]  # (N, 2)
    js = np.zeros((n - 1, n, 2))
    js[:, 0] = dr_ds[0]
    for j in range(n - 1):
        js[j, j + 1] = -dr_ds[j + 1]
    h_mat = base.jacobian(p, st)
    return r[0] - r[1:], np.concatenate([h_mat, -js.reshape(n - 1, 2 * n)], axis=-1), base.noise_cov(p, st)


@pytest.mark.parametrize("n", [2, 3])
def test_one_update_is_the_kalman_update_of_the_stacked_state(n):
    base, told = _model(n)
    rng = np.random.default_rng(4)
    d = 2 + 2 * n
    a = rng.normal(size=(d, d))
    cov = a @ a.T + np.diag(np.r_[1e4, 1e4, np.full(2 * n, 30.0)])
    x = np.r_[6000.0, 8000.0, rng.normal(0.0, 5.0, 2 * n)]
    s = np.array([[0.0, 0.0], [2000.0, 0.0], [1000.0, -1500.0]][:n])
    z = rng.normal(size=n - 1) * 5.0 + 30.0
    h, hm, r = _stacked_by_hand(x, s, base)
    gain = cov @ hm.T @ np.linalg.inv(hm @ cov @ hm.T + r)
    want_mean, want_cov = x + gain @ (z - h), (np.eye(d) - gain @ hm) @ cov
    # a model of the whole state [p, b] (as transition.on_state's), not a MeasurementModel of the position
    model: Any = GnssBiasMeasurement(base, told, d)
    upd = ekf_update(x[None], cov[None], z[None], s[None], model)
    np.testing.assert_allclose(upd.mean[0], want_mean, rtol=0, atol=1e-10 * np.abs(want_mean).max())
    np.testing.assert_allclose(upd.cov[0], want_cov, rtol=0, atol=1e-10 * np.abs(cov).max())

    # Schmidt-Kalman: K_x = (P_xx H^T + P_xb H_b^T) S^-1, P_xx+ = P_xx - K_x S K_x^T,
    # P_xb+ = P_xb - K_x (H P_xb + H_b P_bb), b and P_bb unchanged
    hx, hb = hm[:, :2], hm[:, 2:]
    pxx, pxb, pbb = cov[:2, :2], cov[:2, 2:], cov[2:, 2:]
    s_cov = hm @ cov @ hm.T + r
    kx = (pxx @ hx.T + pxb @ hb.T) @ np.linalg.inv(s_cov)
    model = GnssBiasMeasurement(base, told, d, consider=True)
    con = ekf_update(x[None], cov[None], z[None], s[None], model)
    np.testing.assert_allclose(con.mean[0], np.r_[x[:2] + kx @ (z - h), x[2:]], rtol=0, atol=1e-10 * 8000.0)
    want = np.block([[pxx - kx @ s_cov @ kx.T, pxb - kx @ (hx @ pxb + hb @ pbb)], [np.zeros((2 * n, 2)), pbb]])
    want[2:, :2] = want[:2, 2:].T
    np.testing.assert_allclose(con.cov[0], want, rtol=0, atol=1e-10 * np.abs(cov).max())


def test_the_bias_transition_keeps_the_stationary_variance():
    std, tau = np.array([10.0, 3.0]), np.array([60.0, 200.0])
    tr = GnssBiasTransition(RandomWalk(0.5), std, tau)
    mean, cov = bias_prior(np.array([1.0, 2.0]), np.diag([9.0, 4.0]), std)
    for dt in (1.0, 2.5):
        m2, c2 = predict_gaussian(mean[None], cov[None], tr, dt)
        phi = np.repeat(np.exp(-dt / tau), 2)
        np.testing.assert_allclose(m2[0], np.r_[mean[:2], phi * mean[2:]])
        np.testing.assert_allclose(np.diag(c2[0]), np.r_[9.0 + 0.5 * dt, 4.0 + 0.5 * dt, np.repeat(std**2, 2)])


@pytest.mark.parametrize("method", ["gsf", "ekf"])
def test_a_zero_bias_state_is_the_white_noise_filter(method):
    """Bias states of std 0 (P_bb = 0, phi = 1) change nothing: the closed loop's estimates and covariances are
    those of the 2-D filter with R + J_s Sigma_w J_s^T (the path without bias states, which every scenario
    without a bias takes: the pinned outputs do not move)."""
    sc = load_scenario("default").with_overrides(
        duration=40.0,
        estimator={"method": method},
        uav=[{**u.model_dump(), "position_std": 3.0} for u in load_scenario("default").uav],
    )
    pr = problem_from_scenario(sc)
    zero = PositionErrors(np.full(2, 3.0), np.zeros(2), np.full(2, np.inf))
    with_states = replace(pr, estimation=replace(pr.estimation, bias=zero))
    a = simulate(pr, "gradient", "D", np.arange(6)).trajectories
    b = simulate(with_states, "gradient", "D", np.arange(6)).trajectories
    assert a is not None and b is not None
    np.testing.assert_allclose(b.est, a.est, rtol=0, atol=1e-12 * np.abs(a.est).max())
    np.testing.assert_allclose(b.cov, a.cov, rtol=1e-12, atol=1e-12 * np.abs(a.cov).max())
    np.testing.assert_allclose(b.positions, a.positions, rtol=0, atol=1e-12 * np.abs(a.positions).max())


def test_the_particle_filter_refuses_a_modelled_bias():
    sc = load_scenario("default")
    with pytest.raises(ScenarioError) as exc:
        biased(sc, 5.0, 60.0, estimator={"method": "pf"})
    msg = str(exc.value)
    assert "estimator.method" in msg and "position_bias_std" in msg and "\n" not in msg
    biased(sc, 5.0, 60.0, estimator={"method": "pf", "model_position_errors": False})  # told exact positions: fine
    with pytest.raises(ValueError, match="'pf' does not estimate a GNSS bias"):
        with_gnss_bias(get_estimator("pf"), np.ones(2), np.ones(2), np.zeros(2))
    assert set(BIAS_ESTIMATORS) == {"gsf", "ekf", "iekf", "ukf"}


def test_the_live_engine_refuses_a_modelled_bias():
    from foxhunt.flight.plan_engine import PlanEngine

    pr = problem_from_scenario(biased(load_scenario("default"), 5.0, 60.0), truth=False)
    with pytest.raises(ValueError, match=r"^uav.position_bias_std: the live engine \(plan, fly\) does not carry"):
        PlanEngine(pr, "gradient", "D")
