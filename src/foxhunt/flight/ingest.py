"""Autopilot logs and the payload's TOA file -> `foxhunt locate`'s flight log (`foxhunt ingest`).

Inputs:

- one autopilot log per UAV, UAV i = the i-th log: a PX4 ULog (`.ulg`, read with pyulog),
  an ArduPilot DataFlash log (`.bin`) or a MAVLink telemetry log (`.tlog`) (both read with
  pymavlink). The format is told by the file's first bytes, not its name. What is read:

  * ULog: vehicle_gps_position (else sensor_gps), instance 0, fix_type >= 3; GPS time =
    time_utc_usec (UTC) + GPS-UTC; height altitude_ellipsoid_m as it is (altitude_msl_m + N
    where it is all zero).
  * DataFlash: GPS, instance I = 0, Status >= 3; GPS time = GWk * 604800 s + GMS ms (the
    receiver's GPS week and ms); height Alt (above MSL) + N.
  * tlog: GPS_RAW_INT of the one vehicle in the log, fix_type >= 3; GPS time = time_usec if
    it is Unix time (UTC) + GPS-UTC, else (boot time) through the vehicle's SYSTEM_TIME pairs
    (time_boot_ms, time_unix_usec) + GPS-UTC; height alt (mm above MSL) + N.

  N is the EGM96 geoid undulation (`foxhunt.geoid`); GPS-UTC the leap seconds
  (`gpstime.LEAP_SECONDS`, 18 s since 2017) or a stated `leap_seconds`.

- the payload's TOA file: CSV with the columns `gps_time` (the emission's time tag [s], in
  the stated time base: `gps-week` seconds of the GPS week, `gps` seconds since the GPS epoch
  1980-01-06, or `unix` POSIX UTC seconds), `uav` (1..N, the log's place) and `toa` (the time
  of arrival [s]: absolute, on the same time base, or relative to gps_time; told apart by
  value, every row of a file the same way, or stated). Other columns are ignored.

Rows whose gps_time tags are equal (exactly, as decimal numbers; or within a stated
tolerance of the first tag of a run) are one emission. Each UAV's fix is interpolated
linearly (latitude, longitude, ellipsoidal height) to its reception instant (gps_time +
the relative toa, on GPS time); an instant outside the log's 3-D fixes, or between two fixes
more than `max_gap` apart, is refused (an error, or with skip_gaps the row is dropped and
counted). The output rows are `locate`'s: time = the emission's GPS time (an exact decimal
text), toa relative to it.

Nothing is dropped without saying so: per log, the byte ranges its reader could not read (a
tlog's BAD_DATA and what pymavlink skipped after it, the GPS_RAW_INT frames lost with a bad
checksum and the vehicle's missing sequence numbers; a DataFlash log's bytes outside the whole
messages its index found; a ULog pyulog found corrupt, the logger's dropouts), and its GPS time
checked against its own boot clock at every fix (ULog timestamp, DataFlash TimeUS, a tlog's
SYSTEM_TIME: GPS - boot time changing by CLOCK_JUMP or more between two fixes is a jump, a GPS/UTC
time off on one side); per TOA file, the rows and emissions dropped and why. Each is a key of
ingest.json and a line of `warnings` (the command's stderr).

Times are exact: every time is read as a decimal text (never a float), fixes carry whole
nanoseconds of GPS time, and toa - gps_time is taken exactly before it becomes a (small)
float, so absolute GPS times near 1.4e9 s give what relative ones give. Every problem is an
IngestError: one line naming the file (and the TOA file's line); so is one log given for two
UAVs (the same file, or fixes at identical positions at every common GPS time, as a copy's).
"""

from __future__ import annotations

import contextlib
import csv
import io
import os
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from decimal import Decimal
from pathlib import Path

import numpy as np

from foxhunt import geoid
from foxhunt.flight import gpstime
from foxhunt.flight.flightlog import COLUMNS as LOG_COLUMNS
from foxhunt.flight.flightlog import LogError
from foxhunt.outputs.files import optional_import
from foxhunt.scenario import echo

TIME_BASES = ("gps-week", "gps", "unix")
TOA_MODES = ("auto", "absolute", "relative")
TOA_COLUMNS = ("gps_time", "uav", "toa")
MAX_TOA_OFFSET = Decimal(1)  # s: an absolute toa within this of gps_time, a relative one within this of 0
DEFAULT_MAX_GAP = 1.0  # s
ULOG_MAGIC = b"ULog\x01\x12\x35"
DATAFLASH_MAGIC = b"\xa3\x95"
MIN_UNIX_US = 10**15  # 2001-09-09: a MAVLink time_usec at least this is Unix time, else boot time
MAX_SPEED = 1000.0  # m/s between two fixes: more is a damaged log (the scenario's speed limit too)
DATAFLASH_TAIL = 528  # bytes: less at a DataFlash log's end is the logger's padding or a last message cut short
CLOCK_JUMP = 0.5  # s: GPS time - boot time changing this much between two fixes is a jump (_clock_check)
MAX_LISTED = 20  # jumps listed in ingest.json (all counted)
CLOCK_STEP_US = 20_000  # SYSTEM_TIME's UTC - boot offset jumping by more than this is a clock step
_EXTRA = "logs"


class IngestError(LogError):
    """A bad autopilot log or TOA file, or options that do not fit them; one line naming the file."""


