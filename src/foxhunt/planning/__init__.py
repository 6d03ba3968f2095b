"""Planning: design criteria of the predicted covariance (`criteria`), UAV motion and the
constraints (`motion`), and the planners that steer the UAVs (`planners`)."""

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
    "CRITERIA", "PLANNERS", "Constraints", "Fleet", "PlanContext", "PlanState", "PlannerOptions",
    "criterion_gradient", "criterion_value", "get_criterion", "get_planner", "register_criterion",
    "register_planner", "steer",
]
