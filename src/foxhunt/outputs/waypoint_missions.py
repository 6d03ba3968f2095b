"""Missions a fixed-wing can fly, from a run's planned tracks (`foxhunt run --qgc-plan`).

The planner moves every UAV v T (40 m) per step, far closer than a fixed-wing autopilot can
track waypoint by waypoint (ArduPlane counts a waypoint reached within WP_RADIUS, 90 m by
default). So each UAV's mission is its planned track thinned to one waypoint every
`waypoint_spacing` metres along the track (default: its turn radius r = speed /
max_turn_rate, 382 m for 40 m/s at 6 deg/s): at the planner's tightest turn the heading
changes by spacing / r (one radian) between waypoints and the straight legs pass at most
r (1 - cos(1/2)) = 0.12 r from the planned arc, on its inner side. Each waypoint carries an
acceptance radius (default spacing / 4; it must stay below half the spacing, so that reaching
one waypoint never counts as reaching the next). A leg that would cut into a no-fly circle
deeper than the planned track does is shortened (the waypoint before it is taken instead).

The geofence lies `fence_margin` (default: the acceptance radius) beyond the planner's limits,
on the side the UAV may not go: the keep-in polygon is the planner's area grown by the
margin on every side, each keep-out circle is its no-fly circle shrunk by it. The planner
keeps its UAVs inside its area and out of its circles, so a UAV that flies its track to
within the margin never breaches the fence; the airspace the UAV may use must therefore
contain the grown box (give the planner `area` = that airspace minus the margin).
Optional: a MAV_CMD_NAV_TAKEOFF item first (climb to `takeoff_altitude` above home) and a
MAV_CMD_NAV_RETURN_TO_LAUNCH item last.

Heights: waypoints are above home (MAV_FRAME_GLOBAL_RELATIVE_ALT), i.e. the UAV's altitude
above the origin; home (`plannedHomePosition`) is the UAV's start at the origin's height,
given above mean sea level (EGM96: the origin's ellipsoidal height minus the geoid
undulation there), as QGroundControl and MAVLink expect it.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt

from foxhunt import __version__, geodesy, geoid
from foxhunt.outputs import export
from foxhunt.planning.motion import Constraints, Fleet
from foxhunt.scenario import MissionCfg, ScenarioError


@dataclass(frozen=True)
class Settings:
    """One UAV's resolved mission settings [m]."""

    waypoint_spacing: float
    acceptance_radius: float
    fence_margin: float
    takeoff_altitude: float | None  # None: no takeoff item
    return_to_launch: bool


def turn_radius(speed, max_turn_rate) -> np.ndarray:
    """r = v / omega [m] of speeds [m/s] and turn rates [rad/s]."""
    return np.asarray(speed, dtype=float) / np.asarray(max_turn_rate, dtype=float)


def settings(cfg: MissionCfg, fleet: Fleet, constraints: Constraints, where: str = "scenario") -> list[Settings]:
    """Every UAV's mission settings: the `[mission]` keys, defaults from its turn radius.

    Raises ScenarioError naming the key when an acceptance radius is not below half its
    waypoint spacing, or when the fence margin leaves nothing of a keep-out circle.
    """
    out = []
    radii = constraints.no_fly_radii
    for i, r in enumerate(turn_radius(fleet.speed, fleet.max_turn_rate)):
        spacing = float(r) if cfg.waypoint_spacing is None else cfg.waypoint_spacing
        accept = spacing / 4 if cfg.acceptance_radius is None else cfg.acceptance_radius
        if cfg.acceptance_radius is not None and not accept < spacing / 2:
            raise ScenarioError(
                f"{where}: mission.acceptance_radius: must be less than half the waypoint spacing of "
                f"uav[{i + 1}] ({spacing:g} m, its turn radius), got {accept:g}"
            )
        margin = accept if cfg.fence_margin is None else cfg.fence_margin
        for c, rad in enumerate(radii):
            if margin >= rad:
                what = "" if cfg.fence_margin is not None else f" (the default, uav[{i + 1}]'s acceptance radius)"
                raise ScenarioError(
                    f"{where}: mission.fence_margin: {margin:g} m{what} leaves nothing of the keep-out "
                    f"circle of constraints.no_fly[{c + 1}] (radius {rad:g} m); set a smaller margin"
                )
        out.append(
            Settings(spacing, accept, margin, cfg.takeoff_altitude if cfg.takeoff else None, cfg.return_to_launch)
        )
    return out


