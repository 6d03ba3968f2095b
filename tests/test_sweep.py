"""foxhunt sweep: the sweep file, Dask execution, exactness, resumption, errors."""

from __future__ import annotations

import contextlib
import csv
import io as stdio
import json
import os
import signal
import socket
import subprocess
import sys
import time
import tomllib
from importlib import resources
from pathlib import Path

import distributed  # the test extra installs dask[distributed]
import numpy as np
import pytest

import foxhunt
from foxhunt import scenario, sim
from foxhunt.apps import cli
from foxhunt.apps import sweep as sweeps
from foxhunt.outputs import files
from foxhunt.scenario_to_problem import problem_from_scenario

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SWEEP = """
scenario = "default"
runs = 7
seed = 5

[set]
duration = 8.0

[grid]
"measurement.sigma_toa" = [1e-8, 3e-8]
planner = ["gradient", "straight"]
criterion = ["D", "A"]
"""
# 2 sigma values x (gradient-D, gradient-A, straight) = 6 cells; the straight planner ignores
# the criterion and runs once per sigma.
N_CELLS = 6


def invoke(argv: list[str]) -> tuple[int, str, str]:
    out, err = stdio.StringIO(), stdio.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, out.getvalue(), err.getvalue()


def write(tmp: Path, text: str, name: str = "sweep.toml") -> Path:
    path = tmp / name
    path.write_text(text, encoding="utf-8")
    return path


