"""Robustness: all outputs or none, output paths checked first, bounded memory for
any --runs, the largest run index, SIGTERM like Ctrl-C, progress of `run`, cached numba kernels."""

from __future__ import annotations

import contextlib
import hashlib
import io as stdio
import os
import signal
import subprocess
import sys
import time
import tracemalloc
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from foxhunt.apps import cli, commands
from foxhunt.apps import sweep as sweeps
from foxhunt.flight import flightlog
from foxhunt.outputs import files
from foxhunt.scenario import load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import MAX_RUN_INDEX, fastloop, montecarlo, run_chunks, simulate, standard_normals, studies

SRC = Path(cli.__file__).resolve().parents[2]


def short_scenario(tmp_path: Path, duration: float = 10.0) -> Path:
    text = resources.files("foxhunt").joinpath("scenarios/default.toml").read_text(encoding="utf-8")
    path = tmp_path / "short.toml"
    path.write_text(text.replace("duration = 300.0", f"duration = {duration}"), encoding="utf-8")
    return path


def invoke(argv: list[str]) -> tuple[int, str, str]:
    out, err = stdio.StringIO(), stdio.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, out.getvalue(), err.getvalue()


def digests(folder: Path) -> dict[str, str]:
    """Every file under folder (hidden ones too) -> its SHA-256."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def leftovers(folder: Path) -> list[str]:
    """Temporary files or folders anywhere under folder."""
    return [str(p) for p in folder.rglob(".*") if p.name.endswith((".tmp", ".staged"))]


class Boom(OSError):
    pass


def fail_on_call(n: int, real):
    """A stand-in for `real` that raises Boom on its n-th call (1-based)."""
    calls = []

    def fake(*args, **kwargs):
        calls.append(1)
        if len(calls) == n:
            raise Boom("disk full")
        return real(*args, **kwargs)

    return fake


# --------------------------------------------------------------------------- staged_folder


def test_staged_folder_moves_every_file_in_at_the_end_and_keeps_the_rest(tmp_path):
    out = tmp_path / "out"
    (out / "sub").mkdir(parents=True)
    (out / "old.txt").write_text("old", encoding="utf-8")
    (out / "a.txt").write_text("previous a", encoding="utf-8")
    os.chmod(out / "a.txt", 0o640)
    elsewhere = tmp_path / "other" / "x.bin"
    with files.staged_folder(out) as stage:
        files.write_json(stage.dir / "a.txt", {"a": 1})
        files.write_csv(stage.dir / "sub" / "deep" / "b.csv", ["x"], [[1.5]])
        Path(stage.path(elsewhere)).write_bytes(b"x")
        assert stage.path(out / "c.txt") == stage.dir / "c.txt"
        assert (out / "a.txt").read_text(encoding="utf-8") == "previous a"  # nothing moved yet
        assert not (out / "sub" / "deep").exists() and not elsewhere.exists()
    assert (out / "a.txt").read_text(encoding="utf-8") == '{\n  "a": 1\n}\n'
    assert (out / "a.txt").stat().st_mode & 0o777 == 0o640  # a replaced file keeps its mode
    assert (out / "sub" / "deep" / "b.csv").read_text(encoding="utf-8") == "x\n1.5\n"
    assert (out / "old.txt").read_text(encoding="utf-8") == "old"
    assert elsewhere.read_bytes() == b"x"
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("error", [Boom, KeyboardInterrupt])
def test_staged_folder_on_failure_leaves_out_as_it_was(tmp_path, error):
    out = tmp_path / "out"
    elsewhere = tmp_path / "runs.parquet"
    with pytest.raises(error), files.staged_folder(out) as stage:
        files.write_json(stage.dir / "a.json", {})
        stage.path(elsewhere).write_bytes(b"x")
        raise error()
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # not even `out`


def test_staged_folder_refuses_a_file_and_stage_path_a_folder(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("keep", encoding="utf-8")
    with pytest.raises(NotADirectoryError, match="not a folder"), files.staged_folder(blocker):
        raise AssertionError("not reached")
    with files.staged_folder(tmp_path / "out") as stage:
        with pytest.raises(IsADirectoryError):
            stage.path(tmp_path)
        with pytest.raises(IsADirectoryError):
            stage.path(Path(""))
    assert blocker.read_text(encoding="utf-8") == "keep"


# --------------------------------------------------------------------------- commands


def test_failed_second_run_leaves_the_first_runs_files(tmp_path, monkeypatch):
    scen, out = short_scenario(tmp_path), tmp_path / "out"
    assert invoke(["run", str(scen), "--out", str(out)])[0] == 0
    before = digests(out)
    assert set(before) == {"trajectory.csv", "summary.json", "trajectory.png", "error.png"}
    # the second run (another seed) fails after writing trajectory.csv: at its first figure
    from foxhunt.outputs import plots

    monkeypatch.setattr(plots, "save_figure", fail_on_call(1, plots.save_figure))
    code, _, err = invoke(["run", str(scen), "--out", str(out), "--seed", "7"])
    assert code == 2 and "disk full" in err
    assert digests(out) == before
    assert leftovers(tmp_path) == []


def test_interrupted_run_into_a_new_folder_leaves_no_folder(tmp_path, monkeypatch):
    scen, out = short_scenario(tmp_path), tmp_path / "new"

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(files, "write_json", interrupt)  # summary.json, the last file
    assert invoke(["run", str(scen), "--out", str(out)])[0] == 130
    assert sorted(p.name for p in tmp_path.iterdir()) == ["short.toml"]


def test_failing_montecarlo_writes_no_metrics_without_summary(tmp_path, monkeypatch):
    scen, out, runs_file = short_scenario(tmp_path), tmp_path / "mc", tmp_path / "elsewhere" / "runs.parquet"
    pytest.importorskip("pyarrow")
    monkeypatch.setattr(files, "write_json", fail_on_call(1, files.write_json))  # summary.json, last
    code, _, err = invoke(
        [
            "montecarlo",
            str(scen),
            "--runs",
            "3",
            "--out",
            str(out),
            "--no-progress",
            "--planner",
            "gradient",
            "straight",
            "--save-runs",
            str(runs_file),
        ]
    )
    assert code == 2 and "disk full" in err
    assert not out.exists() and not runs_file.exists()
    assert leftovers(tmp_path) == []


def test_montecarlo_save_runs_outside_out_appears_with_the_rest(tmp_path):
    pytest.importorskip("pyarrow")
    scen, out, runs_file = short_scenario(tmp_path), tmp_path / "mc", tmp_path / "elsewhere" / "r.parquet"
    code, _, err = invoke(
        ["montecarlo", str(scen), "--runs", "2", "--out", str(out), "--no-progress", "--save-runs", str(runs_file)]
    )
    assert code == 0, err
    assert runs_file.is_file() and (out / "summary.json").is_file() and (out / "gradient-D" / "metrics.csv").is_file()
    assert leftovers(tmp_path) == []


def never(*args, **kwargs):
    raise AssertionError("computed before the output paths were checked")


@pytest.mark.parametrize("command", ["run", "montecarlo", "locate", "sweep", "save-runs ''", "save-runs folder"])
def test_bad_output_paths_are_one_line_exit_2_before_any_work(tmp_path, monkeypatch, command):
    scen = short_scenario(tmp_path)
    blocker = tmp_path / "file"
    blocker.write_text("keep", encoding="utf-8")
    for name in ("simulate", "montecarlo"):
        monkeypatch.setattr(studies, name, never)
    monkeypatch.setattr(flightlog, "read_log", never)
    monkeypatch.setattr(sweeps, "run_sweep", never)
    sweep = tmp_path / "s.toml"
    sweep.write_text(f'scenario = "{scen}"\nruns = 2\n[grid]\nseed = [1, 2]\n', encoding="utf-8")
    argv = {
        "run": ["run", str(scen), "--out", str(blocker)],
        "montecarlo": ["montecarlo", str(scen), "--runs", "2", "--out", str(blocker)],
        "locate": ["locate", str(tmp_path / "log.csv"), "--sigma-toa", "1e-8", "--out", str(blocker)],
        "sweep": ["sweep", str(sweep), "--out", str(blocker)],
        "save-runs ''": ["montecarlo", str(scen), "--runs", "2", "--out", str(tmp_path / "o"), "--save-runs", ""],
        "save-runs folder": [
            "montecarlo",
            str(scen),
            "--runs",
            "2",
            "--out",
            str(tmp_path / "o"),
            "--save-runs",
            str(tmp_path),
        ],
    }[command]
    if command.startswith("save-runs"):
        pytest.importorskip("pyarrow")
    code, out, err = invoke(argv)
    assert code == 2 and out == ""
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("foxhunt: error: cannot write output"), err
    assert blocker.read_text(encoding="utf-8") == "keep" and not (tmp_path / "o").exists()
    assert leftovers(tmp_path) == []


# --------------------------------------------------------------------------- any number of runs


def test_run_chunks_are_lazy_for_any_number_of_runs():
    tracemalloc.start()
    try:
        chunks = run_chunks(10**6, 1)  # a list of them took ~60 MB
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2**20 and len(chunks) == 10**6 and chunks[-1] == range(10**6 - 1, 10**6)
    chunks = run_chunks(2**63 - 1, 1000)
    assert len(chunks) == (2**63 - 1 + 999) // 1000
    assert chunks[0] == range(1000) and chunks[-1] == range((len(chunks) - 1) * 1000, 2**63 - 1)
    assert run_chunks(10, 4) == [range(4), range(4, 8), range(8, 10)]
    assert run_chunks(10, 4)[1:] == [range(4, 8), range(8, 10)]
    with pytest.raises(ValueError, match="chunk_size"):
        run_chunks(10, 0)


def test_a_huge_study_starts_in_bounded_memory(tmp_path, monkeypatch):
    """2e6 chunks: a list of them up front took ~100 MB (and 1e8 of them, --runs 1e12, gigabytes)."""
    problem = problem_from_scenario(load_scenario(short_scenario(tmp_path)))
    first = []

    class Started(Exception):
        pass

    def first_chunk(problem, p, c, indices, **kwargs):
        first.append(np.asarray(indices))
        raise Started

    monkeypatch.setattr(sys.modules["foxhunt.sim.montecarlo"], "simulate", first_chunk)  # the module
    tracemalloc.start()
    try:
        with pytest.raises(Started):
            montecarlo(problem, [("gradient", "D")], 2 * 10**6, chunk_size=1)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 5 * 2**20, peak
    assert first[0].tolist() == [0]


def test_the_largest_run_index_runs_and_one_more_is_a_one_line_error(tmp_path):
    problem = problem_from_scenario(load_scenario(short_scenario(tmp_path)))
    res = simulate(problem, "gradient", "D", [MAX_RUN_INDEX, 0])
    assert MAX_RUN_INDEX == 2**63 - 1 and res.run_indices.tolist() == [MAX_RUN_INDEX, 0]
    assert np.isfinite(res.kept_trajectories().est).all()
    last = standard_normals(problem, [MAX_RUN_INDEX])[0]
    assert not np.array_equal(last, standard_normals(problem, [0])[0])
    for argv, name in (
        (["run", "default", "--run-index", str(2**63)], "--run-index"),
        (["montecarlo", "default", "--runs", str(2**63)], "--runs"),
    ):
        with pytest.raises(SystemExit) as ei:
            invoke([*argv, "--out", str(tmp_path / "o")])
        assert ei.value.code == 2
    err = subprocess.run(
        [sys.executable, "-m", "foxhunt", "run", "default", "--run-index", str(2**63)],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(SRC)},
        check=False,
    ).stderr
    assert err.splitlines() == [
        (f"foxhunt run: error: argument --run-index: must be at most {2**63 - 1}, got {2**63} (see --help)")
    ]


# --------------------------------------------------------------------------- SIGTERM


def test_sigterm_is_like_ctrl_c_exit_130_and_no_temporary_files(tmp_path):
    pytest.importorskip("pyarrow")
    out = tmp_path / "mc"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "foxhunt",
            "montecarlo",
            "default",
            "--runs",
            "100000",
            "--out",
            str(out),
            "--save-runs",
            "--no-progress",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(SRC)},
    )
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob("mc/.foxhunt.*.staged/.runs.parquet.*.tmp")):  # the Parquet file is being written
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "foxhunt: interrupted" in err.splitlines() and "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == []


def test_main_restores_the_previous_sigterm_handler(tmp_path):
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(SystemExit):
        invoke(["run"])  # a usage error: before the handler is installed
    assert invoke(["montecarlo", str(tmp_path / "missing.toml"), "--runs", "1"])[0] == 2
    assert signal.getsignal(signal.SIGTERM) is before


# --------------------------------------------------------------------------- progress


def test_run_shows_a_progress_bar_per_step_unless_no_progress(tmp_path, monkeypatch):
    scen = short_scenario(tmp_path, duration=12.0)
    seen = []

    class Bar:
        def __init__(self, total, enabled, what, desc, unit="step"):
            self.args, self.n = (total, enabled, what, desc), 0
            seen.append(self)

        def update(self, n=1):
            self.n += n

        def close(self):
            pass

    monkeypatch.setattr(commands.run, "progress_report", Bar)
    assert invoke(["run", str(scen), "--out", str(tmp_path / "a")])[0] == 0
    assert invoke(["run", str(scen), "--out", str(tmp_path / "b"), "--no-progress", "--run-index", "3"])[0] == 0
    assert [b.args for b in seen] == [(12, True, "foxhunt run", "run 0"), (12, False, "foxhunt run", "run 3")]
    assert [b.n for b in seen] == [12, 12]  # one update per step


@pytest.mark.slow
@pytest.mark.skipif(not fastloop.available(), reason="needs numba")
def test_serial_numba_kernels_are_cached_on_disk(tmp_path):
    """Below 256 runs (the serial kernels) a second process loads the compiled code instead of
    recompiling it (~5 s a call before)."""
    code = (
        "from foxhunt.sim import fastloop, simulate\n"
        "from foxhunt.scenario_to_problem import problem_from_scenario\n"
        "from foxhunt.scenario import load_scenario\n"
        "p = problem_from_scenario(load_scenario('default').with_overrides(duration=5.0, estimator={'method': 'ekf'}))\n"
        "simulate(p, 'gradient', 'D', list(range(10)), keep_trajectories=False, backend='numba')\n"
        "k = (fastloop._closed_loop_serial, fastloop._exponent_range_serial, fastloop._bin_values_serial)\n"
        "print([sum(f.stats.cache_hits.values()) for f in k], [sum(f.stats.cache_misses.values()) for f in k])\n"
        "print(fastloop._closed_loop_serial.py_func.__qualname__, fastloop._closed_loop.py_func.__qualname__)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(SRC), "NUMBA_CACHE_DIR": str(tmp_path)}
    runs = [
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
        for _ in range(2)
    ]
    assert runs[0].splitlines()[0] == "[0, 0, 0] [1, 1, 1]"  # compiled, and stored
    assert runs[1].splitlines() == ["[1, 1, 1] [0, 0, 0]", "_closed_loop_serial _closed_loop"]
