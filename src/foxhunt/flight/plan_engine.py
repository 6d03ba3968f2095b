"""The real-time step: UAV states and new TOAs in, an estimate and the next waypoints out.

Three pieces, so that any transport can drive the same step (`foxhunt plan` reads JSON
lines; a MAVLink adapter would build the observation from autopilot fixes):

  parse_message(msg, n_uav, default_altitudes, origin) -> Observation   the JSON checks
  PlanEngine.step(observation) -> Command                               filter and planner
  serialize(command, origin, emitter_altitude) -> dict                  the JSON answer

`Observation` holds what the UAVs report in local coordinates; `local_state` (and
`Observation.from_geodetic`) convert WGS-84 fixes into them through the scenario's
[origin]. `handle_line` and `serve` answer JSON lines on top of the three
(`PlanEngine.answer` does one decoded message).

`PlanEngine` keeps the filter state between observations and does, per observation,
what one step of `simulation.simulate` does, in the order a flight sees it: the UAVs
report where they are (s_k, psi_k) with the TOAs they measured there; the scenario's
estimator (`[estimator] method`, the EKF by default, with its gate) updates with
z_k = c (toa_ref - toa_j) (from P^- of the previous observation, or the prior on the
first one); then the registered planner and `motion.steer` (via `simulation.plan_step`,
as in simulate) choose the next headings psi_{k+1} from (p_hat_k, P_k + Q, s_k, psi_k),
and the next waypoints s_{k+1} = s_k + v T [cos psi_{k+1}, sin psi_{k+1}]. Fed the
positions, headings and TOAs of a simulated run, it reproduces that run.

Input message (one JSON object per line, at most MAX_LINE characters):
  {"t": 12.0,                                  optional, echoed back [s]; after the last
                                               answered message's t (else an error)
   "uavs": [{"id": 1, "x": 0.0, "y": 0.0,      every UAV 1..N once, any order; local [m]
             "heading": 90.0,                  deg, counter-clockwise from east
             "z": 1000.0},                     optional local altitude [m] (default: the scenario's)
            {"id": 2, "lat": 47.0, "lon": 8.0, or WGS-84 (needs the scenario's [origin]);
             "alt": 1400.0, "heading": 90.0}], "alt" optional [m, ellipsoid]
   "toa": [3.3e-5, 3.1e-5],                    optional: TOA of UAV i at index i-1 [s], any
                                               common epoch; null for a UAV that heard
                                               nothing; absent or null: no measurement
   "reference_toa": [2.1e-5, 2.6e-5]}          the reference emitter's TOAs, as toa (needed
                                               with toa when the scenario calibrates the
                                               clocks against its [reference]; else ignored)
Output message:
  {"k": 3, "t": 12.0, "measured": true,
   "estimate": {"x", "y", "lat", "lon"}, "covariance": [[xx, xy], [xy, yy]],
   "ellipse95": {"semi_major", "semi_minor", "orientation_deg"},
   "waypoints": [{"id", "x", "y", "z", "heading", "lat", "lon", "alt"}],
   "criterion": 1.2e3, "fit": {"chi2": 3.1, "dof": 2, "p_value": 0.21}, "flags": []}
lat/lon/alt only with an [origin]; "criterion" is null when not finite; "fit" is the goodness
of fit of the estimate to every measurement the estimator took in so far (estimators.fit:
chi2 of the normalized residuals at the estimate, dof = scalar measurements - 2, p_value
null where dof <= 0); "flags" are
"infeasible" (no heading met the constraints), "rejected" (the gate skipped the TOAs),
"restarted" (the gate restarted the estimator from the prior), "degenerate" (the update was
not finite and was skipped), "impossible" (the TOAs are physically impossible, e.g. one 1 ms
off: a range difference beyond the UAVs' 3-D distance plus 5 sigma; they are not used), "gap"
(t is more than GAP_STEPS dt after the last answered message's: messages were lost, the filter
still predicted one step), in that order. A bad message gets {"error": "line L: FIELD: ..."} and
changes no state; so does one whose t repeats or precedes the last answered message's (a
retransmit, or out of order), and a line longer than MAX_LINE, unread.

Bounds (beyond them no flight makes sense, and doubles overflow in the squared ranges):
|x|, |y|, |z|, |alt| <= MAX_COORDINATE = 1e7 m; |toa| <= MAX_TOA = 1e10 s (any epoch, e.g.
GPS seconds) and |toa_j - toa_ref| <= MAX_TOA_DIFFERENCE = 1 s (c dt = 3e8 m, more than
any range difference within the position bounds). TOAs of a JSON line beyond EXACT_ABOVE = 1 s in
magnitude (absolute times) are made relative to the reference's exactly, from the numbers'
decimal text (ExactFloat), before they become doubles. A step whose estimate, covariance or
waypoints come out non-finite fails (StepError) and changes no state either.
"""

