"""The Gaussian-sum filter (estimators.mixture, `gsf`, the default): its pieces against closed forms,
and the hunt from wide priors, through the emitter and with outliers against the bound."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from foxhunt import estimators, scenario, sim
from foxhunt.estimators import base, mixture
from foxhunt.estimators.kalman import ekf_update
from foxhunt.models.tdoa import TdoaModel
from foxhunt.scenario_to_problem import problem_from_scenario
from test_degenerate import THROUGH

DEFAULT = scenario.load_scenario("default")


def problem(method="gsf", duration=300.0, **over):
    return problem_from_scenario(DEFAULT.with_overrides(duration=duration, estimator={"method": method}, **over))


def table(pr, runs, planner="gradient"):
    res = sim.simulate(pr, planner, "D", np.arange(runs), keep_trajectories=True)
    return res.sums.table(pr.dt), res.kept_trajectories()


def test_the_prior_grid_has_the_priors_mean_and_nearly_its_covariance():
    mean, cov = np.array([5000.0, 5000.0]), np.array([[9e6, 2e6], [2e6, 4e6]])
    g = mixture.prior_split(mean, cov, 1.0)
    m, p = mixture.flat_moments(g)
    assert np.allclose(m[0], mean, rtol=0, atol=1e-6)  # the grid is symmetric about the mean
    assert np.allclose(p[0], cov, rtol=0.03)  # truncated at 3.5 std and discretized: within 3 %
    assert np.isclose(np.sum(np.exp(g.log_weights)), 1.0)


@pytest.mark.parametrize("eta", [1.0, 3.0, 30.0, 3000.0])
def test_a_split_keeps_the_components_variance_and_shrinks_its_children_enough(eta):
    u, lw, beta = mixture.split_offsets(eta, 1.0)
    w = np.exp(lw)
    assert np.isclose(w.sum(), 1.0) and np.isclose(np.sum(w * u), 0.0, atol=1e-12)
    # the children's eta scales with beta^4: at most the threshold (or DeMars' smallest split)
    assert beta**4 * eta <= 1.0 + 1e-9 or beta == mixture.SPLIT_STD
    assert abs(np.sum(w * u * u) + beta**2 - 1.0) < 0.05  # the tails beyond the reach (3 std) are left out


def test_nonlinearity_scales_with_the_fourth_power_of_the_size():
    model = TdoaModel(np.array([1000.0, 1000.0]), 1e-8)
    s = np.array([[[0.0, 0.0], [2000.0, 0.0]]])
    p = np.array([[6000.0, 8000.0]])
    z = model.predict(p, s)
    etas = [mixture.nonlinearity(p, sd**2 * np.eye(2)[None], z, s, model)[0][0] for sd in (200.0, 400.0)]
    assert np.allclose(etas[1] / etas[0], 16.0, rtol=0.05)  # quadratic h: E[d^2] ~ sigma^4 (per axis)
    tiny = mixture.nonlinearity(p, 1e-2 * np.eye(2)[None], z, s, model)[0][0]
    assert np.all(tiny < 1e-9)


def test_with_two_range_differences_a_component_is_split_along_its_more_nonlinear_axis():
    """With one range difference the split is along the band (axis 0, whatever across it); with two
    (three UAVs) along the axis where h is more nonlinear: splitting only along the least-informed
    one left the 3-UAV round trip from a 20 km prior on a component 45 m off (NEES 115)."""
    p = np.array([[6000.0, 8000.0]])
    cov = np.array([[[4e6, 1e6], [1e6, 2e6]]])
    for n in (2, 3):
        model = TdoaModel(np.full(n, 1000.0), 1e-8)
        s = np.array([[[0.0, 0.0], [2000.0, 0.0], [0.0, 3000.0]][:n]])
        sh = mixture.shape(p, cov, model.linearize(p, s), s, model)
        eta, axis = mixture._split_axis(sh)
        j = 0 if n == 2 else int(np.argmax(sh.eta[0]))
        assert eta[0] == sh.eta[0, j] and np.array_equal(axis[0], sh.axes[0, :, j])
        if n == 3:
            assert sh.eta[0, 1] > sh.eta[0, 0]  # this component is more nonlinear across its least-informed axis


def test_one_gaussian_between_checks_is_the_ekf_to_the_bit():
    model = TdoaModel(np.array([1000.0, 1000.0]), 1e-8)
    rng = np.random.default_rng(0)
    mean = np.array([[6000.0, 8000.0], [5900.0, 8100.0]]) + rng.normal(size=(2, 2))
    cov = np.array([[[25.0, 3.0], [3.0, 16.0]]] * 2)
    s = np.array([[[0.0, 0.0], [2000.0, 0.0]]] * 2)
    z = model.predict(np.array([6000.0, 8000.0]), s) + 3.0
    params = estimators.GsfParams()
    state = mixture.MixtureState(mean, cov, mean[:, None], cov[:, None], np.zeros((2, 1)), np.array([1, 2]))
    new, _ = mixture.gsf_update(state, z, s, model, params)
    want = ekf_update(mean, cov, z, s, model)
    assert np.array_equal(new.mean, want.mean) and np.array_equal(new.cov, want.cov)
    assert np.array_equal(new.updates, [2, 3])


def test_the_first_update_shared_by_a_batch_is_the_same_as_run_by_run():
    """Runs at the prior's grid with the UAVs at the same place go through split_shared and
    update_shared (each component tested once for all); alone, a run goes through split: the same
    bits. A run whose UAVs are elsewhere leaves the group and still gets its own bits."""
    model = TdoaModel(np.array([1000.0, 1000.0]), 1e-8)
    params = estimators.GsfParams()
    prior_mean, prior_cov = np.array([5000.0, 5000.0]), 9e6 * np.eye(2)
    runs = 6
    state = mixture.gsf_init(prior_mean, prior_cov, np.arange(runs), 0, params)
    s = np.broadcast_to(np.array([[0.0, 40.0], [2000.0, 40.0]]), (runs, 2, 2)).copy()
    s[4] += 1.0  # not in the group
    z = model.predict(np.array([6000.0, 8000.0]), s) + np.random.default_rng(1).normal(scale=3.0, size=(runs, 1))
    assert mixture.shared_prior_runs(state, s, model).tolist() == [0, 1, 2, 3, 5]
    batch, upd = mixture.gsf_update(state, z, s, model, params)
    assert np.isfinite(batch.log_weights).sum(axis=1).min() > 10  # a mixture in every run
    for m in range(runs):
        one, u1 = mixture.gsf_update(base.take_runs(state, np.array([m])), z[[m]], s[[m]], model, params)
        c = one.log_weights.shape[1]
        assert np.array_equal(one.means[0], batch.means[m, :c]) and np.array_equal(one.covs[0], batch.covs[m, :c])
        assert np.array_equal(one.log_weights[0], batch.log_weights[m, :c]) and np.all(
            np.isinf(batch.log_weights[m, c:])
        )
        assert np.array_equal(one.mean[0], batch.mean[m]) and np.array_equal(one.cov[0], batch.cov[m])
        assert np.array_equal(u1.innovation[0], upd.innovation[m]) and np.array_equal(
            u1.innovation_cov[0], upd.innovation_cov[m]
        )


def test_reset_grows_the_slots_and_the_gate_can_mix_states_of_different_sizes():
    params = estimators.GsfParams()
    prior_mean, prior_cov = np.array([5000.0, 5000.0]), 9e6 * np.eye(2)
    one = mixture.MixtureState(
        np.zeros((3, 2)),
        np.broadcast_to(np.eye(2), (3, 2, 2)).copy(),
        np.zeros((3, 1, 2)),
        np.broadcast_to(np.eye(2), (3, 1, 2, 2)).copy(),
        np.zeros((3, 1)),
        np.full(3, 7),
    )
    fresh = mixture.gsf_reset(one, np.array([1]), prior_mean, prior_cov, params)
    c = len(mixture.prior_split(prior_mean, prior_cov, params.grid).rows)
    assert fresh.log_weights.shape == (3, c) and np.isfinite(fresh.log_weights[1]).sum() == c
    assert np.isfinite(fresh.log_weights[[0, 2]]).sum() == 2 and fresh.updates.tolist() == [7, 0, 7]
    assert np.array_equal(fresh.mean[1], prior_mean) and np.array_equal(fresh.mean[0], [0.0, 0.0])
    mixed = base.select(np.array([True, False, True]), one, fresh)  # one slot against c slots
    assert np.array_equal(mixed.mean[1], prior_mean) and np.isfinite(mixed.log_weights[0]).sum() == 1
    put = base.put_runs(one, np.array([2]), base.take_runs(fresh, np.array([1])))
    assert np.isfinite(put.log_weights[2]).sum() == c and np.isfinite(put.log_weights[0]).sum() == 1


def test_the_default_scenario_attains_the_bound_with_a_consistent_covariance():
    """200 seeded runs, gradient/D: from step 30 the RMSE within 1.1x the bound (0.99..1.06 measured
    over 1000 runs; the margin is for 200) and the ANEES within 0.85..1.15 at every step (its 95 %
    interval for 200 runs is 0.87..1.14); the EKF on the same runs is at least 1.4x the bound."""
    tab, _ = table(problem(), 200)
    ratio = tab["rmse"][30:] / tab["bound"][30:]
    assert ratio.max() <= 1.1, ratio.max()
    assert 0.85 <= tab["anees"][30:].min() and tab["anees"][30:].max() <= 1.15
    ekf, _ = table(problem("ekf"), 200)
    assert (ekf["rmse"][30:] / ekf["bound"][30:]).max() >= 1.4


def test_a_20_km_prior_finds_the_emitter_in_every_run():
    """From a prior 20 km wide (the truth 3.2 km from its mean) no run ends confidently wrong: the
    final NEES below the chi-square 0.9999 quantile (18.4) in each of 100 runs, RMSE within 1.2x the
    bound from step 50."""
    pr = problem(prior={"mean": [5000.0, 5000.0], "std": 20000.0})
    tab, tr = table(pr, 100)
    e = tr.est[:, -1] - pr.world.truth
    nees = np.einsum("mi,mij,mj->m", e, np.linalg.inv(tr.cov[:, -1]), e)
    assert nees.max() < 18.4, nees.max()
    assert (tab["rmse"][50:] / tab["bound"][50:]).max() <= 1.2


def test_a_uav_flying_through_the_emitter_is_followed():
    """The scenario where the EKF ends 1.3 km off with a 0.4 m ellipse (a band strongly curved
    across the prior near the UAVs): gsf ends within 3 m in each of 10 runs, consistently."""
    d = tomllib.loads(THROUGH)
    d["estimator"] = {"method": "gsf"}
    pr = problem_from_scenario(scenario.validate_scenario(d, "through"))
    _, tr = table(pr, 10, planner="straight")
    e = tr.est[:, -1] - pr.world.truth
    assert np.linalg.norm(e, axis=-1).max() < 3.0
    assert np.einsum("mi,mij,mj->m", e, np.linalg.inv(tr.cov[:, -1]), e).max() < 18.4
    d["estimator"] = {"method": "ekf"}
    _, tr = table(problem_from_scenario(scenario.validate_scenario(d, "through")), 2, planner="straight")
    assert np.linalg.norm(tr.est[:, -1] - pr.world.truth, axis=-1).min() > 1000.0  # the EKF's failure, for contrast


def test_outliers_with_the_gate_cost_at_most_half_the_clean_rmse():
    """5 % of the TOAs 300 m late (the first emissions too), gate 0.999: the final RMSE over 200
    runs within 1.5x the clean one (1.06x measured over 1000 runs)."""
    delay = 300.0 / DEFAULT.propagation_speed
    clean, _ = table(problem(), 200)
    pr = problem_from_scenario(
        DEFAULT.with_overrides(
            estimator={"method": "gsf", "gate": 0.999}, measurement={"outlier_fraction": 0.05, "outlier_delay": delay}
        )
    )
    dirty, _ = table(pr, 200)
    assert dirty["rmse"][-1] <= 1.5 * clean["rmse"][-1]
