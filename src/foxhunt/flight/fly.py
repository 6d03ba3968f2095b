"""`foxhunt fly`: live guidance, the real-time step of `foxhunt plan` closed on the autopilots.

The loop (`Flight.run`), clocked by the host's wall clock: step k is due at t0 + k dt
(time.monotonic(); dt the scenario's) for k = 0..K (the scenario's steps). Between steps it
reads every MAVLink link (`mavlink.Link.poll`) and the TOA stream, and sends each vehicle the
ground station's HEARTBEAT once a second. At each step:

1. the links: a UAV whose HEARTBEAT is older than `link_timeout` is lost for the rest of the
   flight (reported once; never commanded again; its TOAs no longer expected; the planner
   keeps it at its last fix, where it loiters at its last waypoint); a UAV not in a guided
   mode, not armed, or whose last fix is older than `link_timeout` is not commanded (one line
   when that changes) but its fixes and TOAs are still used;
2. the emissions: TOA lines are grouped by gps_time (`Emissions`). An emission is ready when
   every UAV not lost has reported and every reception instant lies inside the UAVs' fixes
   (so their positions there are interpolated, not extrapolated); at `toa_wait` seconds after
   its gps_time one that is not ready is used as it is if two UAVs or more heard it with
   fixes around their instants (`toa-partial`), else dropped (`toa-missing`). The ready
   emissions of a step go to the flight log and, in time order, to the estimator: the older
   ones without planning (`PlanEngine.absorb`), the newest with the step below;
3. the step: `plan_engine.PlanEngine.step` with the UAVs' latest fixes (positions, altitudes,
   headings) and that emission's TOAs at the fixes of their reception instants
   (`Observation.measured_positions`); no emission: the filter only predicts (`no-toa`);
4. the commands: each UAV's waypoint is checked against the scenario's constraints with the
   rules of the simulation (motion.waypoint_margin, the tolerance motion.FEASIBILITY_TOL); an
   infeasible one is not sent (the UAV keeps its target, or, if that is no longer safe to
   loiter at, gets a point on the boundary's safe side). A feasible one is carried along the
   planned heading to the target sent (`Flight._target`: `lead` ahead, shortened until it is
   safe to loiter at: its loiter circle of the turn radius v / omega_max clears every zone and
   keeps the separations, `loiter_margins`). Where no point along the heading is, the target is
   a point on the safe side of the boundaries crossed (`target-boundary`), else the target it
   holds (the last its vehicle accepted; while it has answered nothing, the last sent), if still
   safe (`target-last-safe`), else nothing is sent (`not-sent-unsafe`); one line
   on stderr when that changes. It is sent as COMMAND_INT MAV_CMD_DO_REPOSITION at one height for the whole flight,
   the origin's above mean sea level (geoid) plus the scenario's altitude, at the UAV's speed. A
   COMMAND_ACK that refuses it is one line on stderr and `command-refused`, once per change of
   the result; a vehicle that has answered none of its last UNANSWERED_COUNT DO_REPOSITIONs, the
   oldest sent UNANSWERED_SECONDS ago or more, is one line and `command-unanswered` (it may not be
   taking them), said again when it answers;
5. the records: one status line on stdout; a line of `decisions.jsonl` (the `plan` answer of
   the step, with what was sent to whom and why not); the emissions' rows in `log.csv`
   (locate's format: `foxhunt locate DIR/log.csv --scenario SCENARIO` replays it). Both files
   are flushed and fsync'ed every step; a line is written whole.

TOA lines: JSON objects {"gps_time": s, "uav": i, "toa": s}, numbers read as exact decimals
(json.loads(parse_float=Decimal)): toa absolute on gps_time's time base (within
MAX_TOA_DIFFERENCE of it) or relative to it (|toa| <= that), and the relative TOA is
subtracted exactly, so GPS-second TOAs of 1.4e9 s keep their nanoseconds. GPS time relates to
the host clock by GPS = Unix - 315964800 s + GPS-UTC (leap seconds, gpstime): the host clock
must follow GPS time (chrony on the receiver's PPS) to well below dt. A bad line (not JSON,
an unknown UAV, not a number, out of range, a UAV twice in one emission) is counted and
reported, and changes nothing (`toa-malformed`), and so is a gps_time more than
MAX_TOA_AHEAD ahead of the host's GPS time or MAX_TOA_AGE behind it (a payload or a host
not on GPS time); a TOA of an emission already used or dropped is `toa-late`.
"""

from __future__ import annotations

import json
import math
import os
import queue
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from decimal import Decimal
from pathlib import Path
from typing import IO, Any

import numpy as np

from foxhunt import closed_forms, geodesy, geoid
from foxhunt.flight import flightlog, gpstime, mavlink, plan_engine
from foxhunt.flight.mavlink import Fix, Link
from foxhunt.planning import motion
from foxhunt.sim import Problem

MAX_LINE = 4096  # characters of one TOA line; longer is malformed (and not parsed)
MAX_REPORTS = 20  # malformed / late TOA lines reported one by one on stderr; then counted
HEARTBEAT_PERIOD = 1.0  # s between the ground station's HEARTBEATs
POLL_PERIOD = 0.01  # s between reads of the links while waiting for the next step
DEFAULT_CONNECT_TIMEOUT = 30.0  # s for every vehicle's first HEARTBEAT and fix
DEFAULT_LINK_TIMEOUT = 3.0  # s without HEARTBEAT -> lost
DEFAULT_TOA_WAIT = 1.0  # s after an emission's gps_time: use it as it is or drop it
LEAD_TURN_RADII = 3.0  # default lead: the target this many turn radii v / omega_max ahead (Flight._target)
MAX_TOA_AHEAD, MAX_TOA_AGE = 10.0, 600.0  # s: a TOA line's gps_time from the host's GPS time at most
MAX_FIX_GAP = 1.0  # s: reception instants in a longer gap between fixes are not interpolated
LOITER_SLACK = 1e-3  # m: a target pushed onto a boundary's safe side lies this far beyond it (rounding)
PUSH_ROUNDS = 4  # passes of push_out over the zones and separations (one push may break another's)
# A vehicle silent to this many DO_REPOSITIONs in a row, the first this long ago [s], is said to be:
# both, so that neither a fast step nor a slow radio alone makes a silence of a normal delay.
UNANSWERED_COUNT, UNANSWERED_SECONDS = 5, 5.0


class FlyError(ValueError):
    """A problem before the flight starts (a vehicle that never answers, a bad TOA source)."""