from __future__ import annotations

import copy
import decimal
import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import IO, Any, Self

import numpy as np

from foxhunt import estimators, geodesy
from foxhunt.estimators import fit
from foxhunt.estimators.fit import Fit
from foxhunt.estimators.gnss_bias import heard_model
from foxhunt.flight import gpstime
from foxhunt.models.report import ReportError, SensorReport, measurement
from foxhunt.planning import criteria, planners
from foxhunt.scenario import cut
from foxhunt.sim import Problem, plan_context, plan_step
from foxhunt.sim.summary import ellipse95, fit_summary

MAX_COORDINATE = 1e7  # m: |x|, |y|, |z|, |alt| (the Earth's diameter is 1.3e7 m)
MAX_TOA = 1e10  # s: |toa| in any epoch (GPS seconds are ~1.4e9)
MAX_TOA_DIFFERENCE = 1.0  # s: |toa_j - toa_ref|; c * 1 s = 3e8 m
EXACT_ABOVE = 1.0  # s: TOAs beyond this (absolute times) are subtracted exactly in decimal (_exactly_relative)
ECHO = 200  # characters of a bad value quoted in an error
MAX_LINE = 2**20  # characters of one input line (a message of 100 UAVs is about 20 000): a longer one is refused unread
GAP_STEPS = 5.0  # a message whose t is more than this many dt after the last answered one is flagged "gap"


def _sci(x: float) -> str:
    """1e7 as "1e7" (not "1e+07") in the error messages."""
    return f"{x:g}".replace("e+0", "e").replace("e+", "e")


class MessageError(ValueError):
    """A bad input message; the text names the field."""


class StepError(ValueError):
    """A step that degenerated (a non-finite estimate, covariance or waypoint); nothing changed."""


def _echo(v: Any) -> str:
    """v as JSON for an error message, cut to ECHO characters (a bad value may be megabytes)."""
    try:
        text = json.dumps(v)
    except (ValueError, RecursionError):  # an integer past the str limit, nesting past the stack
        text = f"<{type(v).__name__}>"
    return cut(text, ECHO)


def _frozen(a: Any) -> np.ndarray:
    """A read-only float copy of a."""
    out = np.array(a, dtype=float)
    out.flags.writeable = False
    return out


# -- the observation -----------------------------------------------------------------------
@dataclass(frozen=True, eq=False)  # eq on arrays is ambiguous: compare fields
class Observation:
    """What the N UAVs report at one step, in the local frame (one run: no run axis).

    The arrays are stored as read-only float copies; the constructor raises ValueError
    naming the field when the shapes disagree or a value is not finite.
    """

    positions: np.ndarray  # s (N, 2) [m], local east, north
    headings: np.ndarray  # psi (N,) [rad], counter-clockwise from east
    altitudes: np.ndarray  # (N,) [m], local up: as reported, or the scenario's
    toa: np.ndarray | None = None  # (N,) [s], any common epoch, NaN for a UAV that heard nothing; None: no measurement
    t: float | None = None  # [s], echoed in the Command
    # Where the TOAs were received, when that is not where the UAVs are now (a live link
    # reports the fixes of the reception instants a moment later): (N, 2) [m] and (N,) [m,
    # local up]; None: at `positions` and `altitudes`. The planner starts from `positions`.
    measured_positions: np.ndarray | None = None
    measured_altitudes: np.ndarray | None = None
    # The reference emitter's TOAs (N,) [s] (any common epoch, NaN for none) of the same step, for a
    # scenario that calibrates the receivers' clocks against its [reference]; None: not reported.
    reference_toa: np.ndarray | None = None

    def __post_init__(self) -> None:
        pos, psi, alt = _frozen(self.positions), _frozen(self.headings), _frozen(self.altitudes)
        if pos.ndim != 2 or pos.shape[1] != 2:
            raise ValueError(f"positions: must have shape (N, 2), got {pos.shape}")
        n = pos.shape[0]
        for name, a in (("headings", psi), ("altitudes", alt)):
            if a.shape != (n,):
                raise ValueError(f"{name}: must have shape ({n},) like positions, got {a.shape}")
        for name, a in (("positions", pos), ("headings", psi), ("altitudes", alt)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name}: must be finite")
        for name, a in (("positions", pos), ("altitudes", alt)):
            if np.any(np.abs(a) > MAX_COORDINATE):
                raise ValueError(f"{name}: must be within {_sci(MAX_COORDINATE)} m of the origin")
        toa, ref_toa = _toa_field(self.toa, "toa", n), _toa_field(self.reference_toa, "reference_toa", n)
        if self.t is not None and not math.isfinite(self.t):
            raise ValueError(f"t: must be finite or None, got {self.t!r}")
        t = None if self.t is None else float(self.t)
        mpos = pos if self.measured_positions is None else _frozen(self.measured_positions)
        malt = alt if self.measured_altitudes is None else _frozen(self.measured_altitudes)
        for name, a, shape in (("measured_positions", mpos, (n, 2)), ("measured_altitudes", malt, (n,))):
            if a.shape != shape:
                raise ValueError(f"{name}: must have shape {shape} like positions, got {a.shape}")
            if not np.all(np.isfinite(a)) or np.any(np.abs(a) > MAX_COORDINATE):
                raise ValueError(f"{name}: must be finite and within {_sci(MAX_COORDINATE)} m of the origin")
        for name, value in (
            ("positions", pos),
            ("headings", psi),
            ("altitudes", alt),
            ("toa", toa),
            ("t", t),
            ("measured_positions", mpos),
            ("measured_altitudes", malt),
            ("reference_toa", ref_toa),
        ):
            object.__setattr__(self, name, value)

    @property
    def n_uav(self) -> int:
        return self.positions.shape[0]

    @classmethod
    def from_geodetic(
        cls, lat, lon, headings, origin: geodesy.Origin, default_altitudes, alt=None, toa=None, t: float | None = None
    ) -> Observation:
        """The observation of WGS-84 fixes lat, lon (N,) [deg], alt (N,) [m, ellipsoid; NaN or
        None: not reported]; headings (N,) [rad] and the rest as in the constructor (see local_state)."""
        positions, altitudes = local_state(lat, lon, alt, origin, default_altitudes)
        return cls(positions, headings, altitudes, toa, t)