@dataclass(frozen=True)
class Track:
    """One UAV's 3-D GPS fixes on GPS time, heights above the WGS-84 ellipsoid."""

    path: Path
    format: str  # "PX4 ULog" | "ArduPilot DataFlash" | "MAVLink tlog"
    source: str  # the topic or message read
    time: str  # how the GPS time of a fix was found
    height: str  # how the ellipsoidal height was found
    t: np.ndarray  # (L,) int64, GPS time [ns], strictly increasing
    lat: np.ndarray  # (L,) deg
    lon: np.ndarray  # (L,) deg
    alt: np.ndarray  # (L,) m, WGS-84 ellipsoid
    unused: int = 0  # fixes left out (no 3-D fix, no time, repeated)
    integrity: dict = field(default_factory=dict)  # what the reader skipped or lost (per format; README)
    clock: dict | None = None  # _clock_check of its GPS time against its boot time (None: not checked)

    def summary(self) -> dict:
        return {
            "log": str(self.path),
            "format": self.format,
            "source": self.source,
            "time": self.time,
            "height": self.height,
            "fixes": len(self.t),
            "unused_fixes": self.unused,
            "first_fix_gps_time": gpstime.text(gpstime.from_ns(int(self.t[0]))),
            "last_fix_gps_time": gpstime.text(gpstime.from_ns(int(self.t[-1]))),
            "longest_gap": float(np.max(np.diff(self.t), initial=0)) / gpstime.NS,
            "integrity": self.integrity,
            "clock_check": self.clock,
        }

    def position(self, t: Decimal, max_gap_ns: int) -> tuple[float, float, float] | str:
        """(lat, lon, alt) interpolated to GPS time t [s], or what is wrong (outside, gap)."""
        t_ns = gpstime.scaled_ns(t)  # exact, may have a fraction of a ns
        floor = int(t_ns // 1)
        a = int(np.searchsorted(self.t, floor, side="right")) - 1
        if a >= 0 and t_ns == int(self.t[a]):
            return float(self.lat[a]), float(self.lon[a]), float(self.alt[a])
        if a < 0 or a + 1 >= len(self.t):
            return (
                f"is outside the 3-D fixes of {self.path} ({gpstime.describe(int(self.t[0]))} to "
                f"{gpstime.describe(int(self.t[-1]))})"
            )
        ta, tb = int(self.t[a]), int(self.t[a + 1])
        if tb - ta > max_gap_ns:
            return (
                f"falls in a gap of {(tb - ta) / gpstime.NS:g} s between two fixes of {self.path} (from "
                f"{gpstime.describe(ta)}; --max-gap is {max_gap_ns / gpstime.NS:g} s)"
            )
        w = float(gpstime.sub(t_ns, Decimal(ta)) / (tb - ta))
        dlon = (float(self.lon[a + 1]) - float(self.lon[a]) + 180.0) % 360.0 - 180.0  # across the antimeridian
        lon = float(self.lon[a]) + w * dlon
        lon = (lon + 180.0) % 360.0 - 180.0 if abs(lon) > 180.0 else lon
        return (
            float(self.lat[a]) + w * (float(self.lat[a + 1]) - float(self.lat[a])),
            lon,
            float(self.alt[a]) + w * (float(self.alt[a + 1]) - float(self.alt[a])),
        )


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """The log readers' own prints ('bad header ...') kept off the terminal: pymavlink's Python code
    prints to sys.stdout/sys.stderr, its compiled DataFlash indexer to the file descriptors."""
    sink = io.StringIO()
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    saved = []
    try:
        with open(os.devnull, "w") as null:
            for fd in (1, 2):
                try:
                    saved.append((fd, os.dup(fd)))
                    os.dup2(null.fileno(), fd)
                except OSError:  # no such descriptor (an embedding without stdio): nothing to hide
                    pass
            with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
                yield
    finally:
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)


def _why(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:200]