# -- TOA lines -------------------------------------------------------------------------
def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a number")


def parse_toa_line(line: str, n_uav: int) -> tuple[Decimal, int, Decimal]:
    """(gps_time [s], uav 1..n_uav, toa relative to gps_time [s]) of one TOA line, exactly;
    ValueError naming the field otherwise."""
    if len(line) > MAX_LINE:
        raise ValueError(f"longer than {MAX_LINE} characters")
    try:
        msg = json.loads(line, parse_float=Decimal, parse_int=Decimal, parse_constant=_reject_constant)
    except RecursionError:
        raise ValueError("not JSON: nested too deeply") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"not JSON: {exc.msg} at column {exc.colno}") from None
    if not isinstance(msg, dict):
        raise ValueError('not a JSON object {"gps_time": s, "uav": i, "toa": s}')  # noqa: TRY004 - a bad line, as the others
    unknown = sorted(set(msg) - {"gps_time", "uav", "toa"})
    if unknown:
        raise ValueError(f"{plan_engine._key(unknown[0])}: unknown field (expected gps_time, uav, toa)")
    values = {}
    for key in ("gps_time", "uav", "toa"):
        if key not in msg:
            raise ValueError(f"{key}: missing")
        v = msg[key]
        if not isinstance(v, Decimal) or not v.is_finite():
            raise ValueError(
                f"{key}: must be a number, got {plan_engine._echo(v if not isinstance(v, Decimal) else str(v))}"
            )
        if v != 0 and not -30 <= v.adjusted() <= 12:  # gpstime's range: 1e-30 .. 1e12 s
            raise ValueError(f"{key}: out of range, got {str(v)[:40]}")
        values[key] = v
    uav = values["uav"]
    if uav != uav.to_integral_value() or not 1 <= uav <= n_uav:
        raise ValueError(f"uav: must be a UAV id 1..{n_uav}, got {str(uav)[:40]}")
    t, toa = values["gps_time"], values["toa"]
    limit = Decimal(repr(plan_engine.MAX_TOA_DIFFERENCE))
    rel = gpstime.sub(toa, t)
    if abs(rel) > limit:
        if abs(toa) > limit:
            raise ValueError(
                f"toa: neither within {limit} s of gps_time (absolute) nor at most {limit} s "
                f"(relative), got {str(toa)[:40]}"
            )
        rel = toa  # relative to gps_time already
    return t, int(uav), rel


@dataclass
class Emission:
    gps_time: Decimal
    toa: dict[int, Decimal] = field(default_factory=dict)  # uav index 0..N-1 -> toa relative to gps_time [s]


class Emissions:
    """TOAs grouped into emissions by gps_time, until each is used or dropped."""

    def __init__(self, n_uav: int):
        self.n = n_uav
        self.pending: dict[Decimal, Emission] = {}
        self.resolved_until: Decimal | None = None  # every emission up to this time is used or dropped

    def add(self, t: Decimal, uav: int, rel: Decimal) -> str | None:
        """File one TOA; -> None, or why it was not filed ("late ...", "UAV i twice ...")."""
        if self.resolved_until is not None and t <= self.resolved_until:
            return f"late: the emission at gps_time {gpstime.text(t)} is already used or dropped"
        e = self.pending.setdefault(t, Emission(t))
        if uav - 1 in e.toa:
            return f"UAV {uav} twice in the emission at gps_time {gpstime.text(t)}"
        e.toa[uav - 1] = rel
        return None

    def take(self, upto: Decimal) -> list[Emission]:
        """Remove and return, in time order, the pending emissions up to gps_time `upto`."""
        out = [self.pending.pop(t) for t in sorted(t for t in self.pending if t <= upto)]
        if out:
            self.resolved_until = max(out[-1].gps_time, self.resolved_until or out[-1].gps_time)
        return out


