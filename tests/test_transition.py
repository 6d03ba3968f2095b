"""The transition model takes the time interval: `[estimator] process_noise` is a diffusion in m^2/s,
Q = process_noise dt I over dt, in the simulation (the scenario's dt) and in locate (the log's times)."""

from __future__ import annotations

import numpy as np

from foxhunt import estimators, geodesy, scenario, sim
from foxhunt.estimators.kalman import ekf_update
from foxhunt.flight import flightlog
from foxhunt.models import RandomWalk, TdoaModel, position, position_cov
from foxhunt.scenario_to_problem import problem_from_scenario

BASE = scenario.load_scenario("default").model_dump()


def test_random_walk_covariance_grows_with_dt():
    rw = RandomWalk(2.5)
    np.testing.assert_array_equal(rw.covar(1.0), 2.5 * np.eye(2))  # bit for bit the per-step q I at 1 s
    np.testing.assert_allclose(rw.covar(0.2), 0.5 * np.eye(2), rtol=1e-15)
    np.testing.assert_allclose(RandomWalk(np.array([[2.0, 0.5], [0.5, 1.0]])).covar(3.0), [[6.0, 1.5], [1.5, 3.0]])
    x = np.arange(8.0).reshape(2, 4)
    assert rw.function(x, 7.0) is x and position(x).shape == (2, 2)
    assert position_cov(np.eye(4)[None]).shape == (1, 2, 2)


def test_simulation_predicts_over_the_scenarios_dt():
    """dt = 2 s, process_noise 50 m^2/s: the EKF's first posterior is the update of P_0 + 100 I."""
    cfg = {**BASE, "duration": 4.0, "dt": 2.0, "estimator": {"method": "ekf", "process_noise": 50.0}}
    pr = problem_from_scenario(scenario.validate_scenario(cfg))
    tr = sim.simulate(pr, "gradient", "D", [0]).kept_trajectories()
    model = pr.estimation.model_of(pr.world)
    upd = ekf_update(
        pr.estimation.prior_mean[None],
        (pr.estimation.prior_cov + 100.0 * np.eye(2))[None],
        tr.z[:, 1],
        tr.positions[:, 1],
        model,
    )
    np.testing.assert_allclose(tr.est[:, 1], upd.mean, rtol=1e-12)
    np.testing.assert_allclose(tr.cov[:, 1], upd.cov, rtol=1e-12)


def _log(times):
    """Three UAVs hearing an emitter at (4000, 5000) m, one emission per time [s], TOAs without noise."""
    origin = geodesy.Origin(47.0, 8.0, 400.0)
    model = TdoaModel(np.array([900.0, 1100.0, 700.0]), 1e-8)
    emissions = []
    for k, t in enumerate(times):
        s = np.array([[0.0, 0.0], [9000.0, 500.0], [3000.0, 9000.0]]) + 40.0 * k
        r = np.sqrt(np.sum((np.array([4000.0, 5000.0]) - s) ** 2, axis=-1) + model.altitudes**2)
        lat, lon, alt = geodesy.to_geodetic(s[:, 0], s[:, 1], model.altitudes, origin)
        emissions.append(flightlog.Emission(float(t), k + 2, np.arange(1, 4), lat, lon, alt, r / model.c))
    return flightlog.FlightLog(emissions), origin


def test_locate_predicts_over_the_logs_times():
    """Emissions 2 s apart with a diffusion q are emissions 1 s apart with 2 q (the first one first_dt
    after the prior): the prediction takes the time between emissions, not one step per emission."""
    prior = (np.array([4500.0, 4500.0]), 1e6 * np.eye(2))
    log2, origin = _log(2.0 * np.arange(6))
    log1, _ = _log(np.arange(6.0))
    a = flightlog.locate(log2, origin, *prior, 1e-8, process_noise=30.0, estimator="ekf", first_dt=2.0)
    b = flightlog.locate(log1, origin, *prior, 1e-8, process_noise=60.0, estimator="ekf", first_dt=1.0)
    np.testing.assert_allclose(a.cov, b.cov, rtol=1e-12)
    np.testing.assert_allclose(a.mean, b.mean, rtol=1e-12)
    c = flightlog.locate(log2, origin, *prior, 1e-8, process_noise=60.0, estimator="ekf", first_dt=2.0)
    assert np.trace(c.cov) > 1.01 * np.trace(a.cov)  # the diffusion matters here


def test_every_estimator_takes_the_transition_and_dt():
    """predict(state, transition, dt, params) of every registered estimator adds Q(dt) to a static state
    (the particle filter's cloud by a draw: its covariance grows by about Q)."""
    for name, est in estimators.ESTIMATORS.items():
        params = est.params()
        state = est.init(np.array([0.0, 0.0]), 100.0 * np.eye(2), np.arange(2), 0, params)
        grown = est.moments(est.predict(state, RandomWalk(40.0), 2.5, params))[1]
        added = grown - est.moments(state)[1]
        tol = 1e-9 if name != "pf" else 15.0  # 2000 particles: the sample covariance of a 100 m^2 draw
        np.testing.assert_allclose(added, np.broadcast_to(100.0 * np.eye(2), added.shape), atol=tol, err_msg=name)


def test_live_engine_predicts_over_the_messages_times():
    """foxhunt plan's engine: a message later than the last t + dt predicts over the gap too (here no
    TOAs, so the state is only predicted: P_0 + q (dt + gap + dt) after the second message); without
    t, or on time, one dt per message."""
    from foxhunt.flight.plan_engine import Observation, PlanEngine

    cfg = {**BASE, "duration": 10.0, "estimator": {"method": "ekf", "process_noise": 7.0}}
    pr = problem_from_scenario(scenario.validate_scenario(cfg))
    w = pr.world

    def cov_after(times):
        eng = PlanEngine(pr, "gradient", "D")
        for t in times:
            eng.step(Observation(w.positions0, w.headings0, w.fleet.altitude, None, t))
        return eng.filt.moments(eng.state)[1][0]

    p0 = pr.estimation.prior_cov
    np.testing.assert_allclose(cov_after([0.0, 4.0]), p0 + 7.0 * 5.0 * np.eye(2), rtol=1e-12)
    np.testing.assert_allclose(cov_after([0.0, 1.0]), p0 + 7.0 * 2.0 * np.eye(2), rtol=1e-12)
    np.testing.assert_allclose(cov_after([None, None]), p0 + 7.0 * 2.0 * np.eye(2), rtol=1e-12)