def local_state(lat, lon, alt, origin: geodesy.Origin, default_altitudes) -> tuple[np.ndarray, np.ndarray]:
    """Local positions (..., 2) [m] and altitudes (...) [m] of UAV fixes through the scenario's origin.

    lat, lon (...) [deg]; alt (...) [m above the WGS-84 ellipsoid], NaN (or alt None for all)
    where a fix has none; default_altitudes (...) [m, local up], the scenario's. A fix with
    an altitude gets its up coordinate; one without is taken at the ellipsoid height
    origin.altitude + default and keeps the default (its up coordinate would differ by the
    curvature drop, which the flat-frame model does not carry; see geodesy).
    """
    lat, lon = np.asarray(lat, dtype=float), np.asarray(lon, dtype=float)
    default = np.broadcast_to(np.asarray(default_altitudes, dtype=float), lat.shape)
    given = np.full(lat.shape, np.nan) if alt is None else np.broadcast_to(np.asarray(alt, dtype=float), lat.shape)
    missing = np.isnan(given)
    x, y, up = geodesy.to_local(lat, lon, np.where(missing, origin.altitude + default, given), origin)
    return np.stack([x, y], axis=-1), np.where(missing, default, up)


# -- parsing: JSON message -> Observation --------------------------------------------------
def _num(v: Any, where: str, limit: float | None = None, unit: str = "") -> float:
    """v as a float; a MessageError naming `where` unless it is a finite number with |v| <= limit."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise MessageError(f"{where}: must be a finite number, got {_echo(v)}")
    try:
        f = float(v)
    except OverflowError:  # an integer beyond the doubles: out of range, not "not finite"
        f = math.inf
        if limit is None:
            raise MessageError(f"{where}: out of range (beyond a double), got {_echo(v)}") from None
    else:
        if not math.isfinite(f):
            raise MessageError(f"{where}: must be a finite number, got {_echo(v)}")
    if limit is not None and abs(f) > limit:
        raise MessageError(f"{where}: out of range (at most {_sci(limit)} {unit} in magnitude), got {_echo(v)}")
    return f


def _toa_field(value, name: str, n: int) -> np.ndarray | None:
    """An Observation's TOA vector (`toa`, `reference_toa`) checked, or None: shape (n,), finite or
    NaN (a UAV that heard nothing), at least two UAVs, within range (_check_toa)."""
    if value is None:
        return None
    toa = _frozen(value)
    if toa.shape != (n,):
        raise ValueError(f"{name}: must have shape ({n},) like positions, got {toa.shape}")
    if np.any(np.isinf(toa)):
        raise ValueError(f"{name}: must be finite or NaN (a UAV that heard nothing)")
    if np.sum(np.isfinite(toa)) < 2:
        raise ValueError(f"{name}: need TOAs from at least two UAVs")
    _check_toa(toa, name, ValueError)
    return toa


def _check_toa(toa: np.ndarray, where: str, error: type[ValueError]) -> None:
    """toa (N,) [s], NaN for none: |toa| <= MAX_TOA and within MAX_TOA_DIFFERENCE of the reference's."""
    have = np.flatnonzero(np.isfinite(toa))
    for i in have:
        if abs(toa[i]) > MAX_TOA:
            raise error(f"{where}[{i}]: out of range (at most {_sci(MAX_TOA)} s in magnitude), got {toa[i]!r}")
    ref = have[0]  # the lowest id present, as in the step
    for i in have[1:]:
        dt = float(toa[i]) - float(toa[ref])  # both within MAX_TOA: no overflow
        if abs(dt) > MAX_TOA_DIFFERENCE:
            raise error(
                f"{where}[{i}]: differs from toa[{ref}] by {dt:g} s (at most {_sci(MAX_TOA_DIFFERENCE)} s: "
                f"c dt would exceed any range difference)"
            )


