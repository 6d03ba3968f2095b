"""UAV motion and geometric constraints (SPEC section 4).

Headings are radians here, counter-clockwise from +x (east); the scenario and
the output files use degrees. Shapes: M runs, N UAVs; positions (M, N, 2) [m],
headings (M, N) [rad].

Feasibility of a waypoint. A UAV flies at constant speed and cannot stop, so a
waypoint is only safe if the UAV can stay clear from there on: it is feasible
when at least one of its two tightest turn circles (left or right) keeps clear
of the standoff circle around the current estimate and of every no-fly circle,
and stays inside the area. The UAV can then loiter on that circle for ever, so
it is never led into a corner. Because the motion is discrete (turn by
Delta = omega_max T, then fly v T), turning at the full rate visits the
vertices of a regular polygon; the circle through them, of radius
v T / (2 sin(Delta / 2)) (-> v / omega_max as T -> 0), centred at
pos + rho n(psi +- Delta / 2), maps onto itself step after step, so a feasible
waypoint always has a feasible successor for fixed zones and area. The
pairwise separations are checked on the waypoints themselves. Every constraint
has a margin in metres (>= -FEASIBILITY_TOL where it holds); a step where no
heading on the turn arc is feasible takes the heading of the ARC_GRID grid
with the largest smallest margin and is flagged infeasible.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from foxhunt import closed_forms
from foxhunt.linalg import wrap_angle

ARC_GRID = 121  # headings tried across a turn arc when the desired one is infeasible
SWEEPS = 3  # passes over the UAVs, so a separation one UAV cannot keep alone is kept by the next
BISECTIONS = 40  # refinements of the boundary of the feasible set [rad resolution ~ arc / 2^40]
FEASIBILITY_TOL = 1e-6  # [m] margins >= -tol count as feasible (rounding along the loiter polygon)


@dataclass(frozen=True)
class Fleet:
    """Per-UAV kinematics: speed (N,) [m/s], max_turn_rate (N,) [rad/s], altitude (N,) [m]."""

    speed: np.ndarray
    max_turn_rate: np.ndarray
    altitude: np.ndarray
    dt: float

    @property
    def n(self) -> int:
        return len(self.speed)

    @property
    def step_length(self) -> np.ndarray:
        """v T (N,) [m]."""
        return self.speed * self.dt

    @property
    def max_turn(self) -> np.ndarray:
        """omega_max T (N,) [rad], the half-width of the turn arc per step."""
        return self.max_turn_rate * self.dt

    @property
    def turn_radius(self) -> np.ndarray:
        """v / omega_max (N,) [m], the continuous-time turn radius."""
        return self.speed / self.max_turn_rate

    @property
    def loiter_half_turn(self) -> np.ndarray:
        """Delta / 2 = min(omega_max T, pi) / 2 (N,) [rad] (see the module doc)."""
        return 0.5 * np.minimum(self.max_turn, np.pi)

    @property
    def loiter_radius(self) -> np.ndarray:
        """v T / (2 sin(Delta / 2)) (N,) [m], circumradius of the full-rate turn polygon."""
        return self.step_length / (2.0 * np.sin(self.loiter_half_turn))


@dataclass(frozen=True)
class Constraints:
    """Geometric constraints; None (or empty) switches one off."""

    standoff: float | None = None  # [m] from the current estimate
    min_separation: float | None = None  # [m]
    max_separation: float | None = None  # [m]
    no_fly_centers: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (Z, 2) [m]
    no_fly_radii: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (Z,) [m]
    area: np.ndarray | None = None  # [[xmin, ymin], [xmax, ymax]] [m]

    @property
    def has_zones(self) -> bool:
        return bool(self.standoff) or len(self.no_fly_radii) > 0 or self.area is not None

    @property
    def has_pairs(self) -> bool:
        return self.min_separation is not None or self.max_separation is not None

    def inflated(self, clearance: float) -> Constraints:
        """The constraints a waypoint can break at the next step although it holds them now,
        tightened by clearance [m] >= 0: the standoff (around the estimate, which moves) and the
        minimum separation grown by it, the maximum separation shrunk by it. No-fly circles and
        the area stay: a waypoint clear of them has a clear successor (the module doc)."""
        return Constraints(
            standoff=self.standoff + clearance if self.standoff else self.standoff,
            min_separation=None if self.min_separation is None else self.min_separation + clearance,
            max_separation=None if self.max_separation is None else self.max_separation - clearance,
            no_fly_centers=self.no_fly_centers,
            no_fly_radii=self.no_fly_radii,
            area=self.area,
        )


def advance(s: np.ndarray, heading: np.ndarray, step_length: np.ndarray) -> np.ndarray:
    """s_k = s_{k-1} + v T [cos psi_k, sin psi_k]; s (..., 2), heading (...), step_length broadcast to heading."""
    return _advance_cs(s, np.cos(heading), np.sin(heading), step_length)


def _advance_cs(s: np.ndarray, cos_h: np.ndarray, sin_h: np.ndarray, step_length: np.ndarray) -> np.ndarray:
    """advance() from the cosines and sines of the headings, entry by entry."""
    step_length = np.asarray(step_length)
    out = np.empty(np.broadcast_shapes(s.shape, np.shape(cos_h) + (2,)))
    out[..., 0] = s[..., 0] + step_length * cos_h
    out[..., 1] = s[..., 1] + step_length * sin_h
    return out


def plan_rollout(x: np.ndarray, s0: np.ndarray, psi0: np.ndarray, fleet: Fleet):
    """A plan of heading changes Delta_l = x_l min(omega_max T, pi), x (M, L, N) in [-1, 1], flown from
    s0 (M, N, 2) [m], psi0 (M, N) [rad]: psi_l = psi_0 + sum_{j<=l} Delta_j,
    s_l = s_0 + sum_{j<=l} v T [cos psi_j, sin psi_j]. -> psi (M, L, N), cos psi, sin psi, s (M, L, N, 2)."""
    half = np.minimum(fleet.max_turn, np.pi)  # (N,)
    psi = psi0[:, None, :] + np.cumsum(x * half, axis=1)
    cos, sin = np.cos(psi), np.sin(psi)
    s = s0[:, None] + np.cumsum(fleet.step_length[:, None] * np.stack([cos, sin], axis=-1), axis=1)
    return psi, cos, sin, s


def plan_rollout_vjp(ds: np.ndarray, dpsi: np.ndarray, cos: np.ndarray, sin: np.ndarray, fleet: Fleet) -> np.ndarray:
    """dF/dx of plan_rollout's plan from dF/ds_l (M, L, N, 2) and the direct dF/dpsi_l (M, L, N):
    dF/dpsi_j += sum_{l>=j} v T <dF/ds_l, [-sin psi_j, cos psi_j]>, dF/dDelta_j = sum_{l>=j} dF/dpsi_l,
    dF/dx = dF/dDelta min(omega_max T, pi). -> (M, L, N)."""
    tail = np.flip(np.cumsum(np.flip(ds, axis=1), axis=1), axis=1)  # sum_{l>=j} dF/ds_l
    dpsi = dpsi + fleet.step_length * (tail[..., 1] * cos - tail[..., 0] * sin)
    ddelta = np.flip(np.cumsum(np.flip(dpsi, axis=1), axis=1), axis=1)
    return ddelta * np.minimum(fleet.max_turn, np.pi)


def clamp_heading(desired: np.ndarray, current: np.ndarray, max_turn: np.ndarray) -> np.ndarray:
    """The heading on the arc |psi - current| <= max_turn closest to `desired` (wrapped) [rad]."""
    delta = np.clip(wrap_angle(desired - current), -max_turn, max_turn)
    return wrap_angle(current + delta)


def zone_margin(
    pos: np.ndarray,
    heading: np.ndarray,
    radius: np.ndarray | float,
    estimate: np.ndarray,
    cons: Constraints,
    half_turn: np.ndarray | float = 0.0,
) -> np.ndarray:
    """Smallest clearance [m] of the better of the two turn circles at (pos, heading).

    pos (..., 2), heading (...), radius (of the turn circle, broadcast to heading),
    estimate (..., 2) the current emitter estimate (for the standoff). The circle
    on side +-1 (left/right) is centred at pos +- radius n(heading +- half_turn),
    n(a) = [-sin a, cos a]; half_turn = 0 is the continuous-time turn circle.
    -> (...); +inf when there is no zone, no-fly circle or area.
    """
    if not cons.has_zones:
        return np.full(np.shape(heading), np.inf)
    return _zone_margin_cs(pos, np.cos(heading), np.sin(heading), radius, estimate, cons, half_turn)


def loiter_sides(cos_h: np.ndarray, sin_h: np.ndarray, half_turn: np.ndarray | float):
    """(side, sin a, cos a) for side = +1, -1 and a = heading + side half_turn, by the
    angle-addition formulas (one sin and cos of the heading serve both sides)."""
    sin_p, cos_p, sin_m, cos_m = closed_forms.loiter_angles(cos_h, sin_h, np.sin(half_turn), np.cos(half_turn))
    return [(1.0, sin_p, cos_p), (-1.0, sin_m, cos_m)]


def _zone_margin_cs(pos, cos_h, sin_h, radius, estimate, cons, half_turn=0.0):
    """zone_margin() from the cosines and sines of the headings (cons has zones)."""
    radius = np.broadcast_to(radius, np.shape(cos_h))
    px, py = pos[..., 0], pos[..., 1]
    best = np.full(np.shape(cos_h), -np.inf)
    for side, sin_a, cos_a in loiter_sides(cos_h, sin_h, half_turn):
        cx, cy = closed_forms.loiter_centre(px, py, sin_a, cos_a, side * radius)  # pos + side radius n(a)
        m = np.full(np.shape(cos_h), np.inf)
        if cons.standoff:
            m = np.minimum(
                m, closed_forms.circle_clearance(cx - estimate[..., 0], cy - estimate[..., 1], cons.standoff + radius)
            )
        if len(cons.no_fly_radii):
            zx = cx[..., None] - cons.no_fly_centers[:, 0]
            zy = cy[..., None] - cons.no_fly_centers[:, 1]
            m = np.minimum(m, np.min(closed_forms.circle_clearance(zx, zy, cons.no_fly_radii), axis=-1) - radius)
        if cons.area is not None:
            (x0, y0), (x1, y1) = cons.area
            m = np.minimum(m, closed_forms.box_clearance(cx, cy, x0, y0, x1, y1, radius))
        best = np.maximum(best, m)
    return best


def pair_margin(pos: np.ndarray, others: np.ndarray, cons: Constraints) -> np.ndarray:
    """Smallest separation margin [m] of positions pos (..., 2) to others (..., J, 2); -> (...)."""
    if not cons.has_pairs or others.shape[-2] == 0:
        return np.full(pos.shape[:-1], np.inf)
    dx = pos[..., None, 0] - others[..., 0]
    dy = pos[..., None, 1] - others[..., 1]
    d = np.sqrt(dx * dx + dy * dy)
    if cons.min_separation is not None and cons.max_separation is not None:
        m = np.minimum(d - cons.min_separation, cons.max_separation - d)
    elif cons.min_separation is not None:
        m = d - cons.min_separation
    else:
        m = cons.max_separation - d
    return m[..., 0] if m.shape[-1] == 1 else np.min(m, axis=-1)


def waypoint_margin(
    s_i: np.ndarray,
    heading: np.ndarray,
    i: int,
    others: np.ndarray,
    estimate: np.ndarray,
    fleet: Fleet,
    cons: Constraints,
) -> np.ndarray:
    """Smallest margin [m] of UAV i's waypoint after flying `heading` from s_i.

    s_i (M, 2), heading (M, G) candidate headings, others (M, J, 2) the other
    UAVs' next waypoints, estimate (M, 2). -> (M, G).
    """
    pos = advance(s_i[:, None, :], heading, np.asarray(fleet.step_length[i]))
    zm = zone_margin(pos, heading, fleet.loiter_radius[i], estimate[:, None, :], cons, fleet.loiter_half_turn[i])
    pm = pair_margin(pos, others[:, None, :, :], cons)
    return np.minimum(zm, pm)


def steer(
    desired: np.ndarray,
    heading: np.ndarray,
    s: np.ndarray,
    estimate: np.ndarray,
    fleet: Fleet,
    cons: Constraints,
) -> tuple[np.ndarray, np.ndarray]:
    """Turn desired headings into flyable, feasible ones.

    Each UAV's desired heading is clamped to its turn arc; if that waypoint
    violates a constraint it moves to the nearest feasible heading on the arc
    (grid of ARC_GRID headings, then bisection on the boundary); if none is
    feasible, to the heading with the largest smallest margin. UAVs are taken
    in order; separations are checked against the waypoints already chosen
    for UAVs before i and the clamped desired waypoints of those after i.
    With separation constraints, further sweeps (up to SWEEPS in all) move
    every UAV whose waypoint is still infeasible against the others' current
    choices, again towards its clamped desired heading. A run's step is
    flagged infeasible if any UAV's final waypoint violates a constraint.

    desired, heading (M, N) [rad]; s (M, N, 2) [m]; estimate (M, 2) [m].
    Returns headings (M, N) [rad] and infeasible (M,) bool.
    """
    out, _, infeasible = steer_and_advance(desired, heading, s, estimate, fleet, cons)
    return out, infeasible


def steer_and_advance(
    desired: np.ndarray,
    heading: np.ndarray,
    s: np.ndarray,
    estimate: np.ndarray,
    fleet: Fleet,
    cons: Constraints,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """steer() and then advance(): headings (M, N) [rad], next positions (M, N, 2) [m], infeasible (M,).

    One cosine and sine per heading serve the feasibility check and the move.
    """
    target = clamp_heading(desired, heading, fleet.max_turn)
    infeasible = np.zeros(len(heading), dtype=bool)
    cos_t, sin_t = np.cos(target), np.sin(target)
    wp = _advance_cs(s, cos_t, sin_t, fleet.step_length)  # (M, N, 2)
    if not (cons.has_zones or cons.has_pairs):
        return target, wp, infeasible
    # Cheap first: all clamped desired waypoints at once. Only the runs where one
    # of them violates a constraint go through the search below; the runs are
    # independent, so that gives each run what the search over the whole batch would.
    ok = _all_margins(wp, cos_t, sin_t, estimate, fleet, cons) >= -FEASIBILITY_TOL
    todo = np.flatnonzero(~np.all(ok, axis=-1))
    if todo.size == 0:
        return target, wp, infeasible
    out = target.copy()
    out[todo], infeasible[todo] = _steer_search(target[todo], heading[todo], s[todo], estimate[todo], fleet, cons)
    wp[todo] = advance(s[todo], out[todo], fleet.step_length)
    return out, wp, infeasible


def _all_margins(wp, cos_t, sin_t, estimate, fleet: Fleet, cons: Constraints) -> np.ndarray:
    """Every UAV's waypoint margin [m], all UAVs at their waypoints wp (M, N, 2); -> (M, N).

    The same margins as `waypoint_margin` with the others at their waypoints in wp;
    cos_t, sin_t (M, N) of the headings flown there.
    """
    n = fleet.n
    m = np.full(cos_t.shape, np.inf)
    if cons.has_zones:
        m = _zone_margin_cs(wp, cos_t, sin_t, fleet.loiter_radius, estimate[:, None, :], cons, fleet.loiter_half_turn)
    if cons.has_pairs and n > 1:
        pm = np.stack([pair_margin(wp[:, i], wp[:, [j for j in range(n) if j != i]], cons) for i in range(n)], -1)
        m = np.minimum(m, pm)
    return m


def _steer_search(target, heading, s, estimate, fleet, cons):
    """The sequential search of `steer` for runs (B,) with some infeasible clamped waypoint."""
    n = fleet.n
    out = target.copy()

    def margin_of(i: int) -> tuple[np.ndarray, np.ndarray]:
        """UAV i's margin (M,) against the others' current choices, and their waypoints (M, N-1, 2)."""
        others_idx = [j for j in range(n) if j != i]
        others = advance(s[:, others_idx], out[:, others_idx], fleet.step_length[others_idx])
        return waypoint_margin(s[:, i], out[:, i : i + 1], i, others, estimate, fleet, cons)[:, 0], others

    for _ in range(SWEEPS if cons.has_pairs and n > 1 else 1):
        moved = False
        for i in range(n):
            m0, others = margin_of(i)
            bad = np.flatnonzero(~(m0 >= -FEASIBILITY_TOL))
            if bad.size == 0:
                continue
            moved = True
            out[bad, i], _ = _nearest_feasible(
                target[bad, i], heading[bad, i], s[bad, i], i, others[bad], estimate[bad], fleet, cons
            )
        if not moved:  # every waypoint was just checked against the final others
            return out, np.zeros(len(heading), dtype=bool)
    # The flag describes the waypoints finally chosen, all UAVs together.
    infeasible = np.zeros(len(heading), dtype=bool)
    for i in range(n):
        infeasible |= ~(margin_of(i)[0] >= -FEASIBILITY_TOL)
    return out, infeasible


def _nearest_feasible(target, current, s_i, i, others, estimate, fleet, cons):
    """Nearest feasible heading to `target` (B,) on UAV i's arc around `current` (B,)."""
    max_turn = fleet.max_turn[i]
    offsets = np.linspace(-max_turn, max_turn, ARC_GRID)
    grid = current[:, None] + offsets  # unwrapped, (B, G)
    margins = waypoint_margin(s_i, grid, i, others, estimate, fleet, cons)
    feasible = margins >= -FEASIBILITY_TOL
    any_ok = feasible.any(axis=1)
    tgt = current + wrap_angle(target - current)  # unwrapped into the arc
    dist = np.where(feasible, np.abs(grid - tgt[:, None]), np.inf)
    j = np.argmin(dist, axis=1)
    rows = np.arange(len(current))
    lo = grid[rows, j]  # feasible end
    hi = tgt.copy()  # infeasible end
    for _ in range(BISECTIONS):
        mid = 0.5 * (lo + hi)
        ok = waypoint_margin(s_i, mid[:, None], i, others, estimate, fleet, cons)[:, 0] >= 0.0
        lo = np.where(ok, mid, lo)
        hi = np.where(ok, hi, mid)
    least_bad = grid[rows, np.argmax(margins, axis=1)]
    return wrap_angle(np.where(any_ok, lo, least_bad)), ~any_ok
