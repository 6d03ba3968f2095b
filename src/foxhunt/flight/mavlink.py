"""The MAVLink side of `foxhunt fly`: one pymavlink connection per UAV, as a ground station.

`Link` wraps one `mavutil.mavlink_connection` (any connection string pymavlink takes:
`udpin:0.0.0.0:14551`, `udpout:127.0.0.1:14561`, `tcp:HOST:PORT`, a serial device) and keeps
what the vehicle says about itself:

- HEARTBEAT (of the autopilot component: not another ground station's): the system and
  component to command, the autopilot (ArduPilot or PX4), the vehicle type, base_mode and
  custom_mode, and when it was last heard (time.monotonic());
- GLOBAL_POSITION_INT: fixes (`Fix`): lat, lon [1e-7 deg], alt [mm above mean sea level],
  hdg [cdeg, compass: clockwise from north; 65535 = unknown], vx, vy [cm/s, north, east];
  each stamped on the host's clock through the vehicle's time_boot_ms (see `Link._stamp`);
- COMMAND_ACK of MAV_CMD_DO_REPOSITION: the last result.

It sends the ground station's HEARTBEAT (autopilots use it for their GCS failsafe) and
COMMAND_INT MAV_CMD_DO_REPOSITION (`Link.reposition`). Nothing a link or a vehicle can send
raises out of `Link.poll`: a bad packet is counted and skipped.

Guided modes (`guided_mode`): ArduPilot's GUIDED (ArduPlane custom_mode 15; the number is
looked up by vehicle type in pymavlink's mode maps), PX4's Hold (main mode AUTO = 4, sub mode
LOITER = 3; PX4 flies a DO_REPOSITION in Hold). Every other mode is not guided, and a vehicle
that is not armed is not commanded either.

DO_REPOSITION's param2: PX4's commander answers UNSUPPORTED unless bit 0
(MAV_DO_REPOSITION_FLAGS_CHANGE_MODE) is set, and then switches to Hold, which is the mode the
vehicle is in already when `fly` commands it; ArduPlane accepts the command in GUIDED without
the flag and DENIES it otherwise, so ArduPilot gets param2 = 0: should the pilot switch away
from GUIDED between our last HEARTBEAT and the command's arrival, the autopilot refuses
rather than being pulled back into GUIDED. (PX4 has no such second check: there the window is
the HEARTBEAT's age plus the link latency.)
"""

from __future__ import annotations

import contextlib
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from foxhunt.outputs import files

GCS_COMPONENT = 190  # MAV_COMP_ID_MISSIONPLANNER: the component id ground stations use
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8  # what ground stations (and other non-autopilots) send
ARDUPILOT, PX4 = 3, 12  # MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_PX4
CUSTOM_MODE_ENABLED, SAFETY_ARMED = 1, 128  # MAV_MODE_FLAG_*
PX4_MAIN_AUTO, PX4_SUB_LOITER = 4, 3
MAV_CMD_DO_REPOSITION = 192
MAV_FRAME_GLOBAL_INT = 5  # x, y: lat, lon in 1e-7 deg; z: m above mean sea level
CHANGE_MODE = 1  # MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
UNKNOWN_HEADING = 65535
MIN_TRACK_SPEED = 1.0  # m/s: below this the velocity says nothing about the heading
FIXES_KEPT = 256  # per UAV: a minute at 4 Hz, for the reception instants of late TOAs
MESSAGES_PER_POLL = 2000  # a flood on one link cannot starve the others


def mavutil():
    """pymavlink's mavutil, or files.MissingDependency naming the extra."""
    return files.optional_import("pymavlink.mavutil", "mavlink", "foxhunt fly")


def heading_of(hdg: int, vx: int, vy: int) -> float:
    """foxhunt's heading [rad, counter-clockwise from east, in (-pi, pi]] of GLOBAL_POSITION_INT's
    hdg [cdeg, compass] or, when hdg is 65535 (unknown), of the velocity vx, vy [cm/s north,
    east]; NaN when neither says (unknown heading, below MIN_TRACK_SPEED)."""
    if hdg != UNKNOWN_HEADING and 0 <= hdg <= 36000:
        a = math.radians(90.0 - hdg / 100.0)
    elif math.hypot(vx, vy) >= 100.0 * MIN_TRACK_SPEED:
        a = math.atan2(vx, vy)  # north over east: counter-clockwise from east
    else:
        return math.nan
    return math.atan2(math.sin(a), math.cos(a))


