"""Receiver clock offsets (sim.sensor_errors, models.noisy_tdoa.CalibratedTdoaModel).

Against independent computations: the drawn offsets' statistics, TOAs built by hand for the
calibrated measurement, finite differences of the model's own noise_cov and of the criteria for
R_cal's derivatives, the batch Fisher information over [p, d_1..d_K] (its Schur complement) for
the joint bound, and the closed loop's consistency with and without the calibration.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from _numdiff import fd
from foxhunt.models.noisy_tdoa import CalibratedTdoaModel, NoisyTdoaModel
from foxhunt.models.tdoa import SPEED_OF_LIGHT as C
from foxhunt.models.tdoa import noise_covariance, slant_ranges
from foxhunt.planning import criteria
from foxhunt.scenario import OMITTED_AT_DEFAULT, ScenarioError, load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import montecarlo, simulate
from foxhunt.sim.sensor_errors import ClockBound, ClockErrors, calibrated_information, draw_clock_offsets

P_REF = np.array([-2500.0, 1500.0])


def calibrated(n=3, exponent=2.0, sigma_ref=2e-8):
    return CalibratedTdoaModel(
        np.linspace(600.0, 1500.0, n), 3e-8, 40.0, C, 5000.0, exponent, 0.0, P_REF, 120.0, sigma_ref
    )


def scene(seed=3, m=5, n=3):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(m, 2, 2))
    p_prior = a @ np.swapaxes(a, -1, -2) * 2e5 + 5e4 * np.eye(2)
    return p_prior, rng.uniform(4000.0, 8000.0, (m, 2)), rng.uniform(-3000.0, 3000.0, (m, n, 2))


# ------------------------------------------------------------------ the truth's offsets


def test_offsets_are_constant_with_the_stationary_std():
    b = draw_clock_offsets(7, np.arange(4000), 30, 1.0, 3, ClockErrors(1e-8, 0.0))  # (M, K, N)
    assert b.shape == (4000, 30, 3)
    np.testing.assert_array_equal(b, np.broadcast_to(b[:, :1], b.shape))  # constant over the steps
    # 12000 draws: the sample std is within 3.5 / sqrt(2 x 12000) = 2.3 % of sigma (failure rate 5e-4)
    assert abs(np.std(b[:, 0]) / 1e-8 - 1.0) < 0.023
    assert abs(np.mean(b[:, 0])) < 3.5e-8 / np.sqrt(12000)
    assert abs(np.corrcoef(b[:, 0, 0], b[:, 0, 1])[0, 1]) < 3.5 / np.sqrt(4000)  # independent receivers


def test_drift_is_a_random_walk_of_the_given_std():
    dt, sd = 2.0, 1e-10
    b = draw_clock_offsets(7, np.arange(3000), 40, dt, 2, ClockErrors(1e-8, sd))
    inc = np.diff(b, axis=1)  # (M, K-1, N): sd sqrt(dt) xi
    assert abs(np.std(inc) / (sd * np.sqrt(dt)) - 1.0) < 3.5 / np.sqrt(2 * inc.size)
    # white increments: lag-1 correlation 0; independent of the first step's offset
    assert abs(np.corrcoef(inc[:, :-1].ravel(), inc[:, 1:].ravel())[0, 1]) < 3.5 / np.sqrt(inc[:, 1:].size)
    assert abs(np.corrcoef(b[:, 0, 0], inc[:, 5, 0])[0, 1]) < 3.5 / np.sqrt(3000)
    assert abs(np.std(b[:, 0]) / np.hypot(1e-8, sd * np.sqrt(dt)) - 1.0) < 3.5 / np.sqrt(2 * 6000)
    # the walk's variance grows as k dt sd^2 over the first step's
    var = np.var(b[:, -1] - b[:, 0])
    assert abs(var / (39 * dt * sd**2) - 1.0) < 0.1


def test_offsets_are_reproducible_per_run_and_independent_of_the_batch():
    ce = ClockErrors(1e-8, 1e-10)
    all_ = draw_clock_offsets(5, np.arange(10), 12, 1.0, 3, ce)
    np.testing.assert_array_equal(draw_clock_offsets(5, np.array([7, 3]), 12, 1.0, 3, ce), all_[[7, 3]])
    np.testing.assert_array_equal(draw_clock_offsets(5, np.array([3]), 12, 1.0, 3, ce)[0], all_[3])
    assert not np.allclose(draw_clock_offsets(6, np.array([3]), 12, 1.0, 3, ce)[0], all_[3])  # the seed matters


# ------------------------------------------------------------------ the calibrated measurement


def test_calibrated_error_is_exactly_the_difference_of_the_toa_noises():
    """TOAs built by hand: t^i = t_0 + r^i / c + b^i + n^i for the emitter, the same b^i for the reference."""
    model = calibrated(n=3)
    rng = np.random.default_rng(0)
    p, s = np.array([[5200.0, 7100.0]]), rng.uniform(-3000.0, 3000.0, (1, 3, 2))
    b = np.array([[3e-8, -5e-8, 8e-8]])  # s: 9 m to 24 m of range
    n, n_ref = 1e-8 * rng.normal(size=(1, 3)), 1e-8 * rng.normal(size=(1, 3))
    r = slant_ranges(p, s, model.altitudes, model.emitter_altitude)
    r_ref = slant_ranges(P_REF, s, model.altitudes, model.reference_altitude)
    toa, toa_ref = 4.0 + r / C + b + n, 9.0 + r_ref / C + b + n_ref
    z, z_ref = C * (toa[:, :1] - toa[:, 1:]), C * (toa_ref[:, :1] - toa_ref[:, 1:])
    err = model.calibrate(z, z_ref, s) - model.predict(p, s)
    want = C * (n[:, :1] - n[:, 1:]) - C * (n_ref[:, :1] - n_ref[:, 1:])
    np.testing.assert_allclose(err, want, atol=1e-6)  # 1e-6 m: the rounding of TOAs of 4 and 9 s
    assert np.max(np.abs(z - model.predict(p, s) - C * (n[:, :1] - n[:, 1:]))) > 5.0  # the raw z carries the offsets


def test_r_cal_is_the_emitters_plus_the_references_covariance():
    _, p, s = scene(m=4)
    model = calibrated()
    plain = NoisyTdoaModel(model.altitudes, model.sigma_toa, model.emitter_altitude, C, 5000.0, 2.0)
    r_ref = slant_ranges(P_REF, s, model.altitudes, 120.0)
    v_ref = (C * 2e-8) ** 2 * (r_ref / 5000.0) ** 2  # the reference's TOA variances, its own ranges
    want = plain.noise_cov(p, s) + v_ref[:, :1, None] + v_ref[:, 1:, None] * np.eye(2)
    np.testing.assert_allclose(model.noise_cov(p, s), want, rtol=1e-12)
    np.testing.assert_allclose(model.linearize(p, s).noise, want, rtol=1e-12)
    np.testing.assert_array_equal(model.linearize(p, s).jac, plain.linearize(p, s).jac)


def test_r_cal_derivative_in_p_matches_finite_differences():
    _, p, s = scene(m=4)
    model = calibrated(exponent=3.0)
    got = model.noise_jacobian(model.linearize(p, s))
    for k, col in enumerate(fd(lambda x: model.noise_cov(x, s), p, 0.01)):
        np.testing.assert_allclose(got[:, k], col, rtol=1e-6, atol=1e-9 * np.max(np.abs(col)))


@pytest.mark.parametrize("name", ["D", "A", "E"])
@pytest.mark.parametrize("n", [2, 3])
def test_criterion_gradient_includes_the_references_dr_ds(name, n):
    """The planners' gradient with R_cal (position_vjp with g_noise) against central differences of the
    criterion; the reference's term is needed (the gradient without it is off)."""
    p_prior, p_hat, s = scene(n=n)
    model = calibrated(n=n, exponent=4.0, sigma_ref=6e-8)
    _, grad = criteria.criterion_gradient(name, p_prior, p_hat, s, model)
    num = np.stack(fd(lambda x: criteria.criterion_value(name, p_prior, p_hat, x, model), s, 0.05), axis=-1).reshape(
        grad.shape
    )
    scale = np.max(np.abs(grad), axis=(-2, -1), keepdims=True)
    assert np.max(np.abs(grad - num) / scale) < 1e-6
    lin = model.linearize(p_hat, s)
    post = criteria.predicted_posterior(p_prior, p_hat, s, model)
    w = criteria.sandwich2(post, criteria.get_criterion(name)(post)[1])
    si = np.linalg.solve(lin.noise, lin.jac @ w)
    g_noise = np.linalg.solve(
        lin.noise, np.swapaxes(np.linalg.solve(lin.noise, lin.jac @ w @ np.swapaxes(lin.jac, -1, -2)), -1, -2)
    )
    without = NoisyTdoaModel.position_vjp(model, type(lin)(lin.h, lin.jac, lin.noise, lin.aux[:3]), -2.0 * si, g_noise)
    assert np.max(np.abs(without - num) / scale) > 1e-3


