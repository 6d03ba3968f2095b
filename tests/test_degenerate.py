"""Degenerate numerics never stop a run: a UAV exactly at the emitter, and an
update that comes out not finite, which is flagged `degenerate` and skipped."""

from __future__ import annotations

import json

import numpy as np

from _flight import invoke, read_rows
from foxhunt import estimators
from foxhunt.estimators import kalman
from foxhunt.models import TdoaModel
from foxhunt.models import tdoa as tdoa_fns
from foxhunt.scenario_to_problem import problem_from_scenario

THROUGH = """
name = "through"
duration = 300.0
dt = 1.0
[emitter]
position = [8000.0, 0.0]
[prior]
mean = [5000.0, 5000.0]
std = 3000.0
[measurement]
sigma_toa = 1e-8
[[uav]]
position = [0.0, 0.0]
heading = 0.0
[[uav]]
position = [2000.0, 1000.0]
heading = 90.0
[planner]
method = "straight"
"""


def test_unit_vectors_of_a_uav_at_the_point_are_zero_and_the_rest_unchanged():
    s = np.array([[[8000.0, 0.0], [2000.0, 1000.0]]])
    p = np.array([[8000.0, 0.0]])
    u, r = tdoa_fns.unit_vectors(p, s, np.zeros(2))
    assert r[0, 0] == 0.0 and np.all(u[0, 0] == 0.0)
    d = p[0] - s[0, 1]
    np.testing.assert_array_equal(u[0, 1], d / np.sqrt(d @ d))
    model = TdoaModel(np.zeros(2), 1e-8)
    lin = model.linearize(p, s)
    assert np.all(np.isfinite(model.position_vjp(lin, np.ones((1, 1, 2)))))


def test_a_uav_flying_through_the_emitter_at_its_altitude_completes(tmp_path):
    """Row 200 puts UAV 1 exactly on the emitter (heading 0: y stays 0.0): the slant range is 0."""
    path = tmp_path / "through.toml"
    path.write_text(THROUGH, encoding="utf-8")
    for planner in ("straight", "gradient", "search", "horizon", "toward"):
        out = tmp_path / planner
        code, _, err = invoke(["run", str(path), "--planner", planner, "--out", str(out)])
        assert code == 0, err
        rows = read_rows(out / "trajectory.csv")
        for key in ("est_x", "est_y", "cov_xx", "cov_yy", "bound", "uav1_x"):
            assert all(np.isfinite(float(r[key])) for r in rows), (planner, key)
        summary = json.loads((out / "summary.json").read_text())
        assert np.isfinite(summary["final_error"]) and summary["degenerate_steps"] >= 0
    rows = read_rows(tmp_path / "straight" / "trajectory.csv")
    assert float(rows[200]["uav1_x"]) == 8000.0 and float(rows[200]["uav1_y"]) == 0.0


def test_a_non_finite_update_is_flagged_degenerate_and_skipped(tmp_path, monkeypatch):
    """An update that overflows in some runs at some steps (a stand-in for a singular S): those
    run-steps keep their predicted state, are flagged `degenerate` and counted; the others are
    the EKF's to the bit."""
    real = kalman.ekf_update
    calls = []

    def sometimes_nan(mean, cov, z, s, model):
        upd = real(mean, cov, z, s, model)
        calls.append(1)
        if len(calls) % 7 == 3:  # every 7th step, run 0 only
            bad = upd.mean.copy()
            bad[0] = np.nan
            return upd._replace(mean=bad)
        return upd

    monkeypatch.setattr(kalman, "ekf_update", sometimes_nan)
    code, _, err = invoke(["run", "default", "--estimator", "ekf", "--out", str(tmp_path / "o")])
    assert code == 0, err
    rows = read_rows(tmp_path / "o" / "trajectory.csv")
    flagged = [int(r["k"]) for r in rows if "degenerate" in r["flags"].split()]
    assert flagged == [k for k in range(1, 301) if k % 7 == 3]
    for k in flagged:  # the predicted state: the mean is unchanged by the skipped update
        assert rows[k]["est_x"] == rows[k - 1]["est_x"] and rows[k]["est_y"] == rows[k - 1]["est_y"]
    assert all(np.isfinite(float(r["est_x"])) for r in rows)
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["degenerate_steps"] == len(flagged)


def test_gated_update_separates_degenerate_from_rejected():
    ekf = estimators.get_estimator("ekf")
    model = TdoaModel(np.array([1000.0, 1000.0]), 1e-8)
    state = ekf.init(np.array([5000.0, 5000.0]), 1e4 * np.eye(2), np.arange(3), 0, estimators.NoParams())
    s = np.array([[[0.0, 0.0], [2000.0, 0.0]]] * 3)
    # fine, an outlier, not finite (NaN: an infinite z is physically impossible, test_impossible.py)
    z = model.predict(state.mean, s) + np.array([[3.0], [500.0], [np.nan]])
    res = estimators.gated_update(ekf, state, z, s, model, estimators.NoParams(), estimators.gate_threshold(0.999, 1))
    assert list(res.rejected) == [False, True, False] and list(res.degenerate) == [False, False, True]
    np.testing.assert_array_equal(res.state.mean[1:], state.mean[1:])
    assert not np.array_equal(res.state.mean[0], state.mean[0])


def test_a_collapsed_particle_cloud_is_flagged_and_never_claims_to_know_the_emitter(monkeypatch):
    """1 s outliers (3e8 m of range) leave one particle of a PF's cloud: its covariance is singular.
    Such an update is degenerate: the run keeps its predicted cloud, so no run ends sure of a wrong
    place: the final errors are 1.8-1.9 sqrt(trace P) here, and must stay under 3. (Regularizing
    the singular factor instead, with eps = 1e-12 trace, ended run 0 5.3 km off with a spread of
    1e-10 m.) Such outliers are physically impossible and never reach a filter
    (test_impossible.py); here that check is off, to reach the collapse."""
    from foxhunt.scenario import load_scenario
    from foxhunt.sim import simulate

    monkeypatch.setattr(TdoaModel, "impossible", lambda self, z, s: np.zeros(z.shape[:-1], dtype=bool))

    sc = load_scenario("default").with_overrides(
        duration=30.0,
        estimator={"method": "pf", "particles": 300},
        measurement={"sigma_toa": 1e-8, "outlier_delay": 1.0, "outlier_fraction": 0.1},
    )
    pr = problem_from_scenario(sc)
    tr = simulate(pr, "gradient", "D", [0, 1]).kept_trajectories()
    assert tr.degenerate.any() and np.all(np.isfinite(tr.est)) and np.all(np.isfinite(tr.cov))
    error = np.linalg.norm(tr.est - pr.world.truth, axis=-1)
    spread = np.sqrt(tr.cov[..., 0, 0] + tr.cov[..., 1, 1])
    assert np.all(error[:, -1] < 3.0 * spread[:, -1]), (error[:, -1], spread[:, -1])
