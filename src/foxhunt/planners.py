"""Planners (SPEC section 4), registered by name.

A planner maps the state before step k to desired headings (M, N) [rad];
`motion.steer` then clamps them to the turn arcs and enforces the constraints,
the same way for every planner. Adding a planner is one function and one
decorator line.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from . import criteria
from .motion import Constraints, Fleet


@dataclass(frozen=True)
class PlanState:
    """What a planner sees before step k (all batched over M runs)."""

    k: int  # the step being planned, 1..K
    estimate: np.ndarray  # p_hat_{k-1} (M, 2) [m]
    cov_prior: np.ndarray  # P^- = P_{k-1} + Q (M, 2, 2) [m^2]
    positions: np.ndarray  # s_{k-1} (M, N, 2) [m]
    headings: np.ndarray  # psi_{k-1} (M, N) [rad]


@dataclass(frozen=True)
class PlanContext:
    """What stays fixed over a run."""

    fleet: Fleet
    constraints: Constraints
    criterion: str
    noise_cov: np.ndarray  # R (N-1, N-1) [m^2]
    emitter_altitude: float  # z_e [m]
    prior_mean: np.ndarray  # (M, 2) [m]
    initial_headings: np.ndarray  # (M, N) [rad]


PlannerFn = Callable[[PlanState, PlanContext], np.ndarray]


@dataclass(frozen=True)
class Planner:
    name: str
    fn: PlannerFn
    uses_criterion: bool


PLANNERS: dict[str, Planner] = {}


def register_planner(name: str, uses_criterion: bool = False) -> Callable[[PlannerFn], PlannerFn]:
    def deco(fn: PlannerFn) -> PlannerFn:
        PLANNERS[name] = Planner(name, fn, uses_criterion)
        return fn

    return deco


def get_planner(name: str) -> Planner:
    try:
        return PLANNERS[name]
    except KeyError:
        raise ValueError(f"unknown planner {name!r}; choose from {', '.join(PLANNERS)}") from None


@register_planner("gradient", uses_criterion=True)
def gradient(state: PlanState, ctx: PlanContext) -> np.ndarray:
    """The paper's method: head along -dJ/ds^i evaluated at the current positions.

    Where the gradient vanishes the UAV keeps its heading.
    """
    _, g = criteria.criterion_gradient(
        ctx.criterion,
        state.cov_prior,
        state.estimate,
        state.positions,
        ctx.fleet.altitude,
        ctx.emitter_altitude,
        ctx.noise_cov,
    )
    desired = np.arctan2(-g[..., 1], -g[..., 0])
    return np.where(np.any(g != 0.0, axis=-1), desired, state.headings)


@register_planner("straight")
def straight(state: PlanState, ctx: PlanContext) -> np.ndarray:
    """Keep the initial headings."""
    return ctx.initial_headings


def _circle_guidance(center: np.ndarray, state: PlanState, ctx: PlanContext) -> np.ndarray:
    """Vector field that flies at `center` (M, 2) and then circles it counter-clockwise.

    Orbit radius rho = max(standoff, turn radius). At distance d from the centre
    the desired heading is theta + pi/2 + atan((d - rho) / turn radius), theta the
    bearing from the centre: straight at the centre far out, tangent on the circle,
    outward inside it.
    """
    fleet = ctx.fleet
    rho = np.maximum(ctx.constraints.standoff or 0.0, fleet.turn_radius)  # (N,)
    rel = state.positions - center[:, None, :]
    d = np.linalg.norm(rel, axis=-1)
    theta = np.arctan2(rel[..., 1], rel[..., 0])
    return theta + 0.5 * np.pi + np.arctan((d - rho) / fleet.turn_radius)


@register_planner("toward")
def toward(state: PlanState, ctx: PlanContext) -> np.ndarray:
    """Fly at the current estimate, then circle it at the standoff distance."""
    return _circle_guidance(state.estimate, state, ctx)


@register_planner("orbit")
def orbit(state: PlanState, ctx: PlanContext) -> np.ndarray:
    """Circle the prior mean at the standoff distance."""
    return _circle_guidance(ctx.prior_mean, state, ctx)