def guided_mode(autopilot: int | None, mav_type: int | None, base_mode: int, custom_mode: int) -> tuple[bool, str]:
    """(whether `fly` may command the vehicle, its mode's name) from its HEARTBEAT (module doc)."""
    if autopilot is None:
        return False, "no HEARTBEAT"
    mu = mavutil()
    if autopilot == ARDUPILOT:
        mapping = mu.mode_mapping_bynumber(mav_type) or {}
        name = mapping.get(custom_mode, f"custom mode {custom_mode}")
        guided = name == "GUIDED"
    elif autopilot == PX4:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        name = mu.interpret_px4_mode(base_mode, custom_mode)
        name = "HOLD" if (main, sub) == (PX4_MAIN_AUTO, PX4_SUB_LOITER) else name
        guided = (main, sub) == (PX4_MAIN_AUTO, PX4_SUB_LOITER)
    else:
        return False, f"autopilot {autopilot} (neither ArduPilot nor PX4)"
    if not base_mode & CUSTOM_MODE_ENABLED:
        return False, f"{name} (custom mode flag not set)"
    return guided, name


@dataclass(frozen=True)
class Fix:
    """One GLOBAL_POSITION_INT: t [s, host clock: time.time()], lat, lon [deg], alt [m above mean
    sea level], heading [rad, counter-clockwise from east; NaN: unknown] of hdg (the nose, see
    heading_of), track [rad, same convention] of the ground velocity (NaN below MIN_TRACK_SPEED)."""

    t: float
    lat: float
    lon: float
    alt: float
    heading: float
    track: float = math.nan


