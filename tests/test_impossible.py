"""Physically impossible measurements: a range difference z_j = r^1 - r^j can never
exceed the 3-D distance of UAVs 1 and j; beyond it by more than 5 sigma_j the measurement is
rejected before any update (flag `impossible`), never moves the estimate, does not count
toward the gate's lock-out, and is counted: in the model, the gate, simulate (and the numba
path), trajectory.csv and the summaries, `foxhunt plan`'s engine and `foxhunt locate`."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from _flight import SimulatedFlight, invoke, read_rows, scenario_text, write_log
from foxhunt import estimators
from foxhunt.flight.plan_engine import Observation, PlanEngine
from foxhunt.models import TdoaModel
from foxhunt.models import tdoa as tdoa_fns
from foxhunt.outputs import files
from foxhunt.scenario import load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import Problem, Trajectories, simulate
from foxhunt.sim.problem import World, outlier_delays

C = tdoa_fns.SPEED_OF_LIGHT
SIGMA = 1e-8
SIGMA_Z = math.sqrt(2.0) * C * SIGMA  # std of each range difference: (c sigma)^2 (1 + 1) on R's diagonal


# ------------------------------------------------------------------ the model's test


def test_the_boundary_is_the_3d_baseline_plus_5_sigma():
    alt = np.array([1000.0, 400.0, 1600.0])
    model = TdoaModel(alt, SIGMA)
    s = np.array([[[0.0, 0.0], [3000.0, 4000.0], [-600.0, 800.0]]])
    base = [math.sqrt(3000.0**2 + 4000.0**2 + 600.0**2), math.sqrt(600.0**2 + 800.0**2 + 600.0**2)]
    limit = np.array(base) + 5.0 * SIGMA_Z  # sigma_j = sqrt(R_jj): c sigma sqrt(2) for every j
    ok = np.array([[0.0, 0.0]])
    for j in range(2):
        for sign in (1.0, -1.0):
            at, above = ok.copy(), ok.copy()
            at[0, j], above[0, j] = sign * limit[j] * (1 - 1e-12), sign * limit[j] * (1 + 1e-12)
            assert not model.impossible(at, s)[0] and model.impossible(above, s)[0], (j, sign)
    # the altitudes count: beyond the horizontal baseline + 5 sigma, within the 3-D one
    flat = np.array([[5000.0 + 5.0 * SIGMA_Z + 1.0, 0.0]])
    assert not model.impossible(flat, s)[0]
    assert TdoaModel(np.full(3, 1000.0), SIGMA).impossible(flat, s)[0]  # no altitude gap: impossible
    # per-run altitudes (M, N), non-finite values, shapes
    runs = TdoaModel(np.array([[1000.0, 1000.0], [1000.0, 4000.0]]), SIGMA)
    s2 = np.array([[[0.0, 0.0], [2000.0, 0.0]]] * 2)
    z = np.array([[2100.0], [2100.0]])  # beyond 2000 m + 21 m, within sqrt(2000^2 + 3000^2)
    assert runs.impossible(z, s2).tolist() == [True, False]
    assert TdoaModel(np.zeros(2), SIGMA).impossible(
        np.array([[np.nan], [np.inf], [-np.inf]]), np.zeros((3, 2, 2))
    ).tolist() == [False, True, True]


def test_a_possible_range_difference_is_never_impossible():
    """|r^1 - r^j| <= baseline for any emitter: measurements from the model with noise within
    5 sigma are never impossible (a line of emitters through both UAVs reaches the bound)."""
    rng = np.random.default_rng(4)
    alt = np.array([1200.0, 300.0, 800.0])
    model = TdoaModel(alt, SIGMA, emitter_altitude=50.0)
    s = rng.uniform(-5000.0, 5000.0, (20000, 3, 2))
    p = rng.uniform(-2e4, 2e4, (20000, 2))
    p[:100] = s[:100, 0] + 1e5 * (s[:100, 0] - s[:100, 1])  # far out on the line through UAVs 1 and 2
    z = model.predict(p, s) + rng.uniform(-4.99, 4.99, (20000, 2)) * SIGMA_Z
    assert not model.impossible(z, s).any()
    # far out on that line |r^1 - r^2| reaches the horizontal baseline (the 3-D one, with the
    # altitudes, bounds it): the test is as tight as the geometry allows
    h = np.abs(model.predict(p[:100], s[:100])[:, 0])
    np.testing.assert_allclose(h, np.linalg.norm(s[:100, 0] - s[:100, 1], axis=-1), rtol=0, atol=1.0)
    assert np.all(h <= tdoa_fns.baselines(s[:100], alt)[:, 0])


# ------------------------------------------------------------------ the gate


def _scene(runs=3):
    ekf = estimators.get_estimator("ekf")
    model = TdoaModel(np.array([1000.0, 1000.0]), SIGMA)
    state = ekf.init(np.array([5000.0, 5000.0]), 1e4 * np.eye(2), np.arange(runs), 0, estimators.NoParams())
    s = np.array([[[0.0, 0.0], [2000.0, 0.0]]] * runs)
    return ekf, model, state, s


@pytest.mark.parametrize("gate", [None, 0.999])
def test_gated_update_takes_an_impossible_run_out_before_the_update(gate):
    ekf, model, state, s = _scene()
    z = model.predict(state.mean, s) + np.array([[3.0], [C * 1.0], [3.0]])  # run 1: a TOA 1 s off
    res = estimators.gated_update(ekf, state, z, s, model, estimators.NoParams(), estimators.gate_threshold(gate, 1))
    assert res.impossible.tolist() == [False, True, False]
    assert not res.rejected.any() and not res.degenerate.any() and not res.restarted.any()
    np.testing.assert_array_equal(res.state.mean[1], state.mean[1])
    np.testing.assert_array_equal(res.state.cov[1], state.cov[1])
    assert np.isnan(res.nis[1]) and np.isnan(res.update.innovation[1]).all()
    # the other runs: the update without the impossible one, to the bit
    keep = np.array([0, 2])
    alone = ekf.update(estimators.take_runs(state, keep), z[keep], s[keep], model, estimators.NoParams())[0]
    np.testing.assert_array_equal(res.state.mean[keep], alone.mean)
    np.testing.assert_array_equal(res.state.cov[keep], alone.cov)
    # every run impossible: the estimator is not called at all
    z_ns = 1e9 * model.predict(state.mean, s)  # TOAs in ns instead of s
    res = estimators.gated_update(ekf, state, z_ns, s, model, estimators.NoParams())
    assert res.impossible.all() and np.array_equal(res.state.mean, state.mean)


def test_a_particle_filters_run_is_not_touched_by_an_impossible_measurement():
    pf = estimators.get_estimator("pf")
    params = estimators.PfParams(particles=200)
    model = TdoaModel(np.array([1000.0, 1000.0]), SIGMA)
    state = pf.init(np.array([5000.0, 5000.0]), 1e6 * np.eye(2), np.arange(2), 0, params)
    s = np.array([[[0.0, 0.0], [2000.0, 0.0]]] * 2)
    z = model.predict(state.mean, s) + np.array([[0.0], [-C * 1.0]])
    before = state.rngs[1].bit_generator.state
    res = estimators.gated_update(pf, state, z, s, model, params)
    assert res.impossible.tolist() == [False, True]
    for a, b in zip(res.state, state):
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a[1], b[1])
    assert state.rngs[1].bit_generator.state == before  # it drew nothing for run 1
    assert state.rngs[0].bit_generator.state != before  # (run 0 did draw)


def test_an_impossible_measurement_does_not_count_toward_the_lock_out():
    ekf, model, state, s = _scene(runs=1)
    params = estimators.NoParams()
    gate = estimators.Gate.make(0.999, 2, np.array([5000.0, 5000.0]), 1e4 * np.eye(2), 1)
    state = ekf.init(np.array([5000.0, 5000.0]), 4.0 * np.eye(2), np.arange(1), 0, params)  # sure of itself
    good = model.predict(state.mean, s)
    steps = [("outlier", good + 500.0), ("impossible", good + C), ("impossible", good - C), ("outlier", good + 500.0)]
    flags = []
    for _, z in steps:
        res = gate.update(ekf, state, z, s, model, params)
        state = res.state
        flags.append((bool(res.rejected[0]), bool(res.impossible[0]), bool(res.restarted[0]), int(gate.streak[0])))
    # rejected (streak 1), two impossible (streak stays 1, no restart), the second outlier restarts (patience 2)
    assert flags == [(True, False, False, 1), (False, True, False, 1), (False, True, False, 1), (False, False, True, 0)]


# ------------------------------------------------------------------ the closed loop


@dataclass(frozen=True)
class FaultyTdoa(TdoaModel):
    """TdoaModel whose measurement of run 0 at step k (the k-th call of measure) is faults[k](z)."""

    faults: dict = field(default_factory=dict, compare=False)
    calls: list = field(default_factory=list, compare=False)

    def measure(self, p, s, errors):
        z, lin = super().measure(p, s, errors)
        self.calls.append(None)
        k = len(self.calls)
        if k in self.faults:
            z = z.copy()
            z[0] = self.faults[k](z[0])
        return z, lin


FAULTS = {
    5: lambda z: z - C * 1.0,  # UAV 2's TOA 1 s late
    9: lambda z: 1e9 * z,
}  # TOAs in ns instead of s: every difference 1e9 times too large


def faulty_problem(duration=30.0, gate=None):
    sc = load_scenario("default").with_overrides(duration=duration)
    if gate is not None:
        sc = sc.with_overrides(estimator={"method": "ekf", "gate": gate, "gate_patience": 2})
    pr = problem_from_scenario(sc)
    w = pr.world
    m = w.model
    model = FaultyTdoa(m.altitudes, m.sigma_toa, m.emitter_altitude, m.c, faults=dict(FAULTS))
    return pr, Problem(World(**{**vars(w), "model": model}), pr.estimation, pr.seed, pr.planner_options)


@pytest.mark.parametrize("gate", [None, 0.999])
def test_a_crafted_impossible_measurement_never_moves_the_estimate_in_simulate(gate):
    clean, faulty = faulty_problem(gate=gate)
    ref = simulate(clean, "gradient", "D", [0, 1])
    got = simulate(faulty, "gradient", "D", [0, 1])
    tr, rt = got.kept_trajectories(), ref.kept_trajectories()
    assert np.flatnonzero(tr.impossible[0]).tolist() == [5, 9] and not tr.impossible[1].any()
    for k in (5, 9):  # Q = 0: the predicted state is the previous one
        np.testing.assert_array_equal(tr.est[0, k], tr.est[0, k - 1])
        np.testing.assert_array_equal(tr.cov[0, k], tr.cov[0, k - 1])
    assert not (tr.rejected | tr.degenerate | tr.restarted)[0, [5, 9]].any()
    # before the first fault, and run 1 throughout, it is the clean run to the bit
    np.testing.assert_array_equal(tr.est[0, :5], rt.est[0, :5])
    np.testing.assert_array_equal(tr.est[1], rt.est[1])
    assert not np.array_equal(tr.est[0, 10:], rt.est[0, 10:])  # two measurements fewer
    assert got.sums.impossible == 2 and ref.sums.impossible == 0


def test_one_late_toa_of_a_second_is_impossible_two_cancel():
    """Outliers 1 s late (the largest outlier_delay): z is 3e8 m off when exactly one of the two
    TOAs is late, and impossible exactly then; when both are late they cancel."""
    late_toas = {"sigma_toa": SIGMA, "outlier_fraction": 0.2, "outlier_delay": 1.0}
    sc = load_scenario("default").with_overrides(duration=60.0, measurement=late_toas)
    pr = problem_from_scenario(sc)
    runs = np.arange(4)
    tr = simulate(pr, "gradient", "D", runs).kept_trajectories()
    late = outlier_delays(pr, runs) > 0  # (M, K, N)
    one = late[..., 0] != late[..., 1]
    assert one.sum() > 20 and (late[..., 0] & late[..., 1]).any()
    np.testing.assert_array_equal(tr.impossible[:, 1:], one)
    assert not tr.degenerate.any() and np.all(np.isfinite(tr.est))


def test_flags_word_and_counts_in_the_files(tmp_path):
    text = scenario_text(60.0).replace(
        "sigma_toa = 1e-8          # s\n", "sigma_toa = 1e-8\noutlier_fraction = 0.1\noutlier_delay = 1.0\n"
    )
    path = tmp_path / "late.toml"
    path.write_text(text, encoding="utf-8")
    code, _, err = invoke(["run", str(path), "--out", str(tmp_path / "run"), "--no-progress"])
    assert code == 0, err
    rows = read_rows(tmp_path / "run" / "trajectory.csv")
    pr = problem_from_scenario(load_scenario(path))
    late = outlier_delays(pr, np.array([0]))[0] > 0
    want = [k for k in range(1, pr.steps + 1) if late[k - 1, 0] != late[k - 1, 1]]
    assert [int(r["k"]) for r in rows if "impossible" in r["flags"].split()] == want and want
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["impossible_steps"] == len(want)
    code, _, err = invoke(
        [
            "montecarlo",
            str(path),
            "--runs",
            "3",
            "--planner",
            "gradient",
            "--out",
            str(tmp_path / "mc"),
            "--no-progress",
        ]
    )
    assert code == 0, err
    mc = json.loads((tmp_path / "mc" / "summary.json").read_text())
    late3 = outlier_delays(pr, np.arange(3)) > 0
    assert mc["configs"][0]["impossible_run_steps"] == int((late3[..., 0] != late3[..., 1]).sum()) > 0


def test_the_flags_word_comes_after_the_existing_ones():
    tr = Trajectories.empty(1, 2, 2)
    tr.positions[:], tr.headings[:], tr.est[:], tr.cov[:], tr.bound[:] = 0.0, 0.0, 0.0, 1.0, 1.0
    for name in ("infeasible", "rejected", "restarted", "degenerate", "impossible"):
        getattr(tr, name)[0, 1] = True
    tr.impossible[0, 2] = True
    cols = files.trajectory_arrays(tr, np.arange(3.0), np.zeros(2))
    assert cols["flags"].tolist() == ["", "infeasible rejected restarted degenerate impossible", "impossible"]


# ------------------------------------------------------------------ numba against numpy


def test_numba_hands_an_impossible_measurement_back_to_numpy(monkeypatch):
    pytest.importorskip("numba")
    from foxhunt.planning import motion
    from foxhunt.sim import fastloop, loop

    pr = problem_from_scenario(load_scenario("default").with_overrides(duration=40.0))
    real = loop.standard_normals

    def with_a_fault(problem, run_indices):
        out = real(problem, run_indices).copy()
        out[np.asarray(run_indices) == 3, 12, 1] += 1.0 / SIGMA  # run 3, step 13: UAV 2's TOA 1 s late
        return out

    monkeypatch.setattr(loop, "standard_normals", with_a_fault)
    runs = np.arange(6)
    _, failed = fastloop.closed_loop(pr, "D", with_a_fault(pr, runs), motion.FEASIBILITY_TOL)
    assert failed.tolist() == [False, False, False, True, False, False]  # handed back
    got = simulate(pr, "gradient", "D", runs, keep_trajectories=False, backend="numba")
    want = simulate(pr, "gradient", "D", runs)
    assert got.sums.impossible == want.sums.impossible == 1
    assert np.flatnonzero(want.kept_trajectories().impossible[3]).tolist() == [13]
    for name in ("sq_error", "bound_tr", "nees", "sqrt_trace_p"):
        np.testing.assert_allclose(getattr(got.sums, name), getattr(want.sums, name), rtol=1e-9, atol=0, err_msg=name)


# ------------------------------------------------------------------ foxhunt plan's engine


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return SimulatedFlight(tmp_path_factory.mktemp("imp"), scenario_text(duration=30.0))


def engine_of(flight) -> PlanEngine:
    sc = load_scenario(flight.scenario)
    return PlanEngine(problem_from_scenario(sc), sc.planner.method, sc.planner.criterion, sc.geodetic_origin())


def observation(flight, k, toa="clean") -> Observation:
    pos = flight.pos[k]
    t = np.array(flight.toa(k)) if k and toa is not None else None
    if t is not None and toa != "clean":
        t = toa(t)
    return Observation(pos[:, :2], np.radians(flight.heading[k]), pos[:, 2], t, float(k))


def test_the_plan_engine_flags_an_impossible_measurement_and_only_predicts(flight):
    # UAV 1's TOA 1 s early (within the 1 s the parser allows of toa[0], as UAV 2 is nearer the
    # emitter), UAV 2's 1 ms late (300 km): impossible; the same observations without TOAs.
    faults = {4: lambda t: t - [1.0, 0.0], 7: lambda t: t + [0.0, 1e-3]}
    got_engine, ref_engine = engine_of(flight), engine_of(flight)
    for k in range(flight.k + 1):
        got = got_engine.step(observation(flight, k, faults.get(k, "clean")))
        ref = ref_engine.step(observation(flight, k, None if k in faults else "clean"))
        assert ("impossible" in got.flags) == (k in faults)
        assert got.measured == (k > 0)
        np.testing.assert_array_equal(got.estimate, ref.estimate)
        np.testing.assert_array_equal(got.covariance, ref.covariance)
        np.testing.assert_array_equal(got.waypoints, ref.waypoints)
        assert got.fit is not None and ref.fit is not None
        assert got.fit.dof == ref.fit.dof and got.fit.chi2 == ref.fit.chi2  # nor in the fit
    answer = got_engine.answer(
        {"uavs": [{"id": i + 1, "x": 0.0, "y": 0.0, "heading": 90.0} for i in range(2)], "toa": [0.0, 5e-6]}
    )  # 1.5 km at the same point: impossible
    assert answer["flags"][-1] == "impossible"


def test_toas_in_ns_are_an_error_line_of_plan_and_change_nothing(flight):
    """TOAs in ns differ by thousands of "seconds": the parser's bound (1 s) answers them with an
    error line before the engine; the next line is answered as if the bad one had not come."""
    lines = []
    for k in range(6):
        msg = {
            "t": float(k),
            "uavs": [
                {
                    "id": i + 1,
                    "x": float(flight.pos[k, i, 0]),
                    "y": float(flight.pos[k, i, 1]),
                    "heading": float(flight.heading[k, i]),
                }
                for i in range(2)
            ],
        }
        if k:
            msg["toa"] = flight.toa(k)
        lines.append(json.dumps(msg))
    ns = json.loads(lines[3])
    ns["toa"] = [1e9 * t for t in ns["toa"]]
    stdin = "\n".join([*lines[:3], json.dumps(ns), *lines[3:]]) + "\n"
    code, out, err = invoke(["plan", str(flight.scenario)], stdin=stdin)
    assert code == 0 and err == ""
    answers = [json.loads(a) for a in out.splitlines()]
    assert "differs from toa[0]" in answers[3]["error"]
    code, ref, _ = invoke(["plan", str(flight.scenario)], stdin="\n".join(lines) + "\n")
    assert [a for a in answers if "error" not in a] == [json.loads(a) for a in ref.splitlines()]


# ------------------------------------------------------------------ foxhunt locate


def test_locate_does_not_use_impossible_emissions(flight, tmp_path):
    rows = flight.log_rows()  # (time, uav, lat, lon, alt, toa), two rows per emission k = 1..K
    bad = [list(r) for r in rows]
    bad[2 * 4 + 1][5] += 1.0  # emission 5: UAV 2's TOA 1 s late
    for i in (2 * 8, 2 * 8 + 1):  # emission 9: TOAs in ns (relative to the first, so within 1e4)
        bad[i][5] = (rows[i][5] - rows[2 * 8][5]) * 1e9
    without = [r for i, r in enumerate(rows) if i // 2 not in (4, 8)]
    out = {}
    for name, data in (("bad", bad), ("without", without)):
        log = write_log(tmp_path / f"{name}.csv", data)
        code, text, err = invoke(
            ["locate", str(log), "--scenario", str(flight.scenario), "--out", str(tmp_path / name)]
        )
        assert code == 0, err
        out[name] = json.loads((tmp_path / name / "locate.json").read_text()), text
    (got, text), (ref, _) = out["bad"], out["without"]
    # Q = 0: an emission not used is an emission not there, to the bit
    assert got["estimate"] == ref["estimate"] and got["covariance"] == ref["covariance"]
    assert got["fit"] == ref["fit"] and got["batch_map"] == ref["batch_map"]
    assert got["impossible_emissions"] == 2 and got["impossible_lines"] == [10, 18]  # header + 2 rows each
    assert ref["impossible_emissions"] == 0 and ref["impossible_lines"] == []
    assert got["emissions"] == flight.k and "2 physically impossible, not used (lines 10, 18)" in text
