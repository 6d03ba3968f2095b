"""Range-dependent noise and UAV position errors (models.noisy_tdoa, sim.sensor_errors).

Against independent computations: finite differences of the model's own predict / noise_cov for
dR/dp and the criteria's gradients (with the dR/ds term), a Monte Carlo Fisher information for
gaussian_information, the literature's CRLB with sensor position errors (Ho, Lu &
Kovavisaruch 2007: the Schur complement of the full Fisher information over [p, s] with the
Gaussian prior on s) computed by brute force, the batch Schur complement for a constant bias, and
the closed loop's bound rebuilt by hand from the drawn GNSS errors.
"""

from __future__ import annotations

import numpy as np
import pytest

from _numdiff import fd
from foxhunt.models.information import gaussian_information
from foxhunt.models.noisy_tdoa import NoisyTdoaModel, sensor_jacobian
from foxhunt.models.tdoa import SPEED_OF_LIGHT as C
from foxhunt.models.tdoa import TdoaModel
from foxhunt.planning import criteria
from foxhunt.scenario import ScenarioError, load_scenario, validate_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import sensor_errors, simulate
from foxhunt.sim.problem import standard_normals


def scene(seed=3, m=5, n=3, exponent=2.0, position_var=(4.0, 9.0, 25.0)):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(m, 2, 2))
    p_prior = a @ np.swapaxes(a, -1, -2) * 2e5 + 5e4 * np.eye(2)
    p_hat = rng.uniform(4000.0, 8000.0, (m, 2))
    s = rng.uniform(-3000.0, 3000.0, (m, n, 2))
    model = NoisyTdoaModel(np.linspace(600.0, 1500.0, n), 3e-8, 40.0, C, 5000.0, exponent, np.array(position_var[:n]))
    return p_prior, p_hat, s, model


# ------------------------------------------------------------------ the model


def test_the_variances_follow_the_snr_model_and_the_projection():
    _, p, s, model = scene(m=4, n=3)
    u, r = model.linearize(p, s).aux[:2]
    dz2 = (model.altitudes - model.emitter_altitude) ** 2
    a = (C * 3e-8) ** 2 * (r / 5000.0) ** 2 + model.position_var * np.sum(u * u, axis=-1)
    np.testing.assert_allclose(model.variances(r)[0], a, rtol=1e-12)
    np.testing.assert_allclose(np.sum(u * u, axis=-1), 1 - dz2 / r**2, rtol=1e-12)
    # R = a_1 1 1^T + diag(a_2..): the TOA noise's structure, and J_s Sigma_s J_s^T for the positions
    js = sensor_jacobian(u).reshape(4, 2, 6)
    sig = np.diag(np.repeat(model.position_var, 2))
    toa = (C * model.error_std(p, s)) ** 2
    r_toa = toa[:, :1, None] + toa[:, 1:, None] * np.eye(2)
    np.testing.assert_allclose(model.noise_cov(p, s), r_toa + js @ sig @ np.swapaxes(js, -1, -2), rtol=1e-12)
    np.testing.assert_allclose(model.error_std(p, s), 3e-8 * r / 5000.0, rtol=1e-12)


def test_sensor_jacobian_is_dh_ds():
    _, p, s, model = scene(m=3, n=3)
    js = sensor_jacobian(model.linearize(p, s).aux[0])  # (M, m, N, 2)
    cols = fd(lambda x: model.predict(p, x), s, 0.01)
    for k, idx in enumerate(np.ndindex(s.shape[1:])):
        np.testing.assert_allclose(js[(slice(None), slice(None), *idx)], cols[k], rtol=1e-6, atol=1e-9)


def test_noise_jacobian_matches_finite_differences():
    _, p, s, model = scene(m=4, n=3, exponent=3.0)
    got = model.noise_jacobian(model.linearize(p, s))  # (M, 2, m, m)
    for k, col in enumerate(fd(lambda x: model.noise_cov(x, s), p, 0.01)):
        np.testing.assert_allclose(got[:, k], col, rtol=1e-6, atol=1e-9 * np.max(np.abs(col)))