def parse_message(msg: Any, n_uav: int, default_altitudes: np.ndarray, origin: geodesy.Origin | None) -> Observation:
    """The Observation of one decoded JSON message (see the module doc); raises MessageError.

    n_uav: the scenario's N; default_altitudes (N,) [m]: the scenario's, for UAVs that
    report none; origin: the scenario's, needed only by lat/lon states.
    """
    if not isinstance(msg, dict):
        raise MessageError("message: must be a JSON object")
    unknown = sorted(set(msg) - {"t", "uavs", "toa", "reference_toa"})
    if unknown:
        raise MessageError(f"{_key(unknown[0])}: unknown field (expected t, uavs, toa, reference_toa)")
    t = _num(msg["t"], "t") if msg.get("t") is not None else None
    s, psi, alt = _uavs(msg, n_uav, default_altitudes, origin)
    return Observation(s, psi, alt, _toa(msg, n_uav), t, reference_toa=_toa(msg, n_uav, "reference_toa"))


def _key(k: str) -> str:
    """A field name for an error message, cut like a value."""
    return cut(k, ECHO)


def _uavs(msg: dict, n: int, default_altitudes: np.ndarray, origin: geodesy.Origin | None):
    """(positions (N, 2) [m], headings (N,) [rad], altitudes (N,) [m]) of msg["uavs"]."""
    uavs = msg.get("uavs")
    if not isinstance(uavs, list):
        raise MessageError(f"uavs: must be a list of the {n} UAVs' states")
    if len(uavs) != n:
        raise MessageError(f"uavs: must list all {n} UAVs, got {len(uavs)}")
    s, psi, alt = np.empty((n, 2)), np.empty(n), np.array(default_altitudes, dtype=float)
    seen: set[int] = set()
    for j, u in enumerate(uavs):
        where = f"uavs[{j}]"
        if not isinstance(u, dict):
            raise MessageError(f"{where}: must be an object")
        uid = u.get("id")
        if isinstance(uid, bool) or not isinstance(uid, int) or not 1 <= uid <= n:
            raise MessageError(f"{where}.id: must be a UAV id 1..{n}, got {_echo(uid)}")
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
            raise MessageError(f"{where}.{_key(extra[0])}: unknown field")
        if not local and not geo:
            raise MessageError(f"{where}: missing x, y (or lat, lon)")
        for key in ("x", "y") if local else ("lat", "lon"):
            if key not in u:
                raise MessageError(f"{where}.{key}: missing")
        if "heading" not in u:
            raise MessageError(f"{where}.heading: missing")
        psi[i] = math.radians(_num(u["heading"], f"{where}.heading"))
        if local:
            s[i] = (_num(u["x"], f"{where}.x", MAX_COORDINATE, "m"), _num(u["y"], f"{where}.y", MAX_COORDINATE, "m"))
            if "z" in u:
                alt[i] = _num(u["z"], f"{where}.z", MAX_COORDINATE, "m")
        else:
            if origin is None:
                raise MessageError(f"{where}.lat: lat/lon need a scenario with an [origin]")
            lat, lon = _num(u["lat"], f"{where}.lat"), _num(u["lon"], f"{where}.lon")
            if not (-90 <= lat <= 90 and -180 <= lon <= 180):
                raise MessageError(f"{where}.lat: lat/lon out of range: {lat!r}, {lon!r}")
            h = _num(u["alt"], f"{where}.alt", MAX_COORDINATE, "m") if "alt" in u else None
            # One fix at a time (as the answers' digests were pinned), through the same
            # conversion a MAVLink adapter uses for a whole fleet.
            s[i], alt[i] = local_state(lat, lon, h, origin, alt[i])
            if max(abs(s[i, 0]), abs(s[i, 1]), abs(alt[i])) > MAX_COORDINATE:  # e.g. the far side of the Earth
                raise MessageError(
                    f"{where}.lat: the fix is more than {_sci(MAX_COORDINATE)} m from the origin in the local frame"
                )
    return s, psi, alt


