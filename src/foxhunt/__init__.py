"""foxhunt: find radio emitters with UAVs.

TDOA measurements from two or more UAVs feed a batched estimator (the paper's EKF by
default); planners steer the UAVs to shrink the estimate's uncertainty (D-, A- or
E-optimality) under turn-rate, speed and geometric constraints.

The layout follows the roles: `models` (what the UAVs measure), `estimators`, `planning`
(criteria, motion and constraints, planners), `sim` (problem, closed loop, Monte Carlo,
metrics), `outputs` (files and figures), `flight` (flight logs, the real-time step),
`apps` (command line, sweeps); `scenario` reads scenario files, `scenario_to_problem` resolves
one into a `Problem`, `random_streams` names the
random streams, `linalg` and `geodesy` are the shared primitives.

The names in `__all__` are the public API, importable from here (loaded on first use, so
`import foxhunt` stays light).
"""

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version
from typing import Any

try:
    __version__ = version("foxhunt")
except PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0.0.0+unknown"

_API = {
    "load_scenario": "foxhunt.scenario",
    "Scenario": "foxhunt.scenario",
    "ScenarioError": "foxhunt.scenario",
    "TdoaModel": "foxhunt.models",
    "MeasurementModel": "foxhunt.models",
    "get_estimator": "foxhunt.estimators",
    "register_estimator": "foxhunt.estimators",
    "get_planner": "foxhunt.planning",
    "register_planner": "foxhunt.planning",
    "get_criterion": "foxhunt.planning",
    "register_criterion": "foxhunt.planning",
    "Problem": "foxhunt.sim",
    "problem_from_scenario": "foxhunt.scenario_to_problem",
    "simulate": "foxhunt.sim",
    "montecarlo": "foxhunt.sim",
    "configurations": "foxhunt.sim",
    "PlanEngine": "foxhunt.flight.plan_engine",
    "Observation": "foxhunt.flight.plan_engine",
}

__all__ = ["__version__", *_API]  # noqa: PLE0604 - the lazy names, strings all


def __getattr__(name: str) -> Any:
    if name in _API:
        value = getattr(import_module(_API[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'foxhunt' has no attribute {name!r}")
