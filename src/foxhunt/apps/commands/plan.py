"""foxhunt plan: the real-time step, JSON lines in and out (flight.plan_engine)."""

from __future__ import annotations

import argparse
import sys

from foxhunt.apps import arguments
from foxhunt.flight import plan_engine
from foxhunt.scenario import ScenarioError, load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario

NAME = "plan"


def add_parser(sub) -> argparse.ArgumentParser:
    pl = sub.add_parser(
        NAME,
        help="real-time step: JSON lines in (UAV states, TOAs), JSON lines out (estimate, next waypoints)",
        description="Read one JSON message per line on stdin (the UAVs' states and new TOAs) and answer each "
        "with one JSON line on stdout: the updated estimate, its covariance and every UAV's next waypoint "
        "(local, and latitude/longitude when SCENARIO has an [origin]). The filter state is kept between "
        'lines; a bad line is answered with {"error": ...} naming the field, and reading goes on. '
        "Schema: docs/reference/plan-and-fly.md.",
    )
    pl.add_argument(
        "scenario",
        nargs="?",
        default="default",
        metavar="SCENARIO",
        help="TOML file or built-in name: fleet, constraints, prior, noise (default: %(default)s)",
    )
    arguments.add_live_overrides(pl)
    return pl


def run(args) -> int:
    sc = arguments.with_overrides(load_scenario(args.scenario), args.planner, args.criterion, estimator=args.estimator)
    try:
        engine = plan_engine.PlanEngine(
            problem_from_scenario(sc, truth=False), sc.planner.method, sc.planner.criterion, sc.geodetic_origin()
        )
    except ValueError as exc:  # a planner told the truth (the scenario is validated already)
        raise ScenarioError(f"plan: {exc}") from None
    plan_engine.serve(engine, sys.stdin, sys.stdout)
    return 0