def _toa(msg: dict, n: int, key: str = "toa") -> np.ndarray | None:
    """msg[key] ("toa" or "reference_toa") as (N,) [s], NaN for null; None when absent or null."""
    toa = msg.get(key)
    if toa is None:
        return None
    if not isinstance(toa, list) or len(toa) != n:
        raise MessageError(f"{key}: must be a list of {n} TOAs [s] (null for a UAV without one)")
    out = np.array([np.nan if v is None else _num(v, f"{key}[{i}]", MAX_TOA, "s") for i, v in enumerate(toa)])
    if np.sum(np.isfinite(out)) < 2:
        raise MessageError(f"{key}: need TOAs from at least two UAVs")
    _check_toa(out, key, MessageError)
    return _exactly_relative(toa, out)


class ExactFloat(float):
    """A JSON number as a float that keeps its decimal text (handle_line's parse_float)."""

    text: str

    def __new__(cls, text: str) -> Self:
        obj = super().__new__(cls, text)
        obj.text = text
        return obj


def _exactly_relative(values: list, out: np.ndarray) -> np.ndarray:
    """The TOAs out (N,) [s], NaN for none, relative to the reference's (the lowest id present),
    subtracted exactly from the numbers' decimal texts, when some |toa| > EXACT_ABOVE (an
    absolute time, e.g. GPS seconds of 1.4e9, where a double resolves only 2.4e-7 s: 72 m);
    `out` as it is otherwise (and for numbers without their text), bit for bit as before."""
    have = np.flatnonzero(np.isfinite(out))
    texts = [getattr(values[i], "text", None) for i in have]
    if np.max(np.abs(out[have])) <= EXACT_ABOVE or None in texts:
        return out
    exact = [decimal.Decimal(str(t)) for t in texts]
    rel = np.full(out.shape, np.nan)
    rel[have] = [float(gpstime.sub(d, exact[0])) for d in exact]
    return rel


# -- the step: Observation -> Command ------------------------------------------------------
@dataclass(frozen=True, eq=False)  # eq on arrays is ambiguous: compare fields
class Command:
    """The engine's answer to one Observation: where the emitter is, where the UAVs fly next."""

    k: int  # observations answered before this one (0 for the first)
    t: float | None  # the observation's t [s]
    measured: bool  # the observation had TOAs
    estimate: np.ndarray  # p_hat_k (2,) [m], local, after this observation's TOAs
    covariance: np.ndarray  # P_k (2, 2) [m^2]
    waypoints: np.ndarray  # s_{k+1} (N, 2) [m], local
    headings: np.ndarray  # psi_{k+1} (N,) [rad], counter-clockwise from east
    altitudes: np.ndarray  # (N,) [m], local up: the scenario's planned altitudes
    criterion: float  # the planner's criterion at the waypoints (inf or NaN when undefined)
    flags: tuple[str, ...]  # of "infeasible", "rejected", "restarted", "degenerate", "impossible", "gap", in that order
    fit: Fit | None = None  # the estimate's goodness of fit to every measurement taken in so far (estimators.fit)


# The message's words for a report that gives no measurement (models.report.ReportError's field).
_REPORT_ERRORS = {
    "reference": "reference_toa: needed with toa: the scenario calibrates the receivers' clocks against its "
    "[reference] emitter",
    "reference_sensors": "reference_toa: need TOAs of both emitters from at least two UAVs",
    "sensors": "toa: need TOAs from at least two UAVs",
}