class Link:
    """One UAV's MAVLink connection (see the module doc)."""

    def __init__(self, uav: int, conn: str, sysid: int):
        self.uav, self.conn = uav, conn  # uav: 1..N
        mu = mavutil()
        self.mav_module = mu.mavlink
        # robust_parsing: a corrupt packet comes back as BAD_DATA instead of an exception.
        self.master = mu.mavlink_connection(
            conn, source_system=sysid, source_component=GCS_COMPONENT, robust_parsing=True, autoreconnect=True
        )
        self.target: tuple[int, int] | None = None  # (system, component) of the autopilot
        self.autopilot: int | None = None
        self.mav_type: int | None = None
        self.base_mode = self.custom_mode = 0
        self.last_heartbeat: float | None = None  # time.monotonic()
        self.fixes: deque[Fix] = deque(maxlen=FIXES_KEPT)
        self.bad_packets = 0
        self.last_ack: int | None = None  # MAV_RESULT of the last DO_REPOSITION
        self.acks: dict[int, int] = {}  # MAV_RESULT -> count
        self._boot_offset: float | None = None  # host time - vehicle boot time [s], the smallest seen
        self._last_boot_ms = -1

    # -- receiving ---------------------------------------------------------------------
    def poll(self) -> int:
        """Read what has arrived (without blocking); -> the number of messages read."""
        n = 0
        while n < MESSAGES_PER_POLL:
            try:
                msg = self.master.recv_msg()
            except Exception:  # noqa: BLE001 - whatever the wire holds must not stop the flight
                self.bad_packets += 1
                break
            if msg is None:
                break
            n += 1
            try:
                self._handle(msg)
            except Exception:  # noqa: BLE001 - a field of an unexpected type or range
                self.bad_packets += 1
        return n

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.bad_packets += 1
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "HEARTBEAT":
            if msg.type == MAV_TYPE_GCS or msg.autopilot == MAV_AUTOPILOT_INVALID:
                return  # another ground station, a camera, a gimbal...
            if self.target is None:
                self.target = src
            if src != self.target:
                return
            self.autopilot, self.mav_type = int(msg.autopilot), int(msg.type)
            self.base_mode, self.custom_mode = int(msg.base_mode), int(msg.custom_mode)
            self.last_heartbeat = time.monotonic()
        elif self.target is None or src[0] != self.target[0]:
            return
        elif kind == "GLOBAL_POSITION_INT":
            lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0) or (msg.lat == 0 and msg.lon == 0):
                self.bad_packets += 1  # 0, 0: the autopilot has no position yet
                return
            self.fixes.append(
                Fix(
                    self._stamp(int(msg.time_boot_ms)),
                    lat,
                    lon,
                    msg.alt * 1e-3,
                    heading_of(int(msg.hdg), int(msg.vx), int(msg.vy)),
                    heading_of(UNKNOWN_HEADING, int(msg.vx), int(msg.vy)),
                )
            )
        elif kind == "COMMAND_ACK" and msg.command == MAV_CMD_DO_REPOSITION:
            self.last_ack = int(msg.result)
            self.acks[self.last_ack] = self.acks.get(self.last_ack, 0) + 1

    def _stamp(self, boot_ms: int) -> float:
        """The host time [s] of the vehicle's time_boot_ms: boot time + the smallest host - boot
        offset seen so far, i.e. the fastest delivery; the link's jitter (radios: tens of ms,
        40 m/s x 50 ms = 2 m) drops out, its least latency stays (see docs/reference/plan-and-fly.md)."""
        now = time.time()
        if boot_ms < self._last_boot_ms:  # the vehicle rebooted: a new boot clock
            self._boot_offset = None
        self._last_boot_ms = boot_ms
        offset = now - boot_ms / 1000.0
        if self._boot_offset is None or offset < self._boot_offset:
            self._boot_offset = offset
        return boot_ms / 1000.0 + self._boot_offset

    # -- state ---------------------------------------------------------------------------
    def heartbeat_age(self) -> float:
        """Seconds since the last HEARTBEAT (inf: none yet)."""
        return math.inf if self.last_heartbeat is None else time.monotonic() - self.last_heartbeat

    def mode(self) -> tuple[bool, str]:
        """(in a guided mode, the mode's name) of the last HEARTBEAT (see guided_mode)."""
        return guided_mode(self.autopilot, self.mav_type, self.base_mode, self.custom_mode)

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & SAFETY_ARMED)

    def latest(self) -> Fix | None:
        return self.fixes[-1] if self.fixes else None

    def fix_at(self, t: float, max_gap: float) -> Fix | None:
        """The fix at host time t [s]: interpolated linearly between the two fixes around t when
        they are at most max_gap [s] apart; None when t is outside the fixes or in a longer gap."""
        fixes = self.fixes
        if not fixes or t > fixes[-1].t or t < fixes[0].t:
            return None
        times = np.fromiter((f.t for f in fixes), float, len(fixes))
        j = int(np.searchsorted(times, t, side="left"))
        if times[j] == t:
            return fixes[j]
        a, b = fixes[j - 1], fixes[j]
        if b.t - a.t > max_gap:
            return None
        w = (t - a.t) / (b.t - a.t)

        def angle(p: float, q: float) -> float:
            return p + w * math.atan2(math.sin(q - p), math.cos(q - p))

        return Fix(
            t,
            a.lat + w * (b.lat - a.lat),
            a.lon + w * (b.lon - a.lon),
            a.alt + w * (b.alt - a.alt),
            angle(a.heading, b.heading),
            angle(a.track, b.track),
        )

    # -- sending -------------------------------------------------------------------------
    def heartbeat(self) -> None:
        """The ground station's HEARTBEAT (type GCS, no autopilot)."""
        try:
            self.master.mav.heartbeat_send(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, 0)
        except (OSError, ValueError):
            pass  # a link that is down: its HEARTBEATs will say so

    def reposition(self, lat: float, lon: float, alt_msl: float, ground_speed: float) -> dict:
        """COMMAND_INT MAV_CMD_DO_REPOSITION to (lat, lon [deg], alt_msl [m above mean sea level])
        at ground_speed [m/s] in MAV_FRAME_GLOBAL_INT; -> the fields sent (for decisions.jsonl).
        param2 per autopilot (module doc); param4 (yaw) NaN: unchanged, as a fixed-wing needs."""
        assert self.target is not None
        fields: dict[str, Any] = {
            "target_system": self.target[0],
            "target_component": self.target[1],
            "frame": MAV_FRAME_GLOBAL_INT,
            "command": MAV_CMD_DO_REPOSITION,
            "current": 0,
            "autocontinue": 0,
            "param1": float(ground_speed),
            "param2": float(CHANGE_MODE if self.autopilot == PX4 else 0),
            "param3": 0.0,
            "param4": math.nan,
            "x": round(lat * 1e7),
            "y": round(lon * 1e7),
            "z": float(alt_msl),
        }
        try:
            self.master.mav.command_int_send(*fields.values())
        except (OSError, ValueError) as exc:
            fields["error"] = f"{type(exc).__name__}: {exc}"
        fields["param4"] = None  # NaN is no JSON
        return fields

    def close(self) -> None:
        with contextlib.suppress(Exception):  # closing a broken link
            self.master.close()
