"""The numba closed loop (foxhunt.fastloop, backend="numba") against the numpy path.

Metric sums over the same runs must agree to 1e-9 relative (the per-run numbers
differ only by the rounding of libm against numpy's sin/cos/atan2, and the
order of the sums over runs). Skipped only when numba is not installed; the
`test` extra installs it.
"""

from __future__ import annotations

import numpy as np
import pytest

from foxhunt import scenario, sim
from foxhunt.planning import motion
from foxhunt.sim import fastloop

pytest.importorskip("numba")

BASE = scenario.load_scenario("default").model_dump()


def problem(duration=60.0, **top):
    return sim.Problem.from_scenario(scenario.validate_scenario({**BASE, "duration": duration, **top}))


def assert_same_sums(a, b, rtol=1e-9):
    assert a.runs == b.runs and a.infeasible == b.infeasible
    for name in ("sq_error", "bound_tr", "nees", "sqrt_trace_p"):
        x, y = getattr(a, name), getattr(b, name)
        np.testing.assert_allclose(x, y, rtol=rtol, atol=0, err_msg=name)


CASES = {
    "default": {},
    # process noise, an emitter above ground, another prior covariance
    "q_and_altitude": dict(estimator={"method": "ekf", "process_noise": 4.0},
                           emitter={"position": [6000.0, 8000.0], "altitude": 150.0},
                           prior={"mean": [4000.0, 6000.0], "covariance": [[4e6, 1e6], [1e6, 9e6]]}),
    # every kind of constraint present but never binding: the check code runs, no hand-back
    "all_constraints_loose": dict(constraints={"standoff": 500.0, "min_separation": 100.0, "max_separation": 1e5,
                                               "no_fly": [{"center": [-9000.0, 0.0], "radius": 100.0}],
                                               "area": [[-1e5, -1e5], [1e5, 1e5]]}),
}


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("criterion", ["D", "A", "E"])
def test_numba_sums_equal_numpy(case, criterion):
    pr = problem(**CASES[case])
    runs = np.arange(3, 15)
    got = sim.simulate(pr, "gradient", criterion, runs, keep_trajectories=False, backend="numba")
    want = sim.simulate(pr, "gradient", criterion, runs, keep_trajectories=False)
    assert_same_sums(got.sums, want.sums)
    _, failed = fastloop.closed_loop(pr, criterion, sim.standard_normals(pr, runs), motion.FEASIBILITY_TOL)
    assert not failed.any()  # all of it ran compiled


@pytest.mark.parametrize("constraints", [
    {"standoff": 1000.0, "min_separation": 1900.0, "max_separation": 2100.0},
    {"standoff": 1000.0, "no_fly": [{"center": [1000.0, 1500.0], "radius": 600.0}],
     "area": [[-3000.0, -1000.0], [12000.0, 12000.0]]},
])
def test_runs_handed_back_to_numpy_give_the_same_sums(constraints):
    pr = problem(duration=120.0, constraints=constraints)
    runs = np.arange(10)
    _, failed = fastloop.closed_loop(pr, "D", sim.standard_normals(pr, runs), motion.FEASIBILITY_TOL)
    assert failed.any()  # the search was needed, so those runs went to numpy
    got = sim.simulate(pr, "gradient", "D", runs, keep_trajectories=False, backend="numba")
    want = sim.simulate(pr, "gradient", "D", runs, keep_trajectories=False)
    assert_same_sums(got.sums, want.sums)


def test_per_run_values_do_not_depend_on_the_thread_count_or_the_batch():
    import numba

    pr = problem(duration=20.0)
    runs = np.arange(fastloop.PARALLEL_FROM + 10)  # the parallel kernel
    z = sim.standard_normals(pr, runs)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one, _ = fastloop.closed_loop(pr, "D", z, motion.FEASIBILITY_TOL)
    finally:
        numba.set_num_threads(before)
    many, _ = fastloop.closed_loop(pr, "D", z, motion.FEASIBILITY_TOL)
    assert np.array_equal(one, many)
    alone, _ = fastloop.closed_loop(pr, "D", z[[17]], motion.FEASIBILITY_TOL)  # the serial kernel
    assert np.array_equal(alone[..., 0], many[..., 17])  # run 17 alone = run 17 in the batch