def test_impossible_allows_the_references_noise_and_catches_a_fault():
    model = calibrated(n=2, exponent=0.0)
    s = np.array([[[0.0, 0.0], [2000.0, 0.0]]])
    base = np.hypot(2000.0, 900.0)  # 3-D distance of the two UAVs
    assert not model.impossible(np.array([[base + 4.0 * np.sqrt(2) * C * np.hypot(3e-8, 2e-8)]]), s)[0]
    assert model.impossible(np.array([[base + 300.0]]), s)[0]


# ------------------------------------------------------------------ the joint bound


def batch_information(p0, h, r, r_ref, sigma0, q, k):
    """The Fisher information of K steps of z_l = H dp + d_l + v, z_ref,l = d_l + v_ref over
    [p, d_1..d_K] with the random-walk prior d_1 ~ N(0, Sigma_0 + Q), d_l - d_{l-1} ~ N(0, Q),
    built as one matrix, and its Schur complement on p. Constant offsets (Q = 0) are one d over
    [p, d]: J_pp = P_0^-1 + K H^T R^-1 H, J_pd = K H^T R^-1, J_dd = Sigma_0^-1 + K (R^-1 + R_ref^-1)."""
    if not np.any(q):
        ri = np.linalg.inv(r)
        j_dd = np.linalg.inv(sigma0) + k * (ri + (0.0 if r_ref is None else np.linalg.inv(r_ref)))
        j_pd = k * h.T @ ri
        return np.linalg.inv(p0) + k * h.T @ ri @ h - j_pd @ np.linalg.solve(j_dd, j_pd.T)
    m = h.shape[0]
    dim = 2 + k * m
    prior_cov = np.zeros((dim, dim))
    prior_cov[:2, :2] = p0
    for a in range(k):
        for b in range(k):
            prior_cov[2 + a * m : 2 + (a + 1) * m, 2 + b * m : 2 + (b + 1) * m] = sigma0 + (min(a, b) + 1) * q
    j = np.linalg.inv(prior_cov)
    for a in range(k):
        e = np.zeros((m, dim))
        e[:, 2 + a * m : 2 + (a + 1) * m] = np.eye(m)
        rows = e.copy()
        rows[:, :2] = h
        j += rows.T @ np.linalg.solve(r, rows)
        if r_ref is not None:
            j += e.T @ np.linalg.solve(r_ref, e)
    return j[:2, :2] - j[:2, 2:] @ np.linalg.solve(j[2:, 2:], j[2:, :2])


