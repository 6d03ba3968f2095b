"""foxhunt run: one closed-loop run (trajectory.csv, summary.json, plots; uavN.plan, trajectory.kml)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from foxhunt.apps import arguments
from foxhunt.apps.progress import progress as progress_report
from foxhunt.outputs import files, waypoint_missions, writers
from foxhunt.scenario import ScenarioError, load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import studies

NAME = "run"


def add_parser(sub) -> argparse.ArgumentParser:
    planners, crits, ests = arguments.planners(), arguments.criteria(), arguments.estimators()
    r = sub.add_parser(
        NAME,
        help="one closed-loop run: trajectory.csv, summary.json, plots",
        description="One closed-loop run of SCENARIO. Writes DIR/trajectory.csv (one row per step; columns "
        "in docs/reference/outputs.md), DIR/summary.json and the plots trajectory.png and error.png.",
    )
    r.add_argument("scenario", metavar="SCENARIO", help="TOML file or built-in scenario name")
    r.add_argument(
        "--out", type=Path, default=Path("foxhunt-run"), metavar="DIR", help="output folder (default: %(default)s)"
    )
    r.add_argument(
        "--planner",
        choices=planners,
        metavar="PLANNER",
        help=f"planner, overrides [planner] method ({', '.join(planners)})",
    )
    r.add_argument(
        "--criterion",
        choices=crits,
        metavar="CRITERION",
        help=f"criterion, overrides [planner] criterion ({', '.join(crits)})",
    )
    r.add_argument("--seed", type=arguments.non_negative_int, metavar="S", help="overrides the scenario seed")
    r.add_argument(
        "--estimator",
        choices=ests,
        metavar="ESTIMATOR",
        help=f"estimator, overrides [estimator] method ({', '.join(ests)})",
    )
    r.add_argument(
        "--run-index",
        type=arguments.run_index,
        default=0,
        metavar="m",
        help="which run's random stream to use, at most 2^63 - 1; equals run m of `montecarlo` (default: 0)",
    )
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument(
        "--qgc-plan",
        action="store_true",
        help="also write DIR/uavI.plan, each UAV's track as a QGroundControl mission a fixed-wing can fly "
        "(thinned waypoints, acceptance radius, geofence, optional takeoff and return: the scenario's "
        "[mission] keys; needs [origin])",
    )
    r.add_argument(
        "--kml",
        action="store_true",
        help="also write DIR/trajectory.kml (Google Earth: the tracks above mean sea level, the final "
        "estimate and its 95 %% ellipse; needs [origin])",
    )
    return r


def run(args) -> int:
    sc = arguments.with_overrides(load_scenario(args.scenario), args.planner, args.criterion, args.seed, args.estimator)
    origin = sc.geodetic_origin()
    for flag, wanted in (("--qgc-plan", args.qgc_plan), ("--kml", args.kml)):
        if wanted and origin is None:
            raise ScenarioError(f"{args.scenario}: {flag} needs an [origin] table (latitude, longitude, altitude)")
    problem = problem_from_scenario(sc)
    if args.qgc_plan:  # the [mission] keys checked against the fleet before the run
        waypoint_missions.settings(sc.mission, problem.world.fleet, problem.world.constraints, str(args.scenario))
    out: Path = args.out
    with files.staged_folder(out) as stage:  # --out checked before the run; all files or none
        bar = progress_report(problem.steps, not args.no_progress, "foxhunt run", f"run {args.run_index}")
        try:
            report = studies.run_once(sc, problem, args.run_index, progress=bar.update)
        finally:
            bar.close()
        if report.summary.get("height_warning"):
            print(f"foxhunt: warning: {report.summary['height_warning']}", file=sys.stderr)
        names = [
            "trajectory.csv",
            *(["uavN.plan"] * args.qgc_plan),
            *(["trajectory.kml"] * args.kml),
            "trajectory.png",
            "error.png",
        ]
        written = writers.write(stage.dir, report, names)
        if args.qgc_plan:
            report.summary["qgc_plans"] = [p.name for p in written["uavN.plan"]]
        writers.write(stage.dir, report, ["summary.json"])
    summary = report.summary
    print(
        f"{report.title}: final error {summary['final_error']:.2f} m, sqrt(trace P) {summary['final_sqrt_trace_p']:.2f} m, "
        f"bound {summary['final_bound']:.2f} m, {summary['infeasible_steps']} infeasible steps -> {out}/"
    )
    return 0
