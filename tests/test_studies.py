"""Studies at scale: exact metric sums, chunked Monte Carlo, --save-runs."""

from __future__ import annotations

import contextlib
import csv
import io as stdio
import math
import sys
import tracemalloc
from fractions import Fraction
from importlib import resources
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq  # the test extra installs pyarrow
import pytest

from foxhunt import estimators, scenario, sim
from foxhunt.apps import cli
from foxhunt.outputs import files
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import metrics
from foxhunt.sim.montecarlo import _chunks

BASE = scenario.load_scenario("default")
BASE_TEXT = resources.files("foxhunt").joinpath("scenarios/default.toml").read_text(encoding="utf-8")


def short(duration: float = 12.0, **top) -> scenario.Scenario:
    return BASE.with_overrides(duration=duration, **top)


def invoke(argv: list[str]) -> tuple[int, str, str]:
    out, err = stdio.StringIO(), stdio.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def scen(tmp_path_factory) -> Path:
    """The default scenario cut to 12 steps, with three UAVs (so z3 and uav3_* columns exist)."""
    d = short().model_dump()
    d["uav"] = d["uav"] + [{**d["uav"][0], "position": [4000.0, -500.0], "altitude": 700.0, "heading": 60.0}]
    sc = scenario.validate_scenario(d)
    path = tmp_path_factory.mktemp("scen") / "three.toml"
    lines = [f"duration = {sc.duration!r}", f"dt = {sc.dt!r}", "seed = 3"]
    lines += ["[emitter]", f"position = {list(sc.emitter.position)}"]
    lines += ["[prior]", f"mean = {list(sc.prior.mean)}", f"std = {sc.prior.std!r}"]
    lines += ["[measurement]", f"sigma_toa = {sc.measurement.sigma_toa!r}"]
    for u in sc.uav:
        lines += ["[[uav]]", f"position = {list(u.position)}", f"altitude = {u.altitude!r}", f"heading = {u.heading!r}"]
    lines += ["[constraints]", "standoff = 1000.0", "min_separation = 300.0"]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


# --------------------------------------------------------------------------- exact sums


def test_exact_sums_equal_the_rational_sum_for_any_split_and_order():
    rng = np.random.default_rng(4)
    for trial in range(60):
        n = int(rng.integers(1, 200))
        # magnitudes from subnormal to 1e300, both signs: any finite double
        v = rng.standard_normal((2, n)) * 10.0 ** rng.integers(-320, 300, (2, n)).astype(float)
        v[~np.isfinite(v)] = 1.5
        whole = metrics.ExactSums(2, 3)
        whole.add(1, v)
        for r in range(2):
            exact = float(sum(Fraction(float(x)) for x in v[r]))  # correctly rounded rational sum
            assert whole.values()[r, 1] == exact == math.fsum(v[r])
        assert np.all(whole.values()[:, [0, 2]] == 0.0)
        # the same values in random pieces, merged in a random order
        cuts = np.sort(rng.integers(0, n + 1, 3))
        pieces = np.split(v[:, rng.permutation(n)], cuts, axis=1)
        parts = []
        for piece in pieces:
            part = metrics.ExactSums(2, 3)
            part.add(1, piece)
            parts.append(part)
        merged = parts[0]
        for j in rng.permutation(len(parts) - 1) + 1:
            merged = merged.merge(parts[j])
        assert np.array_equal(merged.values(), whole.values())


def test_plain_float_sums_would_depend_on_the_split():
    """Why the sums are exact: the usual float sum of the same numbers changes with the chunking."""
    v = np.random.default_rng(0).standard_normal(1000) ** 2 * 1e4
    plain = {float(sum(c.sum() for c in np.array_split(v, n))) for n in range(1, 30)}
    assert len(plain) > 1  # a plain sum changes in the last bits with the number of chunks ...
    exact = set()
    for n in range(1, 30):
        s = metrics.ExactSums(1, 1)
        for c in np.array_split(v, n):
            s.add(0, c[None])
        exact.add(float(s.values()[0, 0]))
    assert exact == {math.fsum(v)}  # ... the exact one does not