@pytest.mark.parametrize("drift", [0.0, 3e-10])
@pytest.mark.parametrize("with_reference", [True, False])
def test_joint_bound_is_the_batch_schur_complement(drift, with_reference):
    """A static geometry (N = 3, H and R fixed): ClockBound's recursion against the batch information."""
    model = calibrated(n=3, exponent=0.0)
    p, s = np.array([[5200.0, 7100.0]]), np.array([[[0.0, 0.0], [2500.0, -400.0], [-800.0, 1900.0]]])
    lin = model.linearize(p, s)
    r = NoisyTdoaModel(model.altitudes, 3e-8, 40.0, C).noise_cov(p, s)[0]
    r_ref = lin.noise[0] - r
    p0, k, ce = np.diag([4e6, 1e6]), 25, ClockErrors(2e-8, drift)
    bound = ClockBound(p0, ce, 1.5, C, 3, 1)
    for _ in range(k):
        bound.step(lin.jac, r, r_ref if with_reference else None)
    sigma0 = noise_covariance(3, 2e-8, C)
    q = noise_covariance(3, drift * np.sqrt(1.5), C)
    want = batch_information(p0, lin.jac[0], r, r_ref if with_reference else None, sigma0, q, k)
    np.testing.assert_allclose(bound.information()[0], want, rtol=1e-7)
    # the differential calibration gives information away; without offsets the joint bound is the plain one's
    diff = np.linalg.inv(p0) + k * lin.jac[0].T @ np.linalg.solve(lin.noise[0], lin.jac[0])
    plain = np.linalg.inv(p0) + k * lin.jac[0].T @ np.linalg.solve(r, lin.jac[0])
    got = bound.information()[0]
    if with_reference:
        assert np.linalg.eigvalsh(got - diff)[0] > -1e-12 * np.max(np.abs(diff))  # J_joint >= J_diff
        assert np.trace(np.linalg.inv(got)) < np.trace(np.linalg.inv(diff))
    assert np.linalg.eigvalsh(plain - got)[0] > -1e-12 * np.max(np.abs(plain))  # the offsets cost information