def _segment_distance(a: np.ndarray, b: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distance (C,) of each point (C, 2) from the segment a-b."""
    ab = b - a
    t = np.clip(((points - a) @ ab) / max(float(ab @ ab), 1e-300), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=-1)


def thin(
    path: np.ndarray, spacing: float, centers: npt.ArrayLike | None = None, radii: npt.ArrayLike | None = None
) -> np.ndarray:
    """Indices (ascending, >= 1, ending with K) of the points of `path` (K+1, 2) [m] kept as waypoints.

    From the start (index 0, not itself a waypoint) each next waypoint is the first point at
    least `spacing` along the track from the previous one; if the straight leg to it passes a
    no-fly circle (centers (C, 2), radii (C,)) closer than the planned points in between do
    (or than its radius), the point before is taken instead, down to the next point. The last
    point is always kept; it replaces the waypoint before it when that one is less than
    spacing / 2 along the track before it (and the longer leg stays clear).
    """
    path = np.asarray(path, dtype=float)
    k = len(path) - 1
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    centers = np.zeros((0, 2)) if centers is None else np.asarray(centers, dtype=float).reshape(-1, 2)
    radii = np.zeros(0) if radii is None else np.asarray(radii, dtype=float).reshape(-1)

    def clear(i: int, j: int) -> bool:
        if j == i + 1 or len(radii) == 0:
            return True
        chord = _segment_distance(path[i], path[j], centers)
        track = np.min(np.linalg.norm(path[i : j + 1, None, :] - centers[None], axis=-1), axis=0)
        return bool(np.all(chord >= np.minimum(radii, track) - 1e-9))

    out: list[int] = []
    last = 0
    while last < k:
        j = int(np.searchsorted(s, s[last] + spacing, side="left"))
        if j > k:  # the end is less than a spacing ahead
            if out and s[k] - s[last] < spacing / 2 and clear(out[-2] if len(out) > 1 else 0, k):
                out[-1] = k
                break
            j = k
        while not clear(last, j):
            j -= 1
        out.append(j)
        last = j
    return np.array(out, dtype=int)


def track_offset(path: np.ndarray, idx: np.ndarray) -> float:
    """The largest distance [m] of a planned point from the mission's legs (start, then path[idx])."""
    path = np.asarray(path, dtype=float)
    legs = [0, *(int(i) for i in idx)]
    worst = 0.0
    for a, b in itertools.pairwise(legs):
        worst = max(worst, float(np.max(_segment_distance(path[a], path[b], path[a : b + 1]))))
    return worst


def qgc_plans(
    positions: np.ndarray, fleet: Fleet, constraints: Constraints, origin: geodesy.Origin, sets: Sequence[Settings]
) -> list[dict]:
    """The QGroundControl plan of every UAV from its planned positions (K+1, N, 2) [m] (row 0: the start)."""
    keep_out = [
        (geodesy.xy_to_latlon(c, 0.0, origin), float(r))
        for c, r in zip(constraints.no_fly_centers, constraints.no_fly_radii)
    ]
    plans = []
    for i, st in enumerate(sets):
        track = positions[:, i]
        idx = thin(track, st.waypoint_spacing, constraints.no_fly_centers, constraints.no_fly_radii)
        ll = geodesy.xy_to_latlon(track, fleet.altitude[i], origin)  # (K+1, 2)
        wps = np.column_stack([ll[idx], np.full(len(idx), fleet.altitude[i])])
        home_msl = float(geoid.ellipsoidal_to_msl(origin.altitude, ll[0, 0], ll[0, 1]))
        keep_in = None
        if constraints.area is not None:
            (x0, y0), (x1, y1) = constraints.area
            m = st.fence_margin
            corners = np.array([[x0 - m, y0 - m], [x1 + m, y0 - m], [x1 + m, y1 + m], [x0 - m, y1 + m]])
            keep_in = geodesy.xy_to_latlon(corners, 0.0, origin)
        info = {
            "version": __version__,
            "heights": "plannedHomePosition: m above mean sea level (EGM96); items: m above home "
            "(MAV_FRAME_GLOBAL_RELATIVE_ALT), home at the origin's height",
            **asdict(st),
            "planned_steps": len(track) - 1,
            "waypoints": len(idx),
            "max_offset_from_planned_track": track_offset(track, idx),
        }
        plans.append(
            export.qgc_plan(
                wps,
                [ll[0, 0], ll[0, 1], home_msl],
                float(fleet.speed[i]),
                keep_out=[(c, r - st.fence_margin) for c, r in keep_out],
                keep_in=keep_in,
                acceptance_radius=st.acceptance_radius,
                takeoff_altitude=st.takeoff_altitude,
                return_to_launch=st.return_to_launch,
                info=info,
            )
        )
    return plans
