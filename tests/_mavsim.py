"""Simulated fixed-wing vehicles that speak MAVLink over the loopback interface, and a TOA feeder.

`SimVehicle` (a thread) is an autopilot as `foxhunt fly` sees one: it sends HEARTBEAT (1 Hz)
and GLOBAL_POSITION_INT (`rate` Hz) through pymavlink, answers COMMAND_INT with COMMAND_ACK
(ArduPlane's and PX4's rules for MAV_CMD_DO_REPOSITION, see foxhunt.flight.mavlink) and flies a
point-mass model: constant airspeed, heading turned toward the last accepted DO_REPOSITION
target at most at its turn rate (circling at that rate inside the turn radius, as a plane
loiters at a guided waypoint), plus a constant wind (the nose crabbed so that the ground track points at the target); fixes carry Gaussian GPS noise, commands
take effect `latency` seconds after they arrive; `answer` makes it refuse the commands a test
chooses. Every COMMAND_INT it receives is kept (`commands`, decoded by pymavlink) with the time,
the mode it came in and the result it got.

`ToaFeeder` (a thread) is the receiver payload: every `period` seconds an emission at the
host's GPS time, TOA_i = emission time + slant range from the vehicles' true positions / c +
N(0, sigma^2), as absolute GPS seconds (exact decimal text), sent as JSON lines over UDP.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from decimal import Decimal

import numpy as np
from pymavlink import mavutil

from foxhunt import geodesy, geoid
from foxhunt.flight import gpstime

C = 299_792_458.0
mav = mavutil.mavlink
ARDUPLANE_GUIDED, ARDUPLANE_LOITER = 15, 12
PX4_HOLD = (3 << 24) | (4 << 16)  # sub mode AUTO_LOITER, main mode AUTO
PX4_MISSION = (4 << 24) | (4 << 16)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class SimVehicle(threading.Thread):
    def __init__(
        self,
        port: int,
        sysid: int,
        origin: geodesy.Origin,
        position,
        heading_deg: float,
        speed: float,
        max_turn_rate_deg: float,
        altitude: float,
        autopilot: str = "ardupilot",
        mode: int | None = None,
        wind=(0.0, 0.0),
        gps_noise: float = 0.0,
        latency: float = 0.0,
        rate: float = 4.0,
        seed: int = 0,
        drop_after: int | None = None,
        silent: bool = False,
        tick: float = 0.02,
        hold: bool = False,
        answer=None,
    ):
        super().__init__(daemon=True, name=f"sim-vehicle-{sysid}")
        self.port, self.sysid, self.origin = port, sysid, origin
        self.pos = np.array(position, dtype=float)
        self.psi = math.radians(heading_deg)
        self.speed, self.omega, self.altitude = speed, math.radians(max_turn_rate_deg), altitude
        self.px4 = autopilot == "px4"
        self.custom_mode = mode if mode is not None else (PX4_HOLD if self.px4 else ARDUPLANE_GUIDED)
        self.wind, self.gps_noise, self.latency, self.rate = np.array(wind, float), gps_noise, latency, rate
        self.rng = np.random.default_rng(seed)
        self.drop_after, self.silent, self.tick = drop_after, silent, tick
        self.hold = hold  # stay put (test convenience) until the first command takes effect: run's start
        # answer(n) -> a MAV_RESULT for the n-th DO_REPOSITION (0-based) instead of the autopilot's
        # rules (a refusal: the target is not taken), or None: the rules
        self.answer = answer
        self.dropped_at: float | None = None  # s after start: the link went silent (after drop_after commands)
        self.target: np.ndarray | None = None
        self.pending: list[tuple[float, np.ndarray]] = []
        self.commands: list[dict] = []  # every COMMAND_INT: {"t", "mode", "msg": fields, "result"}
        self.after_drop = 0  # packets that arrived after the link dropped
        self.loops = 0  # passes of run()'s loop: each one reads every packet that has arrived
        self.lock = threading.Lock()
        self.stop_event = threading.Event()
        self.t0 = time.monotonic()
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=1)

    # -- what the tests read -------------------------------------------------------
    def true_state(self) -> tuple[np.ndarray, float]:
        with self.lock:
            return self.pos.copy(), self.altitude

    def set_mode(self, custom_mode: int) -> None:
        with self.lock:
            self.custom_mode = custom_mode

    def guided(self) -> bool:
        return self.custom_mode == (PX4_HOLD if self.px4 else ARDUPLANE_GUIDED)

    def stop(self) -> None:
        self.stop_event.set()

    # -- the model -----------------------------------------------------------------
    def _fly(self, dt: float, now: float) -> None:
        with self.lock:
            while self.pending and self.pending[0][0] <= now:
                self.target = self.pending.pop(0)[1]
            if self.hold and self.target is None:
                return
            if self.target is not None:
                d = self.target - self.pos
                radius = self.speed / self.omega
                if np.hypot(*d) > radius:
                    # The ground track toward the target, the nose crabbed into the wind (as an
                    # autopilot's L1 navigation does): v sin(psi - theta) = -w_perp.
                    theta = math.atan2(d[1], d[0])
                    w_perp = -self.wind[0] * math.sin(theta) + self.wind[1] * math.cos(theta)
                    want = theta - math.asin(float(np.clip(w_perp / self.speed, -1.0, 1.0)))
                    err = math.atan2(math.sin(want - self.psi), math.cos(want - self.psi))
                    self.psi += float(np.clip(err, -self.omega * dt, self.omega * dt))
                else:  # loiter: circle at the full turn rate
                    self.psi += self.omega * dt
            v = self.speed * np.array([math.cos(self.psi), math.sin(self.psi)]) + self.wind
            self.pos = self.pos + v * dt

    def _heartbeat(self) -> None:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_SAFETY_ARMED | mav.MAV_MODE_FLAG_GUIDED_ENABLED
        autopilot = mav.MAV_AUTOPILOT_PX4 if self.px4 else mav.MAV_AUTOPILOT_ARDUPILOTMEGA
        self.conn.mav.heartbeat_send(mav.MAV_TYPE_FIXED_WING, autopilot, base, self.custom_mode, mav.MAV_STATE_ACTIVE)

    def _position(self, now: float) -> None:
        with self.lock:
            pos, psi = self.pos + self.gps_noise * self.rng.standard_normal(2), self.psi
            v = self.speed * np.array([math.cos(psi), math.sin(psi)]) + self.wind
        lat, lon, ell = geodesy.to_geodetic(pos[0], pos[1], self.altitude, self.origin)
        msl = float(geoid.ellipsoidal_to_msl(ell, lat, lon))
        hdg = round(math.degrees(math.pi / 2 - psi) * 100) % 36000
        self.conn.mav.global_position_int_send(
            int((now - self.t0) * 1000),
            round(float(lat) * 1e7),
            round(float(lon) * 1e7),
            round(msl * 1000),
            round(self.altitude * 1000),
            round(v[1] * 100),
            round(v[0] * 100),
            0,
            hdg,
        )

    def _command(self, msg, now: float) -> None:
        fields = msg.to_dict()
        guided = self.guided()
        if msg.command != mav.MAV_CMD_DO_REPOSITION:
            result = mav.MAV_RESULT_UNSUPPORTED
        elif self.px4 and not int(msg.param2) & 1:
            result = mav.MAV_RESULT_UNSUPPORTED  # PX4's commander
        elif not self.px4 and not guided and not int(msg.param2) & 1:
            result = mav.MAV_RESULT_DENIED  # ArduPlane outside GUIDED
        elif self.answer is not None and (forced := self.answer(len(self.commands))) is not None:
            result = forced
        else:
            result = mav.MAV_RESULT_ACCEPTED
            lat, lon = msg.x * 1e-7, msg.y * 1e-7
            e, n, _ = geodesy.to_local(lat, lon, geoid.msl_to_ellipsoidal(msg.z, lat, lon), self.origin)
            with self.lock:
                self.pending.append((now + self.latency, np.array([float(e), float(n)])))
        self.commands.append({"t": now - self.t0, "guided": guided, "msg": fields, "result": result})
        self.conn.mav.command_ack_send(msg.command, result)

    def run(self) -> None:
        last = next_beat = next_fix = time.monotonic()
        dropped = False
        while not self.stop_event.is_set():
            now = time.monotonic()
            self._fly(now - last, now)
            last = now
            if not dropped and self.drop_after is not None and len(self.commands) >= self.drop_after:
                dropped, self.dropped_at = True, now - self.t0
            while True:
                try:
                    msg = self.conn.recv_msg()
                except Exception:  # noqa: BLE001
                    break
                if msg is None:
                    break
                if dropped:
                    self.after_drop += msg.get_type() == "COMMAND_INT"
                    continue
                if msg.get_type() == "COMMAND_INT" and not self.silent:
                    self._command(msg, now)
            if not (self.silent or dropped):
                if now >= next_beat:
                    self._heartbeat()
                    next_beat += 1.0
                if now >= next_fix:
                    self._position(now)
                    next_fix += 1.0 / self.rate
            self.loops += 1
            self.stop_event.wait(self.tick)
        self.conn.close()


def gps_now_ns() -> int:
    return int(gpstime.unix_ns_to_gps_ns(time.time_ns()))


class ToaFeeder(threading.Thread):
    """JSON TOA lines over UDP to 127.0.0.1:port from the vehicles' true positions (module doc)."""

    def __init__(
        self,
        port: int,
        vehicles: list[SimVehicle],
        emitter,
        emitter_altitude: float,
        sigma: float,
        period: float,
        delay: float = 0.05,
        seed: int = 1,
        garbage: list[str] | None = None,
        extra: dict | None = None,
        write=None,
    ):
        super().__init__(daemon=True, name="sim-toa")
        self.port, self.vehicles, self.sigma, self.period, self.delay = port, vehicles, sigma, period, delay
        self.emitter, self.z_e = np.asarray(emitter, float), emitter_altitude
        self.rng = np.random.default_rng(seed)
        self.garbage = list(garbage or [])
        self.extra = extra or {}  # uav index -> callable(line) -> line, to spoil one UAV's lines
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.write = write  # write(text) instead of UDP datagrams (e.g. fly's stdin)
        self.stop_event = threading.Event()
        self.sent = 0
        self.garbage_until: Decimal | None = None  # gps_time of the emission the last garbage line came after

    def stop(self) -> None:
        self.stop_event.set()

    def run(self) -> None:
        # From the flight's start (fly has answered a vehicle): earlier lines would find no
        # socket listening yet, and the garbage of a test would be lost.
        while not any(v.commands for v in self.vehicles):
            if self.stop_event.wait(0.01):
                return
        next_t = time.monotonic() + self.period
        while not self.stop_event.wait(max(0.0, next_t - time.monotonic())):
            next_t += self.period
            t_ns = gps_now_ns()
            t = gpstime.from_ns(t_ns)
            lines = []
            for i, v in enumerate(self.vehicles):
                pos, alt = v.true_state()
                r = math.sqrt(float(np.sum((pos - self.emitter) ** 2)) + (alt - self.z_e) ** 2)
                toa = gpstime.add(t, Decimal(repr(r / C + self.sigma * float(self.rng.standard_normal()))))
                line = f'{{"gps_time": {gpstime.text(t)}, "uav": {i + 1}, "toa": {gpstime.text(toa)}}}'
                lines.append(self.extra[i](line) if i in self.extra else line)
            if self.garbage:
                lines.append(self.garbage.pop(0))
                if not self.garbage:
                    self.garbage_until = t
            time.sleep(self.delay)  # the payload's processing
            for line in lines:
                if line is None:
                    continue
                if self.write is not None:
                    try:
                        self.write(line + "\n")
                    except (OSError, ValueError):  # fly has exited
                        return
                else:
                    self.sock.sendto((line + "\n").encode(), ("127.0.0.1", self.port))
            self.sent += 1
        self.sock.close()


def scenario_text(
    n_uav: int = 2,
    dt: float = 0.2,
    duration: float = 6.0,
    extra: str = "",
    standoff: float = 500.0,
    uavs: list[tuple[list[float], float]] | None = None,
) -> str:
    """A small scenario with an [origin] for the fly tests: the emitter 2-3 km ahead; uavs: the
    UAVs' ([x, y] [m], heading [deg]) instead of the first n_uav of three."""
    if uavs is None:
        uavs = [([0.0, 0.0], 60.0), ([1500.0, 0.0], 90.0), ([-1500.0, 200.0], 45.0)][:n_uav]
    text = f"""
name = "fly-test"
duration = {duration}
dt = {dt}
seed = 3

[origin]
latitude = 47.0
longitude = 8.0
altitude = 448.4

[emitter]
position = [1200.0, 2600.0]
altitude = 0.0

[prior]
mean = [1000.0, 2000.0]
std = 1500.0

[measurement]
sigma_toa = 1e-8

[constraints]
standoff = {standoff}
min_separation = 200.0
"""
    for pos, heading in uavs:
        text += f"""
[[uav]]
position = {list(map(float, pos))}
altitude = 600.0
heading = {heading}
speed = 40.0
max_turn_rate = 20.0
"""
    return text + extra
