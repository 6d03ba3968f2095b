"""The [estimator] and outlier keys of the scenario file, the CLI's outputs for them (SPEC 6)."""

from __future__ import annotations

import contextlib
import io as stdio
import json

import numpy as np
import pytest

from _models import tdoa_model
from foxhunt import estimators, scenario, sim
from foxhunt.apps import cli
from foxhunt.models import tdoa
from foxhunt.scenario_to_problem import problem_from_scenario

BASE = scenario.load_scenario("default").model_dump()
TEXT = (scenario.resources.files("foxhunt") / "scenarios/default.toml").read_text(encoding="utf-8")


def invoke(argv):
    out, err = stdio.StringIO(), stdio.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code: int | str | None
        try:
            code = cli.main(argv)
        except SystemExit as exc:  # argparse's usage errors
            code = exc.code
    return code, out.getvalue(), err.getvalue()


BAD = [
    ("estimator", "method", '"kalman"'),
    ("estimator", "method", "1"),
    ("estimator", "gate", "1.0"),
    ("estimator", "gate", "0.0"),
    ("estimator", "gate", '"high"'),
    ("estimator", "gate_patience", "-1"),
    ("estimator", "iterations", "0"),
    ("estimator", "iterations", "2.5"),
    ("estimator", "tolerance", "0.0"),
    ("estimator", "line_search", '"yes"'),
    ("estimator", "alpha", "0.0"),
    ("estimator", "alpha", "1.5"),
    ("estimator", "beta", "-1.0"),
    ("estimator", "kappa", "-2.0"),
    ("estimator", "particles", "5"),
    ("estimator", "particles", "1000.0"),
    ("estimator", "ess_threshold", "0.0"),
    ("estimator", "ess_threshold", "1.5"),
    ("estimator", "particle_count", "100"),
    ("measurement", "outlier_fraction", "1.5"),
    ("measurement", "outlier_fraction", "-0.1"),
    ("measurement", "outlier_fraction", "nan"),
    ("measurement", "outlier_delay", "-1e-6"),
]


@pytest.mark.parametrize("section, key, value", BAD, ids=[f"{s}.{k}={v}" for s, k, v in BAD])
def test_bad_estimator_and_outlier_keys_are_one_line_errors_naming_the_key(tmp_path, section, key, value):
    if section == "estimator":
        text = TEXT + f"\n[estimator]\n{key} = {value}\n"
    else:
        text = TEXT.replace("sigma_toa = 1e-8", f"sigma_toa = 1e-8\n{key} = {value}")
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(scenario.ScenarioError) as exc:
        scenario.load_scenario(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}: {section}.{key}:") and "\n" not in msg, msg
    # and the command line says so with exit code 2, no traceback
    code, _, err = invoke(["run", str(path), "--out", str(tmp_path / "o")])
    assert code == 2 and err.startswith("foxhunt: error:") and f"{section}.{key}" in err and "Traceback" not in err


def test_good_estimator_keys_reach_the_problem(tmp_path):
    text = TEXT + (
        '\n[estimator]\nmethod = "ukf"\ngate = 0.99\ngate_patience = 3\niterations = 4\ntolerance = 0.01\n'
        "alpha = 0.5\nbeta = 1.0\nkappa = 0.0\nparticles = 64\ness_threshold = 0.3\n"
    )
    text = text.replace("sigma_toa = 1e-8", "sigma_toa = 1e-8\noutlier_fraction = 0.1\noutlier_delay = 1e-6")
    path = tmp_path / "good.toml"
    path.write_text(text, encoding="utf-8")
    pr = problem_from_scenario(scenario.load_scenario(path))
    assert pr.estimation.method == "ukf" and pr.estimation.gate == 0.99 and pr.estimation.gate_patience == 3
    assert pr.estimation.params == estimators.UkfParams(alpha=0.5, beta=1.0, kappa=0.0)  # the chosen one's keys
    sc = scenario.load_scenario(path)  # every estimator's keys are kept, for the one chosen later
    for method, want in (
        ("iekf", estimators.IekfParams(iterations=4, tolerance=0.01)),
        ("pf", estimators.PfParams(particles=64, ess_threshold=0.3)),
        ("ekf", estimators.NoParams()),
    ):
        assert sc.with_overrides(estimator={"method": method}).estimator.params() == want
    assert pr.world.outlier_fraction == 0.1 and pr.world.outlier_delay == 1e-6
    d = scenario.load_scenario("default").to_dict()
    assert d["estimator"]["method"] == estimators.DEFAULT_ESTIMATOR == "gsf" and d["estimator"]["gate"] is None
    assert d["measurement"]["outlier_fraction"] == 0.0