def test_with_exponent_zero_and_no_position_errors_it_is_the_tdoa_model():
    _, p, s, model = scene(exponent=0.0, position_var=(0.0, 0.0, 0.0))
    plain = TdoaModel(model.altitudes, model.sigma_toa, model.emitter_altitude)
    lin, ref = model.linearize(p, s), plain.linearize(p, s)
    np.testing.assert_array_equal(lin.h, ref.h)
    np.testing.assert_array_equal(lin.jac, ref.jac)
    np.testing.assert_allclose(lin.noise, np.broadcast_to(ref.noise, lin.noise.shape), rtol=1e-15)


@pytest.mark.parametrize("name", ["D", "A", "E"])
@pytest.mark.parametrize("n", [2, 3])
def test_criterion_gradient_includes_dr_ds(name, n):
    """The planners' gradient (criteria.position_gradient -> position_vjp with g_noise) against
    central differences of the criterion, for range-dependent noise and position errors at
    different altitudes (where the projected position error depends on the range too)."""
    p_prior, p_hat, s, model = scene(n=n, exponent=4.0, position_var=(400.0, 900.0, 100.0))
    _, grad = criteria.criterion_gradient(name, p_prior, p_hat, s, model)
    cols = fd(lambda x: criteria.criterion_value(name, p_prior, p_hat, x, model), s, 0.05)
    num = np.stack(cols, axis=-1).reshape(grad.shape)
    scale = np.max(np.abs(grad), axis=(-2, -1), keepdims=True)
    assert np.max(np.abs(grad - num) / scale) < 1e-6
    lin = model.linearize(p_hat, s)
    w = criteria.sandwich2(
        criteria.predicted_posterior(p_prior, p_hat, s, model),
        criteria.get_criterion(name)(criteria.predicted_posterior(p_prior, p_hat, s, model))[1],
    )
    without = TdoaModel.position_vjp(
        model, type(lin)(lin.h, lin.jac, lin.noise, lin.aux[:2]), -2.0 * np.linalg.solve(lin.noise, lin.jac @ w)
    )
    assert np.max(np.abs(without - num) / scale) > 1e-3  # the dR/ds term matters here


# ------------------------------------------------------------------ the Fisher information


def test_gaussian_information_matches_a_monte_carlo_fisher_information():
    """E[score score^T] of N(z; h(p), R(p)) by Monte Carlo, the score by central differences of the
    log-density in p, in a geometry where the spread term (1/2 tr(...)) is a third of the total."""
    model = NoisyTdoaModel(np.array([300.0, 300.0, 300.0]), 1e-6, 0.0, C, 1000.0, 4.0)
    p = np.array([[400.0, 900.0]])
    s = np.array([[[0.0, 0.0], [1500.0, 200.0], [-300.0, 1800.0]]])
    lin = model.linearize(p, s)
    total = gaussian_information(lin.jac, lin.noise, model.noise_jacobian(lin))[0]
    mean_only = gaussian_information(lin.jac, lin.noise)[0]
    assert np.trace(total - mean_only) > 0.2 * np.trace(total)

    def logpdf(z, x):
        r = model.noise_cov(x, s)[0]
        d = z - model.predict(x, s)[0]
        return -0.5 * (np.sum(d * np.linalg.solve(r, d.T).T, axis=-1) + np.linalg.slogdet(r)[1])

    rng = np.random.default_rng(7)
    z = model.predict(p, s)[0] + rng.multivariate_normal(np.zeros(2), lin.noise[0], size=200_000)
    score = np.stack(
        [(logpdf(z, p + e) - logpdf(z, p - e)) / 2e-2 for e in (np.array([[0.01, 0]]), np.array([[0, 0.01]]))], -1
    )
    mc = score.T @ score / len(z)
    # Monte Carlo error of E[s s^T] with 2e5 draws: ~ sqrt(2 / 2e5) = 0.3% of the entries' scale
    np.testing.assert_allclose(mc, total, atol=0.02 * np.max(np.abs(total)))
    assert np.max(np.abs(mc - mean_only)) > 0.1 * np.max(np.abs(total))  # and the spread term is seen


