"""The workflows of `foxhunt run`, `montecarlo` and `demo`: what they compute, as report objects.

Nothing here writes a file or prints: the command line hands the reports to the output writers
(outputs.writers). A progress factory, where one is taken, is called once with the total work
(and a label) and returns a reporter with tqdm's update(n) and close().
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from foxhunt import geodesy
from foxhunt.scenario import Scenario, load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import metrics
from foxhunt.sim.loop import simulate
from foxhunt.sim.montecarlo import default_chunk_size, label, montecarlo
from foxhunt.sim.problem import Problem
from foxhunt.sim.processes import Workers
from foxhunt.sim.results import SimResult, Trajectories
from foxhunt.sim.summary import RMSE_THRESHOLD, add_efficiency, run_summary, study_row

DEMO_CONFIGS = [
    ("gradient", "D"),
    ("gradient", "A"),
    ("gradient", "E"),
    ("straight", "D"),
    ("toward", "D"),
    ("orbit", "D"),
]
# After the paper's row: the whole-mission planner and the limit, on the first runs only (they
# cost milliseconds per run-step where the one-step planners cost microseconds).
DEMO_MISSION_CONFIGS = [("mission", "D"), ("clairvoyant", "D")]
DEMO_MISSION_RUNS = 10
PAPER_LABEL = "gradient-D-ekf"  # the paper's configuration (gradient, D, the EKF) in the demo

Progress = Callable[..., Any]  # (total, desc) -> a reporter with update(n) and close()


@dataclass
class RunReport:
    """One closed-loop run (`foxhunt run`).

    uav_latlon (K+1, N, 2) and est_latlon (K+1, 2) [deg] with an origin, else None; summary is
    summary.json without its version (the command adds "qgc_plans" when it writes them).
    """

    scenario: Scenario
    problem: Problem
    result: SimResult
    run_index: int
    origin: geodesy.Origin | None
    uav_latlon: np.ndarray | None
    est_latlon: np.ndarray | None
    summary: dict

    @property
    def trajectories(self) -> Trajectories:
        tr = self.result.trajectories
        assert tr is not None  # simulate keeps them by default
        return tr

    @property
    def label(self) -> str:
        return label(self.scenario.planner.method, self.scenario.planner.criterion)

    @property
    def title(self) -> str:
        return f"{self.scenario.name}: {self.label}, run {self.run_index}"


def run_once(
    sc: Scenario, problem: Problem, run_index: int, progress: Callable[[int], None] | None = None
) -> RunReport:
    """Run `run_index` of the scenario's planner and criterion on `problem` (= problem_from_scenario(sc));
    progress(n) after every n steps."""
    res = simulate(problem, sc.planner.method, sc.planner.criterion, [run_index], progress=progress)
    tr = res.trajectories
    assert tr is not None
    origin = sc.geodetic_origin()
    world = problem.world
    summary = {"scenario": sc.to_dict(), "seed": sc.seed, "run_index": run_index, **run_summary(res, problem)}
    uav_ll = est_ll = None
    if origin is not None:
        uav_ll, est_ll = geodesy.tracks_latlon(
            tr.positions[0], world.fleet.altitude, tr.est[0], world.emitter_altitude, origin
        )
        summary["final_estimate_lat"], summary["final_estimate_lon"] = (float(v) for v in est_ll[-1])
    return RunReport(sc, problem, res, run_index, origin, uav_ll, est_ll, summary)


@dataclass
class StudyReport:
    """A Monte Carlo study (`foxhunt montecarlo`, `foxhunt demo`).

    rows: study_row per configuration (label, metrics_file, ...), in the table's order; tables:
    label -> its per-step metrics table; panels: "<label> (run 0)" -> (positions (K+1, N, 2),
    est (K+1, 2), cov (K+1, 2, 2)) of run 0; runs_file and run_time are filled in by the command
    (the --save-runs file, the whole command's seconds).
    """

    scenario: Scenario
    problem: Problem
    runs: int
    chunk_size: int
    rows: list[dict]
    tables: dict[str, dict[str, np.ndarray]]
    panels: dict[str, tuple]
    runs_file: str | None = None
    run_time: float | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def anees_interval(self) -> tuple[float, float]:
        return metrics.anees_interval(self.runs)

    @property
    def summary(self) -> dict:
        """summary.json without its version."""
        sc = self.scenario
        return {
            "scenario": sc.to_dict(),
            "seed": sc.seed,
            "runs": self.runs,
            "chunk_size": self.chunk_size,
            "runs_file": self.runs_file,
            "anees_95_interval": list(self.anees_interval),
            "configs": self.rows,
            "run_time": self.run_time,
        }


def study_chunk_size(problem: Problem, chunk_size: int | None, keep_trajectories: bool) -> int:
    """The runs simulated at once: chunk_size, or the memory's choice."""
    return chunk_size or default_chunk_size(problem, keep_trajectories=keep_trajectories)


def _config_study(
    problem: Problem,
    config: tuple[str, str],
    runs: int,
    chunk_size: int,
    backend: str,
    panel: bool,
    *,
    progress: Callable[[int], None] | None,
) -> tuple[SimResult, tuple | None]:
    """One configuration of a study (montecarlo_study's task): its result over runs 0..runs-1 and,
    with panel, run 0's (positions, est, cov) for the trajectory panels: from the batch on numpy,
    else run 0 again alone (the same bits)."""
    kept = panel and backend == "numpy"
    res = montecarlo(
        problem, [config], runs, progress=progress, chunk_size=chunk_size, backend=backend, keep_first=kept
    )[0]
    if not panel:
        return res, None
    return res, _panel(res.kept_trajectories() if kept else simulate(problem, *config, [0]).kept_trajectories())


def _panel(tr: Trajectories) -> tuple:
    """A trajectory panel: run 0's (positions (K+1, N, 2), est (K+1, 2), cov (K+1, 2, 2))."""
    return tr.positions[0], tr.est[0], tr.cov[0]


def montecarlo_study(
    sc: Scenario,
    problem: Problem,
    configs: list[tuple[str, str]],
    runs: int,
    chunk_size: int,
    progress: Progress | None = None,
    backend: str = "numpy",
    paper: bool = False,
    after: tuple[list, int] | None = None,
    on_chunk: Callable[[SimResult], None] | None = None,
    jobs: int = 1,
    workers: Workers | None = None,
) -> StudyReport:
    """Runs 0..runs-1 of every configuration on common random numbers; the trajectory panels are run
    0 of each batch (with --backend numba run 0 again alone on numpy, which is the same to ~1e-12).

    paper: also the paper's configuration (gradient, D, the EKF) on the same runs, as gradient-D-ekf;
    after: (configs, R), configurations run on the first R runs only, listed last; on_chunk(result):
    every chunk of the main configurations (then on numpy, keeping the trajectories, in this process).
    jobs: processes, one configuration each at a time, the `after` ones (the costly whole-mission
    planners) first; the same numbers for any jobs; workers: a sim.processes.Workers to run them on
    instead (its jobs).
    """
    ekf = None
    if paper and problem.estimation.method != "ekf":
        ekf = problem_from_scenario(sc.with_overrides(estimator={"method": "ekf"}))
    late, late_runs = after or ([], 0)
    total = ((len(configs) + (ekf is not None)) * runs + len(late) * late_runs) * problem.steps
    desc = f"{len(configs) + (ekf is not None) + len(late)} configs x {runs} runs"
    bar = progress(total, desc) if progress is not None else None
    update = None if bar is None else bar.update
    # (problem, config, runs, label suffix, panel) in the table's order
    parts = [(problem, c, runs, "", True) for c in configs]
    parts += [] if ekf is None else [(ekf, ("gradient", "D"), runs, "-ekf", False)]
    parts += [(problem, c, late_runs, "", True) for c in late]
    try:
        if on_chunk is None:
            with nullcontext(workers) if workers is not None else Workers(jobs) as pool:
                # the whole-mission configurations first: on several jobs the longest tasks start first
                first = len(configs) + (ekf is not None)
                order = [*range(first, len(parts)), *range(first)] if pool.jobs > 1 else list(range(len(parts)))
                tasks = [(_config_study, (*parts[i][:3], chunk_size, backend, parts[i][4])) for i in order]
                got = pool.run(tasks, update)
            done = [got[order.index(i)] for i in range(len(parts))]
        else:  # the chunks stream to on_chunk here; they keep their trajectories, run 0's the panel
            results = montecarlo(
                problem, configs, runs, progress=update, chunk_size=chunk_size, on_chunk=on_chunk, keep_first=True
            )
            done = [(r, _panel(r.kept_trajectories())) for r in results]
            done += [
                _config_study(*part[:3], chunk_size, backend, part[4], progress=update)
                for part in parts[len(configs) :]
            ]
    finally:
        if bar is not None:
            bar.close()
    rows, tables, warnings = [], {}, []
    panels = {}
    for (res, panel), (pr, _, _, suffix, _) in zip(done, parts):
        row = study_row(res, pr)
        if row.get("height_warning"):
            warnings.append(f"{row['label']}: {row['height_warning']}")
        if panel is not None:
            panels[f"{row['label']} (run 0)"] = panel
        row["label"] += suffix
        tables[row["label"]] = res.sums.table(problem.dt)
        row["metrics_file"] = f"{row['label']}/metrics.csv"
        rows.append(row)
    add_efficiency(rows)
    return StudyReport(sc, problem, runs, chunk_size, rows, tables, panels, warnings=warnings)


def demo_scenario() -> Scenario:
    return load_scenario("default")


def demo_configs(runs: int, mission_runs: int) -> tuple[list[tuple[str, str]], tuple[list, int] | None]:
    """The demo's configurations and its whole-mission rows (configs, R) on the first R runs (None
    when R is 0)."""
    return DEMO_CONFIGS, (DEMO_MISSION_CONFIGS, min(runs, mission_runs)) if mission_runs else None


def study_labels(configs: Sequence[tuple[str, str]], after: tuple[list, int] | None, paper: bool) -> list[str]:
    """Every configuration's label in a study, as its rows will have them."""
    return [label(p, c) for p, c in [*configs, *(after[0] if after else [])]] + [PAPER_LABEL] * paper


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def format_table(rows: list[dict], threshold: float = RMSE_THRESHOLD) -> str:
    """The comparison table (Markdown) of `study_row` rows."""
    key = metrics.first_time_key(threshold)
    head = [
        "config",
        "estimator",
        "runs",
        "final RMSE [m]",
        "final bound [m]",
        "RMSE/bound",
        "efficiency",
        "final ANEES",
        f"first t RMSE<{threshold:g} m [s]",
        "plan [µs/run-step]",
        "plan [ms/step]",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---:" if i else ":---" for i in range(len(head))) + "|"]
    for r in rows:
        cells = [
            r["label"],
            r["estimator"],
            str(r["runs"]),
            _fmt(r["final_rmse"], ".2f"),
            _fmt(r["final_bound"], ".2f"),
            _fmt(r["final_rmse"] / r["final_bound"], ".2f"),
            _fmt(r.get("efficiency"), ".2f"),
            _fmt(r["final_anees"], ".2f"),
            _fmt(r[key], ".0f"),
            _fmt(r["plan_us_per_run_step"], ".1f"),
            _fmt(r["plan_ms_per_step"], ".2f"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