def test_gate_restarts_a_locked_out_run_from_the_prior():
    prior_mean, prior_cov = np.array([5000.0, 5000.0]), 1e4 * np.eye(2)
    ekf = estimators.get_estimator("ekf")
    params = estimators.NoParams()
    s = np.array([[[0.0, 0.0], [2000.0, 0.0]]] * 2)
    z_uav = np.array([1000.0, 1000.0])
    r = 2 * 9.0 * np.eye(1)
    gate = estimators.Gate.make(0.999, 2, prior_mean, prior_cov, 2)
    state = ekf.init(prior_mean, 4.0 * np.eye(2), np.arange(2), 0, params)  # sure of itself
    z_ok = tdoa.predict(state.mean, s, z_uav)
    z = z_ok + np.array([[0.0], [500.0]])  # run 1 disagrees by 500 m, again and again
    state, _, _, rej, res, _, _ = gate.update(ekf, state, z, s, tdoa_model(z_uav, 0.0, r), params)
    assert list(rej) == [False, True] and not res.any()
    state, _, _, rej, res, _, _ = gate.update(ekf, state, z, s, tdoa_model(z_uav, 0.0, r), params)
    assert list(rej) == [False, False] and list(res) == [False, True]
    # run 1 restarted from the prior and took in z ungated
    want = estimators.ekf_update(prior_mean[None], prior_cov[None], z[1:], s[1:], tdoa_model(z_uav, 0.0, r))
    np.testing.assert_allclose(state.mean[1], want.mean[0], rtol=1e-12)
    np.testing.assert_allclose(state.cov[1], want.cov[0], rtol=1e-12)
    assert list(gate.streak) == [0, 0]


@pytest.mark.slow
def test_run_and_montecarlo_report_rejections(tmp_path):
    text = TEXT.replace("duration = 300.0", "duration = 60.0") + '\n[estimator]\nmethod = "ukf"\ngate = 0.999\n'
    text = text.replace("sigma_toa = 1e-8", "sigma_toa = 1e-8\noutlier_fraction = 0.1\noutlier_delay = 1.0007e-6")
    path = tmp_path / "s.toml"
    path.write_text(text, encoding="utf-8")
    code, _, err = invoke(["run", str(path), "--out", str(tmp_path / "r"), "--run-index", "2"])
    assert code == 0, err
    summary = json.loads((tmp_path / "r" / "summary.json").read_text(encoding="utf-8"))
    tr = sim.simulate(problem_from_scenario(scenario.load_scenario(path)), "gradient", "D", [2]).kept_trajectories()
    assert summary["rejected_steps"] == int(tr.rejected.sum()) > 0 and summary["estimator"] == "ukf"
    lines = (tmp_path / "r" / "trajectory.csv").read_text(encoding="utf-8").splitlines()
    flags = [line.rsplit(",", 1)[1] for line in lines[1:]]
    assert [("rejected" in f) for f in flags] == list(tr.rejected[0])
    code, _, err = invoke(["montecarlo", str(path), "--runs", "4", "--no-progress", "--out", str(tmp_path / "m")])
    assert code == 0, err
    s = json.loads((tmp_path / "m" / "summary.json").read_text(encoding="utf-8"))["configs"][0]
    res = sim.simulate(problem_from_scenario(scenario.load_scenario(path)), "gradient", "D", range(4))
    assert s["rejected_run_steps"] == int(res.sums.rejected.sum()) > 0
    rows = (tmp_path / "m" / "gradient-D" / "metrics.csv").read_text(encoding="utf-8").splitlines()
    assert rows[0].split(",")[-1] == "rejected"
    np.testing.assert_allclose(
        [float(r.split(",")[-1]) for r in rows[1:]], res.kept_trajectories().rejected.mean(axis=0)
    )


def test_estimator_option_overrides_the_scenario(tmp_path):
    code, _, err = invoke(["run", "default", "--estimator", "iekf", "--out", str(tmp_path / "r")])
    assert code == 0, err
    summary = json.loads((tmp_path / "r" / "summary.json").read_text(encoding="utf-8"))
    assert summary["estimator"] == "iekf" and summary["scenario"]["estimator"]["method"] == "iekf"
    pr = problem_from_scenario(scenario.load_scenario("default").with_overrides(estimator={"method": "iekf"}))
    tr = sim.simulate(pr, "gradient", "D", [0]).kept_trajectories()
    assert summary["final_error"] == float(np.linalg.norm(tr.est[0, -1] - pr.world.truth))
    code, _, err = invoke(["montecarlo", "default", "--runs", "2", "--estimator", "kalman"])
    assert code == 2 and "--estimator" in err and "Traceback" not in err