def read_rows(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster of two worker processes (real pickling between processes)."""
    with sweeps.local_cluster(2) as c, distributed.Client(c) as client:
        yield c, client


@pytest.fixture(scope="module")
def swept(cluster, tmp_path_factory):
    """The sweep on the two-worker cluster, chunks of 3 runs (3 tasks per cell)."""
    base = tmp_path_factory.mktemp("sweep")
    study = sweeps.load_sweep(write(base, SWEEP))
    out = base / "out"
    done = sweeps.run_sweep(study, out, cluster[1], chunk_size=3, progress=False)
    return study, out, done


# --------------------------------------------------------------------------- the grid


def test_sweep_file_expands_into_cells():
    study = sweeps.parse_sweep(SWEEP, Path("s.toml"))
    assert study.keys == ["measurement.sigma_toa"] and study.runs == 7
    assert study.configs == [("gradient", "D"), ("gradient", "A"), ("straight", "D")]
    got = [(c.values["measurement.sigma_toa"], c.label) for c in study.cells]
    assert got == [(s, lab) for s in (1e-8, 3e-8) for lab in ("gradient-D", "gradient-A", "straight")]
    for c in study.cells:
        sc = c.scenario
        assert (sc.duration, sc.seed, sc.measurement.sigma_toa) == (8.0, 5, c.values["measurement.sigma_toa"])
        assert (sc.planner.method, sc.planner.criterion) == (c.planner, c.criterion)
    assert len({c.key for c in study.cells}) == N_CELLS


def test_key_paths_reach_every_uav_or_one():
    base = scenario.load_scenario("default").model_dump()
    every = sweeps.apply_override(base, "uav.speed", 33.0)
    assert [u["speed"] for u in every["uav"]] == [33.0, 33.0]
    second = sweeps.apply_override(base, "uav[2].speed", 33.0)
    assert [u["speed"] for u in second["uav"]] == [40.0, 33.0]
    assert base["uav"][1]["speed"] == 40.0  # the input is not changed
    assert sweeps.apply_override(base, "planner", "orbit")["planner"]["method"] == "orbit"
    nested = sweeps.parse_sweep("runs = 1\n[grid.uav]\nspeed = [30.0, 50.0]\n", Path("n.toml"))
    assert nested.keys == ["uav.speed"] and [c.scenario.uav[1].speed for c in nested.cells] == [30.0, 50.0]


def test_fixed_overrides_apply_to_every_cell_including_the_planner():
    study = sweeps.parse_sweep(
        'runs = 2\nseed = 9\n[set]\nplanner = "orbit"\n"uav[1].altitude" = 500.0\n'
        '[grid]\n"prior.mean" = [[5000.0, 5000.0], [7000.0, 6000.0]]\n',
        Path("s.toml"),
    )
    assert study.configs == [("orbit", "D")] and study.keys == ["prior.mean"]
    assert [c.scenario.prior.mean for c in study.cells] == [[5000.0, 5000.0], [7000.0, 6000.0]]
    assert all(c.scenario.uav[0].altitude == 500.0 and c.scenario.uav[1].altitude == 1000.0 for c in study.cells)
    assert all(c.scenario.seed == 9 and c.label == "orbit" for c in study.cells)


def test_cell_key_changes_with_what_the_result_depends_on():
    a = sweeps.parse_sweep(SWEEP, Path("a.toml")).cells[0]
    same = sweeps.parse_sweep(SWEEP.replace('"default"', '"default"  # comment'), Path("b.toml")).cells[0]
    assert a.key == same.key  # the sweep file's name and layout do not matter
    for old, new in (("runs = 7", "runs = 8"), ("seed = 5", "seed = 6"), ("duration = 8.0", "duration = 9.0")):
        assert sweeps.parse_sweep(SWEEP.replace(old, new), Path("a.toml")).cells[0].key != a.key, old


# --------------------------------------------------------------------------- on the cluster


def expected_table(cell: sweeps.Cell) -> dict[str, np.ndarray]:
    """The single-process result: the whole cell in one batch."""
    pr = problem_from_scenario(cell.scenario)
    return sim.montecarlo(pr, [(cell.planner, cell.criterion)], cell.runs, chunk_size=cell.runs)[0].sums.table(pr.dt)


@pytest.mark.slow
def test_cluster_results_equal_single_process_exactly(swept, tmp_path):
    study, out, done = swept
    assert done.computed == N_CELLS and done.reused == 0
    rows = read_rows(out / "sweep.csv")
    assert [r["label"] for r in rows] == [c.label for c in study.cells]
    for cell, row in zip(study.cells, rows):
        want = expected_table(cell)
        ref = files.write_metrics_csv(tmp_path / cell.key / "metrics.csv", want)
        assert (out / row["metrics_file"]).read_bytes() == ref.read_bytes(), cell.label  # bit for bit
        assert row["cell"] == cell.key and float(row["measurement.sigma_toa"]) == cell.values["measurement.sigma_toa"]
        assert float(row["final_rmse"]) == want["rmse"][-1] and float(row["final_bound"]) == want["bound"][-1]
        assert float(row["final_anees"]) == want["anees"][-1]
        assert (int(row["runs"]), int(row["seed"])) == (7, 5)
        record = json.loads((out / "cells" / cell.key / "cell.json").read_text(encoding="utf-8"))
        assert record["scenario"] == cell.scenario.to_dict()


@pytest.mark.slow
def test_sweep_writes_a_figure_per_varied_key_and_the_record(swept):
    _, out, _ = swept
    png = out / "final_vs_measurement.sigma_toa.png"
    assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 1000
    record = json.loads((out / "sweep.json").read_text(encoding="utf-8"))
    assert record["cells"] == N_CELLS and record["varied_keys"] == ["measurement.sigma_toa"]
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]


@pytest.mark.slow
def test_cli_on_an_existing_scheduler_gives_the_same_table(swept, cluster, tmp_path):
    """`--scheduler ADDRESS`, another chunk size: the same bytes."""
    _, out, _ = swept
    path = write(tmp_path, SWEEP)
    code, stdout, stderr = invoke(
        [
            "sweep",
            str(path),
            "--scheduler",
            cluster[0].scheduler_address,
            "--chunk-size",
            "2",
            "--out",
            str(tmp_path / "o"),
            "--no-progress",
        ]
    )
    assert code == 0, stderr
    assert f"{N_CELLS} cells ({N_CELLS} computed, 0 already done)" in stdout
    assert stderr == ""
    assert (tmp_path / "o" / "sweep.csv").read_bytes() == (out / "sweep.csv").read_bytes()


@pytest.mark.slow
def test_resume_skips_finished_cells(swept, cluster, tmp_path):
    study, full_out, _ = swept
    out = tmp_path / "out"
    # an "interrupted" sweep: only the first sigma value finished ...
    part = sweeps.load_sweep(write(tmp_path, SWEEP.replace("[1e-8, 3e-8]", "[1e-8]"), "part.toml"))
    assert sweeps.run_sweep(part, out, cluster[1], chunk_size=4, progress=False).computed == 3
    stamps = {p: p.stat().st_mtime_ns for p in (out / "cells").rglob("*")}
    # ... and one of those cells lost its completion record (as if killed before writing it)
    lost = part.cells[1].key
    (out / "cells" / lost / "cell.json").unlink()
    done = sweeps.run_sweep(study, out, cluster[1], chunk_size=4, progress=False)
    assert (done.computed, done.reused) == (4, 2)
    for p, t in stamps.items():
        if lost not in str(p):
            assert p.stat().st_mtime_ns == t, p  # finished cells untouched
    assert (out / "sweep.csv").read_bytes() == (full_out / "sweep.csv").read_bytes()
    again = sweeps.run_sweep(study, out, None, progress=False)  # nothing left: no cluster needed
    assert (again.computed, again.reused) == (0, N_CELLS)


# --------------------------------------------------------------------------- bad input


BAD = [
    ("unknown top-level key", "workers = 3\n" + SWEEP, "workers: unknown key"),
    ("missing runs", SWEEP.replace("runs = 7", ""), "runs: missing required key"),
    ("zero runs", SWEEP.replace("runs = 7", "runs = 0"), "runs: Input should be greater than or equal to 1"),
    (
        "unknown scenario key",
        SWEEP.replace('"measurement.sigma_toa"', '"measurement.sigma"'),
        'grid."measurement.sigma" = 1e-08: measurement.sigma: unknown key',
    ),
    ("unknown section", SWEEP.replace('"measurement.sigma_toa"', '"sensor.sigma_toa"'), "sensor: unknown key"),
    ("empty grid list", SWEEP.replace("[1e-8, 3e-8]", "[]"), 'grid."measurement.sigma_toa": must have at least 1 item'),
    ("empty grid", "runs = 3\n[grid]\n", "grid: must have at least 1 item"),
    ("no grid", "runs = 3\n", "grid: missing required key"),
    (
        "bad value",
        SWEEP.replace("[1e-8, 3e-8]", "[1e-8, -1.0]"),
        'grid."measurement.sigma_toa" = -1.0: measurement.sigma_toa: Input should be greater than or equal to 1e-12',
    ),
    ("wrong type", SWEEP.replace("[1e-8, 3e-8]", '["fast"]'), "measurement.sigma_toa: Input should be a valid number"),
    ("unknown planner", SWEEP.replace('"straight"]', '"zigzag"]'), "planner.method: unknown planner"),
    ("no such UAV", SWEEP + '"uav[3].speed" = [30.0]\n', 'grid."uav[3].speed" = 30.0: uav[3]: there are only 2'),
    ("bad key syntax", SWEEP + '"uav..speed" = [30.0]\n', 'grid."uav..speed" = 30.0: not a key path'),
    (
        "listed twice",
        SWEEP.replace("[1e-8, 3e-8]", "[1e-8, 1e-8]"),
        'grid."measurement.sigma_toa": 1e-08 is listed twice',
    ),
    (
        "bad fixed override",
        SWEEP.replace("duration = 8.0", "duration = -8.0"),
        "set.duration: duration: Input should be",
    ),
    # each value alone is fine (6 s of 1 s steps, 8 s of 4 s steps), the pair is not
    (
        "bad combination",
        SWEEP + "duration = [8.0, 6.0]\ndt = [4.0]\n",
        "grid cell measurement.sigma_toa = 1e-08, duration = 6.0, dt = 4.0, gradient-D: duration: must be a whole",
    ),
    ("planner twice", SWEEP + '"planner.method" = ["orbit"]\n', "planner.method is already given as grid.planner"),
    ("TOML syntax", SWEEP + "runs = \n", "TOML syntax error"),
    ("unknown scenario", SWEEP.replace('"default"', '"nowhere.toml"'), "nowhere.toml: no such scenario file"),
]


@pytest.mark.parametrize("text, needle", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_sweep_file_is_one_line_exit_2_and_writes_nothing(tmp_path, text, needle):
    path = write(tmp_path, text)
    out = tmp_path / "out"
    code, stdout, stderr = invoke(["sweep", str(path), "--out", str(out), "--no-progress"])
    assert code == 2 and stdout == ""
    assert stderr.count("\n") == 1 and stderr.startswith("foxhunt: error: "), stderr
    assert needle in stderr, stderr
    if "no such scenario" not in needle:
        assert str(path) in stderr  # names the sweep file
    assert not out.exists()


SIZES = [
    (
        "huge grid value",
        SWEEP.replace("[1e-8, 3e-8]", f'[1e-8, "{"q" * 1_000_000}"]'),
        'grid."measurement.sigma_toa" = "'
        + "q" * 79
        + "... (1000002 characters): measurement.sigma_toa: Input should be a "
        "valid number (got 'qqqq",
    ),
    (
        "huge key",
        SWEEP + f'"{"k" * 1_000_000}" = [1.0]\n',
        'grid."'
        + "k" * 80
        + '"... (1000000 characters) = 1.0: "'
        + "k" * 80
        + '"... (1000000 characters): unknown key',
    ),
    (
        "values listed twice",
        SWEEP.replace("[1e-8, 3e-8]", f'["{"d" * 1_000_000}", "{"d" * 1_000_000}"]'),
        'grid."measurement.sigma_toa": "' + "d" * 79 + "... (1000002 characters) is listed twice",
    ),
    (
        "too many values",
        SWEEP.replace("[1e-8, 3e-8]", "[" + ", ".join(["1e-8"] * 1001) + "]"),
        'grid."measurement.sigma_toa": must have at most 1000 items, got 1001',
    ),
    (
        "too many cells",
        SWEEP + "seed = [" + ", ".join(map(str, range(1000))) + "]\ndt = [1.0, 2.0]\n",
        "grid: 16000 combinations, more than 10000 (each cell is a Monte Carlo study)",
    ),
    ("file over 10 MiB", SWEEP + "#" * (10 * 2**20), "larger than 10 MiB: not a sweep file"),
]


@pytest.mark.parametrize("text, needle", [b[1:] for b in SIZES], ids=[b[0] for b in SIZES])
def test_huge_sweep_input_is_one_short_line(tmp_path, text, needle):
    path = write(tmp_path, text)
    code, stdout, stderr = invoke(["sweep", str(path), "--out", str(tmp_path / "out"), "--no-progress"])
    assert code == 2 and stdout == "" and stderr.count("\n") == 1, stderr[:300]
    assert needle in stderr and len(stderr) < 400, stderr[:500]


def test_scenario_path_is_relative_to_the_sweep_file(tmp_path):
    d = tmp_path / "study"
    d.mkdir()
    text = resources.files("foxhunt").joinpath("scenarios/default.toml").read_text(encoding="utf-8")
    (d / "mine.toml").write_text(text.replace("duration = 300.0", "duration = 4.0"), encoding="utf-8")
    study = sweeps.parse_sweep('scenario = "mine.toml"\nruns = 2\n[grid]\nseed = [1, 2]\n', d / "s.toml")
    assert [c.scenario.steps for c in study.cells] == [4, 4] and [c.scenario.seed for c in study.cells] == [1, 2]


def test_sweep_without_dask_is_one_line_exit_2(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed now raises ImportError
    path = write(tmp_path, SWEEP)
    code, _, stderr = invoke(["sweep", str(path), "--out", str(tmp_path / "out"), "--no-progress"])
    assert code == 2 and stderr.count("\n") == 1
    assert "foxhunt sweep needs" in stderr and "pip install 'foxhunt[cluster]'" in stderr, stderr
    assert not (tmp_path / "out").exists()


def test_workers_with_scheduler_is_a_usage_error(tmp_path):
    path = write(tmp_path, SWEEP)
    code, _, stderr = invoke(["sweep", str(path), "--scheduler", "tcp://127.0.0.1:1", "--workers", "2"])
    assert code == 2 and "--workers" in stderr and stderr.count("\n") == 1


def test_unreachable_scheduler_is_one_line_exit_2(tmp_path, monkeypatch):
    monkeypatch.setattr(sweeps, "CONNECT_TIMEOUT", "1s")
    path = write(tmp_path, SWEEP)
    code, _, stderr = invoke(["sweep", str(path), "--scheduler", "tcp://127.0.0.1:9", "--out", str(tmp_path / "o")])
    assert code == 2 and stderr.count("\n") == 1 and "cannot connect to the Dask scheduler" in stderr, stderr


def test_sweep_help_answers_how_to_run_it(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["sweep", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for option in ("--out", "--scheduler", "--workers", "--chunk-size", "--no-progress", "foxhunt[cluster]"):
        assert option in text, option


class _Done:
    """A stand-in for a finished Dask future."""

    def __init__(self, value=None, error=None):
        self.value, self.error = value, error

    def result(self):
        if self.error is not None:
            raise self.error
        return self.value


def test_worker_with_another_version_or_without_foxhunt_is_an_error():
    cell = sweeps.parse_sweep(SWEEP, Path("s.toml")).cells[0]
    sums = object()
    assert sweeps._chunk_result(_Done((sums, 1.0, 2.0, foxhunt.__version__)), cell) == (sums, 1.0, 2.0)
    with pytest.raises(sweeps.SweepError, match="a worker runs foxhunt 0.0.1, this is foxhunt"):
        sweeps._chunk_result(_Done((sums, 1.0, 2.0, "0.0.1")), cell)
    with pytest.raises(sweeps.SweepError, match="installed on every worker"):
        sweeps._chunk_result(_Done(error=ModuleNotFoundError("No module named 'foxhunt'")), cell)


def fake_records(study: sweeps.Sweep) -> list[dict]:
    """Records as run_sweep makes them, with made-up final numbers that identify the cell."""
    return [
        {
            "key": c.key,
            "values": c.values,
            "label": c.label,
            "planner": c.planner,
            "criterion": c.criterion,
            "runs": c.runs,
            "seed": c.scenario.seed,
            "summary": {"final_rmse": float(i), "final_bound": i + 0.5},
        }
        for i, c in enumerate(study.cells)
    ]


def test_figure_series_put_every_cell_at_its_place():
    text = SWEEP.replace('criterion = ["D", "A"]', 'criterion = ["D"]\n"uav.speed" = [50.0, 30.0]')
    study = sweeps.parse_sweep(text, Path("s.toml"))
    records = fake_records(study)  # cells: sigma x speed x (gradient-D, straight)
    x, ticks, series, styles = sweeps.figure_series(study, records, "uav.speed")
    assert list(x) == [30.0, 50.0] and ticks == ["30.0", "50.0"]  # numeric, sorted; labelled as written
    assert set(series) == {
        f"{lab}, measurement.sigma_toa={s}" for lab in ("gradient-D", "straight") for s in ("1e-08", "3e-08")
    }
    for r in records:
        name = f"{r['label']}, measurement.sigma_toa={json.dumps(r['values']['measurement.sigma_toa'])}"
        j = list(x).index(r["values"]["uav.speed"])
        assert series[name][0][j] == r["summary"]["final_rmse"] and series[name][1][j] == r["summary"]["final_bound"]
    assert styles["gradient-D, measurement.sigma_toa=1e-08"] == (0, "-")
    assert styles["straight, measurement.sigma_toa=3e-08"] == (1, "--")
    # a key with list values is categorical; with only planner x criterion, x is the configuration
    cat = sweeps.parse_sweep('runs = 1\n[grid]\n"prior.mean" = [[1.0, 2.0], [0.0, 0.0]]\n', Path("c.toml"))
    x, ticks, series, _ = sweeps.figure_series(cat, fake_records(cat), "prior.mean")
    assert list(x) == [0.0, 1.0] and ticks == ["[0.0, 0.0]", "[1.0, 2.0]"]
    assert list(series["gradient-D"][0]) == [1.0, 0.0]
    only = sweeps.parse_sweep('runs = 1\n[grid]\nplanner = ["gradient", "orbit"]\n', Path("o.toml"))
    x, ticks, series, _ = sweeps.figure_series(only, fake_records(only), "config")
    assert ticks == ["gradient-D", "orbit"] and list(series["final"][0]) == [0.0, 1.0]


GEODETIC = """
duration = 6.0
dt = 1.0
[origin]
latitude = 47.0
longitude = 8.0
altitude = 400.0
[emitter]
latlon = [47.07, 8.08]
[prior]
latlon = [47.05, 8.06]
std = 3000.0
[measurement]
sigma_toa = 1e-8
[[uav]]
latlon = [47.01, 8.02]
altitude = 1000.0
[[uav]]
position = [2000.0, 0.0]
altitude = 1000.0
"""


def test_geodetic_points_are_resolved_again_in_every_cell(tmp_path):
    """A resolved scenario holds latlon and the position it gave; a new origin or altitude must
    move the position, and a position set in the grid must win over the latlon."""
    (tmp_path / "geo.toml").write_text(GEODETIC, encoding="utf-8")
    text = (
        'scenario = "geo.toml"\nruns = 1\n[grid]\n"origin.altitude" = [400.0, 0.0]\n'
        '"uav.altitude" = [1000.0, 3000.0]\n"emitter.position" = [[6000.0, 8000.0]]\n'
    )
    study = sweeps.parse_sweep(text, tmp_path / "s.toml")
    assert len(study.cells) == 4
    raw = tomllib.loads(GEODETIC)
    for cell in study.cells:
        want = json.loads(json.dumps(raw))
        want["origin"]["altitude"] = cell.values["origin.altitude"]
        for u in want["uav"]:
            u["altitude"] = cell.values["uav.altitude"]
        want["emitter"] = {"position": [6000.0, 8000.0]}
        expected = scenario.validate_scenario(want)  # straight from the latlon, never resolved before
        assert cell.scenario.uav[0].position == expected.uav[0].position
        assert cell.scenario.prior.mean == expected.prior.mean
        assert cell.scenario.emitter.position == [6000.0, 8000.0] and cell.scenario.emitter.latlon is None
    moved = {tuple(c.scenario.uav[0].position) for c in study.cells}
    assert len(moved) == 4  # each origin height and UAV altitude puts the latlon elsewhere in x, y


# --------------------------------------------------------------------------- robustness


def test_failed_sweep_keeps_finished_cells_and_the_previous_table_figures_and_record(swept, tmp_path, monkeypatch):
    """Cells are resumable, so they stay; sweep.csv, sweep.json and the figures change together or not."""
    import shutil

    study, full_out, _ = swept
    out = tmp_path / "out"
    shutil.copytree(full_out, out)
    (out / "sweep.csv").write_text("previous table\n", encoding="utf-8")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(sweeps, "write_figures", fail)  # after sweep.csv, before sweep.json
    with pytest.raises(OSError, match="disk full"):
        sweeps.run_sweep(study, out, None, progress=False)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no temporary folder left


def test_tasks_are_submitted_in_a_window_not_all_at_once(tmp_path, monkeypatch):
    """One future per chunk up front was unbounded (runs = 1e12: 1e9 futures); the window is
    4 tasks per worker thread, topped up as they finish."""
    study = sweeps.parse_sweep(SWEEP.replace("runs = 7", "runs = 40"), tmp_path / "s.toml")
    in_flight, most = set(), [0]

    class Future:
        def __init__(self, key, result):
            self.key, self._result = key, result

        def result(self):
            in_flight.discard(self.key)
            return self._result

        def release(self):
            pass

    class Client:
        def nthreads(self):
            return {"w1": 1}

        def submit(self, fn, *args, key, pure):
            in_flight.add(key)
            most[0] = max(most[0], len(in_flight))
            return Future(key, fn(*args))

    class AsCompleted:  # distributed.as_completed over finished futures, in submission order
        def __init__(self):
            self.queue = []

        def add(self, f):
            self.queue.append(f)

        def __iter__(self):
            while self.queue:
                yield self.queue.pop(0)

    monkeypatch.setattr(distributed, "as_completed", AsCompleted)
    done = sweeps.run_sweep(study, tmp_path / "out", Client(), chunk_size=1, progress=False)
    assert done.computed == N_CELLS and most[0] == 4  # 6 cells x 40 chunks, at most 4 at a time
    assert (tmp_path / "out" / "sweep.csv").is_file()


def test_workers_beyond_the_cores_are_capped_with_a_warning(tmp_path, monkeypatch):
    """--workers 1000 started 155 worker processes of 125 MB."""
    seen = []

    @contextlib.contextmanager
    def fake_client(scheduler, workers):
        seen.append(workers)
        yield None

    monkeypatch.setattr(sweeps, "usable_cores", lambda: 2)
    monkeypatch.setattr(sweeps, "dask_client", fake_client)
    monkeypatch.setattr(sweeps, "run_sweep", lambda *a: sweeps.SweepRun([], 0, 0, 0.0))
    path = write(tmp_path, SWEEP)
    for workers in ("1000", "2", "1"):
        code, _, err = invoke(["sweep", str(path), "--out", str(tmp_path / "o"), "--workers", workers])
        assert code == 0
        assert err == (
            "foxhunt sweep: warning: --workers 1000 is more than the 2 cores; using 2\n" if workers == "1000" else ""
        )
    assert seen == [2, 2, 1]


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


# One short cell, then a long one: the short cell's record (DIR/cells/KEY/cell.json) is the sign
# that the workers are at work, with the long cell's runs (seconds each) still to come.
SHORT_THEN_LONG = """
scenario = "default"
runs = 20
seed = 5

[grid]
duration = [4.0, 2000.0]
planner = ["gradient"]
"""


def _sweep_process(tmp_path: Path, text: str, *args: str) -> subprocess.Popen:
    path = write(tmp_path, text)
    src = str(Path(cli.__file__).resolve().parents[2])
    return subprocess.Popen(
        [sys.executable, "-m", "foxhunt", "sweep", str(path), "--out", str(tmp_path / "o"), "--no-progress", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": src},
    )


def _wait_for(what: str, ready, proc: subprocess.Popen | None = None, timeout: float = 300.0, poll: float = 0.05):
    """ready()'s first true value, polled (while proc runs); the deadline is for a hang, not a speed."""
    deadline = time.monotonic() + timeout
    while not (value := ready()):
        assert proc is None or proc.poll() is None, f"the sweep ended before {what}: {proc.communicate()}"
        assert time.monotonic() < deadline, f"no {what} within {timeout:g} s"
        time.sleep(poll)
    return value


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
@pytest.mark.parametrize(
    "sig, when", [("SIGTERM", "starting"), ("SIGTERM", "working"), ("SIGINT", "working"), ("SIGKILL", "working")]
)
def test_local_workers_exit_with_the_sweep_process(tmp_path, sig, when):
    """SIGTERM is handled as Ctrl-C: one line, exit 130, no sweep files, also while the cluster
    starts ("starting": as soon as both worker processes exist); on SIGKILL the workers exit too.
    (SIGINT while the cluster starts is ignored, as the workers must inherit ignoring it.)"""
    proc = _sweep_process(tmp_path, SHORT_THEN_LONG, "--workers", "2", "--chunk-size", "1")
    try:
        children = _wait_for(
            "two workers and the resource tracker", lambda: c if len(c := _children(proc.pid)) >= 3 else None, proc
        )
        if when == "working":
            _wait_for("the short cell", lambda: list((tmp_path / "o" / "cells").glob("*/cell.json")), proc)
        proc.send_signal(getattr(signal, sig))
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    if sig == "SIGKILL":
        assert proc.returncode == -signal.SIGKILL
    else:
        assert proc.returncode == 130, err
        assert err.splitlines() == ["foxhunt: interrupted"], err  # no traceback, no leaked semaphore
    _wait_for("end of the workers", lambda: not any(Path(f"/proc/{c}").exists() for c in children))
    assert not (tmp_path / "o" / "sweep.csv").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


@pytest.mark.slow
def test_a_sweep_beside_another_dask_does_not_want_its_dashboard_port(tmp_path):
    """Port 8787 (Dask's dashboard) taken, as by any other Dask on the machine: the sweep's local
    cluster binds none of its own fixed ports, so distributed has nothing to warn about."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as held:
        try:
            held.bind(("127.0.0.1", 8787))
            held.listen()
        except OSError:  # taken already: held by someone else all the same
            pass
        proc = _sweep_process(tmp_path, SWEEP, "--workers", "1")
        out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert f"{N_CELLS} cells ({N_CELLS} computed" in out
    assert "already in use" not in err and err == "", err