# ------------------------------------------------------------------ scenarios and the closed loop


def with_clocks(std=1e-8, drift=0.0, reference=True, modelled=True, **over):
    sc = load_scenario("default")
    o = {
        "measurement": {"clock_offset_std": std, "clock_drift_std": drift},
        "estimator": {"model_clock_offsets": modelled},
        **over,
    }
    if reference:
        o["reference"] = {"position": [3000.0, 2000.0]}
    return sc.with_overrides(**o)


def test_absent_keys_leave_the_problem_and_the_resolved_scenario_as_before():
    sc = load_scenario("default")
    pr = problem_from_scenario(sc)
    assert pr.world.clock_errors is None and pr.world.reference is None and pr.estimation.model is None
    d = sc.to_dict()
    assert "reference" not in d and not set(d["measurement"]) & {"clock_offset_std", "clock_drift_std"}
    assert "model_clock_offsets" not in d["estimator"]
    assert {"clock_offset_std", "clock_drift_std"} <= set(OMITTED_AT_DEFAULT["measurement"])
    # a scenario with the keys round-trips through its resolved dump
    sc2 = with_clocks(3e-9, 1e-11)
    assert sc2.with_overrides() == sc2 and sc2.to_dict()["reference"]["position"] == [3000.0, 2000.0]


@pytest.mark.parametrize(
    ("over", "key"),
    [
        ({"measurement": {"clock_offset_std": -1e-9}}, "measurement.clock_offset_std"),
        ({"measurement": {"clock_drift_std": 1.0}}, "measurement.clock_drift_std"),
        ({"reference": {"position": [1.0]}}, "reference.position"),
        ({"reference": {"position": [1.0, 2.0], "sigma_toa": 0.0}}, "reference.sigma_toa"),
        ({"reference": {"position": [1.0, 2.0], "height": 3.0}}, "reference.height"),
        ({"estimator": {"model_clock_offsets": 1}}, "estimator.model_clock_offsets"),
    ],
)
def test_bad_values_name_the_key(over, key):
    with pytest.raises(ScenarioError) as exc:
        load_scenario("default").with_overrides(**over)
    msg = str(exc.value)
    assert "\n" not in msg and f": {key}: " in msg


@pytest.mark.parametrize("key", ["clock_offset_std", "clock_drift_std"])
def test_offsets_without_a_reference_are_refused_when_modelled(key):
    sc = load_scenario("default")
    with pytest.raises(ScenarioError, match=rf"measurement\.{key}: .*add a \[reference\].*model_clock_offsets = false"):
        sc.with_overrides(measurement={key: 1e-9})
    sc.with_overrides(measurement={key: 1e-9}, estimator={"model_clock_offsets": False})  # allowed: told it is biased