class PlanEngine:
    """The closed loop of one run (M = 1), one observation at a time."""

    def __init__(
        self, problem: Problem, planner: str, criterion: str, origin: geodesy.Origin | None = None, run_index: int = 0
    ):
        self.problem, self.origin = problem, origin
        self.plan = planners.get_planner(planner)
        if self.plan.told_truth:  # it reads PlanContext.truth, which a real flight does not have
            raise ValueError(
                f"planner {planner!r} is told the true emitter position: it exists only in simulation "
                "(a limit, not a recommendation); choose another planner"
            )
        criteria.get_criterion(criterion)
        self.criterion = criterion
        # The scenario's estimator (and gate), as in simulate; a particle filter draws from
        # run `run_index`'s stream, so the engine reproduces that run of `foxhunt run`.
        setup = problem.estimation
        self.filt, self.params = setup.estimator(), setup.params
        self.state = self.filt.init(
            setup.prior_mean, setup.prior_cov, np.array([run_index]), problem.seed, self.params
        )  # the predicted state for the next update
        self.gate = estimators.Gate.make(setup.gate, setup.gate_patience, setup.prior_mean, setup.prior_cov, 1)
        self.k = 0  # observations answered
        self.t_last: float | None = None  # t of the last answered observation that had one (the order check)
        self.t_next: float | None = None  # the time [s] the state is predicted to (the last t + dt), if messages give t
        # The measurements the estimator took in so far, for the fit check of every answer.
        told = problem.estimation.model_of(problem.world)  # R as the filter has it (its noise models)
        w = problem.world.model
        self.history = fit.TdoaHistory(w.sigma_toa, w.emitter_altitude, w.c, told)
        self.ctx: planners.PlanContext | None = None  # fixed by the first observation's headings
        self.prepared = self._prepare()

    def _prepare(self) -> dict:
        """The planner's memory after planning the first step from the scenario's start (positions0,
        headings0, the prior), made before any observation arrives. A planner with a costly first
        plan (mission's multistart, about a second) refines it from there at the first observation
        instead of starting cold, so no answer waits for it; -> entries for PlanContext.memory."""
        pb, w = self.problem, self.problem.world
        ctx = plan_context(pb, self.criterion, w.headings0[None])
        plan_step(
            pb,
            self.plan,
            ctx,
            self.filt,
            self.params,
            copy.deepcopy(self.state),
            1,
            w.positions0[None],
            w.headings0[None],
        )
        return {
            planners.PREPARED + name: mem["x"]
            for name, mem in ctx.memory.items()
            if isinstance(mem, dict) and "x" in mem
        }

    def step(self, obs: Observation) -> Command:
        """The estimator's update with obs's TOAs (if any), then the planner's next waypoints.

        Raises ValueError for an observation of another number of UAVs than the scenario's,
        StepError when the estimate, covariance or waypoints come out non-finite. The engine's state (filter, gate, k) is replaced only when the step returns: an
        exception anywhere (a bad observation, a failure in the estimator or planner) leaves
        it as it was.
        """
        if not isinstance(obs, Observation):
            raise TypeError(f"step takes an Observation (parse_message makes one), got {type(obs).__name__}")
        pb = self.problem
        model = pb.estimation.model_of(pb.world)  # the filter's and planner's, as simulate's criterion has it
        if obs.n_uav != pb.n_uav:
            raise ValueError(f"observation: has {obs.n_uav} UAVs, the scenario {pb.n_uav}")
        gap = self._check_time(obs.t, strictly=True)
        # Copies: the gate counts rejections in place and a particle filter's state holds
        # the generators it draws from.
        state, gate = copy.deepcopy(self.state), copy.deepcopy(self.gate)
        state, flags, taken = self._update(obs, self._predict_to(state, obs.t), gate)
        s, psi = obs.positions[None], obs.headings[None]
        if self.ctx is None:
            ctx = plan_context(pb, self.criterion, psi)
            ctx.memory.update(self.prepared)  # the planner takes (pops) what it uses
        else:
            ctx = self.ctx
        planned = plan_step(pb, self.plan, ctx, self.filt, self.params, state, self.k + 1, s, psi)
        s_next = planned.positions
        # The criterion of what the planner saw (p_hat, P^-), as in simulate.
        p_hat, cov_prior = self.filt.moments(planned.predicted)
        crit = criteria.criterion_value(self.criterion, cov_prior, p_hat, s_next, model)
        mean, cov = self.filt.moments(state)
        # Within the bounds of parse_message this should not happen; if the numerics still
        # degenerate, fail before anything is committed (and before NaN reaches the JSON).
        for name, a in (("estimate", mean), ("covariance", cov), ("waypoints", s_next), ("headings", planned.headings)):
            if not np.all(np.isfinite(a)):
                raise StepError(f"{name}: not finite after this observation (the observation is ignored)")
        command = Command(
            k=self.k,
            t=obs.t,
            measured=obs.toa is not None,
            estimate=_frozen(mean[0]),
            covariance=_frozen(cov[0]),
            waypoints=_frozen(s_next[0]),
            headings=_frozen(planned.headings[0]),
            altitudes=_frozen(pb.world.fleet.altitude),
            criterion=float(crit[0]),
            flags=("infeasible",) * bool(planned.infeasible[0]) + tuple(flags) + ("gap",) * gap,
            fit=fit.fit_of(mean[0], self.history.batches(pending=taken)),  # the new measurement not kept yet
        )
        self.state, self.gate, self.ctx, self.k = planned.predicted, gate, ctx, self.k + 1
        self.t_last = self.t_last if obs.t is None else obs.t
        self.t_next = None if obs.t is None else obs.t + pb.dt
        if taken is not None:
            self.history.add(*taken)
        return command

    def _check_time(self, t: float | None, strictly: bool) -> bool:
        """Raise MessageError when t is not after (strictly: not after; else: before) the last answered
        observation's t: a repeated message (a retransmit) or one out of order would otherwise be taken
        in again, or late, as if new. -> whether t jumps more than GAP_STEPS dt past it (messages lost:
        flagged; the filter predicts over the whole gap). A t of None is not checked."""
        last = self.t_last
        if t is None or last is None:
            return False
        if t < last or (strictly and t == last):
            how = "repeats" if t == last else "is before"
            raise MessageError(
                f"t: {t!r} {how} the last answered message's t = {last!r} (a duplicate or out of order): ignored"
            )
        return t - last > GAP_STEPS * self.problem.dt

    def _update(self, obs: Observation, state: Any, gate: Any) -> tuple[Any, list[str], tuple | None]:
        """The estimator's update of `state` with obs's TOAs (gate updated in place); ->
        (state, flags, (z, s, altitudes, position_var or None) of the measurement taken in, or None)."""
        flags: list[str] = []
        taken = None  # (z, s, altitudes, position_var) of a measurement the estimator took in
        told = self.problem.estimation.model_of(self.problem.world)
        if obs.toa is not None:
            mpos, malt = obs.measured_positions, obs.measured_altitudes
            assert mpos is not None and malt is not None  # __post_init__ fills them in
            # the UAVs that heard (both emitters, for a calibrated model), at their reported heights, the
            # lowest id present the reference: the scenario's model of them (models.report)
            ref = None if obs.reference_toa is None else obs.reference_toa[None]
            try:
                meas = measurement(told, SensorReport(mpos[None], obs.toa[None], malt, ref))
            except ReportError as exc:
                raise MessageError(_REPORT_ERRORS.get(exc.field, f"toa: {exc}")) from None
            bias = self.problem.estimation.bias  # with bias states: the biases of the UAVs that heard
            upd = gate.update(self.filt, state, meas.z, meas.s, heard_model(meas, bias), self.params)
            state = upd.state
            flags = [
                w
                for w, on in (
                    ("rejected", upd.rejected[0]),
                    ("restarted", upd.restarted[0]),
                    ("degenerate", upd.degenerate[0]),
                    ("impossible", upd.impossible[0]),
                )
                if on
            ]
            if not (upd.rejected[0] or upd.degenerate[0] or upd.impossible[0]):
                taken = meas.record()
        return state, flags, taken

    def _predict_to(self, state, t: float | None):
        """state predicted on over t - t_next when an observation's time t [s] is later than the time the
        state was predicted to (the last message's t + the scenario's dt); as it is otherwise (no t, or
        an observation early: a prediction is not undone)."""
        if t is None or self.t_next is None or t <= self.t_next:
            return state
        return self.filt.predict(state, self.problem.estimation.transition, t - self.t_next, self.params)

    def absorb(self, obs: Observation) -> list[str]:
        """Take in obs's TOAs without planning (an extra emission between two steps, e.g. when
        `foxhunt fly` has two ready at one step): the update, then the prediction P += Q, as
        between two steps; k does not advance. -> the update's flags (as a Command's, without
        "infeasible"). The state is replaced only when it returns, as in step. obs.t may equal the last
        step's t (the extras of a step share it) but not be before it (MessageError); it is not kept."""
        if not isinstance(obs, Observation) or obs.toa is None:
            raise TypeError("absorb takes an Observation with TOAs")
        if obs.n_uav != self.problem.n_uav:
            raise ValueError(f"observation: has {obs.n_uav} UAVs, the scenario {self.problem.n_uav}")
        self._check_time(obs.t, strictly=False)
        state, gate = copy.deepcopy(self.state), copy.deepcopy(self.gate)
        state, flags, taken = self._update(obs, self._predict_to(state, obs.t), gate)
        predicted = self.filt.predict(state, self.problem.estimation.transition, self.problem.dt, self.params)
        mean, cov = self.filt.moments(predicted)
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
            raise StepError("estimate: not finite after this observation (the observation is ignored)")
        self.state, self.gate = predicted, gate
        self.t_next = None if obs.t is None else obs.t + self.problem.dt
        if taken is not None:
            self.history.add(*taken)
        return flags

    def answer(self, msg: Any) -> dict:
        """serialize(step(parse_message(msg))) with this engine's scenario: one decoded JSON message."""
        pb = self.problem
        obs = parse_message(msg, pb.n_uav, pb.world.fleet.altitude, self.origin)
        return serialize(self.step(obs), self.origin, pb.world.emitter_altitude)


