"""Tests of the command line (SPEC section 6): run, montecarlo, demo, errors, help, entry points."""

from __future__ import annotations

import contextlib
import io as stdio
import json
import math
import re
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

import foxhunt
from foxhunt.apps import cli
from foxhunt.scenario import load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import Problem, simulate, toa_noise

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TRAJECTORY_HEADER_2 = [
    "k",
    "t",
    "uav1_x",
    "uav1_y",
    "uav1_z",
    "uav1_heading",
    "uav2_x",
    "uav2_y",
    "uav2_z",
    "uav2_heading",
    "z2",
    "est_x",
    "est_y",
    "cov_xx",
    "cov_xy",
    "cov_yy",
    "true_x",
    "true_y",
    "criterion",
    "bound",
    "flags",
]
METRICS_HEADER = ["k", "t", "rmse", "bound", "anees", "mean_sqrt_trace_p"]
K = 20  # steps of the short scenario (duration 20 s, dt 1 s)


def default_text() -> str:
    return resources.files("foxhunt").joinpath("scenarios/default.toml").read_text(encoding="utf-8")


def short_text(**replace: str) -> str:
    text = default_text()
    assert text.count("duration = 300.0") == 1
    text = text.replace("duration = 300.0", "duration = 20.0")
    for old, new in replace.items():
        assert text.count(old) == 1
        text = text.replace(old, new)
    return text


def invoke(argv: list[str]) -> tuple[int, str, str]:
    """cli.main in-process with stdout/stderr captured (for module-scoped fixtures)."""
    out, err = stdio.StringIO(), stdio.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, out.getvalue(), err.getvalue()


def read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    lines = path.read_text(encoding="utf-8").splitlines()
    rows = [line.split(",") for line in lines]
    return rows[0], rows[1:]


def column(header: list[str], rows: list[list[str]], name: str) -> list[str]:
    j = header.index(name)
    return [r[j] for r in rows]


def floats(header, rows, name) -> np.ndarray:
    return np.array([float(c) for c in column(header, rows, name)])


def is_png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == PNG_MAGIC and path.stat().st_size > 1000


