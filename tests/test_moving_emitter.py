"""A moving emitter ([emitter] motion = "constant_velocity"): the transition's closed forms, the truth's
motion, the posterior Cramér-Rao bound, the estimators over [x, y, vx, vy], trajectory.csv's columns and
the refusals."""

from __future__ import annotations

import contextlib
import csv
import io as stdio
import json
from importlib import resources

import numpy as np
import pytest

from foxhunt import scenario, sim
from foxhunt.apps import cli
from foxhunt.linalg import posterior_covariance
from foxhunt.models import ConstantVelocity
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import metrics

BASE = scenario.load_scenario("default")
MOVING = {"motion": "constant_velocity", "velocity": [10.0, 0.0], "acceleration_std": 0.1}


def moving(duration: float = 300.0, estimator: str = "gsf", **emitter) -> scenario.Scenario:
    return BASE.with_overrides(
        duration=duration, emitter={**MOVING, **emitter}, prior={"velocity_std": 10.0}, estimator={"method": estimator}
    )


def test_constant_velocity_closed_forms():
    cv = ConstantVelocity(0.3, diffusion=2.0)
    dt = 2.0
    f = cv.matrix(dt)
    np.testing.assert_array_equal(f, [[1, 0, 2, 0], [0, 1, 0, 2], [0, 0, 1, 0], [0, 0, 0, 1]])
    q = 0.09 * np.block([[dt**4 / 4 * np.eye(2), dt**3 / 2 * np.eye(2)], [dt**3 / 2 * np.eye(2), dt**2 * np.eye(2)]])
    q[:2, :2] += 2.0 * dt * np.eye(2)
    np.testing.assert_allclose(cv.covar(dt), q, rtol=1e-15)
    x = np.array([[1.0, 2.0, 3.0, -4.0]])
    np.testing.assert_array_equal(cv.function(x, dt), x @ f.T)
    assert x[0, 0] == 1.0  # not changed in place