# -- serialising: Command -> JSON answer ---------------------------------------------------
def serialize(command: Command, origin: geodesy.Origin | None, emitter_altitude: float) -> dict:
    """The JSON answer to a Command (see the module doc); lat/lon/alt only with an origin,
    the estimate's at the emitter altitude [m, local up]."""
    est, cov, s_next, alt = command.estimate, command.covariance, command.waypoints, command.altitudes
    out: dict[str, Any] = {"k": command.k}
    if command.t is not None:
        out["t"] = command.t
    out["measured"] = command.measured
    out["estimate"] = {"x": float(est[0]), "y": float(est[1])}
    out["covariance"] = [[float(cov[0, 0]), float(cov[0, 1])], [float(cov[1, 0]), float(cov[1, 1])]]
    ell = ellipse95(cov)  # locate's, without the compass bearing
    out["ellipse95"] = {key: ell[key] for key in ("semi_major", "semi_minor", "orientation_deg")}
    wps = [
        {
            "id": i + 1,
            "x": float(s_next[i, 0]),
            "y": float(s_next[i, 1]),
            "z": float(alt[i]),
            "heading": math.degrees(command.headings[i]),
        }
        for i in range(len(s_next))
    ]
    if origin is not None:
        lat, lon, _ = geodesy.to_geodetic(est[0], est[1], emitter_altitude, origin)
        out["estimate"].update(lat=float(lat), lon=float(lon))
        wlat, wlon, walt = geodesy.to_geodetic(s_next[:, 0], s_next[:, 1], alt, origin)
        for i, w in enumerate(wps):
            w.update(lat=float(wlat[i]), lon=float(wlon[i]), alt=float(walt[i]))
    out["waypoints"] = wps
    out["criterion"] = command.criterion if math.isfinite(command.criterion) else None
    if command.fit is not None:
        out["fit"] = fit_summary(command.fit)
    out["flags"] = list(command.flags)
    return out