def test_sums_from_values_equal_add():
    pr = problem(duration=20.0)
    tr = sim.simulate(pr, "gradient", "D", range(7)).trajectories
    from foxhunt.sim import metrics

    truth = np.broadcast_to(pr.world.truth, (7, 2))
    info = np.linalg.inv(tr.cov[:, 0])  # any SPD stand-in for J
    want = metrics.MetricSums.zeros(pr.steps, runs=7)
    values = np.empty((4, pr.steps + 1, 7))
    for k in range(pr.steps + 1):
        want.add(k, tr.est[:, k], tr.cov[:, k], truth, info)
        values[:, k] = [metrics.squared_error(tr.est[:, k], truth), metrics.bound_trace(info),
                        metrics.nees(tr.est[:, k], tr.cov[:, k], truth), np.sqrt(np.trace(tr.cov[:, k], axis1=1, axis2=2))]
    got = metrics.MetricSums.from_values(values)
    assert got.runs == want.runs
    for name in ("sq_error", "bound_tr", "nees", "sqrt_trace_p"):
        assert np.array_equal(getattr(got, name), getattr(want, name)), name


def test_unsupported_configurations_run_on_numpy():
    pr = problem(duration=20.0)
    for planner, criterion, keep in (("orbit", "D", False), ("gradient", "D", True)):
        got = sim.simulate(pr, planner, criterion, [0, 1], keep_trajectories=keep, backend="numba")
        want = sim.simulate(pr, planner, criterion, [0, 1], keep_trajectories=keep)
        assert np.array_equal(got.sums.sq_error, want.sums.sq_error)
    for estimator in ({"method": "ukf"}, {"method": "ekf", "gate": 0.999}):  # not the plain EKF
        pr_e = problem(duration=20.0, estimator=estimator)
        got = sim.simulate(pr_e, "gradient", "D", [0, 1], keep_trajectories=False, backend="numba")
        want = sim.simulate(pr_e, "gradient", "D", [0, 1], keep_trajectories=False)
        assert np.array_equal(got.sums.sq_error, want.sums.sq_error) and np.isfinite(got.plan_seconds)
    with pytest.raises(ValueError, match="backend"):
        sim.simulate(pr, "gradient", "D", [0], backend="cuda")


@pytest.mark.slow
def test_cli_backend_numba_metrics_match_numpy(tmp_path, capsys, monkeypatch):
    import csv

    from foxhunt.apps.cli import main

    for backend in ("numpy", "numba"):
        assert main(["montecarlo", "default", "--runs", "6", "--out", str(tmp_path / backend),
                     "--backend", backend, "--no-progress"]) == 0
    capsys.readouterr()
    rows = {b: list(csv.DictReader(open(tmp_path / b / "gradient-D" / "metrics.csv"))) for b in ("numpy", "numba")}
    for col in ("rmse", "bound", "anees", "mean_sqrt_trace_p"):
        a = np.array([float(r[col]) for r in rows["numpy"]])
        b = np.array([float(r[col]) for r in rows["numba"]])
        np.testing.assert_allclose(b, a, rtol=1e-9, err_msg=col)
    # without numba: one line, exit code 2
    monkeypatch.setattr(fastloop, "available", lambda: False)
    assert main(["montecarlo", "default", "--runs", "2", "--out", str(tmp_path / "x"), "--backend", "numba"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "foxhunt[fast]" in err


def test_slices_of_runs_give_the_same_sums(monkeypatch):
    pr = problem(duration=30.0)
    runs = np.arange(23)
    whole = sim.simulate(pr, "gradient", "D", runs, keep_trajectories=False, backend="numba")
    monkeypatch.setattr(sim.loop, "NUMBA_SLICE", 5)
    sliced = sim.simulate(pr, "gradient", "D", runs, keep_trajectories=False, backend="numba")
    assert_same_sums(sliced.sums, whole.sums, rtol=0)  # exact sums: the same bits


def test_compiled_binning_gives_the_exact_sums_of_from_values():
    from foxhunt.sim import metrics

    pr = problem(duration=20.0)
    real, _ = fastloop.closed_loop(pr, "D", sim.standard_normals(pr, np.arange(40)), motion.FEASIBILITY_TOL)
    rng = np.random.default_rng(3)
    wide = rng.standard_normal((4, 5, 300)) * 10.0 ** rng.uniform(-300, 300, (4, 5, 300))  # signs, exponents
    wide[0, 0, :7] = 0.0
    wide[1, 2, :3] = 5e-324  # subnormal
    for values in (real, wide):
        want = metrics.MetricSums.from_values(values)
        got = metrics.MetricSums.zeros(values.shape[1] - 1, runs=values.shape[-1])
        fastloop.add_values_to(got, values)
        assert got.exact.exact == want.exact.exact  # the same integers
    zero = metrics.MetricSums.zeros(2, runs=3)
    assert fastloop.add_values_to(zero, np.zeros((4, 3, 3)))
    assert zero.exact.exact == metrics.MetricSums.zeros(2).exact.exact
    bad = real.copy()
    bad[2, 3, 5] = np.inf  # left to ExactSums.add
    untouched = metrics.MetricSums.zeros(real.shape[1] - 1)
    assert not fastloop.add_values_to(untouched, bad)
    assert untouched.exact.exact == metrics.MetricSums.zeros(real.shape[1] - 1).exact.exact
