"""Planning: design criteria of the predicted covariance (`criteria`), UAV motion and the
constraints (`motion`), the planners that steer the UAVs (`planners`), and the whole-mission
planners `clairvoyant` and `mission` with their objective and optimizers (`mission`)."""

from foxhunt.planning import mission  # noqa: F401  (registers clairvoyant and mission)
from foxhunt.planning.criteria import CRITERIA, criterion_gradient, criterion_value, get_criterion, register_criterion
from foxhunt.planning.motion import Constraints, Fleet, steer
from foxhunt.planning.planners import (
    PLANNERS,
    PlanContext,
    PlannerOptions,
    PlanState,
    get_planner,
    register_planner,
)

__all__ = [
    "CRITERIA",
    "PLANNERS",
    "Constraints",
    "Fleet",
    "PlanContext",
    "PlanState",
    "PlannerOptions",
    "criterion_gradient",
    "criterion_value",
    "get_criterion",
    "get_planner",
    "register_criterion",
    "register_planner",
    "steer",
]
