"""The real-time step: one JSON message in (UAV states, new TOAs), one out (estimate, waypoints).

`PlanEngine` keeps the filter state between messages and does, per message, what
one step of `simulation.simulate` does, in the order a flight sees it: the UAVs
report where they are (s_k, psi_k) with the TOAs they measured there; the scenario's
estimator (`[estimator] method`, the EKF by default, with its gate) updates with
z_k = c (toa_ref - toa_j) (from P^- of the previous message, or the prior on the first one); then the registered planner and `motion.steer` (via `simulation.plan_step`, as in simulate) choose
the next headings psi_{k+1} from (p_hat_k, P_k + Q, s_k, psi_k), and the next
waypoints s_{k+1} = s_k + v T [cos psi_{k+1}, sin psi_{k+1}]. Fed the positions,
headings and TOAs of a simulated run, it reproduces that run.

Input message (one JSON object per line):
  {"t": 12.0,                                  optional, echoed back [s]
   "uavs": [{"id": 1, "x": 0.0, "y": 0.0,      every UAV 1..N once, any order; local [m]
             "heading": 90.0,                  deg, counter-clockwise from east
             "z": 1000.0},                     optional local altitude [m] (default: the scenario's)
            {"id": 2, "lat": 47.0, "lon": 8.0, or WGS-84 (needs the scenario's [origin]);
             "alt": 1400.0, "heading": 90.0}], "alt" optional [m, ellipsoid]
   "toa": [3.3e-5, 3.1e-5]}                    optional: TOA of UAV i at index i-1 [s], any
                                               common epoch; null for a UAV that heard
                                               nothing; absent or null: no measurement
Output message:
  {"k": 3, "t": 12.0, "measured": true,
   "estimate": {"x", "y", "lat", "lon"}, "covariance": [[xx, xy], [xy, yy]],
   "ellipse95": {"semi_major", "semi_minor", "orientation_deg"},
   "waypoints": [{"id", "x", "y", "z", "heading", "lat", "lon", "alt"}],
   "criterion": 1.2e3, "flags": []}
lat/lon/alt only with an [origin]. A bad message gets {"error": "line L: FIELD: ..."}
and changes no state.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from typing import IO, Any

import numpy as np

from foxhunt import estimators, geodesy
from foxhunt.linalg import error_ellipse_axes
from foxhunt.models import tdoa
from foxhunt.planning import criteria, planners
from foxhunt.sim import Problem, plan_context, plan_step


class MessageError(ValueError):
    """A bad input message; the text names the field."""


def _num(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise MessageError(f"{where}: must be a finite number, got {json.dumps(v)}")
    return float(v)


def _opt(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


class PlanEngine:
    """The closed loop of one run (M = 1), one message at a time."""

    def __init__(self, problem: Problem, planner: str, criterion: str, origin: geodesy.Origin | None = None,
                 run_index: int = 0):  # fmt: skip
        self.problem, self.origin = problem, origin
        self.plan = planners.get_planner(planner)
        criteria.get_criterion(criterion)
        self.criterion = criterion
        # The scenario's estimator (and gate), as in simulate; a particle filter draws from
        # run `run_index`'s stream, so the engine reproduces that run of `foxhunt run`.
        setup = problem.estimation
        self.filt, self.params = estimators.get_estimator(setup.method), setup.params
        self.state = self.filt.init(setup.prior_mean, setup.prior_cov, np.array([run_index]), problem.seed,
                                    self.params)  # fmt: skip  # the predicted state for the next update
        self.gate = estimators.Gate.make(setup.gate, setup.gate_patience, setup.prior_mean, setup.prior_cov, 1)
        self.k = 0  # messages answered
        self.ctx: planners.PlanContext | None = None

    # -- parsing -------------------------------------------------------------------------
    def _uavs(self, msg: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n, fleet = self.problem.n_uav, self.problem.world.fleet
        uavs = msg.get("uavs")
        if not isinstance(uavs, list):
            raise MessageError(f"uavs: must be a list of the {n} UAVs' states")
        if len(uavs) != n:
            raise MessageError(f"uavs: must list all {n} UAVs, got {len(uavs)}")
        s, psi, alt = np.empty((n, 2)), np.empty(n), fleet.altitude.astype(float).copy()
        seen: set[int] = set()
        for j, u in enumerate(uavs):
            where = f"uavs[{j}]"
            if not isinstance(u, dict):
                raise MessageError(f"{where}: must be an object")
            uid = u.get("id")
            if isinstance(uid, bool) or not isinstance(uid, int) or not 1 <= uid <= n:
                raise MessageError(f"{where}.id: must be a UAV id 1..{n}, got {json.dumps(uid)}")
            if uid in seen:
                raise MessageError(f"{where}.id: UAV {uid} is listed twice")
            seen.add(uid)
            i = uid - 1
            local, geo = ("x" in u or "y" in u), ("lat" in u or "lon" in u)
            allowed = {"id", "heading"} | ({"x", "y", "z"} if local else {"lat", "lon", "alt"})
            extra = sorted(set(u) - allowed)
            if local and geo:
                raise MessageError(f"{where}: give x, y or lat, lon, not both")
            if extra:
                raise MessageError(f"{where}.{extra[0]}: unknown field")
            if not local and not geo:
                raise MessageError(f"{where}: missing x, y (or lat, lon)")
            for key in ("x", "y") if local else ("lat", "lon"):
                if key not in u:
                    raise MessageError(f"{where}.{key}: missing")
            if "heading" not in u:
                raise MessageError(f"{where}.heading: missing")
            psi[i] = math.radians(_num(u["heading"], f"{where}.heading"))
            if local:
                s[i] = _num(u["x"], f"{where}.x"), _num(u["y"], f"{where}.y")
                if "z" in u:
                    alt[i] = _num(u["z"], f"{where}.z")
            else:
                if self.origin is None:
                    raise MessageError(f"{where}.lat: lat/lon need a scenario with an [origin]")
                lat, lon = _num(u["lat"], f"{where}.lat"), _num(u["lon"], f"{where}.lon")
                if not (-90 <= lat <= 90 and -180 <= lon <= 180):
                    raise MessageError(f"{where}.lat: lat/lon out of range: {lat!r}, {lon!r}")
                h = _num(u["alt"], f"{where}.alt") if "alt" in u else self.origin.altitude + alt[i]
                x, y, up = geodesy.to_local(lat, lon, h, self.origin)
                s[i] = float(x), float(y)
                if "alt" in u:
                    alt[i] = float(up)
        return s, psi, alt

    def _toa(self, msg: dict) -> np.ndarray | None:
        n = self.problem.n_uav
        toa = msg.get("toa")
        if toa is None:
            return None
        if not isinstance(toa, list) or len(toa) != n:
            raise MessageError(f"toa: must be a list of {n} TOAs [s] (null for a UAV without one)")
        out = np.array([np.nan if v is None else _num(v, f"toa[{i}]") for i, v in enumerate(toa)])
        if np.sum(np.isfinite(out)) < 2:
            raise MessageError("toa: need TOAs from at least two UAVs")
        return out

    # -- one step --------------------------------------------------------------------------
    def step(self, msg: Any) -> dict:
        """Answer one message (see the module doc); raises MessageError and leaves the state as it was."""
        if not isinstance(msg, dict):
            raise MessageError("message: must be a JSON object")
        unknown = sorted(set(msg) - {"t", "uavs", "toa"})
        if unknown:
            raise MessageError(f"{unknown[0]}: unknown field (expected t, uavs, toa)")
        t = _num(msg["t"], "t") if msg.get("t") is not None else None
        s, psi, alt = self._uavs(msg)
        toa = self._toa(msg)
        pb, model = self.problem, self.problem.world.model

        state, gate_flags = self.state, []
        if toa is not None:
            have = np.flatnonzero(np.isfinite(toa))  # the lowest id present is the reference
            z = tdoa.toa_differences(toa[have], model.c)[None]
            heard = tdoa.TdoaModel(alt[have], model.sigma_toa, model.emitter_altitude, model.c)  # as reported
            upd = self.gate.update(self.filt, state, z, s[None, have], heard, self.params)
            state = upd.state
            gate_flags = [w for w, on in (("rejected", upd.rejected[0]), ("restarted", upd.restarted[0])) if on]
        est, cov = self.filt.moments(state)

        s1, psi1 = s[None], psi[None]
        ctx = self.ctx or plan_context(pb, self.criterion, psi1)
        step = plan_step(pb, self.plan, ctx, self.filt, self.params, state, self.k + 1, s1, psi1)
        pred, psi_next, s_next, infeasible = step.predicted, step.headings, step.positions, step.infeasible
        p_hat, cov_prior = self.filt.moments(pred)  # what the planner saw, as in simulate
        crit = criteria.criterion_value(self.criterion, cov_prior, p_hat, s_next, model)
        out = self._answer(t, toa is not None, est[0], cov[0], s_next[0], psi_next[0], float(crit[0]), bool(infeasible[0]))
        out["flags"] += gate_flags
        # Commit the state only now: a bad message above changed nothing.
        self.state, self.ctx, self.k = pred, ctx, self.k + 1
        return out

    def _answer(self, t, measured, est, cov, s_next, psi_next, crit, infeasible) -> dict:
        a, b, angle = error_ellipse_axes(cov)
        out: dict[str, Any] = {"k": self.k}
        if t is not None:
            out["t"] = t
        out["measured"] = measured
        out["estimate"] = {"x": float(est[0]), "y": float(est[1])}
        out["covariance"] = [[float(cov[0, 0]), float(cov[0, 1])], [float(cov[1, 0]), float(cov[1, 1])]]
        out["ellipse95"] = {"semi_major": float(a), "semi_minor": float(b), "orientation_deg": math.degrees(angle)}
        alt = self.problem.world.fleet.altitude
        wps = [
            {"id": i + 1, "x": float(s_next[i, 0]), "y": float(s_next[i, 1]), "z": float(alt[i]),
             "heading": math.degrees(psi_next[i])}
            for i in range(len(s_next))
        ]
        if self.origin is not None:
            lat, lon, _ = geodesy.to_geodetic(est[0], est[1], self.problem.world.emitter_altitude, self.origin)
            out["estimate"].update(lat=float(lat), lon=float(lon))
            wlat, wlon, walt = geodesy.to_geodetic(s_next[:, 0], s_next[:, 1], alt, self.origin)
            for i, w in enumerate(wps):
                w.update(lat=float(wlat[i]), lon=float(wlon[i]), alt=float(walt[i]))
        out["waypoints"] = wps
        out["criterion"] = _opt(crit)
        out["flags"] = ["infeasible"] if infeasible else []
        return out


def handle_line(engine: PlanEngine, line: str, number: int) -> str:
    """The answer line (JSON, no newline) to input line `number` (1-based)."""
    try:
        msg = json.loads(line)
    except json.JSONDecodeError as exc:
        return json.dumps({"error": f"line {number}: not JSON: {exc.msg} at column {exc.colno}"})
    try:
        return json.dumps(engine.step(msg), allow_nan=False)
    except MessageError as exc:
        return json.dumps({"error": f"line {number}: {exc}"})


def serve(engine: PlanEngine, lines: Iterable[str], out: IO) -> tuple[int, int]:
    """Answer every non-blank line, flushing after each; -> (answered, errors)."""
    answered = errors = 0
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        reply = handle_line(engine, line, number)
        errors += reply.startswith('{"error"')
        answered += 1
        out.write(reply + "\n")
        out.flush()
    return answered, errors