def test_crlb_with_sensor_position_errors_is_ho_et_al_s_schur_complement():
    """Ho, Lu & Kovavisaruch (IEEE TSP 2007), the sensor positions s nuisance parameters with the
    Gaussian prior N(s_reported, Sigma_s): CRLB(p) = (X - Y Z^-1 Y^T)^-1 with X = H^T Q^-1 H,
    Y = H^T Q^-1 J_s, Z = J_s^T Q^-1 J_s + Sigma_s^-1 (Q the TOA noise's R), the p block of the inverse
    of the full Fisher information over [p, s]. By the matrix inversion lemma this is
    (H^T (Q + J_s Sigma_s J_s^T)^-1 H)^-1, the model's R with position_var. Brute force here: H and
    J_s by central differences of h, the full FIM assembled and inverted."""
    n = 4
    var = np.array([25.0, 100.0, 4.0, 64.0])
    model = NoisyTdoaModel(np.array([800.0, 1000.0, 1200.0, 500.0]), 2e-8, 50.0, C, 1000.0, 0.0, var)
    plain = TdoaModel(model.altitudes, model.sigma_toa, model.emitter_altitude)
    p = np.array([[5200.0, 7300.0]])
    s = np.array([[[0.0, 0.0], [3000.0, 500.0], [1500.0, 4000.0], [-2000.0, 2500.0]]])
    closed = np.linalg.inv(gaussian_information(model.jacobian(p, s), model.noise_cov(p, s)))[0]

    h = np.stack(fd(lambda x: plain.predict(x, s), p, 0.01), -1)[0]  # (m, 2)
    js = np.stack(fd(lambda x: plain.predict(p, x), s, 0.01), -1)[0]  # (m, 2N)
    g = np.concatenate([h, js], axis=-1)  # d h / d [p, s]
    q_inv = np.linalg.inv(plain.noise_cov())
    fim = g.T @ q_inv @ g
    fim[2:, 2:] += np.diag(1.0 / np.repeat(var, 2))  # the prior on s
    x, y, zz = fim[:2, :2], fim[:2, 2:], fim[2:, 2:]
    schur = np.linalg.inv(x - y @ np.linalg.solve(zz, y.T))
    np.testing.assert_allclose(schur, np.linalg.inv(fim)[:2, :2], rtol=1e-9)
    np.testing.assert_allclose(closed, schur, rtol=1e-6)
    # and the position errors cost: the bound is wider than with exact positions
    exact = np.linalg.inv(gaussian_information(plain.jacobian(p, s), plain.noise_cov()))[0]
    assert np.trace(closed) > 1.5 * np.trace(exact)
    assert n == s.shape[1]


def test_bias_bound_is_the_batch_schur_complement_for_a_constant_bias():
    """A bias with tau -> infinity is one nuisance vector b over all steps: the batch Fisher
    information over [p, b] with the priors N(0, P_0) and N(0, sigma_b^2 I), Schur-complemented,
    against sensor_errors.BiasBound's recursion, on a moving geometry."""
    n, steps = 2, 12
    pe = sensor_errors.PositionErrors(np.array([1.0, 2.0]), np.array([5.0, 8.0]), np.array([1e15, 1e15]))
    model = NoisyTdoaModel(np.array([1000.0, 1000.0]), 1e-8, 0.0, C, 1000.0, 0.0, pe.std**2)
    p = np.array([[6000.0, 8000.0]])
    prior = np.diag([4e5, 9e5])
    bb = sensor_errors.BiasBound(prior, pe, 1.0, 1)
    big = np.zeros((2 + 2 * n, 2 + 2 * n))
    big[:2, :2] = np.linalg.inv(prior)
    big[2:, 2:] = np.diag(1.0 / np.repeat(pe.bias_std**2, 2))
    for k in range(steps):
        s = np.array([[[40.0 * k, 0.0], [2000.0 + 30.0 * k, 35.0 * k]]])
        lin = model.linearize(p, s)
        js = sensor_jacobian(lin.aux[0])
        bb.step(lin.jac, js, lin.noise)
        g = np.concatenate([lin.jac[0], -js[0].reshape(n - 1, -1)], axis=-1)
        big += g.T @ np.linalg.solve(lin.noise[0], g)
    schur = big[:2, :2] - big[:2, 2:] @ np.linalg.solve(big[2:, 2:], big[2:, :2])
    np.testing.assert_allclose(bb.information()[0], schur, rtol=1e-6)