# -- JSON lines --------------------------------------------------------------------------
def _too_long(number: int, length: int) -> str:
    return json.dumps({"error": f"line {number}: longer than {MAX_LINE} characters ({length}): refused unread"})


def handle_line(engine: PlanEngine, line: str, number: int) -> str:
    """The answer line (JSON, no newline) to input line `number` (1-based)."""
    if len(line) > MAX_LINE and len(line.rstrip("\r\n")) > MAX_LINE:
        return _too_long(number, len(line.rstrip("\r\n")))
    try:
        msg = json.loads(line, parse_float=ExactFloat)  # the texts, for absolute TOAs (_exactly_relative)
    except json.JSONDecodeError as exc:
        return json.dumps({"error": f"line {number}: not JSON: {exc.msg} at column {exc.colno}"})
    except RecursionError:
        return json.dumps({"error": f"line {number}: not JSON: nested too deeply"})
    except ValueError:  # Python's limit on the digits of an integer (4300)
        return json.dumps({"error": f"line {number}: not JSON: a number with too many digits"})
    try:
        return json.dumps(engine.answer(msg), allow_nan=False)
    except (MessageError, StepError) as exc:
        return json.dumps({"error": f"line {number}: {exc}"})
    except (ValueError, ArithmeticError, RecursionError) as exc:  # a failure in the step: its state is unchanged
        return json.dumps({"error": f"line {number}: step: failed ({type(exc).__name__}: {_key(str(exc))})"})


def _bounded_lines(lines: Iterable[str] | IO) -> Iterator[str | int]:
    """The lines of `lines`; from a stream (one with readline), a line longer than MAX_LINE characters
    as its length instead, read through in pieces and not kept (a runaway sender's line may be
    gigabytes)."""
    readline = getattr(lines, "readline", None)
    if readline is None:
        yield from lines
        return
    while line := readline(MAX_LINE + 2):  # room for "\r\n"
        if len(line) <= MAX_LINE or line.endswith("\n"):
            yield line
            continue
        length = len(line)
        while not line.endswith("\n") and (line := readline(MAX_LINE)):
            length += len(line)
        yield length - line.endswith("\n") - line.endswith("\r\n")


def serve(engine: PlanEngine, lines: Iterable[str] | IO, out: IO) -> tuple[int, int]:
    """Answer every non-blank line, flushing after each; -> (answered, errors). A line longer than
    MAX_LINE characters gets an error without being read into memory whole."""
    answered = errors = 0
    for number, line in enumerate(_bounded_lines(lines), start=1):
        if isinstance(line, int):
            reply = _too_long(number, line)
        elif not line.strip():
            continue
        else:
            reply = handle_line(engine, line, number)
        errors += reply.startswith('{"error"')
        answered += 1
        out.write(reply + "\n")
        out.flush()
    return answered, errors