class ToaSource:
    """Lines from `-` (stdin) or `udp:HOST:PORT` (datagrams of one or more lines; we listen),
    read by a daemon thread into a queue of (line, None) and, at the end of stdin, (None, "ended")."""

    def __init__(self, spec: str, stdin: IO | None = None):
        self.spec = spec
        self.queue: queue.Queue[tuple[str | None, str | None]] = queue.Queue()
        self.sock: socket.socket | None = None
        if spec == "-":
            stream = stdin if stdin is not None else sys.stdin
            target: Callable[[], None] = lambda: self._read_stream(stream)
        elif spec.startswith("udp:"):
            host, sep, port = spec[4:].rpartition(":")
            if not sep or not port.isdigit() or not 0 < int(port) < 65536:
                raise FlyError(f"--toa {spec}: expected udp:HOST:PORT, e.g. udp:0.0.0.0:14600")
            try:
                self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self.sock.bind((host or "0.0.0.0", int(port)))
            except OSError as exc:
                raise FlyError(f"--toa {spec}: cannot listen: {exc.strerror or exc}") from None
            self.sock.settimeout(0.2)
            target = self._read_udp
        else:
            raise FlyError(f"--toa {spec}: expected - (stdin) or udp:HOST:PORT")
        self.thread = threading.Thread(target=target, name="foxhunt-toa", daemon=True)
        self.stopped = threading.Event()

    def start(self) -> None:
        self.thread.start()

    def _read_stream(self, stream: IO) -> None:
        try:
            for line in stream:
                if self.stopped.is_set():
                    return
                self.queue.put((line if isinstance(line, str) else line.decode("utf-8", "replace"), None))
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            self.queue.put((None, f"the TOA stream failed: {exc}"))
            return
        self.queue.put((None, "the TOA stream ended (stdin closed); predicting only from now on"))

    def _read_udp(self) -> None:
        assert self.sock is not None
        while not self.stopped.is_set():
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            for line in data.decode("utf-8", "replace").splitlines():
                self.queue.put((line, None))

    def lines(self) -> list[tuple[str | None, str | None]]:
        out = []
        while True:
            try:
                out.append(self.queue.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        self.stopped.set()
        if self.sock is not None:
            self.sock.close()


# -- targets safe to loiter at ---------------------------------------------------------
def loiter_margins(
    points: np.ndarray,
    radius: float,
    estimate: np.ndarray,
    cons: motion.Constraints,
    others: np.ndarray,
    other_radii: np.ndarray,
) -> dict[str, np.ndarray]:
    """How far [m] loiter circles of `radius` centred at points (B, 2) keep clear of each kind of
    constraint: "standoff" (the circle of cons.standoff around estimate (2,)), "no-fly zone", "area",
    and "separation" from the loiter circles of other_radii (J,) centred at others (J, 2) (any point
    of one to any point of the other: d - radius - r_j >= min_separation, d + radius + r_j <=
    max_separation, for every phase of the two circles). -> {kind: (B,)} for the kinds cons has,
    negative where a circle breaks it.

    Why the whole circle: a fixed-wing autopilot circles a guided target it has reached on a circle of
    its loiter radius around it (ArduPlane WP_LOITER_RAD, PX4 NAV_LOITER_RAD), here v / omega_max."""
    pts = np.asarray(points, dtype=float)
    out: dict[str, np.ndarray] = {}
    if cons.standoff:
        out["standoff"] = np.hypot(*(pts - estimate).T) - (cons.standoff + radius)
    if len(cons.no_fly_radii):
        d = np.hypot(pts[:, None, 0] - cons.no_fly_centers[:, 0], pts[:, None, 1] - cons.no_fly_centers[:, 1])
        out["no-fly zone"] = np.min(d - cons.no_fly_radii - radius, axis=-1)
    if cons.area is not None:
        (x0, y0), (x1, y1) = cons.area
        out["area"] = closed_forms.box_clearance(pts[:, 0], pts[:, 1], x0, y0, x1, y1, radius)
    if cons.has_pairs and len(others):
        d = np.hypot(pts[:, None, 0] - others[:, 0], pts[:, None, 1] - others[:, 1])  # (B, J)
        reach = radius + np.asarray(other_radii, dtype=float)
        m = np.full(d.shape, np.inf)
        if cons.min_separation is not None:
            m = np.minimum(m, d - reach - cons.min_separation)
        if cons.max_separation is not None:
            m = np.minimum(m, cons.max_separation - d - reach)
        out["separation"] = np.min(m, axis=-1)
    return out


def push_out(
    point: np.ndarray,
    radius: float,
    estimate: np.ndarray,
    cons: motion.Constraints,
    others: np.ndarray,
    other_radii: np.ndarray,
    away: np.ndarray,
) -> np.ndarray:
    """point (2,) [m] moved onto the safe side of every boundary its loiter circle of `radius` crosses
    (loiter_margins' constraints): radially out of the standoff and the no-fly circles, into the area,
    away from (or toward) another circle it is too close to (too far from), LOITER_SLACK beyond each,
    PUSH_ROUNDS passes; away (2,), a unit vector, is the direction out of a circle whose centre the
    point sits on. The result may still break a constraint (two pushes that undo each other): check
    it with loiter_margins."""

    def onto(p: np.ndarray, centre: np.ndarray, distance: float) -> np.ndarray:
        d = p - centre
        n = float(np.hypot(*d))
        return centre + distance * (d / n if n > 0 else away)

    p = np.array(point, dtype=float)
    for _ in range(PUSH_ROUNDS):
        if cons.standoff and np.hypot(*(p - estimate)) < cons.standoff + radius:
            p = onto(p, estimate, cons.standoff + radius + LOITER_SLACK)
        for c, r in zip(cons.no_fly_centers, cons.no_fly_radii):
            if np.hypot(*(p - c)) < r + radius:
                p = onto(p, c, r + radius + LOITER_SLACK)
        if cons.area is not None:
            (x0, y0), (x1, y1) = cons.area
            lo = np.array([x0, y0]) + radius + LOITER_SLACK
            hi = np.array([x1, y1]) - radius - LOITER_SLACK
            p = np.where(lo <= hi, np.clip(p, lo, hi), 0.5 * (lo + hi))  # a box narrower than the circle: its middle
        for o, r in zip(others, other_radii):
            d = float(np.hypot(*(p - o)))
            if cons.min_separation is not None and d < cons.min_separation + radius + r:
                p = onto(p, o, cons.min_separation + radius + r + LOITER_SLACK)
            elif cons.max_separation is not None and d > cons.max_separation - radius - r:
                p = onto(p, o, max(cons.max_separation - radius - r - LOITER_SLACK, 0.0))
    return p


def path_clearance(start: np.ndarray, points: np.ndarray, cons: motion.Constraints) -> np.ndarray:
    """How far [m] the straight paths from start (2,) to points (B, 2) keep out of the no-fly circles,
    min over the circles of |c - nearest point of the segment| - r; (B,), inf without circles. A circle
    that start is inside is left out: the path out of it is what the UAV needs.

    Why: the autopilot flies to a guided target on about the straight line (after its turn), so a
    target beyond a no-fly circle is not safe however clear its loiter circle is."""
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    c, r = np.asarray(cons.no_fly_centers, dtype=float).reshape(-1, 2), np.asarray(cons.no_fly_radii, dtype=float)
    outside = np.hypot(*(start - c).T) >= r
    if not outside.any():
        return np.full(len(pts), np.inf)
    c, r = c[outside], r[outside]
    d = pts - start  # (B, 2)
    dd = np.einsum("bi,bi->b", d, d)
    # the segment's point nearest each centre: start + s d, s in [0, 1]
    s = np.clip(np.einsum("bi,ji->bj", d, c - start) / np.where(dd > 0, dd, 1.0)[:, None], 0.0, 1.0)
    near = start + s[..., None] * d[:, None, :]  # (B, J, 2)
    return np.min(np.hypot(*(near - c).transpose(2, 0, 1)) - r, axis=-1)


def _safe(
    point: np.ndarray, radius: float, estimate, cons: motion.Constraints, others, other_radii, start=None
) -> bool:
    """Whether a loiter circle of `radius` around point (2,) keeps every constraint (loiter_margins)
    and, from start (2,) if given, the straight path there keeps out of the no-fly circles."""
    margins = loiter_margins(point[None], radius, estimate, cons, others, other_radii)
    if start is not None and path_clearance(start, point, cons)[0] < -motion.FEASIBILITY_TOL:
        return False
    return all(m[0] >= -motion.FEASIBILITY_TOL for m in margins.values())


@dataclass(frozen=True)
class Target:
    """What is sent to one UAV: point (2,) [m, local], lead [m] (the distance from the UAV), kind:
    "lead" (along the planned heading, Flight._along), "boundary" (a point on the safe side of the
    boundaries the planned ones cross) or "last-safe" (the last target sent, still safe); unsafe: why
    none along the planned heading was safe (None for "lead")."""

    point: np.ndarray
    lead: float
    kind: str
    unsafe: str | None = None


def _result_name(link: Link, result: int) -> str:
    """MAV_RESULT_DENIED (2), from pymavlink's enum (the number alone if it has no name)."""
    entry = link.mav_module.enums["MAV_RESULT"].get(result)
    return f"{entry.name} ({result})" if entry is not None else f"MAV_RESULT {result}"


# -- the flight ------------------------------------------------------------------------
@dataclass(frozen=True)
class Settings:
    connect_timeout: float = DEFAULT_CONNECT_TIMEOUT
    link_timeout: float = DEFAULT_LINK_TIMEOUT
    toa_wait: float = DEFAULT_TOA_WAIT
    leap_seconds: int | None = None  # GPS - UTC [s]; None: the table's
    lead: float | None = None  # s of flight from the UAV to the target sent; None: LEAD_TURN_RADII turn radii
    heading: str = "hdg"  # the planner's heading: "hdg" (the nose, GLOBAL_POSITION_INT.hdg) or "track" (vx, vy)


def connect(conns: list[str], sysid: int, timeout: float, stop: threading.Event) -> list[Link]:
    """One Link per connection string, in order (UAV 1 first), each with a HEARTBEAT from its
    autopilot and a position fix within `timeout` seconds (all of them together); FlyError
    naming the first that did not answer (every link closed); [] when `stop` is set first."""
    links: list[Link] = []
    try:
        for i, conn in enumerate(conns, start=1):
            try:
                links.append(Link(i, conn, sysid))
            except Exception as exc:  # noqa: BLE001 - pymavlink raises whatever the OS or device does
                raise FlyError(f"UAV {i}: --mavlink {conn}: cannot open: {exc}") from None
        deadline = time.monotonic() + timeout
        last_beat = 0.0
        while True:
            for link in links:
                link.poll()
            waiting = [lk for lk in links if lk.last_heartbeat is None or lk.latest() is None]
            if not waiting:
                seen: dict[int, Link] = {}
                for lk in links:
                    assert lk.target is not None
                    if lk.target[0] in seen:  # two connections to one vehicle: the fleet is not the scenario's
                        raise FlyError(
                            f"UAV {seen[lk.target[0]].uav} (--mavlink {seen[lk.target[0]].conn}) and UAV "
                            f"{lk.uav} (--mavlink {lk.conn}) are the same vehicle, system "
                            f"{lk.target[0]}: one connection per UAV"
                        )
                    seen[lk.target[0]] = lk
                return links
            if stop.is_set():
                for link in links:
                    link.close()
                return []
            now = time.monotonic()
            if now >= deadline:
                lk = waiting[0]
                what = "no HEARTBEAT" if lk.last_heartbeat is None else "a HEARTBEAT but no GLOBAL_POSITION_INT fix"
                raise FlyError(
                    f"UAV {lk.uav} (--mavlink {lk.conn}): {what} within {timeout:g} s; nothing was "
                    "commanded (fly needs every UAV of the scenario; check the link, or leave the UAV "
                    "out of the scenario)"
                )
            if now - last_beat >= HEARTBEAT_PERIOD:  # some autopilots only talk to a GCS they hear
                for link in links:
                    link.heartbeat()
                last_beat = now
            stop.wait(POLL_PERIOD)
    except BaseException:
        for link in links:
            link.close()
        raise


class Flight:
    """One live flight: the links, the TOA source, the engine and the records (module doc)."""

    def __init__(
        self,
        problem: Problem,
        engine: plan_engine.PlanEngine,
        origin: geodesy.Origin,
        links: list[Link],
        toa: ToaSource,
        out: Path,
        settings: Settings,
        stdout: IO,
        stderr: IO,
    ):
        self.pb, self.engine, self.origin, self.links, self.toa = problem, engine, origin, links, toa
        self.settings, self.stdout, self.stderr = settings, stdout, stderr
        self.n = problem.n_uav
        self.emissions = Emissions(self.n)
        self.lost = [False] * self.n
        self.commanded: list[bool | None] = [None] * self.n  # the last "may be commanded" said, per UAV
        self.malformed = self.late = self.reported = 0
        self.used = self.logged = self.dropped = 0
        self.leap = settings.leap_seconds
        self.headings = problem.world.headings0.copy()  # the last known, for a fix without one
        self._last_beat = 0.0  # time.monotonic() of the last GCS HEARTBEAT
        fleet = problem.world.fleet
        lead = LEAD_TURN_RADII * fleet.turn_radius if settings.lead is None else settings.lead * fleet.speed
        self.lead = np.maximum(lead, fleet.step_length)  # [m] per UAV, at least the step itself
        # The commanded height [m above mean sea level]: the origin's plus the scenario's altitude, one
        # level for the whole flight however far the target (the local frame's up would climb d^2 / 2R).
        origin_msl = float(geoid.ellipsoidal_to_msl(origin.altitude, origin.latitude, origin.longitude))
        self.height_msl = origin_msl + np.asarray(fleet.altitude, dtype=float)
        self.last_sent: list[np.ndarray | None] = [None] * self.n  # the last target sent, per UAV [m, local]
        self.target_said: list[str | None] = ["lead"] * self.n  # the last kind of target said, per UAV
        self.ack_said: list[int | None] = [None] * self.n  # the last COMMAND_ACK result said, per UAV
        # per UAV, when said that it answers no DO_REPOSITION: its COMMAND_ACK count then; else None
        self.silence_said: list[int | None] = [None] * self.n
        out.mkdir(parents=True, exist_ok=True)
        # "x": never over a flight's record; open for the whole flight (closed by close()).
        self.log = open(out / "log.csv", "x", encoding="utf-8", newline="")  # noqa: SIM115
        try:
            self.decisions = open(out / "decisions.jsonl", "x", encoding="utf-8")  # noqa: SIM115
        except BaseException:
            self.log.close()
            raise
        self.log.write(",".join(flightlog.COLUMNS) + "\n")
        self._sync()

    # -- small helpers -------------------------------------------------------------------
    def say(self, text: str) -> None:
        self.stderr.write(f"foxhunt fly: {text}\n")
        self.stderr.flush()

    def _sync(self) -> None:
        for f in (self.log, self.decisions):
            f.flush()
            os.fsync(f.fileno())

    def close(self) -> None:
        for f in (self.log, self.decisions):
            if not f.closed:
                try:
                    self._sync_one(f)
                finally:
                    f.close()
        self.toa.close()
        for link in self.links:
            link.close()

    @staticmethod
    def _sync_one(f: IO) -> None:
        f.flush()
        os.fsync(f.fileno())

    def gps_now(self) -> Decimal:
        """GPS time [s] of the host clock, exactly (to the ns)."""
        unix_ns = time.time_ns()
        return gpstime.from_ns(int(gpstime.unix_ns_to_gps_ns(unix_ns, self.leap)))

    def host_time(self, gps: Decimal) -> float:
        """time.time() [s] of a GPS time."""
        unix_ns = gpstime.to_ns(gps) + gpstime.GPS_EPOCH_UNIX * gpstime.NS
        leap = self.leap if self.leap is not None else int(gpstime.gps_minus_utc(unix_ns // gpstime.NS))
        return (unix_ns - leap * gpstime.NS) / gpstime.NS

    # -- reading ---------------------------------------------------------------------------
    def _read_toas(self, events: set[str]) -> None:
        for line, note in self.toa.lines():
            if line is None:
                self.say(note or "the TOA stream ended")
                continue
            if not line.strip():
                continue
            try:
                t, uav, rel = parse_toa_line(line.strip(), self.n)
                ahead = float(gpstime.sub(t, self.gps_now()))
                if not -MAX_TOA_AGE <= ahead <= MAX_TOA_AHEAD:  # never matched with fixes; would pile up
                    raise ValueError(
                        f"gps_time {gpstime.text(t)[:40]} is {ahead:+.3g} s from the host's GPS time "
                        f"(at most {MAX_TOA_AHEAD:g} s ahead, {MAX_TOA_AGE:g} s behind): is the "
                        "payload on GPS time, and the host clock?"
                    )
            except ValueError as exc:
                self.malformed += 1
                events.add("toa-malformed")
                self._report(f"TOA line ignored: {exc}")
                continue
            if self.lost[uav - 1]:
                continue  # no longer expected: no fix to put them at
            why = self.emissions.add(t, uav, rel)
            if why is not None:
                if why.startswith("late"):
                    self.late += 1
                    events.add("toa-late")
                else:
                    self.malformed += 1
                    events.add("toa-malformed")
                self._report(f"TOA of UAV {uav} ignored: {why}")

    def _report(self, text: str) -> None:
        self.reported += 1
        if self.reported <= MAX_REPORTS:
            self.say(
                text + (" (further TOA problems are counted, not printed)" if self.reported == MAX_REPORTS else "")
            )

    def _wait_until(self, due: float, events: set[str], stop: threading.Event) -> None:
        """Poll the links and the TOAs until time.monotonic() >= due (or stop)."""
        while not stop.is_set():
            for link in self.links:
                link.poll()
            self._read_toas(events)
            now = time.monotonic()
            if now - self._last_beat >= HEARTBEAT_PERIOD:
                for i, link in enumerate(self.links):
                    if not self.lost[i]:
                        link.heartbeat()
                self._last_beat = now
            if now >= due:
                return
            stop.wait(min(POLL_PERIOD, due - now))

    # -- one step ----------------------------------------------------------------------------
    def _check_links(self, events: set[str]) -> list[str | None]:
        """Lost UAVs, and why each UAV may not be commanded now (None: it may)."""
        why: list[str | None] = []
        now = time.time()
        for i, link in enumerate(self.links):
            if not self.lost[i] and link.heartbeat_age() > self.settings.link_timeout:
                self.lost[i] = True
                self.say(
                    f"UAV {i + 1} lost: no HEARTBEAT for {link.heartbeat_age():.1f} s (more than "
                    f"{self.settings.link_timeout:g} s): no longer commanded, its TOAs no longer expected; "
                    "the others go on"
                )
            if self.lost[i]:
                why.append("lost")
                events.add("lost")
                continue
            guided, mode = link.mode()
            fix = link.latest()
            reason = None
            if not guided:
                reason = f"in {mode}, not a guided mode"
            elif not link.armed:
                reason = "not armed"
            elif fix is None or now - fix.t > self.settings.link_timeout:
                reason = "no fresh position fix"
            if reason is not None:
                events.add("not-commanded")
            if (reason is None) != self.commanded[i]:
                self.say(
                    f"UAV {i + 1} is {reason}: not commanded (estimating goes on)"
                    if reason
                    else f"UAV {i + 1} is in {mode}: commanded"
                )
                self.commanded[i] = reason is None
            why.append(reason)
        return why

    def _check_acks(self, events: set[str]) -> None:
        """A UAV whose last COMMAND_ACK of DO_REPOSITION changed to a refusal (any result but ACCEPTED
        and IN_PROGRESS) is said once on stderr and is the event `command-refused`; one that accepts
        again after a refusal is said once too. The result stays in decisions.jsonl's uavs[].last_ack."""
        for i, link in enumerate(self.links):
            ack, before = link.last_ack, self.ack_said[i]
            if ack == before or ack is None:
                continue
            self.ack_said[i] = ack
            if mavlink.refusal(ack):
                events.add("command-refused")
                self.say(f"UAV {i + 1} refused DO_REPOSITION: {_result_name(link, ack)}; it keeps the target it had")
            elif before is not None and mavlink.refusal(before):
                self.say(f"UAV {i + 1} accepts DO_REPOSITION again ({_result_name(link, ack)})")
        now = time.monotonic()
        for i, link in enumerate(self.links):  # a vehicle that answers nothing (the module doc)
            answered, said = sum(link.acks.values()), self.silence_said[i]
            if said is None:
                if len(link.unanswered) >= UNANSWERED_COUNT and now - link.unanswered[0] >= UNANSWERED_SECONDS:
                    self.silence_said[i] = answered
                    events.add("command-unanswered")
                    self.say(
                        f"UAV {i + 1} has answered none of its last {len(link.unanswered)} DO_REPOSITIONs "
                        f"(no COMMAND_ACK for {now - link.unanswered[0]:.0f} s): it may not be taking them"
                    )
            elif answered > said:
                self.silence_said[i] = None
                self.say(f"UAV {i + 1} answers DO_REPOSITION again")

    def _emission_ready(self, e: Emission) -> list[Fix | None] | None:
        """The fixes of e's receivers at their reception instants, if e is ready (module doc)."""
        fixes: list[Fix | None] = []
        for i in range(self.n):
            if i not in e.toa:
                if not self.lost[i]:
                    return None
                fixes.append(None)
                continue
            fix = self.links[i].fix_at(self.host_time(gpstime.add(e.gps_time, e.toa[i])), MAX_FIX_GAP)
            if fix is None:
                return None
            fixes.append(fix)
        return fixes if sum(f is not None for f in fixes) >= 2 else None  # one UAV left: no TDOA

    def _partial(self, e: Emission) -> list[Fix | None]:
        """Each receiver's fix at its instant where there is one (None elsewhere)."""
        return [
            None
            if i not in e.toa
            else self.links[i].fix_at(self.host_time(gpstime.add(e.gps_time, e.toa[i])), MAX_FIX_GAP)
            for i in range(self.n)
        ]

    def _emissions(self, events: set[str]) -> list[tuple[Emission, list[Fix | None]]]:
        """The emissions resolved at this step, in time order, each with its receivers' fixes
        (None for a UAV without one); the dropped ones are counted."""
        gps_deadline = gpstime.sub(self.gps_now(), Decimal(repr(self.settings.toa_wait)))
        ready = [t for t, e in self.emissions.pending.items() if self._emission_ready(e) is not None]
        upto = max([*ready, *(t for t in self.emissions.pending if t <= gps_deadline)], default=None)
        if upto is None:
            return []
        out = []
        for e in self.emissions.take(upto):
            fixes = self._emission_ready(e)
            if fixes is None:
                fixes = self._partial(e)
                if sum(f is not None for f in fixes) < 2:
                    self.dropped += 1
                    events.add("toa-missing")
                    continue
                events.add("toa-partial")
            out.append((e, fixes))
        return out

    def _write_log(self, e: Emission, fixes: list[Fix | None]) -> None:
        rows = []
        for i, fix in enumerate(fixes):
            if fix is None:
                continue
            alt = float(geoid.msl_to_ellipsoidal(fix.alt, fix.lat, fix.lon))
            rows.append(
                f"{gpstime.text(e.gps_time)},{i + 1},{fix.lat!r},{fix.lon!r},{alt!r},{gpstime.text(e.toa[i])}\n"
            )
        self.log.write("".join(rows))  # one write: an interruption never leaves half an emission
        self.logged += 1

    def _local(self, fixes: list[Fix]) -> tuple[np.ndarray, np.ndarray]:
        """Local positions (n, 2) [m] and up (n,) [m] of fixes (heights above mean sea level)."""
        lat = np.array([f.lat for f in fixes])
        lon = np.array([f.lon for f in fixes])
        ell = geoid.msl_to_ellipsoidal(np.array([f.alt for f in fixes]), lat, lon)
        return plan_engine.local_state(lat, lon, ell, self.origin, np.zeros(len(fixes)))

    def _observation(
        self,
        e: Emission,
        fixes: list[Fix | None],
        positions: np.ndarray,
        headings: np.ndarray,
        altitudes: np.ndarray,
        t: float,
    ) -> plan_engine.Observation:
        """The Observation of emission e: the UAVs where they are now, the TOAs where they were received."""
        have = [i for i, f in enumerate(fixes) if f is not None]
        toa = np.full(self.n, np.nan)
        toa[have] = [float(e.toa[i]) for i in have]  # relative to gps_time: exact before the float
        mpos, malt = positions.copy(), altitudes.copy()
        mp, ma = self._local([f for f in fixes if f is not None])
        mpos[have], malt[have] = mp, ma
        return plan_engine.Observation(positions, headings, altitudes, toa, t, mpos, malt)

    def step(self, k: int, t: float, events: set[str]) -> dict:
        """Step k at t [s since the start] (module doc); -> the decisions.jsonl record."""
        why_not = self._check_links(events)
        self._check_acks(events)
        resolved = self._emissions(events)
        for e, fixes in resolved:
            self._write_log(e, fixes)
        now_fixes = []
        for i, link in enumerate(self.links):
            fix = link.latest()
            assert fix is not None  # connect waited for one
            now_fixes.append(fix)
            heading = fix.track if self.settings.heading == "track" else fix.heading
            if math.isfinite(heading):
                self.headings[i] = heading
        headings = self.headings.copy()
        positions, altitudes = self._local(now_fixes)
        record: dict[str, Any] = {"wall_time": time.time(), "t": t}
        emission = None
        absorbed: list[dict[str, Any]] = []
        for e, fixes in resolved[:-1]:  # more than one ready: the older ones update without planning
            try:
                flags = self.engine.absorb(self._observation(e, fixes, positions, headings, altitudes, t))
            except (ValueError, ArithmeticError) as exc:
                events.add("step-failed")
                absorbed.append({"gps_time": gpstime.text(e.gps_time), "error": str(exc)})
                continue
            self.used += 1
            absorbed.append({"gps_time": gpstime.text(e.gps_time), "flags": flags})
        try:
            obs = plan_engine.Observation(positions, headings, altitudes, None, t)
            if resolved:
                e, fixes = resolved[-1]
                obs = self._observation(e, fixes, positions, headings, altitudes, t)
                emission = {
                    "gps_time": gpstime.text(e.gps_time),
                    "uavs": [i + 1 for i, f in enumerate(fixes) if f],
                    "absorbed_before": absorbed,
                }
                self.used += 1
            else:
                events.add("no-toa")
            cmd = self.engine.step(obs)
        except (ValueError, ArithmeticError) as exc:  # StepError, a degenerate observation: nothing changed
            events.add("step-failed")
            record.update(k=k, error=f"step: {exc}", events=sorted(events), emission=emission)
            return record
        answer = plan_engine.serialize(cmd, self.origin, self.pb.world.emitter_altitude)
        record.update(answer)
        record["emission"] = emission
        sent, not_sent = self._command(cmd, positions, why_not, events)
        record.update(
            sent=sent, not_sent=not_sent, events=sorted(events), uavs=[self._uav_state(i) for i in range(self.n)]
        )
        return record

    def _uav_state(self, i: int) -> dict:
        link = self.links[i]
        fix = link.latest()
        return {
            "id": i + 1,
            "lost": self.lost[i],
            "mode": link.mode()[1],
            "armed": link.armed,
            "heartbeat_age": None if math.isinf(link.heartbeat_age()) else round(link.heartbeat_age(), 3),
            "fix": None
            if fix is None
            else {"lat": fix.lat, "lon": fix.lon, "alt_msl": fix.alt, "age": round(time.time() - fix.t, 3)},
            "last_ack": link.last_ack,
            "target_held": None if (held := self._held(i)) is None else {"x": float(held[0]), "y": float(held[1])},
        }

    def _along(self, cmd: plan_engine.Command, positions: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray]:
        """UAV i's candidates along its planned heading (B, 2) [m], longest lead first, and their leads
        (B,) [m]: `lead` metres from where it is (Settings.lead), half that, a quarter... while longer
        than the step, then the waypoint itself."""
        step = float(self.pb.world.fleet.step_length[i])
        leads = []
        lead = float(self.lead[i])
        while lead > step * (1 + 1e-9):
            leads.append(lead)
            lead /= 2
        u = np.array([math.cos(cmd.headings[i]), math.sin(cmd.headings[i])])
        points = positions[i] + np.array(leads)[:, None] * u
        return np.vstack([points, cmd.waypoints[i][None]]), np.array([*leads, step])

    def _target(
        self,
        cmd: plan_engine.Command,
        positions: np.ndarray,
        i: int,
        others: np.ndarray,
        other_radii: np.ndarray,
        infeasible: str | None = None,
    ) -> Target | str:
        """UAV i's target (Target), or why none is safe to loiter at (str); infeasible: why its waypoint
        is not to be flown (_command), so only a point on the boundary's safe side will do.

        Why a lead: a fixed-wing autopilot that reaches a guided target circles it (ArduPlane
        WP_LOITER_RAD, PX4 NAV_LOITER_RAD); a target one step of v T ahead is inside that circle at
        once, and the UAV would circle instead of flying the planned heading. From a target further
        along the same heading it flies that heading until the next step's target replaces it;
        should the link drop, it loiters there. So every target sent must be safe to loiter at: its
        loiter circle of the turn radius v / omega_max clears every zone and keeps the separations
        from the others' loiter circles (loiter_margins), whichever point it is.

        The candidates, in order: the points along the planned heading (_along), the longest that is
        safe and on which the waypoint rule holds too (the turn circles of motion.zone_margin: the
        UAV can turn there as the simulation's would); else the first of them pushed onto the safe
        side of the boundaries its loiter circle crosses (push_out) that is safe ("boundary"); else
        the last target sent, if it is still safe ("last-safe").
        """
        if infeasible is not None:
            return self._pushed(cmd, positions, i, others, other_radii, infeasible)
        world = self.pb.world
        fleet, cons, est = world.fleet, world.constraints, cmd.estimate
        radius = float(fleet.turn_radius[i])
        points, leads = self._along(cmd, positions, i)
        tangent = motion.zone_margin(
            points,
            np.full(len(points), cmd.headings[i]),
            fleet.loiter_radius[i],
            est[None],
            cons,
            fleet.loiter_half_turn[i],
        )
        margins = loiter_margins(points, radius, est, cons, others, other_radii)
        path = path_clearance(positions[i], points, cons)
        worst = np.min([tangent, path, *margins.values()], axis=0)
        ok = np.flatnonzero(worst >= -motion.FEASIBILITY_TOL)
        if ok.size:
            return Target(points[ok[0]], float(leads[ok[0]]), "lead")
        at_waypoint = {kind: float(m[-1]) for kind, m in margins.items()}
        kind = min(at_waypoint, key=lambda k: at_waypoint[k], default=None)
        if kind is not None and at_waypoint[kind] < -motion.FEASIBILITY_TOL:
            miss = -at_waypoint[kind]
            why = f"its loiter circle of {radius:.0f} m around the waypoint misses the {kind} by {miss:.1f} m"
        elif path[-1] < -motion.FEASIBILITY_TOL:
            why = f"the path to the waypoint enters a no-fly zone by {-float(path[-1]):.1f} m"
        else:  # the waypoint rule itself, by rounding (_command checked it on the waypoint)
            why = f"the waypoint's turn circles miss a constraint by {-float(tangent[-1]):.1f} m"
        unsafe = f"no point along the planned heading is safe to loiter at: {why}"
        pushed = self._pushed(cmd, positions, i, others, other_radii, unsafe)
        if isinstance(pushed, Target):
            return pushed
        last = self._held(i)
        if last is not None and _safe(last, radius, est, cons, others, other_radii, positions[i]):
            return Target(last, float(np.hypot(*(last - positions[i]))), "last-safe", unsafe)
        return unsafe + "; neither a point on the safe side of the boundary nor the last target sent is safe"

    def _held(self, i: int) -> np.ndarray | None:
        """The target UAV i flies to while it is sent nothing new [m, local]: the last one its vehicle
        accepted (a refused one is not flown), or, while the vehicle has answered nothing, the last sent."""
        link = self.links[i]
        return link.accepted_tag if link.acks else self.last_sent[i]

    def _pushed(
        self, cmd: plan_engine.Command, positions: np.ndarray, i: int, others: np.ndarray, other_radii, unsafe: str
    ) -> Target | str:
        """The first of UAV i's candidates along its planned heading (_along) that push_out makes safe to
        loiter at, as a "boundary" target with the reason `unsafe`; else why not (str)."""
        radius = float(self.pb.world.fleet.turn_radius[i])
        est, cons = cmd.estimate, self.pb.world.constraints
        u = np.array([math.cos(cmd.headings[i]), math.sin(cmd.headings[i])])
        for p in self._along(cmd, positions, i)[0]:
            q = push_out(p, radius, est, cons, others, other_radii, u)
            if _safe(q, radius, est, cons, others, other_radii, positions[i]):
                return Target(q, float(np.hypot(*(q - positions[i]))), "boundary", unsafe)
        return unsafe + "; no point on the safe side of the boundary is safe"

    def _say_target(self, i: int, kind: str | None, text: str | None) -> None:
        """One line on stderr when UAV i's kind of target changes (None: no safe target)."""
        if kind == self.target_said[i]:
            return
        self.target_said[i] = kind
        if kind == "lead":
            self.say(f"UAV {i + 1}: a point along the planned heading is safe to loiter at again")
        elif kind == "boundary":
            self.say(f"UAV {i + 1}: {text}: sent a point on the safe side of the boundary instead (target-boundary)")
        elif kind == "last-safe":
            self.say(f"UAV {i + 1}: {text}: sent the last target sent again, still safe (target-last-safe)")
        else:
            self.say(f"UAV {i + 1}: {text}: not sent (not-sent-unsafe); it keeps the target it had")

    def _command(
        self, cmd: plan_engine.Command, positions: np.ndarray, why_not: list[str | None], events: set[str]
    ) -> tuple[list[dict], list[dict]]:
        """Send each UAV that may be commanded, and whose waypoint is feasible, a target safe to loiter
        at (_target); one whose waypoint is infeasible keeps the target it has, unless that is no longer
        safe to loiter at: then a point on the boundary's safe side. -> (sent, not sent).

        Each pair of loiter circles is checked once: UAV i's against the targets just chosen for the
        commanded UAVs before it (or, where none was safe, the target each holds: _held) and against
        where the UAVs that are not commanded now go: the target each holds (where it loiters
        once lost), else its waypoint. The commanded UAVs after it check theirs against i's."""
        world = self.pb.world
        wp = cmd.waypoints
        radii = world.fleet.turn_radius
        margins = [
            float(
                motion.waypoint_margin(
                    positions[i][None],
                    cmd.headings[i][None, None],
                    i,
                    np.delete(wp, i, axis=0)[None],
                    cmd.estimate[None],
                    world.fleet,
                    world.constraints,
                )[0, 0]
            )
            for i in range(self.n)
        ]
        feasible = [m >= -motion.FEASIBILITY_TOL for m in margins]  # the rule of the simulation, on the waypoint
        ahead = [p if p is not None else wp[j] for j, p in enumerate(map(self._held, range(self.n)))]
        goes_to = {j: ahead[j] for j in range(self.n) if why_not[j] is not None or not feasible[j]}
        sent, not_sent = [], []
        for i in range(self.n):
            if why_not[i] is not None:
                not_sent.append({"id": i + 1, "reason": why_not[i]})
                continue
            j = sorted(k for k in goes_to if k != i)
            others, other_radii = np.array([goes_to[k] for k in j]).reshape(-1, 2), radii[j]
            if not feasible[i]:
                # Not flown; the UAV keeps the target it had, unless that is no longer safe to loiter at
                # (the estimate moved): then a point on the boundary's safe side, if there is one.
                reason = f"infeasible: the waypoint misses a constraint by {-margins[i]:.1f} m"
                last = self._held(i)
                held_safe = last is not None and _safe(
                    last, float(radii[i]), cmd.estimate, world.constraints, others, other_radii, positions[i]
                )
                if last is None or held_safe:
                    events.add("not-sent-infeasible")
                    not_sent.append({"id": i + 1, "reason": reason})
                    continue
                target = self._target(
                    cmd, positions, i, others, other_radii, f"{reason}, and the last target sent is no longer safe"
                )
                if isinstance(target, str):
                    events.add("not-sent-infeasible")
                    not_sent.append({"id": i + 1, "reason": target})
                    continue
            else:
                target = self._target(cmd, positions, i, others, other_radii)
            if isinstance(target, str):
                events.add("not-sent-unsafe")
                self._say_target(i, None, target)
                not_sent.append({"id": i + 1, "reason": target})
                goes_to[i] = ahead[i]  # it goes on to the target it had
                continue
            goes_to[i] = target.point
            if target.kind != "lead":
                events.add(f"target-{target.kind}")
            self._say_target(i, target.kind, target.unsafe)
            lat, lon, _ = geodesy.to_geodetic(target.point[0], target.point[1], cmd.altitudes[i], self.origin)
            alt = float(self.height_msl[i])
            fields = self.links[i].reposition(float(lat), float(lon), alt, float(world.fleet.speed[i]), target.point)
            self.last_sent[i] = target.point
            sent.append(
                {
                    "id": i + 1,
                    "lat": float(lat),
                    "lon": float(lon),
                    "alt_msl": alt,
                    "x": float(target.point[0]),
                    "y": float(target.point[1]),
                    "lead": target.lead,
                    "target": target.kind,
                    **({"unsafe": target.unsafe} if target.unsafe else {}),
                    "ground_speed": float(world.fleet.speed[i]),
                    "command_int": fields,
                }
            )
        return sent, not_sent

    def status(self, record: dict) -> str:
        """The step's status line."""
        head = f"k {record.get('k', '?')} t {record['t']:.1f} s:"
        if "error" in record:
            return f"{head} {record['error']}; events: {' '.join(record['events'])}"
        est, ell = record["estimate"], record["ellipse95"]
        sent = " ".join(str(s["id"]) for s in record["sent"]) or "none"
        held = "; ".join(f"{n['id']} {n['reason']}" for n in record["not_sent"])
        flags = " ".join(record["flags"]) or "-"
        return (
            f"{head} estimate {est['lat']:.7f}, {est['lon']:.7f} (x {est['x']:.1f} m, y {est['y']:.1f} m), "
            f"95 % ellipse {ell['semi_major']:.1f} x {ell['semi_minor']:.1f} m; "
            f"{'measured' if record['measured'] else 'predicted'}; sent to {sent}"
            + (f" (not to {held})" if held else "")
            + f"; flags {flags}; events {' '.join(record['events']) or '-'}"
        )

    def run(self, stop: threading.Event, on_step: Callable[[dict], None] | None = None) -> int:
        """Steps k = 0..K until the end of the mission or `stop`; -> the steps done. on_step(record)
        after each step's records are written (fly --map: the live map's cue to read them again)."""
        dt, steps = self.pb.dt, self.pb.steps
        self.toa.start()
        t0 = time.monotonic()
        k = 0
        events: set[str] = set()
        while k <= steps:
            self._wait_until(t0 + k * dt, events, stop)
            if stop.is_set():
                break
            record = self.step(k, k * dt, events)
            self.decisions.write(json.dumps(record, allow_nan=False) + "\n")
            self._sync()
            self.stdout.write(self.status(record) + "\n")
            self.stdout.flush()
            if on_step is not None:
                on_step(record)
            events = set()
            k += 1
        return k

    def summary(self, k: int) -> str:
        return (
            f"{k} steps, {self.used} emissions used ({self.logged} logged, {self.dropped} dropped), "
            f"{self.malformed} malformed and {self.late} late TOA lines, lost UAVs: "
            f"{', '.join(str(i + 1) for i in range(self.n) if self.lost[i]) or 'none'}"
            + "".join(
                f"; DO_REPOSITION refused: UAV {i + 1} {refused} of {sum(link.acks.values())}"
                for i, link in enumerate(self.links)
                if (refused := sum(c for r, c in link.acks.items() if mavlink.refusal(r)))
            )
            + "".join(
                f"; DO_REPOSITION unanswered: UAV {i + 1} {silent} of {link.repositions}"
                for i, link in enumerate(self.links)
                if (silent := link.repositions - sum(link.acks.values())) >= UNANSWERED_COUNT
            )
        )