def test_the_truth_moves_at_its_velocity_and_its_accelerations_have_their_std():
    pr = problem_from_scenario(moving(duration=20.0, acceleration_std=0.0))
    tr = sim.simulate(pr, "gradient", "D", [0, 1]).kept_trajectories()
    t = pr.times
    want = np.array(BASE.emitter.position) + np.outer(t, [10.0, 0.0])
    np.testing.assert_allclose(tr.truth, np.broadcast_to(want, tr.truth.shape), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(tr.true_velocity, np.broadcast_to([10.0, 0.0], tr.true_velocity.shape))
    pr = problem_from_scenario(moving(duration=200.0, acceleration_std=0.5))
    tr = sim.simulate(pr, "straight", "D", range(20)).kept_trajectories()
    dv = np.diff(tr.true_velocity, axis=1) / (0.5 * pr.dt)  # standard normal draws
    assert abs(dv.std() - 1.0) < 0.03 and abs(dv.mean()) < 0.03  # 8000 draws: 3 sigma is 0.024
    # the position moves by v T + a T^2 / 2 with the step's own acceleration
    a = np.diff(tr.true_velocity, axis=1) / pr.dt
    step = tr.truth[:, :-1] + tr.true_velocity[:, :-1] * pr.dt + a * pr.dt**2 / 2
    np.testing.assert_allclose(tr.truth[:, 1:], step, rtol=0, atol=1e-8)


def test_a_moving_emitter_without_motion_is_the_static_one():
    """Zero velocity, velocity_std 0 and acceleration_std 0: the static results (to rounding)."""
    short = BASE.with_overrides(duration=60.0)
    for est in ("gsf", "ekf"):
        a = sim.simulate(
            problem_from_scenario(short.with_overrides(estimator={"method": est})), "gradient", "D", range(3)
        )
        b = sim.simulate(
            problem_from_scenario(
                short.with_overrides(estimator={"method": est}, emitter={"motion": "constant_velocity"})
            ),
            "gradient",
            "D",
            range(3),
        )
        ta, tb = a.kept_trajectories(), b.kept_trajectories()
        np.testing.assert_allclose(tb.est, ta.est, rtol=0, atol=1e-6)
        np.testing.assert_allclose(tb.bound, ta.bound, rtol=1e-8)
        np.testing.assert_allclose(tb.positions, ta.positions, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(tb.est_velocity, 0.0)


def test_the_bound_is_the_information_recursion_at_the_true_path():
    """The position part of B_k = ((F B_{k-1} F^T + Q)^-1 + H^T R^-1 H)^-1, H at the true positions,
    computed here in the information form (the loop uses the Kalman form)."""
    sc = moving(duration=40.0)
    pr = problem_from_scenario(sc)
    tr = sim.simulate(pr, "gradient", "D", [0, 3]).kept_trajectories()
    cv = ConstantVelocity(0.1)
    f, q = cv.matrix(pr.dt), cv.covar(pr.dt)
    model = pr.world.model
    for run in range(2):
        b = pr.estimation.prior_cov.copy()
        for k in range(1, pr.steps + 1):
            lin = model.linearize(tr.truth[run, k][None], tr.positions[run, k][None])
            h = np.concatenate([lin.jac[0], np.zeros((lin.jac.shape[1], 2))], axis=1)
            r = np.broadcast_to(lin.noise, lin.jac.shape[:1] + (h.shape[0], h.shape[0]))[0]
            b = np.linalg.inv(np.linalg.inv(f @ b @ f.T + q) + h.T @ np.linalg.solve(r, h))
            assert tr.bound[run, k] == pytest.approx(np.sqrt(np.trace(b[:2, :2])), rel=1e-7)
    # and the Kalman form is the same for a singular prior (a known velocity)
    p = np.diag([4.0, 9.0, 0.0, 0.0])[None]
    h = np.array([[[0.6, 0.8, 0.0, 0.0]]])
    info = np.linalg.inv(np.linalg.inv(p[0, :2, :2]) + h[0, :, :2].T @ h[0, :, :2] / 2.0)
    np.testing.assert_allclose(posterior_covariance(p, h, np.array([[[2.0]]]))[0, :2, :2], info, rtol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("est", ["gsf"])
def test_the_filters_track_a_moving_emitter_at_its_bound(est):
    """The default scenario with a 10 m/s emitter, acceleration_std 0.1, velocity_std 10, gradient-D, 200 runs:
    RMSE within 1.15x the bound at the end and ANEES inside its 95 % interval on at least 90 % of the steps
    from k = 30, for the default estimator (the EKF, inconsistent on the default wide prior, is not held to it)."""
    sc = moving()
    pr = problem_from_scenario(sc.with_overrides(estimator={"method": est}))
    res = sim.simulate(pr, "gradient", "D", range(200), keep_trajectories=False)
    table = res.sums.table(pr.dt)
    assert table["rmse"][-1] <= 1.15 * table["bound"][-1]
    lo, hi = metrics.anees_interval(200)
    inside = (table["anees"][30:] >= lo) & (table["anees"][30:] <= hi)
    assert inside.mean() >= 0.9


def invoke(argv):
    out, err = stdio.StringIO(), stdio.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, out.getvalue(), err.getvalue()


def moving_file(tmp_path, emitter_keys: str):
    """The default scenario's file cut to 5 s, the emitter moving (emitter_keys added to [emitter])."""
    text = tmp_path / "m.toml"
    base_text = resources.files("foxhunt").joinpath("scenarios/default.toml").read_text(encoding="utf-8")
    text.write_text(
        base_text.replace("duration = 300.0", "duration = 5.0")
        .replace("[prior]", "[prior]\nvelocity_std = 2.0")
        .replace("[emitter]", f'[emitter]\nmotion = "constant_velocity"\n{emitter_keys}'),
        encoding="utf-8",
    )
    return text


def test_run_writes_the_velocity_columns_and_a_static_run_does_not(tmp_path):
    text = moving_file(tmp_path, "velocity = [3.0, -4.0]")
    code, _, err = invoke(["run", str(text), "--out", str(tmp_path / "m")])
    assert code == 0, err
    with open(tmp_path / "m" / "trajectory.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0])[-4:] == ["est_vx", "est_vy", "true_vx", "true_vy"]
    assert [float(r["true_x"]) for r in rows] == pytest.approx([BASE.emitter.position[0] + 3.0 * k for k in range(6)])
    assert float(rows[-1]["true_vy"]) == -4.0
    # the error the run reports is against the truth where it is at the end, not where it started
    summary = json.loads((tmp_path / "m" / "summary.json").read_text())
    last = rows[-1]
    error = np.hypot(float(last["est_x"]) - float(last["true_x"]), float(last["est_y"]) - float(last["true_y"]))
    assert summary["final_error"] == pytest.approx(error, rel=1e-9)
    code, _, err = invoke(["run", "default", "--out", str(tmp_path / "s")])
    assert code == 0, err
    with open(tmp_path / "s" / "trajectory.csv", newline="") as f:
        assert "est_vx" not in next(csv.reader(f))


@pytest.mark.parametrize(
    "emitter, prior, extra, key",
    [
        ({"velocity": [1.0, 0.0]}, {}, {}, "emitter.velocity"),
        ({"acceleration_std": 0.2}, {}, {}, "emitter.acceleration_std"),
        ({}, {"velocity_std": 1.0}, {}, "prior.velocity_std"),
        ({}, {"velocity": [1.0, 1.0]}, {}, "prior.velocity"),
        (MOVING, {"velocity_std": -1.0}, {}, "prior.velocity_std"),
        ({**MOVING, "acceleration_std": -0.1}, {"velocity_std": 1.0}, {}, "emitter.acceleration_std"),
        (MOVING, {}, {"estimator": {"method": "ukf"}}, "prior.velocity_std"),
        (MOVING, {"velocity_std": 1.0, "altitude_std": 100.0}, {}, "prior.altitude_std"),
        ({"motion": "circling"}, {}, {}, "emitter.motion"),
    ],
)
def test_bad_motion_keys_are_one_line_naming_the_key(emitter, prior, extra, key):
    with pytest.raises(scenario.ScenarioError) as ei:
        BASE.with_overrides(emitter=emitter, prior=prior, **extra)
    msg = str(ei.value)
    assert key in msg and len(msg.splitlines()) == 1, msg


def test_the_planners_that_do_not_predict_the_motion_are_refused():
    pr = problem_from_scenario(moving(duration=5.0))
    for name in ("mission", "horizon", "clairvoyant"):
        with pytest.raises(ValueError, match="moving emitter"):
            sim.simulate(pr, name, "D", [0])


def test_the_commands_refuse_what_is_not_built_for_a_moving_emitter_in_one_line(tmp_path):
    text = moving_file(tmp_path, "")
    for argv, key in (
        (["run", str(text), "--planner", "mission"], "planner 'mission'"),
        (["montecarlo", str(text), "--runs", "2", "--planner", "horizon"], "planner 'horizon'"),
        (["montecarlo", str(text), "--runs", "2", "--save-runs"], "--save-runs"),
        (["plan", str(text)], "emitter.motion"),
    ):
        out = tmp_path / "out"
        code, _, err = invoke([*argv, "--out", str(out)] if argv[0] != "plan" else argv)
        assert code == 2 and key in err and len(err.strip().splitlines()) == 1, (argv, err)
        assert not out.exists()