def test_a_reference_with_position_errors_is_refused():
    sc = load_scenario("default")
    uav = [{**u.model_dump(), "position_std": 2.0} for u in sc.uav]
    with pytest.raises(ScenarioError, match=r": reference: not supported together with \[\[uav\]\] position errors"):
        sc.with_overrides(reference={"position": [0.0, 0.0]}, uav=uav)


def test_the_calibration_cancels_the_offsets_in_the_closed_loop():
    """With the calibration the estimates do not depend on the offsets (up to rounding): 30 ns of
    offsets and none give the same runs; the joint bound differs (it sees the offsets)."""
    runs = np.arange(6)
    a = simulate(problem_from_scenario(with_clocks(3e-8, 1e-10)), "gradient", "D", runs)
    b = simulate(problem_from_scenario(with_clocks(0.0, 0.0)), "gradient", "D", runs)
    np.testing.assert_allclose(a.kept_trajectories().est, b.kept_trajectories().est, atol=1e-5)
    assert (
        np.max(np.abs(a.kept_trajectories().z[:, 1:] - b.kept_trajectories().z[:, 1:])) > 1.0
    )  # the raw z (recorded) carry them
    assert np.all(a.kept_trajectories().bound[:, -1] > b.kept_trajectories().bound[:, -1])


def test_the_loops_bound_is_the_joint_recursion_and_below_the_differential_bound():
    sc = with_clocks(1e-8)
    pr = problem_from_scenario(sc)
    res = simulate(pr, "gradient", "D", np.arange(4))
    tr, model = res.kept_trajectories(), pr.estimation.model_of(pr.world)
    w = pr.world
    assert w.truth is not None and w.clock_errors is not None and w.reference is not None
    truth = np.broadcast_to(w.truth, (4, 2))
    joint = ClockBound(pr.estimation.prior_cov, w.clock_errors, pr.dt, C, 2, 4)
    ref_model = w.reference.model
    for k in range(1, pr.steps + 1):
        s = tr.positions[:, k]
        lin = w.model.linearize(truth, s)
        lin_ref = ref_model.linearize(np.broadcast_to(w.reference.position, (4, 2)), s)
        joint.step(lin.jac, lin.noise, lin_ref.noise)
    np.testing.assert_allclose(
        tr.bound[:, -1], np.sqrt(np.trace(np.linalg.inv(joint.information()), axis1=1, axis2=2)), rtol=1e-9
    )
    diff = calibrated_information(model, truth, tr.positions[:, 1:], pr.estimation.prior_cov)
    diff_bound = np.sqrt(np.trace(np.linalg.inv(diff), axis1=-2, axis2=-1))
    assert np.all(tr.bound[:, 1:] <= diff_bound[:, 1:] * (1 + 1e-9))
    assert np.all(tr.bound[:, -1] < 0.95 * diff_bound[:, -1])  # the constant offsets: pinned over the steps


RUNS = 200


def test_gsf_with_the_calibration_is_consistent_and_without_it_is_not():
    """gsf on the default scenario with 10 ns offsets, 200 runs (seed 0): with the calibration the final
    ANEES is within [0.75, 1.3] (the chi2(400)/400 95 % interval is [0.87, 1.14]; the margin is the
    filter's own, as without offsets) and the final RMSE within 15 % of the differential bound;
    without it the offsets (10 ns is 3 m of range per receiver) bias every run: ANEES > 10 and the
    RMSE more than 3 times the joint bound."""
    cal = montecarlo(problem_from_scenario(with_clocks(1e-8)), [("gradient", "D")], RUNS, keep_trajectories=True)[0]
    pr = problem_from_scenario(with_clocks(1e-8))
    tab = cal.sums.table(pr.dt)
    assert 0.75 < tab["anees"][-1] < 1.3
    assert pr.world.truth is not None
    truth = np.broadcast_to(pr.world.truth, (RUNS, 2))
    diff = calibrated_information(
        pr.estimation.model_of(pr.world), truth, cal.kept_trajectories().positions[:, 1:], pr.estimation.prior_cov
    )
    diff_bound = np.sqrt(np.mean(np.trace(np.linalg.inv(diff[:, -1]), axis1=-2, axis2=-1)))
    assert abs(tab["rmse"][-1] / diff_bound - 1.0) < 0.15
    raw = montecarlo(problem_from_scenario(with_clocks(1e-8, modelled=False)), [("gradient", "D")], RUNS)[0]
    tab_raw = raw.sums.table(pr.dt)
    assert tab_raw["anees"][-1] > 10.0
    assert tab_raw["rmse"][-1] > 3.0 * tab_raw["bound"][-1]


