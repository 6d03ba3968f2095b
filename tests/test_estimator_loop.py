"""Every estimator in the closed loop with every planner; TOA outliers and the gate (SPEC 2, 5)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from foxhunt import estimators, scenario, sim
from foxhunt.planning import criteria, planners
from foxhunt.scenario_to_problem import problem_from_scenario

BASE = scenario.load_scenario("default").model_dump()


def make_problem(duration=6.0, estimator=None, measurement=None, **top):
    d = {**BASE, "duration": duration, **top}
    d["estimator"] = {**BASE["estimator"], "method": "ekf", "process_noise": 1.0, "particles": 200, **(estimator or {})}
    d["measurement"] = {**BASE["measurement"], **(measurement or {})}
    return problem_from_scenario(scenario.validate_scenario(d))


@pytest.mark.parametrize("method", sorted(estimators.ESTIMATORS))
@pytest.mark.parametrize("planner", sorted(planners.PLANNERS))
def test_planner_receives_the_estimators_own_covariance(monkeypatch, planner, method):
    pr = make_problem(estimator={"method": method})
    seen = []
    orig = planners.PLANNERS[planner]

    def spy(state, ctx):
        seen.append((state.k, state.estimate.copy(), state.cov_prior.copy()))
        return orig.fn(state, ctx)

    monkeypatch.setitem(planners.PLANNERS, planner, planners.Planner(planner, spy, orig.uses_criterion))
    runs = np.array([0, 1, 2])
    tr = sim.simulate(pr, planner, "A", runs).kept_trajectories()
    assert [k for k, _, _ in seen] == list(range(1, pr.steps + 1))

    # the estimator on its own, fed the recorded positions and measurements
    est = estimators.get_estimator(method)
    params = pr.estimation.params
    state = est.init(pr.estimation.prior_mean, pr.estimation.prior_cov, runs, pr.seed, params)
    np.testing.assert_array_equal(tr.est[:, 0], state.mean)
    for k, planner_est, planner_cov in seen:
        state = est.predict(state, pr.estimation.transition, pr.dt, params)
        np.testing.assert_allclose(planner_est, state.mean, rtol=1e-12)
        np.testing.assert_allclose(planner_cov, state.cov, rtol=1e-12)
        crit = criteria.criterion_value("A", state.cov, state.mean, tr.positions[:, k], pr.world.model)
        np.testing.assert_allclose(tr.criterion[:, k], crit, rtol=1e-12)
        state, _ = est.update(state, tr.z[:, k], tr.positions[:, k], pr.world.model, params)
        np.testing.assert_allclose(tr.est[:, k], state.mean, rtol=1e-12)
        np.testing.assert_allclose(tr.cov[:, k], state.cov, rtol=1e-12)
    assert not tr.rejected.any()


def test_estimators_differ_in_the_loop():
    # the dispatch is real: the same noise gives different estimates per estimator
    finals = {
        m: sim.simulate(make_problem(20.0, {"method": m}), "gradient", "D", [0]).kept_trajectories().est[0, -1]
        for m in estimators.ESTIMATORS
    }
    vals = list(finals.values())
    assert all(not np.array_equal(a, b) for i, a in enumerate(vals) for b in vals[i + 1 :])


def test_pf_in_the_loop_is_the_same_alone_and_in_a_batch():
    pr = make_problem(15.0, {"method": "pf"})
    batch = sim.simulate(pr, "gradient", "D", [0, 1, 2, 3]).kept_trajectories()
    for j, m in enumerate([3, 1]):
        one = sim.simulate(pr, "gradient", "D", [m]).kept_trajectories()
        assert np.array_equal(one.est[0], batch.est[m]) and np.array_equal(one.cov[0], batch.cov[m])
        assert np.array_equal(one.positions[0], batch.positions[m])


# --------------------------------------------------------------------------- outliers


def test_outlier_draws_have_the_configured_fraction_and_leave_the_clean_noise_alone():
    delay = 300.0 / 299_792_458.0
    pr = make_problem(300.0, measurement={"outlier_fraction": 0.05, "outlier_delay": delay})
    runs = np.arange(40)
    d = sim.outlier_delays(pr, runs)
    assert d.shape == (40, 300, 2) and set(np.unique(d)) == {0.0, delay}
    late = (d > 0).mean()
    # 24 000 Bernoulli(0.05) draws: sd sqrt(0.05 * 0.95 / 24000) = 0.0014, bound 5 sd
    assert abs(late - 0.05) < 5 * math.sqrt(0.05 * 0.95 / d.size), late
    # independent of the TOA noise and per run: run 7 alone equals run 7 in the batch
    np.testing.assert_array_equal(sim.outlier_delays(pr, [7])[0], d[7])
    clean = make_problem(300.0)
    np.testing.assert_array_equal(sim.toa_noise(pr, runs), sim.toa_noise(clean, runs))


def test_outliers_shift_the_measured_range_differences_by_c_times_the_delay():
    delay = 300.0 / 299_792_458.0
    dirty = make_problem(60.0, measurement={"outlier_fraction": 0.2, "outlier_delay": delay})
    clean = make_problem(60.0)
    runs = [0, 1, 2]
    # `straight` flies the same path whatever the estimate, so z differs only by the outliers
    zd = sim.simulate(dirty, "straight", "D", runs).kept_trajectories().z[:, 1:, 0]
    zc = sim.simulate(clean, "straight", "D", runs).kept_trajectories().z[:, 1:, 0]
    d = sim.outlier_delays(dirty, runs)
    want = dirty.world.model.c * (d[..., 0] - d[..., 1])  # late at UAV 1: +300 m; at UAV 2: -300 m
    np.testing.assert_allclose(zd - zc, want, atol=1e-6)
    assert np.count_nonzero(want) > 10


@pytest.mark.parametrize("method", ["ukf", "pf"])
def test_gate_rejects_the_outliers_and_little_else(method):
    delay = 300.0 / 299_792_458.0
    pr = make_problem(
        200.0,
        {"method": method, "gate": 0.999, "process_noise": 0.0},
        {"outlier_fraction": 0.05, "outlier_delay": delay},
    )
    runs = np.arange(10)
    res = sim.simulate(pr, "gradient", "D", runs)
    tr = res.kept_trajectories()
    d = sim.outlier_delays(pr, runs)
    bad = d[..., 0] != d[..., 1]  # one of the two TOAs late: z is off by 300 m (100 sd)
    rejected = tr.rejected[:, 1:]
    # from step 20 on the filter's innovation sd is a few metres: every 300 m outlier is caught
    assert np.all(rejected[:, 19:][bad[:, 19:]]), "an outlier got through"
    # false alarms among the clean steps: ~0.1 % for a consistent filter; allow 1 %
    clean = ~bad
    assert rejected[clean].mean() < 0.01, rejected[clean].mean()
    assert res.sums.rejected.sum() == tr.rejected.sum() and not tr.rejected[:, 0].any()
    # a rejected step leaves the estimate where it was
    m, k = np.argwhere(tr.rejected[:, 1:])[0]
    k += 1
    if method == "ukf":  # Q = 0: the prediction leaves a Gaussian state unchanged
        np.testing.assert_array_equal(tr.est[m, k], tr.est[m, k - 1])
        np.testing.assert_array_equal(tr.cov[m, k], tr.cov[m, k - 1])
