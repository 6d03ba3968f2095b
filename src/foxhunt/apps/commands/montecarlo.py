"""foxhunt montecarlo: many runs of several planners/criteria on common random numbers; and the
study's files, which `demo` shares (write_study)."""

from __future__ import annotations

import argparse
import errno
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

from foxhunt import __version__
from foxhunt.apps import arguments
from foxhunt.apps.progress import progress as progress_report
from foxhunt.outputs import files, writers
from foxhunt.scenario import Scenario, ScenarioError, load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import MAX_CHUNK, configurations, label, processes, studies

NAME = "montecarlo"
SAVE_RUNS_DEFAULT = "runs.parquet"  # --save-runs without FILE: in the output folder
STUDY_OUTPUTS = ["CONFIG/metrics.csv", "rmse_vs_bound.png", "trajectories.png", "summary.json"]


def add_parser(sub) -> argparse.ArgumentParser:
    planners, crits, ests = arguments.planners(), arguments.criteria(), arguments.estimators()
    m = sub.add_parser(
        NAME,
        help="many runs of several planners/criteria on common random numbers",
        description="Monte Carlo runs 0..M-1 of SCENARIO for every planner x criterion (planners that ignore "
        "the criterion run once), all on the same random numbers. Writes DIR/<config>/metrics.csv, "
        "DIR/summary.json and the plots rmse_vs_bound.png and trajectories.png; prints a table.",
    )
    m.add_argument("scenario", metavar="SCENARIO", help="TOML file or built-in scenario name")
    m.add_argument(
        "--runs", type=arguments.run_count, required=True, metavar="M", help="number of runs (at most 2^63 - 1)"
    )
    m.add_argument(
        "--out",
        type=Path,
        default=Path("foxhunt-montecarlo"),
        metavar="DIR",
        help="output folder (default: %(default)s)",
    )
    m.add_argument(
        "--planner",
        nargs="+",
        choices=planners,
        metavar="PLANNER",
        help=f"planners (default: the scenario's); {', '.join(planners)}",
    )
    m.add_argument(
        "--criterion",
        nargs="+",
        choices=crits,
        metavar="CRITERION",
        help=f"criteria (default: the scenario's); {', '.join(crits)}",
    )
    m.add_argument("--seed", type=arguments.non_negative_int, metavar="S", help="overrides the scenario seed")
    m.add_argument(
        "--estimator",
        choices=ests,
        metavar="ESTIMATOR",
        help=f"estimator, overrides [estimator] method ({', '.join(ests)})",
    )
    m.add_argument(
        "--chunk-size",
        type=arguments.positive_int,
        metavar="C",
        help="runs simulated at once (default: chosen for memory, at most "
        f"{MAX_CHUNK}); the results have the same bits for every C",
    )
    m.add_argument(
        "--save-runs",
        nargs="?",
        type=Path,
        const=True,
        metavar="FILE",
        help="write every run's trajectory (trajectory.csv's columns plus config, planner, "
        f"criterion_name, run) to one Parquet file (default: DIR/{SAVE_RUNS_DEFAULT}; inside DIR any "
        "name but the study's own files); "
        "needs pip install 'foxhunt[save]'",
    )
    arguments.add_jobs_argument(m, 1)
    m.add_argument("--no-progress", action="store_true", help="no progress bar")
    arguments.add_backend_argument(m)
    return m


def run(args) -> int:
    if arguments.backend_missing(args.backend):
        return 2
    sc = arguments.with_overrides(load_scenario(args.scenario), seed=args.seed, estimator=args.estimator)
    configs = configurations(args.planner or [sc.planner.method], args.criterion or [sc.planner.criterion])
    if args.save_runs is not None:
        if sc.emitter.motion != "static":
            raise ScenarioError('--save-runs: not for a moving emitter yet ([emitter] motion = "constant_velocity")')
        files.optional_import("pyarrow.parquet", "save", "--save-runs")  # before any work
    write_study(
        sc,
        configs,
        args.runs,
        args.out,
        not args.no_progress,
        args.chunk_size,
        args.save_runs,
        args.backend,
        jobs=args.jobs,
    )
    return 0


def write_study(
    sc: Scenario,
    configs,
    runs: int,
    out: Path,
    progress: bool,
    chunk_size: int | None = None,
    save_runs: Path | bool | None = None,
    backend: str = "numpy",
    paper: bool = False,
    after: tuple[list, int] | None = None,
    jobs: int = 1,
) -> list[dict]:
    """The Monte Carlo study behind `montecarlo` and `demo` (sim.studies.montecarlo_study) and its
    files in out, all or none; prints the table. save_runs: a file, True for DIR/runs.parquet;
    jobs: processes."""
    t_start = time.perf_counter()
    problem = problem_from_scenario(sc)
    chunk_size = studies.study_chunk_size(problem, chunk_size, keep_trajectories=save_runs is not None)
    runs_file = out / SAVE_RUNS_DEFAULT if save_runs is True else save_runs if isinstance(save_runs, Path) else None
    if runs_file is not None:
        _check_runs_file(
            runs_file,
            out,
            [
                "summary.json",
                "rmse_vs_bound.png",
                "trajectories.png",
                *(f"{name}/metrics.csv" for name in studies.study_labels(configs, after, paper)),
            ],
        )
    what = "foxhunt demo" if paper else "foxhunt montecarlo"

    def bar(total: int, desc: str):
        return progress_report(total, progress, what, desc, "run-step")

    # the output paths checked before any run; all files or none
    with files.staged_folder(out) as stage, processes.Workers(jobs) as workers:
        d = stage.dir
        if runs_file is None:
            report = studies.montecarlo_study(
                sc, problem, configs, runs, chunk_size, bar, backend, paper, after, workers=workers
            )
        else:
            meta = {"version": __version__, "scenario": sc.to_dict(), "seed": sc.seed, "runs": runs}
            origin = sc.geodetic_origin()
            with files.RunsWriter(stage.path(runs_file), problem.n_uav, meta, geodetic=origin is not None) as w:

                def save(res) -> None:
                    cols = writers.runs_chunk_columns(problem, res, origin)
                    w.write(label(res.planner, res.criterion), res.planner, res.criterion, res.run_indices, cols)

                report = studies.montecarlo_study(
                    sc, problem, configs, runs, chunk_size, bar, backend, paper, after, on_chunk=save
                )
        for warning in report.warnings:
            print(f"foxhunt: warning: {warning}", file=sys.stderr)
        writers.write(d, report, STUDY_OUTPUTS[:-1], workers)
        report = replace(
            report, runs_file=None if runs_file is None else str(runs_file), run_time=time.perf_counter() - t_start
        )
        writers.write(d, report, STUDY_OUTPUTS[-1:])
    print(studies.format_table(report.rows))
    print(f"{len(report.rows)} configurations x {runs} runs -> {out}/")
    return report.rows


def _check_runs_file(runs_file: Path, out: Path, outputs: list[str]) -> None:
    """--save-runs FILE may be inside --out (DIR/runs.parquet by default), but not one of the study's
    own files there (`outputs`, relative to out), nor a folder holding some, nor inside one of them:
    raises FileExistsError naming FILE."""
    files.check_file(runs_file)
    real = Path(os.path.realpath(runs_file))
    try:
        rel = real.relative_to(os.path.realpath(out))
    except ValueError:
        return
    for name in [*outputs, files.LOCK_NAME]:
        own = Path(name)
        if rel == own or own.is_relative_to(rel) or rel.is_relative_to(own):
            raise FileExistsError(
                errno.EEXIST, f"--save-runs would replace the study's own {name} in --out {out}", str(runs_file)
            )