def test_gnss_errors_are_stationary_and_per_run():
    pe = sensor_errors.PositionErrors(np.array([3.0, 0.0]), np.array([0.0, 4.0]), np.array([np.inf, 20.0]))
    e = sensor_errors.draw_offsets(5, np.arange(400), 200, 1.0, pe)  # (M, K, N, 2)
    np.testing.assert_allclose(e[:, :, 0].std(), 3.0, rtol=0.02)
    np.testing.assert_allclose(e[:, :, 1].std(), 4.0, rtol=0.05)
    lag = np.mean(e[:, 10:, 1] * e[:, 9:-1, 1]) / np.mean(e[:, :, 1] ** 2)
    assert abs(lag - np.exp(-1.0 / 20.0)) < 0.02  # the bias's correlation from step to step
    np.testing.assert_array_equal(sensor_errors.draw_offsets(5, np.array([17]), 200, 1.0, pe)[0], e[17])


# ------------------------------------------------------------------ scenario and closed loop


def with_keys(measurement=None, uav=None, estimator=None, duration=30.0):
    sc = load_scenario("default").with_overrides(duration=duration)
    over = {}
    if measurement:
        over["measurement"] = measurement
    if uav:
        over["uav"] = [{**u.model_dump(), **uav} for u in sc.uav]
    if estimator:
        over["estimator"] = estimator
    return sc.with_overrides(**over)


@pytest.mark.parametrize(
    "bad, key",
    [
        ({"measurement": {"reference_range": -5.0}}, "reference_range"),
        ({"measurement": {"reference_range": 1000.0, "path_loss_exponent": -1.0}}, "path_loss_exponent"),
        ({"uav": {"position_bias_std": 3.0}}, "position_bias_tau"),
        ({"uav": {"position_std": -1.0}}, "position_std"),
    ],
)
def test_bad_keys_are_one_line_errors_naming_the_key(bad, key):
    with pytest.raises(ScenarioError) as exc:
        with_keys(**bad)
    assert key in str(exc.value) and "\n" not in str(exc.value)


def test_reference_range_alone_changes_nothing_and_defaults_to_1_km():
    assert type(problem_from_scenario(with_keys({"reference_range": 5000.0})).world.model) is TdoaModel
    model = problem_from_scenario(with_keys({"path_loss_exponent": 2.0})).world.model
    assert isinstance(model, NoisyTdoaModel) and model.reference_range == 1000.0


def test_absent_keys_leave_the_problem_and_the_resolved_scenario_as_they_were():
    sc = load_scenario("default")
    pr = problem_from_scenario(sc)
    assert type(pr.world.model) is TdoaModel and pr.world.position_errors is None and pr.estimation.model is None
    d = sc.to_dict()
    assert "reference_range" not in d["measurement"] and "position_std" not in d["uav"][0]
    assert "model_range_noise" not in d["estimator"] and validate_scenario(d) == sc
    sc2 = with_keys({"reference_range": 5000.0, "path_loss_exponent": 2.0}, {"position_std": 3.0})
    assert validate_scenario(sc2.to_dict()) == sc2 and sc2.to_dict()["uav"][1]["position_std"] == 3.0