@pytest.fixture(scope="module")
def scen(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("scen") / "short.toml"
    path.write_text(short_text(), encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def problem(scen) -> Problem:
    return problem_from_scenario(load_scenario(scen))


@pytest.fixture(scope="module")
def run_default(scen, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    code, stdout, stderr = invoke(["run", str(scen), "--out", str(out)])
    assert code == 0, stderr
    header, rows = read_csv(out / "trajectory.csv")
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    return out, header, rows, summary, stdout, stderr


# --------------------------------------------------------------------------- run


def test_run_trajectory_header_and_rows(run_default):
    _, header, rows, _, _, _ = run_default
    assert header == TRAJECTORY_HEADER_2
    assert len(rows) == K + 1
    assert all(len(r) == len(header) for r in rows)
    assert column(header, rows, "k") == [str(k) for k in range(K + 1)]
    np.testing.assert_array_equal(floats(header, rows, "t"), np.arange(K + 1) * 1.0)


def test_run_row0_is_the_start_and_the_prior(run_default):
    _, header, rows, _, _, _ = run_default
    row0 = dict(zip(header, rows[0]))
    assert row0["z2"] == "" and row0["criterion"] == "" and row0["flags"] == ""
    assert [float(row0[c]) for c in ("uav1_x", "uav1_y", "uav1_z", "uav2_x", "uav2_y", "uav2_z")] == [
        0.0,
        0.0,
        1000.0,
        2000.0,
        0.0,
        1000.0,
    ]
    assert float(row0["uav1_heading"]) == pytest.approx(90.0, abs=1e-12)
    assert float(row0["uav2_heading"]) == pytest.approx(90.0, abs=1e-12)
    assert [float(row0[c]) for c in ("est_x", "est_y")] == [5000.0, 5000.0]
    assert [float(row0[c]) for c in ("cov_xx", "cov_xy", "cov_yy")] == [9.0e6, 0.0, 9.0e6]
    assert float(row0["bound"]) == pytest.approx(math.sqrt(2 * 9.0e6), rel=1e-12)  # sqrt(trace P0)


def test_run_later_rows_have_measurements_and_valid_flags(run_default):
    _, header, rows, _, _, _ = run_default
    for r in rows[1:]:
        row = dict(zip(header, r))
        for c in ("z2", "criterion", "bound", "est_x", "est_y", "cov_xx", "cov_xy", "cov_yy"):
            assert math.isfinite(float(row[c])), (c, row)
        assert float(row["cov_xx"]) > 0 and float(row["cov_yy"]) > 0
    assert set(column(header, rows, "flags")) <= {"", "infeasible"}
    assert set(column(header, rows, "true_x")) == {"6000.0"}
    assert set(column(header, rows, "true_y")) == {"8000.0"}


def test_run_positions_follow_headings_and_turn_limits(run_default):
    _, header, rows, _, _, _ = run_default
    for i in (1, 2):
        xy = np.stack([floats(header, rows, f"uav{i}_x"), floats(header, rows, f"uav{i}_y")], axis=1)
        psi = np.deg2rad(floats(header, rows, f"uav{i}_heading"))
        step = np.diff(xy, axis=0)
        # Row k's position = row k-1's + v T [cos psi_k, sin psi_k], v T = 40 m.
        np.testing.assert_allclose(step, 40.0 * np.stack([np.cos(psi[1:]), np.sin(psi[1:])], axis=1), atol=1e-9)
        turn = np.angle(np.exp(1j * np.diff(psi)))
        assert np.all(np.abs(turn) <= np.deg2rad(6.0) + 1e-12)


def test_run_z_is_the_range_difference_at_the_rows_positions(run_default, problem):
    _, header, rows, _, _, _ = run_default
    truth = np.array([6000.0, 8000.0])

    def slant(i):
        xy = np.stack([floats(header, rows, f"uav{i}_x"), floats(header, rows, f"uav{i}_y")], axis=1)[1:]
        return np.sqrt(np.sum((xy - truth) ** 2, axis=1) + (floats(header, rows, f"uav{i}_z")[1:] - 0.0) ** 2)

    n = toa_noise(problem, [0])[0]  # (K, N) seconds
    expected = slant(1) - slant(2) + 299792458.0 * (n[:, 0] - n[:, 1])
    np.testing.assert_allclose(floats(header, rows[1:], "z2"), expected, rtol=0, atol=1e-6)


def test_run_summary_has_the_resolved_scenario_and_final_numbers(run_default, scen):
    _out, header, rows, summary, _, _ = run_default
    assert summary["scenario"] == load_scenario(scen).to_dict()
    sc = summary["scenario"]
    assert sc["duration"] == 20.0
    assert sc["propagation_speed"] == 299792458.0
    assert sc["emitter"]["altitude"] == 0.0
    assert sc["estimator"]["process_noise"] == 0.0
    assert sc["planner"] == {
        "method": "gradient",
        "criterion": "D",
        "grid": 9,
        "sweeps": 3,
        "horizon": 5,
        "iterations": 8,
        "deadline": None,
        "path_weight": 1.0,
        "localize_weight": 0.0,
        "localize_radius": 50.0,
    }
    assert summary["seed"] == 0
    assert summary["version"] == foxhunt.__version__
    last = dict(zip(header, rows[-1]))
    err = math.hypot(float(last["est_x"]) - float(last["true_x"]), float(last["est_y"]) - float(last["true_y"]))
    assert summary["final_error"] == pytest.approx(err, rel=1e-12)
    assert summary["final_sqrt_trace_p"] == pytest.approx(
        math.sqrt(float(last["cov_xx"]) + float(last["cov_yy"])), rel=1e-12
    )
    assert summary["final_bound"] == float(last["bound"])
    assert summary["run_time"] > 0 and math.isfinite(summary["run_time"])


def test_run_writes_png_plots(run_default):
    out = run_default[0]
    assert is_png(out / "trajectory.png")
    assert is_png(out / "error.png")


def test_run_output_folder_has_no_leftovers(run_default):
    out = run_default[0]
    assert {p.name for p in out.iterdir()} == {"trajectory.csv", "summary.json", "trajectory.png", "error.png"}


def test_run_estimates_equal_the_simulation(run_default, problem):
    _, header, rows, _, _, _ = run_default
    tr = simulate(problem, "gradient", "D", [0]).kept_trajectories()
    est = np.stack([floats(header, rows, "est_x"), floats(header, rows, "est_y")], axis=1)
    np.testing.assert_array_equal(est, tr.est[0])
    np.testing.assert_array_equal(floats(header, rows, "bound"), tr.bound[0])


def test_run_overrides_are_applied_and_recorded(scen, tmp_path, capsys):
    out = tmp_path / "out"
    code = cli.main(["run", str(scen), "--out", str(out), "--planner", "orbit", "--criterion", "A", "--seed", "3"])
    assert code == 0
    capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert {k: summary["scenario"]["planner"][k] for k in ("method", "criterion")} == {
        "method": "orbit",
        "criterion": "A",
    }
    assert summary["scenario"]["seed"] == 3
    assert summary["seed"] == 3
    # ... and actually used: the CSV is the orbit/A run of seed 3.
    sc = load_scenario(scen).with_overrides(planner={"method": "orbit", "criterion": "A"}, seed=3)
    tr = simulate(problem_from_scenario(sc), "orbit", "A", [0]).kept_trajectories()
    header, rows = read_csv(out / "trajectory.csv")
    np.testing.assert_array_equal(floats(header, rows, "est_x"), tr.est[0, :, 0])
    np.testing.assert_array_equal(floats(header, rows, "uav1_x"), tr.positions[0, :, 0, 0])


def test_run_index_equals_that_run_of_a_batch(scen, problem, tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main(["run", str(scen), "--out", str(out), "--run-index", "2"]) == 0
    capsys.readouterr()
    header, rows = read_csv(out / "trajectory.csv")
    batch = simulate(problem, "gradient", "D", [0, 1, 2, 3]).kept_trajectories()
    est_x = [float(c) for c in column(header, rows, "est_x")]
    est_y = [float(c) for c in column(header, rows, "est_y")]
    assert est_x == batch.est[2, :, 0].tolist()
    assert est_y == batch.est[2, :, 1].tolist()
    assert est_x != batch.est[0, :, 0].tolist()  # another run's noise really was used


@pytest.mark.slow
def test_run_flags_infeasible_steps(tmp_path, capsys):
    # A box the UAVs cannot stay inside: heading north at 40 m/s, it is left after a few steps.
    scen = tmp_path / "boxed.toml"
    scen.write_text(
        short_text(
            **{"# area = [[-5000.0, -5000.0], [20000.0, 20000.0]]": "area = [[-100.0, -100.0], [2100.0, 100.0]]"}
        ),
        encoding="utf-8",
    )
    out = tmp_path / "out"
    assert cli.main(["run", str(scen), "--out", str(out)]) == 0
    capsys.readouterr()
    header, rows = read_csv(out / "trajectory.csv")
    flags = column(header, rows, "flags")
    tr = simulate(problem_from_scenario(load_scenario(scen)), "gradient", "D", [0]).kept_trajectories()
    assert flags == ["infeasible" if f else "" for f in tr.infeasible[0]]
    assert flags[0] == "" and "infeasible" in flags


# --------------------------------------------------------------------------- montecarlo


@pytest.fixture(scope="module")
def mc(scen, tmp_path_factory):
    out = tmp_path_factory.mktemp("mc") / "out"
    code, stdout, stderr = invoke(
        [
            "montecarlo",
            str(scen),
            "--runs",
            "5",
            "--planner",
            "gradient",
            "straight",
            "--criterion",
            "D",
            "A",
            "--no-progress",
            "--out",
            str(out),
        ]
    )
    assert code == 0, stderr
    return out, stdout, stderr


MC_CONFIGS = {"gradient-D": ("gradient", "D"), "gradient-A": ("gradient", "A"), "straight": ("straight", "D")}


def test_montecarlo_writes_one_metrics_file_per_config(mc):
    out = mc[0]
    assert {p.name for p in out.iterdir() if p.is_dir()} == set(MC_CONFIGS)
    for name in MC_CONFIGS:
        header, rows = read_csv(out / name / "metrics.csv")
        # the SPEC columns first, in order; added columns (never renamed) after them
        assert (out / name / "metrics.csv").read_text(encoding="utf-8").splitlines()[0] == (
            "k,t,rmse,bound,anees,mean_sqrt_trace_p,rejected"
        )
        assert len(rows) == K + 1
        assert column(header, rows, "k") == [str(k) for k in range(K + 1)]
        np.testing.assert_array_equal(floats(header, rows, "t"), np.arange(K + 1) * 1.0)


def test_montecarlo_metrics_equal_the_simulated_runs(mc, problem):
    out = mc[0]
    truth = problem.world.truth
    for name, (planner, criterion) in MC_CONFIGS.items():
        header, rows = read_csv(out / name / "metrics.csv")
        tr = simulate(problem, planner, criterion, [0, 1, 2, 3, 4]).kept_trajectories()
        e = tr.est - truth  # (M, K+1, 2)
        rmse = np.sqrt(np.mean(np.sum(e**2, axis=-1), axis=0))
        np.testing.assert_allclose(floats(header, rows, "rmse"), rmse, rtol=1e-12)
        np.testing.assert_allclose(floats(header, rows, "bound"), np.sqrt(np.mean(tr.bound**2, axis=0)), rtol=1e-12)
        trace_p = tr.cov[..., 0, 0] + tr.cov[..., 1, 1]
        np.testing.assert_allclose(
            floats(header, rows, "mean_sqrt_trace_p"), np.mean(np.sqrt(trace_p), axis=0), rtol=1e-12
        )
        nees = np.einsum("mki,mki->mk", e, np.linalg.solve(tr.cov, e[..., None])[..., 0])
        np.testing.assert_allclose(floats(header, rows, "anees"), np.mean(nees, axis=0) / 2, rtol=1e-8)


def test_montecarlo_summary_lists_the_configs(mc, scen):
    out = mc[0]
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    labels = [c["label"] for c in summary["configs"]]
    assert sorted(labels) == sorted(MC_CONFIGS)
    assert summary["scenario"] == load_scenario(scen).to_dict()
    for c in summary["configs"]:
        header, rows = read_csv(out / c["label"] / "metrics.csv")
        assert c["final_rmse"] == float(rows[-1][header.index("rmse")])


def test_montecarlo_plots_table_and_no_progress(mc):
    out, stdout, stderr = mc
    assert is_png(out / "rmse_vs_bound.png")
    assert is_png(out / "trajectories.png")
    for name in MC_CONFIGS:
        assert re.search(rf"(?<![\w-]){re.escape(name)}(?![\w-])", stdout), stdout
    assert stderr == ""  # --no-progress: no bar


# --------------------------------------------------------------------------- demo

DEMO_LABELS = [
    "gradient-D",
    "gradient-A",
    "gradient-E",
    "straight",
    "toward",
    "orbit",
    "gradient-D-ekf",
    "mission-D",
    "clairvoyant-D",
]


@pytest.mark.slow
def test_demo_prints_all_configs_and_writes_plots(tmp_path, capsys):
    out = tmp_path / "demo"
    assert cli.main(["demo", "--runs", "3", "--out", str(out), "--no-progress"]) == 0
    captured = capsys.readouterr()
    table_lines = captured.out.splitlines()
    for name in DEMO_LABELS:
        hits = [ln for ln in table_lines if re.search(rf"(?<![\w-]){re.escape(name)}(?![\w-])", ln)]
        assert len(hits) == 1, (name, captured.out)
    assert is_png(out / "rmse_vs_bound.png")
    assert is_png(out / "trajectories.png")
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert sorted(c["label"] for c in summary["configs"]) == sorted(DEMO_LABELS)
    assert summary["scenario"] == load_scenario("default").to_dict()
    # the default estimator for every row but the paper's own (gradient, D, the EKF)
    assert {c["label"]: c["estimator"] for c in summary["configs"]} == {
        n: "ekf" if n == "gradient-D-ekf" else "gsf" for n in DEMO_LABELS
    }
    # the whole-mission rows after the paper's, on the first min(M, --mission-runs) runs, with the limit's efficiency
    eff = {c["label"]: c for c in summary["configs"]}
    assert [c["label"] for c in summary["configs"]][-3:] == ["gradient-D-ekf", "mission-D", "clairvoyant-D"]
    assert eff["clairvoyant-D"]["efficiency"] == 1.0 and eff["mission-D"]["runs"] == 3
    assert 0 < eff["gradient-D"]["efficiency"] < 1 and eff["gradient-A"]["efficiency"] is None
    assert captured.err == ""


# --------------------------------------------------------------------------- bad input


def bad_scenario(tmp_path: Path) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(short_text(**{"sigma_toa = 1e-8": 'sigma_toa = "small"'}), encoding="utf-8")
    return path


def line_starting(prefix: str) -> int:
    """1-based line number of the short scenario's line that starts with `prefix`."""
    return next(i for i, line in enumerate(short_text().splitlines(), start=1) if line.startswith(prefix))


def syntax_error_scenario(tmp_path: Path) -> Path:
    path = tmp_path / "broken.toml"
    path.write_text(short_text(**{"dt = 1.0": "dt = = 1.0"}), encoding="utf-8")
    return path


# (id, argv builder given (scen, tmp_path, out), raises SystemExit?, text the error line must contain
#  or a function of tmp_path giving it)
BAD_CLI = [
    ("run-bad-scenario", lambda s, t, o: ["run", str(bad_scenario(t)), "--out", o], False, "sigma_toa"),
    (
        "run-toml-syntax",
        lambda s, t, o: ["run", str(syntax_error_scenario(t)), "--out", o],
        False,
        lambda t: f"line {line_starting('dt =')}",
    ),
    ("run-missing-file", lambda s, t, o: ["run", str(t / "missing.toml"), "--out", o], False, "missing.toml"),
    ("run-directory", lambda s, t, o: ["run", str(t), "--out", o], False, lambda t: str(t)),
    (
        "montecarlo-bad-scenario",
        lambda s, t, o: ["montecarlo", str(bad_scenario(t)), "--runs", "2", "--no-progress", "--out", o],
        False,
        "sigma_toa",
    ),
    ("run-unknown-planner", lambda s, t, o: ["run", str(s), "--planner", "teleport", "--out", o], True, "teleport"),
    ("run-unknown-criterion", lambda s, t, o: ["run", str(s), "--criterion", "Q", "--out", o], True, "--criterion"),
    (
        "montecarlo-unknown-planner",
        lambda s, t, o: ["montecarlo", str(s), "--runs", "2", "--planner", "gradient", "teleport", "--out", o],
        True,
        "teleport",
    ),
    ("montecarlo-runs-0", lambda s, t, o: ["montecarlo", str(s), "--runs", "0", "--out", o], True, "--runs"),
    ("montecarlo-runs-abc", lambda s, t, o: ["montecarlo", str(s), "--runs", "abc", "--out", o], True, "--runs"),
    ("montecarlo-runs-missing", lambda s, t, o: ["montecarlo", str(s), "--out", o], True, "--runs"),
    ("run-scenario-missing", lambda s, t, o: ["run", "--out", o], True, "SCENARIO"),
    ("run-negative-seed", lambda s, t, o: ["run", str(s), "--seed", "-1", "--out", o], True, "--seed"),
    ("demo-runs-0", lambda s, t, o: ["demo", "--runs", "0", "--out", o], True, "--runs"),
    ("unknown-command", lambda s, t, o: ["teleport", "--out", o], True, "teleport"),
    ("no-command", lambda s, t, o: [], True, ""),
]


@pytest.mark.parametrize("make_argv, raises, needle", [pytest.param(a, r, n, id=i) for i, a, r, n in BAD_CLI])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(scen, tmp_path, capsys, make_argv, raises, needle):
    out = tmp_path / "out"
    argv = make_argv(scen, tmp_path, str(out))
    if raises:
        with pytest.raises(SystemExit) as ei:
            cli.main(argv)
        assert ei.value.code == 2
    else:
        assert cli.main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].strip(), captured.err
    assert "Traceback" not in captured.err
    if callable(needle):
        needle = needle(tmp_path)
    assert needle in lines[0], lines[0]
    assert captured.out == ""
    assert not out.exists() or not any(out.iterdir())


def test_unwritable_output_is_one_line_exit_2(scen, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder", encoding="utf-8")
    assert cli.main(["run", str(scen), "--out", str(blocker)]) == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1 and "Traceback" not in captured.err
    assert str(blocker) in lines[0]
    assert blocker.read_text(encoding="utf-8") == "not a folder"


# --------------------------------------------------------------------------- help


@pytest.mark.parametrize(
    "command, options",
    [
        ("run", ["SCENARIO", "--out", "--planner", "--criterion", "--seed", "--run-index"]),
        ("montecarlo", ["SCENARIO", "--runs", "--out", "--planner", "--criterion", "--seed", "--no-progress"]),
        ("demo", ["--out", "--runs", "--no-progress"]),
    ],
)
def test_help_of_each_command(command, options, capsys):
    with pytest.raises(SystemExit) as ei:
        cli.main([command, "--help"])
    assert ei.value.code == 0
    text = capsys.readouterr().out
    for opt in options:
        assert opt in text, (command, opt)


def test_top_level_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as ei:
        cli.main(["--help"])
    assert ei.value.code == 0
    text = capsys.readouterr().out
    for command in ("demo", "run", "montecarlo"):
        assert re.search(rf"\b{command}\b", text), command


# --------------------------------------------------------------------------- entry points


@pytest.mark.slow
def test_python_dash_m_foxhunt_run(scen, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "foxhunt", "run", str(scen), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    header, rows = read_csv(out / "trajectory.csv")
    assert header == TRAJECTORY_HEADER_2 and len(rows) == K + 1


@pytest.mark.slow
def test_python_dash_m_foxhunt_bad_input_exit_code(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "foxhunt", "run", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        check=False,
    )
    assert proc.returncode == 2
    assert len(proc.stderr.splitlines()) == 1 and "Traceback" not in proc.stderr


@pytest.mark.slow
def test_installed_console_script_runs_the_cli():
    """The `foxhunt` executable the install put beside this Python answers like the module."""
    exe = Path(sys.executable).with_name("foxhunt")
    proc = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0 and proc.stdout.strip() == f"foxhunt {foxhunt.__version__}"
    bad = subprocess.run(
        [str(exe), "run", "no_such_scenario"], capture_output=True, text=True, timeout=120, check=False
    )
    assert bad.returncode == 2 and "no_such_scenario" in bad.stderr and "Traceback" not in bad.stderr