# ------------------------------------------------------------------ foxhunt plan's engine


def test_plan_engine_calibrates_with_the_reference_toas():
    """`foxhunt plan` (PlanEngine) with a calibrating scenario: TOAs built by hand along a simulated
    run's positions; offsets added to both emitters' TOAs leave the answers as they were (to
    rounding), and an observation without reference_toa is refused naming the field."""
    from foxhunt.flight.plan_engine import Observation, PlanEngine, handle_line

    sc = with_clocks(1e-8).with_overrides(duration=20.0)
    pr = problem_from_scenario(sc)
    tr = simulate(pr, "gradient", "D", np.arange(1)).kept_trajectories()
    alt, rng = pr.world.fleet.altitude, np.random.default_rng(4)
    b = np.array([2e-8, -4e-8])  # 6 m and 12 m of range
    truth, ref = pr.world.truth, pr.world.reference
    assert truth is not None and ref is not None

    def answers(offsets):
        eng, out = PlanEngine(pr, "gradient", "D", None), []
        for k in range(1, pr.steps + 1):
            s = tr.positions[0, k]
            r = slant_ranges(truth, s, alt, pr.world.emitter_altitude)
            r_ref = slant_ranges(ref.position, s, alt, ref.model.emitter_altitude)
            n, n_ref = 1e-8 * rng.normal(size=2), 1e-8 * rng.normal(size=2)
            obs = Observation(
                s, tr.headings[0, k], alt, toa=r / C + n + offsets, reference_toa=r_ref / C + n_ref + offsets
            )
            out.append(eng.step(obs).estimate)
        return np.array(out)

    rng = np.random.default_rng(4)
    a = answers(0.0)
    rng = np.random.default_rng(4)
    np.testing.assert_allclose(answers(b), a, atol=1e-6)
    assert np.all(np.isfinite(a)) and np.linalg.norm(a[-1] - truth) < 500.0
    eng = PlanEngine(pr, "gradient", "D", None)
    line = '{"uavs": [{"id": 1, "x": 0, "y": 0, "heading": 90}, {"id": 2, "x": 2000, "y": 0, "heading": 90}], "toa": [1e-5, 2e-5]}'
    assert json.loads(handle_line(eng, line, 1))["error"].startswith("line 1: reference_toa: needed with toa")
    ok = json.loads(handle_line(eng, line[:-1] + ', "reference_toa": [3e-5, 1e-5]}', 2))
    assert "error" not in ok and ok["measured"]


def test_a_sweep_can_set_the_absent_reference_table():
    """`foxhunt sweep`'s override of reference.position on a scenario without [reference] (its dump has None)."""
    from foxhunt.apps.sweep import apply_override, axis_label
    from foxhunt.scenario import validate_scenario

    sc = load_scenario("default")
    data = apply_override(sc.model_dump(), "reference.position", [1000.0, -2000.0])
    data = apply_override(data, "measurement.clock_offset_std", 1e-8)
    got = validate_scenario(data)
    assert got.reference is not None and got.reference.position == [1000.0, -2000.0]
    assert axis_label("measurement.clock_offset_std") == "measurement.clock_offset_std [s]"