def test_what_the_filter_is_told():
    ranged = {"reference_range": 5000.0, "path_loss_exponent": 2.0}
    pr = problem_from_scenario(
        with_keys(ranged, {"position_std": 3.0, "position_bias_std": 4.0, "position_bias_tau": 60.0})
    )
    assert isinstance(pr.world.model, NoisyTdoaModel) and not np.any(pr.world.model.position_var)
    told = pr.estimation.model
    assert isinstance(told, NoisyTdoaModel) and told.path_loss_exponent == 2.0
    np.testing.assert_array_equal(told.position_var, [25.0, 25.0])
    off = problem_from_scenario(
        with_keys(ranged, {"position_std": 3.0}, {"model_range_noise": False, "model_position_errors": False})
    )
    assert type(off.estimation.model) is TdoaModel  # sigma_toa everywhere, exact positions


def test_truth_noise_scales_with_the_true_ranges_and_the_bound_adds_the_full_information():
    """The loop's TOA errors are sigma_toa (r / r_ref)^(n/2) x the run's standard normals, at the
    true positions; its bound the sum of gaussian_information along them."""
    pr = problem_from_scenario(with_keys({"reference_range": 3000.0, "path_loss_exponent": 3.0}, duration=10.0))
    res = simulate(pr, "gradient", "D", [0, 1])
    tr, w = res.kept_trajectories(), pr.world
    assert w.truth is not None
    normals = standard_normals(pr, np.array([0, 1]))
    info = np.linalg.inv(pr.estimation.prior_cov)[None].repeat(2, 0)
    truth = np.broadcast_to(w.truth, (2, 2))
    for k in range(1, 11):
        s = tr.positions[:, k]
        r = np.sqrt(np.sum((truth[:, None] - s) ** 2, -1) + (w.model.altitudes - w.model.emitter_altitude) ** 2)
        errors = 1e-8 * (r / 3000.0) ** 1.5 * normals[:, k - 1]
        np.testing.assert_allclose(tr.z[:, k], (r[:, :1] - r[:, 1:]) + C * (errors[:, :1] - errors[:, 1:]), rtol=1e-12)
        lin = w.model.linearize(truth, s)
        info = info + gaussian_information(lin.jac, lin.noise, w.model.noise_jacobian(lin))
    np.testing.assert_allclose(tr.bound[:, -1], np.sqrt(np.trace(np.linalg.inv(info), axis1=-2, axis2=-1)), rtol=1e-10)


def test_gnss_errors_move_the_measurement_not_the_reported_track_and_enter_the_bound():
    pr = problem_from_scenario(with_keys(uav={"position_std": 20.0}, duration=10.0))
    res = simulate(pr, "gradient", "D", [0, 1, 2])
    tr, w = res.kept_trajectories(), pr.world
    told = pr.estimation.model
    assert w.truth is not None and w.position_errors is not None and told is not None
    e = sensor_errors.draw_offsets(pr.seed, np.arange(3), 10, 1.0, w.position_errors)
    normals = standard_normals(pr, np.arange(3))
    truth = np.broadcast_to(w.truth, (3, 2))
    info = np.linalg.inv(pr.estimation.prior_cov)[None].repeat(3, 0)
    for k in range(1, 11):
        s_true = tr.positions[:, k] - e[:, k - 1]
        z_ref = w.model.measure(truth, s_true, 1e-8 * normals[:, k - 1])[0]
        np.testing.assert_allclose(tr.z[:, k], z_ref, rtol=1e-12)
        lin = told.linearize(truth, s_true)  # R + J_s (20 m)^2 J_s^T at the truth
        info = info + gaussian_information(lin.jac, lin.noise, told.noise_jacobian(lin))
    np.testing.assert_allclose(tr.bound[:, -1], np.sqrt(np.trace(np.linalg.inv(info), axis1=-2, axis2=-1)), rtol=1e-9)
    exact = simulate(problem_from_scenario(with_keys(duration=10.0)), "gradient", "D", [0, 1, 2]).kept_trajectories()
    assert np.all(tr.bound[:, -1] > exact.bound[:, -1])