def _ellipsoidal(alt_msl: np.ndarray, lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """Heights above MSL [m] -> above the WGS-84 ellipsoid, with the EGM96 undulation."""
    out = np.full(len(alt_msl), np.nan)
    ok = (np.abs(lat) <= 90) & (np.abs(lon) <= 180)  # the others are refused by _track, naming them
    out[ok] = geoid.msl_to_ellipsoidal(alt_msl[ok], lat[ok], lon[ok])
    return out


def _track(
    path: Path,
    fmt: str,
    source: str,
    time: str,
    height: str,
    t: np.ndarray,
    lat,
    lon,
    alt,
    unused: int,
    integrity: dict | None = None,
    clock: dict | None = None,
) -> Track:
    """A Track of fixes in any order: sorted by time, exact repeats dropped, checked."""
    t = np.asarray(t, dtype=np.int64)
    lat, lon, alt = (np.asarray(a, dtype=float) for a in (lat, lon, alt))
    if len(t) == 0:
        raise IngestError(f"{path}: {source} has no 3-D GPS fix with a GPS/UTC time")
    order = np.argsort(t, kind="stable")
    t, lat, lon, alt = t[order], lat[order], lon[order], alt[order]
    same = np.diff(t) == 0
    if np.any(same):
        rep = np.flatnonzero(same)
        differ = rep[(lat[rep] != lat[rep + 1]) | (lon[rep] != lon[rep + 1]) | (alt[rep] != alt[rep + 1])]
        if len(differ):
            raise IngestError(f"{path}: {source} has two different fixes at {gpstime.describe(int(t[differ[0]]))}")
        keep = np.concatenate([[True], ~same])
        unused += int(np.sum(~keep))
        t, lat, lon, alt = t[keep], lat[keep], lon[keep], alt[keep]
    bad = ~(
        np.isfinite(lat)
        & np.isfinite(lon)
        & np.isfinite(alt)
        & (np.abs(lat) <= 90)
        & (np.abs(lon) <= 180)
        & (np.abs(alt) <= 1e5)
    )
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise IngestError(
            f"{path}: {source}: a fix out of range at {gpstime.describe(int(t[i]))}: "
            f"lat {lat[i]!r}, lon {lon[i]!r}, height {alt[i]!r}"
        )
    if len(t) > 1:  # a damaged log (DataFlash has no checksums) shows as a jump no aircraft makes
        dt_s = np.diff(t) / gpstime.NS
        north = np.diff(lat) * 111_320.0
        east = ((np.diff(lon) + 180.0) % 360.0 - 180.0) * 111_320.0 * np.cos(np.radians(lat[1:]))
        speed = np.sqrt(north**2 + east**2 + np.diff(alt) ** 2) / dt_s
        if np.max(speed) > MAX_SPEED:
            i = int(np.argmax(speed))
            raise IngestError(
                f"{path}: {source}: the fixes at {gpstime.describe(int(t[i]))} and {dt_s[i]:g} s later "
                f"are {speed[i] * dt_s[i]:.0f} m apart (faster than {MAX_SPEED:g} m/s): a damaged log?"
            )
    return Track(path, fmt, source, time, height, t, lat, lon, alt, unused, integrity or {}, clock)


def read_track(path: str | Path, leap_seconds: int | None = None) -> Track:
    """The 3-D GPS fixes of one autopilot log (ULog, DataFlash or tlog, told by its first bytes)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(16)
    except OSError as exc:
        raise IngestError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if head.startswith(ULOG_MAGIC):
        return _read_ulog(path, leap_seconds)
    if head.startswith(DATAFLASH_MAGIC):
        return _read_dataflash(path)
    if len(head) > 8 and head[8] in (0xFE, 0xFD):  # tlog: 8-byte timestamp, then a MAVLink 1 or 2 frame
        return _read_tlog(path, leap_seconds)
    raise IngestError(
        f"{path}: not a PX4 ULog (.ulg), an ArduPilot DataFlash log (.bin) or a MAVLink "
        "telemetry log (.tlog)" + (" (empty file)" if not head else "")
    )


def _leap_text(leap_seconds: int | None) -> str:
    return "GPS-UTC from the leap second table" if leap_seconds is None else f"GPS-UTC = {leap_seconds} s (stated)"


def _read_ulog(path: Path, leap_seconds: int | None) -> Track:
    pyulog = optional_import("pyulog", _EXTRA, "foxhunt ingest of a PX4 ULog")
    topics = ("vehicle_gps_position", "sensor_gps")
    try:
        with _quiet():
            ulog = pyulog.ULog(str(path), list(topics))
    except Exception as exc:  # pyulog raises anything on a damaged file
        raise IngestError(f"{path}: not a readable PX4 ULog: {_why(exc)}") from None
    found = {(d.name, d.multi_id): d for d in ulog.data_list}
    data = next((found[(t, 0)] for t in topics if (t, 0) in found), None)
    if data is None:
        raise IngestError(f"{path}: no vehicle_gps_position or sensor_gps topic (the GPS fixes) in this ULog")
    d, name = data.data, data.name

    def column(*names: str, scale: float = 1.0) -> np.ndarray | None:
        for n in names:
            if n in d:
                return np.asarray(d[n], dtype=float) * (1.0 if n.endswith(("_deg", "_m")) else scale)
        return None

    lat, lon = column("latitude_deg", "lat", scale=1e-7), column("longitude_deg", "lon", scale=1e-7)
    ell, msl = column("altitude_ellipsoid_m", "alt_ellipsoid", scale=1e-3), column("altitude_msl_m", "alt", scale=1e-3)
    missing = [
        n
        for n, v in (
            ("latitude_deg", lat),
            ("longitude_deg", lon),
            ("time_utc_usec", d.get("time_utc_usec")),
            ("fix_type", d.get("fix_type")),
            ("altitude_ellipsoid_m", ell if ell is not None else msl),
        )
        if v is None
    ]
    if missing:
        raise IngestError(f"{path}: {name} has no field {', '.join(missing)}")
    assert lat is not None and lon is not None
    utc = np.asarray(d["time_utc_usec"], dtype=np.int64)
    ok = (np.asarray(d["fix_type"]) >= 3) & (utc >= MIN_UNIX_US)
    if ell is not None and np.any(ell[ok] != 0):
        alt, height = ell[ok], "altitude_ellipsoid_m"
    else:
        assert msl is not None
        alt, height = _ellipsoidal(msl[ok], lat[ok], lon[ok]), "altitude_msl_m + EGM96 undulation"
    t = gpstime.unix_ns_to_gps_ns(utc[ok] * 1000, leap_seconds)
    integrity = {
        "corrupt": bool(ulog.file_corruption),  # pyulog skipped bytes to find the next message
        "dropouts": len(ulog.dropouts),  # the logger's own: its buffer overflowed, messages not written
        "dropout_ms": int(sum(int(x.duration) for x in ulog.dropouts)),
    }
    # PX4: time_utc_usec is the UTC at boot time timestamp + timestamp_time_relative (us)
    boot_us, boot = np.asarray(d["timestamp"], dtype=np.int64), f"{name}.timestamp"
    if "timestamp_time_relative" in d:
        boot_us, boot = (
            boot_us + np.asarray(d["timestamp_time_relative"], dtype=np.int64),
            f"{boot} + timestamp_time_relative",
        )
    clock = _clock_check(t, boot_us[ok] * 1000, boot)
    return _track(
        path,
        "PX4 ULog",
        name,
        f"time_utc_usec + {_leap_text(leap_seconds)}",
        height,
        t,
        lat[ok],
        lon[ok],
        alt,
        int(np.sum(~ok)),
        integrity,
        clock,
    )


def _clock_check(gps_ns: np.ndarray, clock_ns: np.ndarray, clock: str) -> dict:
    """A log's GPS time of each fix against its own monotonic clock (boot time) at that fix.

    gps_ns, clock_ns: (L,) int64 [ns], the fixes in the log's order. GPS time - boot time is
    constant but for the autopilot clock's drift (< 1e-4: 0.1 ms between fixes 1 s apart) and the
    fix's latency (the boot time is when the driver decoded it: it varies by tens of ms, less than
    a navigation period); a step is GPS/UTC time set wrong on one side of it (leap seconds the
    receiver did not know yet, a clock set late): whole seconds. A change of at least CLOCK_JUMP
    (half of the one second a leap second makes) between two fixes is a jump.
    """
    off = np.asarray(gps_ns, dtype=np.int64) - np.asarray(clock_ns, dtype=np.int64)
    change = np.diff(off)
    at = np.flatnonzero(np.abs(change) >= CLOCK_JUMP * gpstime.NS)
    return {
        "clock": clock,
        "largest_change": float(np.max(np.abs(change), initial=0)) / gpstime.NS,  # s, between two fixes
        "jumps": [
            {"gps_time": gpstime.text(gpstime.from_ns(int(gps_ns[i + 1]))), "by": int(change[i]) / gpstime.NS}
            for i in at[:MAX_LISTED]
        ],
        "jump_count": len(at),
    }


def _read_dataflash(path: Path) -> Track:
    dfreader = optional_import("pymavlink.DFReader", _EXTRA, "foxhunt ingest of an ArduPilot DataFlash log")
    rows = []
    unused = 0
    try:
        with _quiet():
            log = dfreader.DFReader_binary(str(path))
            try:
                integrity = _dataflash_integrity(log)
                columns = None
                while (m := log.recv_match(type="GPS")) is not None:
                    if columns is None:
                        columns = set(m.get_fieldnames())
                        missing = [c for c in ("GWk", "GMS", "Lat", "Lng", "Alt", "Status") if c not in columns]
                        if missing:
                            raise IngestError(
                                f"{path}: the GPS message has no field {', '.join(missing)} "
                                "(needs ArduPilot's GPS week time GWk, GMS)"
                            )
                    if "I" in columns and int(m.I) != 0:
                        continue
                    if int(m.Status) < 3 or int(m.GWk) <= 0:
                        unused += 1
                        continue
                    rows.append(
                        (int(m.GWk), int(m.GMS), float(m.Lat), float(m.Lng), float(m.Alt), int(getattr(m, "TimeUS", 0)))
                    )
            finally:
                log.close()
    except IngestError:
        raise
    except Exception as exc:  # pymavlink raises anything on a damaged file
        raise IngestError(f"{path}: not a readable ArduPilot DataFlash log: {_why(exc)}") from None
    if not rows and unused == 0:
        raise IngestError(f"{path}: no GPS message (the GPS fixes) in this DataFlash log")
    a = np.array(rows, dtype=object).reshape(-1, 6)
    week, ms = a[:, 0].astype(np.int64), a[:, 1].astype(np.int64)
    t = (week * gpstime.WEEK * 1000 + ms) * 1_000_000
    lat, lon, msl = (a[:, k].astype(float) for k in (2, 3, 4))
    clock = _clock_check(t, a[:, 5].astype(np.int64) * 1000, "GPS.TimeUS") if "TimeUS" in (columns or ()) else None
    return _track(
        path,
        "ArduPilot DataFlash",
        "GPS (instance 0)",
        "GWk * 604800 s + GMS (GPS time)",
        "Alt (above MSL) + EGM96 undulation",
        t,
        lat,
        lon,
        _ellipsoidal(msl, lat, lon),
        unused,
        integrity,
        clock,
    )


def _dataflash_integrity(log) -> dict:
    """The byte ranges of a DataFlash log (a pymavlink DFReader_binary, indexed) outside the whole
    messages its index found: garbage it skipped, message types it had no format for, and at the end
    a message cut short (or the logger's padding: trailing_bytes, not among the ranges)."""
    size = int(log.data_len)
    starts, ends = [], []
    for mtype, offs in enumerate(log.offsets):
        if len(offs) and mtype in log.formats:
            o = np.asarray(offs, dtype=np.int64)
            starts.append(o)
            ends.append(o + int(log.formats[mtype].len))
    first = np.concatenate(starts) if starts else np.zeros(0, np.int64)
    end = np.concatenate(ends) if ends else np.zeros(0, np.int64)
    whole = end <= size
    ranges = _skipped(list(zip(first[whole].tolist(), end[whole].tolist())), size)
    trailing = ranges.pop()[1] if ranges and sum(ranges[-1]) == size else 0
    return {
        "bytes": size,
        "skipped_bytes": sum(n for _, n in ranges),
        "skipped_ranges": ranges,
        "trailing_bytes": trailing,
    }


def _read_tlog(path: Path, leap_seconds: int | None) -> Track:
    mavutil = optional_import("pymavlink.mavutil", _EXTRA, "foxhunt ingest of a MAVLink telemetry log")
    gps: dict[tuple[int, int], list] = {}
    clock: dict[tuple[int, int], list] = {}
    read: list[tuple[int, int]] = []  # (first, end) byte offsets of the records read with a good checksum
    bad_frames: list[tuple[int, int]] = []  # (system, message id) of BAD_DATA that starts with a frame header
    bad = unknown = 0
    last_seq: dict[tuple[int, int], int] = {}
    missing: dict[tuple[int, int], int] = {}
    try:
        with _quiet():
            mlog = mavutil.mavlogfile(str(path), robust_parsing=True)
            try:
                while (m := mlog.recv_msg()) is not None:
                    if m.get_msgId() < 0:  # BAD_DATA, or an UNKNOWN_ message id (no checksum to check it by)
                        if m.get_type() == "BAD_DATA":
                            bad += 1
                            if (head := _frame_header(bytes(m.data))) is not None:
                                bad_frames.append(head)
                        else:
                            unknown += 1
                        continue
                    end = int(mlog.f.tell()) - int(mlog.mav.buf_len())  # bytes read but not parsed yet
                    read.append((end - len(m.get_msgbuf()) - 8, end))  # its 8-byte timestamp and the frame
                    src = (int(m.get_srcSystem()), int(m.get_srcComponent()))
                    seq = int(m.get_seq())
                    if src in last_seq and (lost := (seq - last_seq[src] - 1) % 256):
                        missing[src] = missing.get(src, 0) + lost
                    last_seq[src] = seq
                    if m.get_type() == "GPS_RAW_INT":
                        gps.setdefault(src, []).append(
                            (int(m.time_usec), int(m.fix_type), int(m.lat), int(m.lon), int(m.alt))
                        )
                    elif m.get_type() == "SYSTEM_TIME":
                        clock.setdefault(src, []).append((int(m.time_boot_ms), int(m.time_unix_usec)))
            finally:
                mlog.close()
    except Exception as exc:  # pymavlink raises anything on a damaged file
        raise IngestError(f"{path}: not a readable MAVLink telemetry log: {_why(exc)}") from None
    if not gps:
        raise IngestError(f"{path}: no GPS_RAW_INT message (the GPS fixes) in this telemetry log")
    systems = sorted({s for s, _ in gps})
    if len(systems) > 1:
        raise IngestError(
            f"{path}: GPS_RAW_INT from {len(systems)} vehicles (system ids "
            f"{', '.join(map(str, systems))}): give one log per UAV"
        )
    src = (systems[0], 1) if (systems[0], 1) in gps else min(gps)
    a = np.array(gps[src], dtype=np.int64)
    time_us, fix = a[:, 0], a[:, 1]
    ok = fix >= 3
    unix = time_us[ok] >= MIN_UNIX_US
    if np.any(unix) and not np.all(unix):
        raise IngestError(f"{path}: GPS_RAW_INT.time_usec is Unix time in some fixes and boot time in others")
    check = None  # time_usec as UTC: the log's own times are the ground station's receptions, not checked
    if np.all(unix):
        t_unix_us, how, unused = time_us[ok], "time_usec (UTC)", int(np.sum(~ok))
    else:
        pairs = clock.get(src) or next((v for k, v in sorted(clock.items()) if k[0] == src[0]), None)
        t_unix_us, mapped = _boot_to_unix(path, time_us[ok], pairs)
        how = "time_usec (boot time) -> UTC through SYSTEM_TIME"
        ok[np.flatnonzero(ok)[~mapped]] = False
        t_unix_us, unused = t_unix_us[mapped], int(np.sum(~ok))
        p = np.array([q for q in pairs or [] if q[1] >= MIN_UNIX_US], dtype=np.int64).reshape(-1, 2)
        gps_ns = gpstime.unix_ns_to_gps_ns(p[:, 1] * 1000, leap_seconds)
        check = {
            **_clock_check(gps_ns, p[:, 0] * 1_000_000, "SYSTEM_TIME.time_boot_ms"),
            "untimed_fixes": int(np.sum(~mapped)),  # 3-D fixes before its last step (CLOCK_STEP_US): left out
        }
    lat, lon, msl = a[ok, 2] / 1e7, a[ok, 3] / 1e7, a[ok, 4] / 1e3
    t = gpstime.unix_ns_to_gps_ns(t_unix_us * 1000, leap_seconds)
    skipped = _skipped(read, path.stat().st_size)
    integrity = {
        "bytes": path.stat().st_size,
        "skipped_bytes": sum(n for _, n in skipped),
        "skipped_ranges": skipped,
        "bad_data_messages": bad,
        "unknown_messages": unknown,
        "lost_fixes": sum(1 for head in bad_frames if head == (src[0], mavutil.mavlink.MAVLINK_MSG_ID_GPS_RAW_INT)),
        "missing_messages": missing.get(src, 0),
    }
    return _track(
        path,
        "MAVLink tlog",
        f"GPS_RAW_INT of system {src[0]}",
        f"{how} + {_leap_text(leap_seconds)}",
        "alt (above MSL) + EGM96 undulation",
        t,
        lat,
        lon,
        _ellipsoidal(msl, lat, lon),
        unused,
        integrity,
        check,
    )


def _frame_header(data: bytes) -> tuple[int, int] | None:
    """(system id, message id) of the MAVLink 1 or 2 frame header that `data` starts with, if it does
    (a frame whose checksum failed: its header says what was lost)."""
    if len(data) >= 10 and data[0] == 0xFD:  # MAVLink 2: magic, len, incompat, compat, seq, sys, comp, id (3 bytes)
        return data[5], data[7] | data[8] << 8 | data[9] << 16
    if len(data) >= 6 and data[0] == 0xFE:  # MAVLink 1: magic, len, seq, sys, comp, id
        return data[3], data[5]
    return None


def _skipped(read: Sequence[tuple[int, int]], size: int) -> list[list[int]]:
    """[offset, length] of every byte range of a file of `size` bytes outside the (first, end) ranges read."""
    out, done = [], 0
    for first, end in sorted(read):
        if first > done:
            out.append([done, first - done])
        done = max(done, end)
    if size > done:
        out.append([done, size - done])
    return out


def _boot_to_unix(path: Path, boot_us: np.ndarray, pairs: list | None) -> tuple[np.ndarray, np.ndarray]:
    """Unix times [us] of boot times [us] through SYSTEM_TIME's (time_boot_ms, time_unix_usec)
    pairs, and which boot times could be mapped.

    The offset UTC - boot is fitted by a straight line (the autopilot's clock may drift) over
    the pairs after the last step of the offset by more than CLOCK_STEP_US (the clock set
    from the GPS, e.g.); boot times before that step cannot be mapped.
    """
    if np.any(np.diff(boot_us) < -1_000_000):
        raise IngestError(f"{path}: GPS_RAW_INT's boot time runs backwards (the autopilot rebooted?): split the log")
    p = np.array([q for q in (pairs or []) if q[1] >= MIN_UNIX_US], dtype=np.int64).reshape(-1, 2)
    if len(p) == 0:
        raise IngestError(
            f"{path}: GPS_RAW_INT times are boot times and the log has no SYSTEM_TIME with a UTC "
            "time (time_unix_usec) of that vehicle to relate them to GPS time"
        )
    b, u = p[:, 0] * 1000, p[:, 1]
    if np.any(np.diff(b) < 0):
        raise IngestError(f"{path}: SYSTEM_TIME's boot time runs backwards (the autopilot rebooted?): split the log")
    off = u - b
    steps = np.flatnonzero(np.abs(np.diff(off)) > CLOCK_STEP_US)
    start = int(steps[-1]) + 1 if len(steps) else 0
    b0, seg_b, seg_off = b[start], b[start:], off[start:]
    if len(seg_b) >= 2 and seg_b[-1] > seg_b[0]:
        slope, icpt = np.polyfit((seg_b - b0).astype(float), (seg_off - seg_off[0]).astype(float), 1)
    else:
        slope, icpt = 0.0, 0.0
    rel = (boot_us - b0).astype(float)
    unix = boot_us + seg_off[0] + np.round(icpt + slope * rel).astype(np.int64)
    mapped = boot_us > (b[start - 1] if start > 0 else np.iinfo(np.int64).min)
    return unix, mapped


@dataclass(frozen=True)
class ToaRow:
    line: int  # in the TOA file (the header is line 1)
    tag: Decimal  # gps_time as written, in the file's time base [s]
    uav: int
    toa: Decimal  # s, as written


def read_toa_file(path: str | Path, n_uav: int) -> tuple[list[ToaRow], list[str]]:
    """The rows of the payload's TOA file (UAV ids 1..n_uav), and the columns it ignores."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            lines = list(csv.reader(f))
    except OSError as exc:
        raise IngestError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (csv.Error, UnicodeDecodeError) as exc:
        raise IngestError(f"{path}: not a readable CSV file: {_why(exc)}") from None
    if not lines:
        raise IngestError(f"{path}: line 1: empty file (expected the header {','.join(TOA_COLUMNS)})")
    header = [h.strip() for h in lines[0]]
    missing = [c for c in TOA_COLUMNS if c not in header]
    duplicated = [c for c in TOA_COLUMNS if header.count(c) > 1]
    if missing or duplicated:
        what = f"missing column(s) {', '.join(missing)}" if missing else f"duplicated column(s) {', '.join(duplicated)}"
        raise IngestError(f"{path}: line 1: bad header: {what} (expected {','.join(TOA_COLUMNS)})")
    col = {c: header.index(c) for c in TOA_COLUMNS}
    rows = []
    for i, cells in enumerate(lines[1:], start=2):
        if not cells or all(c.strip() == "" for c in cells):
            continue
        if len(cells) != len(header):
            raise IngestError(f"{path}: line {i}: malformed row: {len(cells)} cells, expected {len(header)}")
        values = {}
        for c in TOA_COLUMNS:
            cell = cells[col[c]]
            if cell.strip() == "":
                raise IngestError(f"{path}: line {i}: missing {c}")
            try:
                values[c] = gpstime.seconds(cell)
            except ValueError as exc:
                raise IngestError(f"{path}: line {i}: {c} is {exc}") from None
        uav = values["uav"]
        if uav != uav.to_integral_value() or not 1 <= uav <= n_uav:
            raise IngestError(
                f"{path}: line {i}: unknown UAV id {echo(cells[col['uav']].strip())} (the {n_uav} "
                f"--uav-log files are UAVs 1..{n_uav})"
            )
        rows.append(ToaRow(i, values["gps_time"], int(uav), values["toa"]))
    if not rows:
        raise IngestError(f"{path}: no TOA rows")
    return rows, [h for h in header if h not in TOA_COLUMNS]


def toa_mode(path: Path, rows: Sequence[ToaRow], mode: str = "auto") -> str:
    """'absolute' (toa on gps_time's time base) or 'relative' (toa - gps_time): as stated, checked
    against every row, or (auto) the one that every row fits."""
    fits = {
        "absolute": lambda r: abs(gpstime.sub(r.toa, r.tag)) <= MAX_TOA_OFFSET,
        "relative": lambda r: abs(r.toa) <= MAX_TOA_OFFSET,
    }
    need = {"absolute": "within 1 s of gps_time", "relative": "at most 1 s in magnitude (relative to gps_time)"}
    if mode == "auto":
        ok = [m for m in fits if all(fits[m](r) for r in rows)]
        if len(ok) == 1:
            return ok[0]
        if len(ok) == 2:
            raise IngestError(
                f"{path}: cannot tell whether toa is absolute or relative to gps_time (both are "
                "within 1 s of zero): give --toa absolute or --toa relative"
            )
        # name the first row off the likelier mode (relative, locate's, on a tie)
        mode = max(fits, key=lambda m: (sum(map(fits[m], rows)), m == "relative"))
    bad = next((r for r in rows if not fits[mode](r)), None)
    if bad is not None:
        raise IngestError(
            f"{path}: line {bad.line}: toa {gpstime.text(bad.toa)} is not {need[mode]} "
            f"(gps_time {gpstime.text(bad.tag)}); toa is either absolute or relative, the same in "
            "every row"
        )
    return mode


def _to_gps(
    path: Path, rows: Sequence[ToaRow], base: str, week: int | None, tracks: Sequence[Track], leap_seconds: int | None
) -> tuple[list[Decimal], list[int]]:
    """Every row's gps_time on GPS time [s], and the GPS weeks used (time base gps-week)."""
    if base not in TIME_BASES:
        raise ValueError(f"unknown time base {base!r}")
    out: list[Decimal] = []
    weeks: set[int] = set()
    if base == "gps-week":
        mid = (min(int(t.t[0]) for t in tracks) + max(int(t.t[-1]) for t in tracks)) // 2 // gpstime.NS
        for r in rows:
            if not 0 <= r.tag < gpstime.WEEK:
                raise IngestError(
                    f"{path}: line {r.line}: gps_time {gpstime.text(r.tag)} is not a time of week "
                    f"(0 <= gps_time < 604800 s): is --time-base right?"
                )
            w = week if week is not None else round((mid - float(r.tag)) / gpstime.WEEK)
            weeks.add(w)
            out.append(gpstime.week_to_gps(w, r.tag))
    elif base == "gps":
        for r in rows:
            if r.tag < 0:
                raise IngestError(f"{path}: line {r.line}: gps_time {gpstime.text(r.tag)} is before the GPS epoch")
            out.append(r.tag)
    else:
        for r in rows:
            if r.tag < gpstime.GPS_EPOCH_UNIX:
                raise IngestError(
                    f"{path}: line {r.line}: gps_time {gpstime.text(r.tag)} is before the GPS epoch "
                    "(1980-01-06) as Unix time: is --time-base right?"
                )
            out.append(gpstime.unix_to_gps(r.tag, leap_seconds))
    return out, sorted(weeks)


@dataclass
class Ingested:
    """locate's log rows (time text, uav, lat, lon, alt, toa) and what was done."""

    rows: list[tuple[str, int, float, float, float, float]]
    emissions: int
    tracks: list[Track]
    toa: str  # 'absolute' | 'relative'
    weeks: list[int]
    ignored_columns: list[str]
    single: list[int] = field(default_factory=list)  # the one line left of each emission heard by one UAV (dropped)
    gaps: list[int] = field(default_factory=list)  # lines dropped with skip_gaps
    gap_single: list[int] = field(default_factory=list)  # those of `single` left alone by dropped gap lines
    gap_emissions: int = 0  # emissions whose every line was dropped with skip_gaps
    toa_rows: int = 0  # the TOA file's rows, all of them
    toa_emissions: int = 0  # the TOA file's emissions, all of them


def ingest(
    toa_path: str | Path,
    logs: Sequence[str | Path],
    time_base: str,
    gps_week: int | None = None,
    max_gap: float = DEFAULT_MAX_GAP,
    toa: str = "auto",
    match_tolerance: float = 0.0,
    skip_gaps: bool = False,
    leap_seconds: int | None = None,
) -> Ingested:
    """Read every UAV's log and the TOA file, match the emissions and interpolate the fixes
    (the module doc); raises IngestError."""
    toa_path = Path(toa_path)
    if len(logs) < 2:
        raise IngestError("foxhunt ingest: give at least two --uav-log files (one per UAV, UAV 1 first)")
    _refuse_same_file(logs)
    rows, ignored = read_toa_file(toa_path, len(logs))
    mode = toa_mode(toa_path, rows, toa)
    tracks = [read_track(p, leap_seconds) for p in logs]
    _refuse_same_track(tracks)
    tags, weeks = _to_gps(toa_path, rows, time_base, gps_week, tracks, leap_seconds)
    relative = [r.toa if mode == "relative" else gpstime.sub(r.toa, r.tag) for r in rows]
    order = sorted(range(len(rows)), key=lambda i: (tags[i], rows[i].uav, rows[i].line))
    tolerance = gpstime.seconds(repr(float(match_tolerance)))
    groups: list[list[int]] = []
    for i in order:
        if groups and gpstime.sub(tags[i], tags[groups[-1][0]]) <= tolerance:
            groups[-1].append(i)
        else:
            groups.append([i])
    max_gap_ns = round(max_gap * gpstime.NS)
    out = Ingested([], 0, tracks, mode, weeks, ignored, toa_rows=len(rows), toa_emissions=len(groups))
    for g in groups:
        seen: dict[int, int] = {}
        for i in g:
            if rows[i].uav in seen:
                raise IngestError(
                    f"{toa_path}: line {rows[i].line}: UAV {rows[i].uav} appears twice in the emission "
                    f"at gps_time {gpstime.text(rows[g[0]].tag)} (also line {seen[rows[i].uav]})"
                )
            seen[rows[i].uav] = rows[i].line
        if len(g) < 2:
            out.single.append(rows[g[0]].line)
            continue
        t0 = tags[g[0]]
        kept = []
        for i in g:
            arrival = gpstime.add(tags[i], relative[i])  # GPS time of the reception
            pos = tracks[rows[i].uav - 1].position(arrival, max_gap_ns)
            if isinstance(pos, str):
                if not skip_gaps:
                    raise IngestError(
                        f"{toa_path}: line {rows[i].line}: UAV {rows[i].uav}'s reception at "
                        f"{gpstime.describe(gpstime.to_ns(arrival))} {pos}"
                    )
                out.gaps.append(rows[i].line)
                continue
            kept.append((gpstime.text(t0), rows[i].uav, *pos, float(gpstime.sub(arrival, t0))))
        if len(kept) >= 2:
            out.rows.extend(sorted(kept, key=lambda row: row[1]))
            out.emissions += 1
        elif kept:  # the others dropped above: one UAV's TOA alone says nothing (dropped, counted)
            line = next(rows[i].line for i in g if rows[i].uav == kept[0][1])
            out.single.append(line)
            out.gap_single.append(line)
        else:
            out.gap_emissions += 1
    if not out.emissions:
        once = len(out.single) - len(out.gap_single)
        why = (
            f" ({once} emissions heard by one UAV only: do the UAVs' gps_time tags differ? see --match-tolerance)"
            if once
            else f" ({len(out.gaps)} rows outside the fixes or in gaps dropped with --skip-gaps)"
            if out.gaps
            else ""
        )
        raise IngestError(f"{toa_path}: no emission heard by two UAVs at fixes of their logs{why}")
    return out


def _refuse_same_file(logs: Sequence[str | Path]) -> None:
    """One log given for two UAVs would put both at the same place: every TDOA then 0 or impossible."""
    paths = [Path(p) for p in logs]
    for j, b in enumerate(paths):
        for i, a in enumerate(paths[:j]):
            try:
                same = os.path.samefile(a, b)
            except OSError:  # a missing file: read_track names it
                same = a.resolve() == b.resolve()
            if same:
                raise IngestError(
                    f"{b}: UAV {j + 1}'s log is the same file as UAV {i + 1}'s ({a}): give each UAV its own --uav-log"
                )


def _refuse_same_track(tracks: Sequence[Track]) -> None:
    """Two logs whose fixes at every common GPS time are identical (a copy of one log, whole or cut)
    are one UAV's flight given twice: two receivers are never at exactly the same place then."""
    for j, b in enumerate(tracks):
        for i, a in enumerate(tracks[:j]):
            _, ia, ib = np.intersect1d(a.t, b.t, assume_unique=True, return_indices=True)
            if len(ia) >= 2 and all(
                np.array_equal(x[ia], y[ib]) for x, y in ((a.lat, b.lat), (a.lon, b.lon), (a.alt, b.alt))
            ):
                raise IngestError(
                    f"{b.path}: UAV {j + 1}'s GPS track is UAV {i + 1}'s ({a.path}): its {len(ia)} "
                    "fixes at the same GPS times are at identical positions (the same flight's log "
                    "given twice?)"
                )


def write_log(path: str | Path, result: Ingested) -> Path:
    """locate's log file (flightlog.COLUMNS), every float as its shortest round-trip text."""
    from foxhunt.outputs.files import atomic_write

    def write(f) -> None:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(LOG_COLUMNS)
        for time, uav, lat, lon, alt, toa in result.rows:
            w.writerow([time, uav, repr(lat), repr(lon), repr(alt), repr(toa)])

    return atomic_write(path, write)


def report(
    result: Ingested,
    toa_path: str | Path,
    time_base: str,
    max_gap: float,
    match_tolerance: float,
    leap_seconds: int | None,
) -> dict:
    """ingest.json: the inputs, how times and heights were read, and the counts."""
    return {
        "toa_file": str(toa_path),
        "time_base": time_base,
        "gps_weeks": result.weeks,
        "toa": result.toa,
        "max_gap": max_gap,
        "match_tolerance": match_tolerance,
        "leap_seconds": leap_seconds,  # as stated (null: the table's)
        "gps_minus_utc": int(gpstime.gps_minus_utc(int(result.tracks[0].t[0]) // gpstime.NS + gpstime.GPS_EPOCH_UNIX))
        if leap_seconds is None
        else leap_seconds,  # s, at UAV 1's first fix
        "uavs": [{"uav": i + 1, **t.summary()} for i, t in enumerate(result.tracks)],
        "emissions": result.emissions,
        "rows": len(result.rows),
        "ignored_columns": result.ignored_columns,
        "single_uav_emissions": len(result.single),
        "single_uav_lines": result.single,
        "gap_rows": len(result.gaps),
        "gap_lines": result.gaps,
        "gap_single_uav_emissions": len(result.gap_single),
        "gap_emissions": result.gap_emissions,
        "toa_rows": result.toa_rows,  # = rows + gap_rows + single_uav_emissions
        "toa_emissions": result.toa_emissions,  # = emissions + single_uav_emissions + gap_emissions
        "warnings": warnings(result, toa_path),
    }


def _lines(numbers: Sequence[int], most: int = 10) -> str:
    """'line 4' or 'lines 4, 9, 12' of the first `most` line numbers, then ', ...'."""
    listed = ", ".join(map(str, numbers[:most])) + (", ..." if len(numbers) > most else "")
    return f"line {listed}" if len(numbers) == 1 else f"lines {listed}"


def _ranges(ranges: Sequence[Sequence[int]], most: int = 3) -> str:
    """'at byte 11357 (3050 bytes), at byte 20000 (12 bytes), ...' of [offset, length] pairs."""
    listed = ", ".join(f"at byte {o} ({n} bytes)" for o, n in ranges[:most])
    return listed + (", ..." if len(ranges) > most else "")


def _log_warnings(track: Track) -> list[str]:
    """What one log's reader skipped or lost (Track.integrity) and a jump of its GPS time against its own clock
    (Track.clock), one line."""
    g = track.integrity
    parts = []
    if g.get("skipped_bytes"):
        ranges = g["skipped_ranges"]
        why = (
            f"{g['bad_data_messages']} BAD_DATA from pymavlink, {g['unknown_messages']} unknown message ids"
            if "bad_data_messages" in g
            else "no message header there; DataFlash has no checksums: the message before each may be damaged too"
        )
        parts.append(
            f"{g['skipped_bytes']} bytes unreadable in {len(ranges)} range{'s' if len(ranges) > 1 else ''} "
            f"({_ranges(ranges)}; {why})"
        )
    if g.get("trailing_bytes", 0) >= DATAFLASH_TAIL:
        parts.append(f"the last {g['trailing_bytes']} bytes are no whole message (the log cut short?)")
    if g.get("corrupt"):
        parts.append("pyulog found it corrupt and skipped to the next whole message (messages, maybe fixes, lost)")
    if g.get("dropouts"):
        parts.append(
            f"the logger dropped data {g['dropouts']} times ({g['dropout_ms']} ms in all; fixes then are not in it)"
        )
    c = track.clock
    if c is not None and c.get("untimed_fixes"):
        parts.append(
            f"{c['untimed_fixes']} 3-D fixes before SYSTEM_TIME's last clock step (UTC - boot time changing by more "
            f"than {CLOCK_STEP_US / 1000:g} ms) left out: no UTC time for them"
        )
    if c is not None and c["jump_count"]:
        first = c["jumps"][0]
        more = f" and {c['jump_count'] - 1} more times" if c["jump_count"] > 1 else ""
        parts.append(
            f"GPS time - boot time ({c['clock']}) jumps by {first['by']:+.3f} s at GPS {first['gps_time']} s{more}: "
            "the GPS/UTC time of the fixes on one side is off by that much (leap seconds the receiver did not know "
            "yet? a clock set late?)"
        )
    if g.get("lost_fixes"):
        parts.append(f"{g['lost_fixes']} GPS_RAW_INT fixes lost in them (frames with a bad checksum)")
    if g.get("missing_messages"):
        parts.append(
            f"{g['missing_messages']} messages of the vehicle missing from its sequence numbers "
            "(lost in the file or on the radio link)"
        )
    return [f"{track.path}: " + "; ".join(parts)] if parts else []


def warnings(result: Ingested, toa_path: str | Path) -> list[str]:
    """One line for each log that lost data or whose clocks disagree, and one for the TOA rows and
    emissions dropped: what the command prints on stderr, and ingest.json's `warnings`."""
    out = [w for t in result.tracks for w in _log_warnings(t)]
    dropped = []
    if result.gaps:
        dropped.append(f"{len(result.gaps)} rows outside the fixes or in gaps ({_lines(result.gaps)})")
    if result.gap_single:
        dropped.append(f"{len(result.gap_single)} emissions left with one UAV by them ({_lines(result.gap_single)})")
    if result.gap_emissions:
        dropped.append(f"{result.gap_emissions} emissions with no UAV left by them")
    once = [n for n in result.single if n not in set(result.gap_single)]
    if once:
        dropped.append(f"{len(once)} emissions heard by one UAV only ({_lines(once)})")
    if dropped:
        out.append(f"{toa_path}: dropped " + ", ".join(dropped))
    return out


@dataclass
class IngestReport:
    """What `foxhunt ingest` made: the log rows and ingest.json's content (without its version)."""

    result: Ingested
    summary: dict


def ingest_report(
    toa_path: str | Path,
    logs: Sequence[str | Path],
    time_base: str,
    gps_week: int | None = None,
    max_gap: float = DEFAULT_MAX_GAP,
    toa: str = "auto",
    match_tolerance: float = 0.0,
    skip_gaps: bool = False,
    leap_seconds: int | None = None,
) -> IngestReport:
    """ingest(...) with its report (the arguments are ingest's); raises IngestError."""
    res = ingest(toa_path, logs, time_base, gps_week, max_gap, toa, match_tolerance, skip_gaps, leap_seconds)
    return IngestReport(res, report(res, toa_path, time_base, max_gap, match_tolerance, leap_seconds))
