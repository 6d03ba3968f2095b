"""foxhunt demo: the default scenario with every criterion and the baselines (a table, plots)."""

from __future__ import annotations

import argparse
from pathlib import Path

from foxhunt.apps import arguments
from foxhunt.apps.commands.montecarlo import write_study
from foxhunt.sim import MAX_RUNS, processes, studies

NAME = "demo"


def add_parser(sub) -> argparse.ArgumentParser:
    d = sub.add_parser(
        NAME,
        help="the default scenario with every criterion and the baselines; prints a table, writes plots",
        description="Run the built-in default scenario with the gradient planner for the D, A and E criteria "
        "and the straight, toward and orbit baselines, with the default estimator (gsf), and the paper's "
        "configuration (gradient, D, the EKF: row gradient-D-ekf), on common random numbers; print a comparison "
        "table and write metrics, summary and plots into DIR.",
    )
    d.add_argument(
        "--out", type=Path, default=Path("foxhunt-demo"), metavar="DIR", help="output folder (default: %(default)s)"
    )
    d.add_argument(
        "--runs", type=arguments.run_count, default=200, metavar="M", help="Monte Carlo runs (default: %(default)s)"
    )
    d.add_argument(
        "--mission-runs",
        type=arguments.int_at_least(0, MAX_RUNS),
        default=studies.DEMO_MISSION_RUNS,
        metavar="R",
        help="runs (the first R of the M) of the whole-mission rows mission-D and clairvoyant-D, "
        "printed after the paper's; 0 leaves them out (default: %(default)s)",
    )
    arguments.add_jobs_argument(d, processes.available_cores())
    d.add_argument("--no-progress", action="store_true", help="no progress bar")
    arguments.add_backend_argument(d)
    return d


def run(args) -> int:
    if arguments.backend_missing(args.backend):
        return 2
    configs, after = studies.demo_configs(args.runs, args.mission_runs)
    write_study(
        studies.demo_scenario(),
        configs,
        args.runs,
        args.out,
        not args.no_progress,
        backend=args.backend,
        paper=True,
        after=after,
        jobs=args.jobs,
    )
    return 0