@pytest.mark.parametrize("method", ["ekf", "iekf", "ukf", "pf", "gsf"])
def test_every_estimator_runs_with_geometry_dependent_noise(method):
    sc = with_keys(
        {"reference_range": 5000.0, "path_loss_exponent": 2.0}, {"position_std": 5.0}, {"method": method}, duration=20.0
    )
    tr = simulate(problem_from_scenario(sc), "gradient", "D", [0, 1]).kept_trajectories()
    assert np.all(np.isfinite(tr.est)) and np.all(np.isfinite(tr.bound))


def test_ekf_uses_r_at_the_estimate():
    from foxhunt import estimators

    p_prior, p_hat, s, model = scene(n=3, exponent=2.0)
    z = model.predict(p_hat, s) + 3.0
    upd = estimators.ekf_update(p_hat, p_prior, z, s, model)
    h, r = model.jacobian(p_hat, s), model.noise_cov(p_hat, s)
    np.testing.assert_allclose(upd.innovation_cov, h @ p_prior @ np.swapaxes(h, -1, -2) + r, rtol=1e-12)


@pytest.mark.parametrize("planner", ["gradient", "search", "horizon", "mission"])
def test_planners_see_the_noise_model(planner):
    ref = simulate(problem_from_scenario(with_keys(duration=20.0)), planner, "D", [0]).kept_trajectories()
    got = simulate(
        problem_from_scenario(with_keys({"reference_range": 5000.0, "path_loss_exponent": 4.0}, duration=20.0)),
        planner,
        "D",
        [0],
    ).kept_trajectories()
    assert np.all(np.isfinite(got.est)) and np.max(np.abs(got.positions - ref.positions)) > 1.0


def test_the_compiled_loop_leaves_the_new_keys_to_numpy():
    from foxhunt.sim import fastloop

    plain = problem_from_scenario(with_keys())
    assert fastloop.supports(plain, "gradient", "D", False) == (plain.estimation.method == "ekf")
    for sc in (
        with_keys({"reference_range": 5000.0, "path_loss_exponent": 2.0}, estimator={"method": "ekf"}),
        with_keys(uav={"position_std": 3.0}, estimator={"method": "ekf", "model_position_errors": False}),
    ):
        assert not fastloop.supports(problem_from_scenario(sc), "gradient", "D", False)


def test_with_the_snr_falling_with_range_the_planner_comes_closer():
    def mean_distance(sc):
        tr = simulate(problem_from_scenario(sc), "gradient", "D", [0, 1]).kept_trajectories()
        return np.mean(np.linalg.norm(tr.positions[:, 1:] - sc.emitter.position, axis=-1))

    flat = mean_distance(with_keys(duration=150.0))
    steep = mean_distance(with_keys({"reference_range": 8000.0, "path_loss_exponent": 4.0}, duration=150.0))
    assert steep < 0.9 * flat


def test_the_particle_filter_weighs_each_particle_with_its_own_r():
    from foxhunt.estimators import particle

    _, p, s, model = scene(m=2, n=3, exponent=4.0)
    x = p[:, None, :] + np.random.default_rng(1).normal(scale=2000.0, size=(2, 5, 2))
    z = model.predict(p, s) + 2.0
    ll = particle._log_likelihood(x, z, s, model, None)
    for m in range(2):
        for j in range(5):
            r = model.noise_cov(x[m, j][None], s[m][None])[0]
            d = z[m] - model.predict(x[m, j][None], s[m][None])[0]
            assert ll[m, j] == pytest.approx(-0.5 * (d @ np.linalg.solve(r, d) + np.linalg.slogdet(r)[1]), rel=1e-12)