def test_exact_sums_carry_non_finite_values():
    s = metrics.ExactSums(1, 2)
    s.add(0, np.array([[1.0, np.inf, 2.0]]))
    s.add(1, np.array([[np.nan, 1.0]]))
    v = s.values()
    assert v[0, 0] == np.inf and np.isnan(v[0, 1])


# --------------------------------------------------------------------------- chunked Monte Carlo


def test_montecarlo_sums_have_the_same_bits_for_every_chunk_size():
    pr = problem_from_scenario(short(20.0))
    configs = [("gradient", "D"), ("straight", "D")]
    whole = sim.montecarlo(pr, configs, 23, chunk_size=23)
    for chunk in (1, 4, 10):
        parts = sim.montecarlo(pr, configs, 23, chunk_size=chunk)
        for a, b in zip(whole, parts):
            assert (a.planner, a.criterion) == (b.planner, b.criterion)
            assert np.array_equal(a.run_indices, np.arange(23)) and np.array_equal(b.run_indices, a.run_indices)
            assert b.sums.runs == 23 and b.sums.infeasible == a.sums.infeasible
            ta, tb = a.sums.table(pr.dt), b.sums.table(pr.dt)
            for col in metrics.COLUMNS:
                assert np.array_equal(ta[col], tb[col]), (chunk, col)
    # and the sums are the correctly rounded sums of the per-run values
    tr = sim.simulate(pr, "gradient", "D", range(23)).kept_trajectories()
    sq = np.sum((tr.est - pr.world.truth) ** 2, axis=-1)  # (M, K+1)
    want = [math.fsum(sq[:, k]) for k in range(pr.steps + 1)]
    assert np.array_equal(whole[0].sums.sq_error, want)


def test_montecarlo_progress_counts_run_steps_and_trajectories_concatenate():
    pr = problem_from_scenario(short(10.0))
    done: list[int] = []
    res = sim.montecarlo(pr, [("gradient", "A")], 11, keep_trajectories=True, chunk_size=4, progress=done.append)
    assert sum(done) == 11 * pr.steps and set(done) <= {4, 3}  # per step: the chunk's runs
    one = sim.simulate(pr, "gradient", "A", range(11)).kept_trajectories()
    for name, value in vars(res[0].kept_trajectories()).items():
        np.testing.assert_array_equal(value, getattr(one, name), err_msg=name)


def test_montecarlo_memory_is_bounded_by_the_chunk():
    """Peak memory with 10x the runs stays within 1.5x (all runs at once would take ~10x)."""
    pr = problem_from_scenario(short(20.0))

    def peak(runs: int, chunk: int) -> int:
        tracemalloc.start()
        try:
            sim.montecarlo(pr, [("gradient", "D")], runs, chunk_size=chunk)
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    small, large, unchunked = peak(400, 400), peak(4000, 400), peak(4000, 4000)
    assert large < 1.5 * small, (small, large)
    assert unchunked > 4 * small, (small, unchunked)  # the measure itself sees batch memory


def test_default_chunk_size_fits_memory():
    gsf = problem_from_scenario(BASE)  # the default estimator holds components: chunks bounded by memory
    assert 1 <= sim.default_chunk_size(gsf) <= sim.MAX_CHUNK
    assert (
        sim.default_chunk_size(gsf) * estimators.get_estimator("gsf").memory_per_run(gsf.estimation.params)
        <= sim.CHUNK_MEMORY
    )
    pr = problem_from_scenario(BASE.with_overrides(estimator={"method": "ekf"}))
    assert sim.default_chunk_size(pr) == sim.MAX_CHUNK
    with_tr = sim.default_chunk_size(pr, keep_trajectories=True)
    assert 1 <= with_tr < sim.MAX_CHUNK
    per_run = pr.steps * pr.n_uav * 8 + (pr.steps + 1) * (8 * (4 * pr.n_uav + 14) + 1)
    assert with_tr * per_run <= sim.CHUNK_MEMORY
    huge = problem_from_scenario(BASE.with_overrides(duration=5e6))
    assert sim.default_chunk_size(huge) * 5e6 * 2 * 8 <= sim.CHUNK_MEMORY
    assert sim.run_chunks(10, 4) == [range(4), range(4, 8), range(8, 10)]