def test_fly_refuses_a_calibrating_scenario(tmp_path):
    """`foxhunt fly`'s --toa source carries no reference TOAs: a calibrating scenario is a usage error
    (one line, exit 2, --out left alone), not a flight whose every step fails."""
    import contextlib
    import io

    from _mavsim import scenario_text
    from foxhunt.apps import cli

    geo = tmp_path / "geo.toml"
    geo.write_text(scenario_text() + "\n[reference]\nposition = [1000.0, -2000.0]\n")
    out, err = tmp_path / "out", io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = cli.main(
            ["fly", str(geo), "--mavlink", "udpin:127.0.0.1:1", "udpin:127.0.0.1:2", "--toa", "-", "--out", str(out)]
        )
    msg = err.getvalue().strip()
    assert code == 2 and len(msg.splitlines()) == 1 and "[reference]" in msg and "model_clock_offsets = false" in msg
    assert not out.exists()


@pytest.mark.parametrize("exponent", [None, 2.0])
def test_plans_fit_check_takes_the_filters_r(exponent):
    """plan's fit check with R as the filter has it: a calibrated z carries the reference's noise too,
    and with a path loss each UAV's own; TOAs drawn by hand from that model along a run's positions
    (300 steps, dof 298: chi2 / dof has std 0.08) give chi2 / dof within [0.75, 1.25] (R without the
    reference's part: about 2; with sigma_toa at every range on the n = 2 scenario: far off)."""
    from foxhunt.flight.plan_engine import Observation, PlanEngine

    over = (
        {}
        if exponent is None
        else {"measurement": {"clock_offset_std": 1e-8, "path_loss_exponent": exponent, "reference_range": 5000.0}}
    )
    sc = with_clocks(1e-8, **over)
    pr = problem_from_scenario(sc)
    tr = simulate(pr, "gradient", "D", np.arange(1)).kept_trajectories()
    alt, rng = pr.world.fleet.altitude, np.random.default_rng(11)
    truth, reference = pr.world.truth, pr.world.reference
    assert truth is not None and reference is not None
    model, ref = pr.world.model, reference.model
    eng = PlanEngine(pr, "gradient", "D", None)
    offsets = np.array([3e-8, -1e-8])
    for k in range(1, pr.steps + 1):
        s = tr.positions[0, k]
        r = slant_ranges(truth, s, alt, pr.world.emitter_altitude)
        r_ref = slant_ranges(reference.position, s, alt, ref.emitter_altitude)
        sig = model.error_std(truth, s) if isinstance(model, NoisyTdoaModel) else model.sigma_toa
        sig_ref = ref.error_std(reference.position, s) if isinstance(ref, NoisyTdoaModel) else ref.sigma_toa
        obs = Observation(
            s,
            tr.headings[0, k],
            alt,
            toa=r / C + sig * rng.normal(size=2) + offsets,
            reference_toa=r_ref / C + sig_ref * rng.normal(size=2) + offsets,
        )
        cmd = eng.step(obs)
    assert cmd.fit is not None
    assert cmd.fit.dof == pr.steps - 2
    assert 0.75 <= float(cmd.fit.chi2) / cmd.fit.dof <= 1.25


def test_an_observations_reference_toa_is_checked_as_its_toa():
    """Observation's reference_toa: the same checks as toa, by name (an all-NaN one raised IndexError)."""
    from foxhunt.flight.plan_engine import Observation

    s, psi, alt, toa = np.zeros((2, 2)), np.zeros(2), np.full(2, 1000.0), np.array([1e-5, 2e-5])
    for bad, needle in (
        ([np.nan, np.nan], "need TOAs from at least two UAVs"),
        ([1e-5], "must have shape (2,)"),
        ([np.inf, 1e-5], "must be finite or NaN"),
        ([1e-5, 2.0], "differs from toa[0]"),
    ):
        with pytest.raises(ValueError, match=r"^reference_toa" + ("" if "[" in needle else ": ")):
            Observation(s, psi, alt, toa=toa, reference_toa=np.array(bad))
        with pytest.raises(ValueError, match=re.escape(needle)):
            Observation(s, psi, alt, toa=toa, reference_toa=np.array(bad))
    assert Observation(s, psi, alt, toa=toa, reference_toa=toa + 1e-7).reference_toa is not None