@pytest.mark.parametrize("process_noise", [0.0, 3.0])
@pytest.mark.parametrize("terms", [(0.0, None), (1.0, (0.3, 50.0))])
def test_mission_objective_gradient_with_geometry_dependent_noise(process_noise, terms):
    """mission_objective (mission, clairvoyant) through the noise's dR/ds, against central differences."""
    import dataclasses

    from foxhunt.planning import mission
    from foxhunt.sim import plan_context

    pb = problem_from_scenario(
        with_keys({"reference_range": 5000.0, "path_loss_exponent": 4.0}, {"position_std": 30.0})
    )
    w, m, steps = pb.world, 2, 10
    rng = np.random.default_rng(4)
    ctx = dataclasses.replace(
        plan_context(pb, "D", np.broadcast_to(w.headings0, (m, 2))), process_cov=process_noise * np.eye(2)
    )
    assert isinstance(ctx.model, NoisyTdoaModel)
    x = rng.uniform(-1, 1, (m, steps, 2))
    s0, psi0 = np.broadcast_to(w.positions0, (m, 2, 2)).copy(), np.broadcast_to(w.headings0, (m, 2)).copy()
    cov0 = np.broadcast_to(pb.estimation.prior_cov, (m, 2, 2)) * 0.01
    assert w.truth is not None
    points, weights = w.truth + rng.normal(0.0, 800.0, (m, 3, 2)), np.array([0.5, 0.3, 0.2])
    center = np.broadcast_to(pb.estimation.prior_mean, (m, 2)).copy()

    def value(v):
        return mission.mission_objective(v, s0, psi0, cov0, points, weights, center, ctx, *terms)[0]

    g = mission.mission_objective(x, s0, psi0, cov0, points, weights, center, ctx, *terms)[1]
    num = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[idx] += 1e-6
        xm[idx] -= 1e-6
        num[idx] = (value(xp)[idx[0]] - value(xm)[idx[0]]) / 2e-6
    assert np.max(np.abs(g - num)) <= 1e-4 * np.max(np.abs(num)) + 1e-7


def test_horizon_objective_gradient_with_geometry_dependent_noise():
    from foxhunt.planning import planners
    from foxhunt.sim import plan_context

    pb = problem_from_scenario(
        with_keys({"reference_range": 5000.0, "path_loss_exponent": 4.0}, {"position_std": 30.0})
    )
    w, m = pb.world, 3
    rng = np.random.default_rng(5)
    ctx = plan_context(pb, "A", np.broadcast_to(w.headings0, (m, 2)))
    assert w.truth is not None
    st = planners.PlanState(
        1,
        w.truth + rng.normal(0.0, 500.0, (m, 2)),
        np.broadcast_to(pb.estimation.prior_cov, (m, 2, 2)) * 0.05,
        np.broadcast_to(w.positions0, (m, 2, 2)).copy(),
        np.broadcast_to(w.headings0, (m, 2)).copy(),
    )
    x = rng.uniform(-0.9, 0.9, (m, 6, 2))
    g = planners.horizon_objective(x, st, ctx)[1]
    num = np.zeros_like(x)
    for ell, i in np.ndindex(*x.shape[1:]):
        xp, xm = x.copy(), x.copy()
        xp[:, ell, i] += 1e-4
        xm[:, ell, i] -= 1e-4
        num[:, ell, i] = (
            planners.horizon_objective(xp, st, ctx)[0] - planners.horizon_objective(xm, st, ctx)[0]
        ) / 2e-4
    np.testing.assert_allclose(g, num, rtol=1e-5, atol=1e-6 * np.abs(g).max())


def test_modelled_errors_keep_the_filter_consistent_and_unmodelled_ones_do_not():
    """gsf on 200 runs with n = 3 and 10 m of white GNSS error: modelled, RMSE within 10 % of the
    bound and ANEES (per dimension) within [0.8, 1.25] on average from step 50 (its Monte Carlo
    spread ~0.07 per step); told the positions are exact, the covariance is overconfident (> 3)."""
    from foxhunt.sim import montecarlo

    def table(**est):
        sc = with_keys(
            {"reference_range": 8000.0, "path_loss_exponent": 3.0}, {"position_std": 10.0}, est, duration=150.0
        )
        return montecarlo(problem_from_scenario(sc), [("gradient", "D")], 200)[0].sums.table(1.0)

    good, blind = table(), table(model_position_errors=False)
    assert abs(good["rmse"][-1] / good["bound"][-1] - 1.0) < 0.1
    assert 0.8 < np.mean(good["anees"][50:]) < 1.25
    assert np.mean(blind["anees"][50:]) > 3.0