@pytest.mark.slow
def test_cli_metrics_files_have_the_same_bytes_for_every_chunk_size(scen, tmp_path):
    texts = []
    for chunk in ("1", "3", "9"):
        out = tmp_path / f"c{chunk}"
        code, _, err = invoke(
            [
                "montecarlo",
                str(scen),
                "--runs",
                "9",
                "--planner",
                "gradient",
                "toward",
                "--chunk-size",
                chunk,
                "--no-progress",
                "--out",
                str(out),
            ]
        )
        assert code == 0, err
        texts.append([(out / name / "metrics.csv").read_bytes() for name in ("gradient-D", "toward")])
    assert texts[0] == texts[1] == texts[2]


# --------------------------------------------------------------------------- --save-runs


def read_trajectory_csv(path: Path) -> tuple[list[str], list[dict]]:
    with open(path, newline="", encoding="utf-8") as f:
        r = csv.DictReader(f)
        rows = list(r)
        assert r.fieldnames is not None
        return list(r.fieldnames), rows


@pytest.fixture(scope="module")
def saved(scen, tmp_path_factory):
    """--save-runs at two chunk sizes, two configurations, 7 runs."""
    base = tmp_path_factory.mktemp("saved")
    files = {}
    for chunk in ("2", "7"):
        out = base / f"c{chunk}"
        argv = [
            "montecarlo",
            str(scen),
            "--runs",
            "7",
            "--planner",
            "gradient",
            "straight",
            "--criterion",
            "E",
            "--chunk-size",
            chunk,
            "--no-progress",
            "--out",
            str(out),
            "--save-runs",
        ]
        code, _, err = invoke(argv)
        assert code == 0, err
        files[chunk] = out / "runs.parquet"
    return base, files


@pytest.mark.slow
@pytest.mark.parametrize("m", [0, 3, 6])
def test_saved_run_equals_run_index(saved, scen, m, capsys):
    base, files = saved
    out = base / f"run{m}"
    assert (
        cli.main(
            ["run", str(scen), "--planner", "gradient", "--criterion", "E", "--run-index", str(m), "--out", str(out)]
        )
        == 0
    )
    capsys.readouterr()
    for path in files.values():
        assert_saved_run_equals_csv(path, "gradient-E", m, out / "trajectory.csv")


def assert_saved_run_equals_csv(path: Path, config: str, m: int, csv_path: Path) -> None:
    """Run m of `config` in the Parquet file has trajectory.csv's columns and values, cell by cell."""
    header, rows = read_trajectory_csv(csv_path)
    table = pq.read_table(path, filters=[("config", "=", config), ("run", "=", m)])
    assert table.column_names == ["config", "planner", "criterion_name", "run", *header]
    got = table.to_pylist()
    assert len(got) == len(rows)
    for want_row, got_row in zip(rows, got):
        assert (got_row["config"], got_row["run"]) == (config, m)
        for col in header:
            cell, value = want_row[col], got_row[col]
            if cell == "":
                assert value is None, col  # an empty cell is a null
            elif col == "flags":
                assert value == cell
            elif col == "k":
                assert value == int(cell)
            else:
                assert value == float(cell), (col, value, cell)  # the same double


GEODETIC_UAVS = """
[origin]
latitude = 47.0
longitude = 8.0
altitude = 400.0
"""


def test_saved_runs_of_a_geodetic_scenario_have_the_lat_lon_columns(tmp_path, capsys):
    text = (
        BASE_TEXT.replace("duration = 300.0", "duration = 6.0").replace(
            "position = [0.0, 0.0]", "latlon = [47.01, 8.02]"
        )
        + GEODETIC_UAVS
    )
    path = tmp_path / "geo.toml"
    path.write_text(text, encoding="utf-8")
    code, _, err = invoke(
        [
            "montecarlo",
            str(path),
            "--runs",
            "5",
            "--chunk-size",
            "2",
            "--no-progress",
            "--out",
            str(tmp_path / "mc"),
            "--save-runs",
            str(tmp_path / "geo.parquet"),
        ]
    )
    assert code == 0, err
    for m in (1, 4):
        assert cli.main(["run", str(path), "--run-index", str(m), "--out", str(tmp_path / f"r{m}")]) == 0
        capsys.readouterr()
        header = read_trajectory_csv(tmp_path / f"r{m}" / "trajectory.csv")[0]
        assert header[-2:] == ["est_lat", "est_lon"] and "uav2_lon" in header
        assert_saved_run_equals_csv(tmp_path / "geo.parquet", "gradient-D", m, tmp_path / f"r{m}" / "trajectory.csv")


@pytest.mark.slow
def test_saved_file_holds_every_run_in_order_with_metadata(saved, scen):
    _, files = saved
    k = 12
    for path in files.values():
        f = pq.ParquetFile(path)
        table = f.read()
        assert table.num_rows == 2 * 7 * (k + 1)
        assert table.column("config").to_pylist() == ["gradient-E"] * 7 * (k + 1) + ["straight"] * 7 * (k + 1)
        assert table.column("run").to_pylist() == (np.repeat(np.arange(7), k + 1).tolist()) * 2
        assert table.column("k").to_pylist() == list(range(k + 1)) * 14
        assert "uav3_heading" in table.column_names and "z3" in table.column_names
        import json

        meta = json.loads(f.schema_arrow.metadata[b"foxhunt"])
        assert meta["runs"] == 7 and meta["seed"] == 3 and meta["scenario"] == scenario.load_scenario(scen).to_dict()
    assert pq.read_table(files["2"]).equals(pq.read_table(files["7"]))
    assert pq.ParquetFile(files["2"]).metadata.num_row_groups == 8  # one per chunk: 4 + 4


def test_saved_file_is_written_atomically(tmp_path):
    pr = problem_from_scenario(short(5.0))
    path = tmp_path / "runs.parquet"
    calls = []

    def write_then_fail(res):
        tr = res.kept_trajectories()
        writer.write(
            "gradient-D",
            "gradient",
            "D",
            res.run_indices,
            files.trajectory_arrays(tr, pr.times, pr.world.fleet.altitude),
        )
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt), files.RunsWriter(path, pr.n_uav) as writer:
        sim.montecarlo(pr, [("gradient", "D")], 10, chunk_size=3, on_chunk=write_then_fail)
    assert list(tmp_path.iterdir()) == []  # no file, no temporary left


def test_save_runs_without_pyarrow_is_one_line_exit_2(scen, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow now raises ImportError
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    out = tmp_path / "out"
    code, stdout, err = invoke(["montecarlo", str(scen), "--runs", "2", "--save-runs", "--out", str(out)])
    assert code == 2 and stdout == ""
    assert err.count("\n") == 1 and "--save-runs" in err and "pip install 'foxhunt[save]'" in err, err
    assert not out.exists()


# --------------------------------------------------------------------------- several processes


def test_a_study_on_two_processes_equals_it_on_one():
    """--jobs spreads the configurations over processes: the same numbers, the progress of all of
    them; the panels (run 0 of each batch) are run 0 simulated alone, mission's too."""
    sc = short(duration=8.0)
    pr = problem_from_scenario(sc)
    reports, counted = [], []

    class Bar:
        def __init__(self):
            self.seen = []

        def update(self, n):
            self.seen.append(n)

        def close(self):
            pass

    for jobs in (1, 2):
        bar = Bar()
        reports.append(
            sim.studies.montecarlo_study(
                sc,
                pr,
                [("gradient", "D"), ("toward", "D")],
                5,
                5,
                lambda total, desc, bar=bar: bar,
                paper=True,
                after=([("mission", "A")], 2),
                jobs=jobs,
            )
        )
        counted.append(sum(bar.seen))
    one, two = reports
    assert counted == [(3 * 5 + 2) * pr.steps] * 2
    timing = ("plan_us_per_run_step", "plan_ms_per_step", "run_time")
    strip = [[{k: v for k, v in r.items() if k not in timing} for r in rep.rows] for rep in reports]
    assert [r["label"] for r in one.rows] == ["gradient-D", "toward", "gradient-D-ekf", "mission-A"]
    assert strip[0] == strip[1]
    for label in one.tables:
        for col, v in one.tables[label].items():
            np.testing.assert_array_equal(v, two.tables[label][col])
    assert list(one.panels) == list(two.panels) == ["gradient-D (run 0)", "toward (run 0)", "mission-A (run 0)"]
    for (planner, crit), key in zip([("gradient", "D"), ("toward", "D"), ("mission", "A")], one.panels):
        alone = sim.simulate(pr, planner, crit, [0]).kept_trajectories()
        for a, b, c in zip(one.panels[key], two.panels[key], (alone.positions[0], alone.est[0], alone.cov[0])):
            np.testing.assert_array_equal(a, b)
            np.testing.assert_array_equal(a, c)


def test_montecarlo_keeps_run_0_from_a_first_chunk_its_trajectories_fit_in():
    pr = problem_from_scenario(short(duration=6.0))
    (res,) = sim.montecarlo(pr, [("gradient", "D")], 7, chunk_size=3, keep_first=True)
    (whole,) = sim.montecarlo(pr, [("gradient", "D")], 7, chunk_size=7, keep_trajectories=True)
    assert res.kept_trajectories().runs == 1
    np.testing.assert_array_equal(res.kept_trajectories().est, whole.kept_trajectories().est[:1])
    assert [list(c) for c in _chunks(10, 4, 3)] == [[0, 1, 2], [3, 4, 5, 6], [7, 8, 9]]
    assert [list(c) for c in _chunks(5, 4, 9)] == [[0, 1, 2, 3], [4]]
    assert list(_chunks(2, 4, 3)) == [range(2)]


def test_a_task_that_fails_in_another_process_raises_here():
    pr = problem_from_scenario(short(duration=4.0))
    task = (sim.studies._config_study, (pr, ("no-such-planner", "D"), 2, 2, "numpy", False))
    with pytest.raises(Exception, match="no-such-planner"), sim.processes.Workers(2) as workers:
        workers.run([task, task])


def test_montecarlo_jobs_write_the_same_files(scen, tmp_path):
    outs = []
    for jobs in ("1", "2"):
        out = tmp_path / f"j{jobs}"
        argv = ["montecarlo", str(scen), "--runs", "3", "--planner", "gradient", "toward", "--no-progress"]
        code, _, err = invoke([*argv, "--jobs", jobs, "--out", str(out)])
        assert code == 0, err
        outs.append(out)
    for name in ("gradient-D/metrics.csv", "toward/metrics.csv", "rmse_vs_bound.png", "trajectories.png"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name
    err_io = stdio.StringIO()
    with contextlib.redirect_stderr(err_io), pytest.raises(SystemExit) as ei:
        cli.main(["montecarlo", str(scen), "--runs", "3", "--jobs", "0", "--out", str(tmp_path / "bad")])
    assert ei.value.code == 2 and "argument --jobs: must be at least 1, got 0" in err_io.getvalue()
    assert not (tmp_path / "bad").exists()
