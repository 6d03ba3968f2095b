"""GPS time: exact decimal seconds, GPS weeks, and UTC (Unix) time with the leap seconds.

GPS time here is seconds since the GPS epoch, 1980-01-06 00:00:00 UTC, on the GPS time
scale (no leap seconds): about 1.4e9 s in 2024. A double near 1.4e9 s resolves only
2.4e-7 s (72 m of light travel), so times are never parsed into floats: `seconds` reads a
decimal text exactly (decimal.Decimal), and tracks keep whole nanoseconds (int64, which
holds GPS times to the year 2272). Floats appear only for differences of such exact values.

Unix time is POSIX UTC seconds since 1970-01-01 (leap seconds not counted, as `date +%s`):
GPS = Unix - 315 964 800 + (GPS - UTC), where GPS - UTC is the count of leap seconds
inserted since 1980 (18 since 2017-01-01; `LEAP_SECONDS`). No leap second has been
inserted since; should one be, `gps_minus_utc` needs the new row (or callers a stated
override).
"""

from __future__ import annotations

import calendar
import datetime as dt
import decimal
from decimal import Decimal

import numpy as np

GPS_EPOCH_UNIX = 315_964_800  # s: 1980-01-06 00:00:00 UTC as Unix time
WEEK = 604_800  # s in a GPS week
NS = 1_000_000_000

# (UTC date from which, GPS - UTC [s]): the leap seconds of IERS Bulletin C since the GPS epoch.
LEAP_SECONDS = (
    ((1981, 7, 1), 1),
    ((1982, 7, 1), 2),
    ((1983, 7, 1), 3),
    ((1985, 7, 1), 4),
    ((1988, 1, 1), 5),
    ((1990, 1, 1), 6),
    ((1991, 1, 1), 7),
    ((1992, 7, 1), 8),
    ((1993, 7, 1), 9),
    ((1994, 7, 1), 10),
    ((1996, 1, 1), 11),
    ((1997, 7, 1), 12),
    ((1999, 1, 1), 13),
    ((2006, 1, 1), 14),
    ((2009, 1, 1), 15),
    ((2012, 7, 1), 16),
    ((2015, 7, 1), 17),
    ((2017, 1, 1), 18),
)
_LEAP_UNIX = np.array([calendar.timegm((y, m, d, 0, 0, 0)) for (y, m, d), _ in LEAP_SECONDS], dtype=np.int64)
_LEAP_COUNT = np.array([0] + [n for _, n in LEAP_SECONDS], dtype=np.int64)

# Exact arithmetic on decimal seconds: 60 digits hold 1e10 s to 1e-50 s.
_EXACT = decimal.Context(prec=60, traps=[decimal.InvalidOperation, decimal.Inexact, decimal.Overflow])


def seconds(text: str) -> Decimal:
    """The exact value of a decimal number of seconds ('1394805369.000033440035', '1.4e9');
    ValueError for anything else (empty, not a number, NaN, infinite)."""
    t = text.strip()
    try:
        v = Decimal(t)
    except decimal.InvalidOperation:
        raise ValueError(f"not a number: {text.strip()[:40]!r}") from None
    if not v.is_finite():
        raise ValueError(f"not a finite number: {text.strip()[:40]!r}")
    if v.adjusted() > 12 or (v != 0 and v.adjusted() < -30):
        raise ValueError(f"out of range: {text.strip()[:40]!r}")
    return v


def add(a: Decimal, b: Decimal) -> Decimal:
    return _EXACT.add(a, b)


def sub(a: Decimal, b: Decimal) -> Decimal:
    return _EXACT.subtract(a, b)


def to_ns(t: Decimal) -> int:
    """Whole nanoseconds of t seconds, rounded to nearest (ties to even)."""
    return int(_EXACT.multiply(t, NS).to_integral_value(decimal.ROUND_HALF_EVEN))


def scaled_ns(t: Decimal) -> Decimal:
    """t [s] in nanoseconds, exactly (a fraction of a ns kept)."""
    return _EXACT.multiply(t, NS)


def from_ns(ns: int) -> Decimal:
    """t [s] of ns whole nanoseconds, exactly."""
    return _EXACT.divide(Decimal(int(ns)), NS)


def text(t: Decimal) -> str:
    """A plain decimal text of t, without exponent ('1394805369.5', '0.0000334')."""
    return format(t.normalize(_EXACT), "f")


def gps_minus_utc(unix_s) -> np.ndarray:
    """GPS - UTC [s] (int) at Unix times unix_s [s] (array-like): the leap seconds since 1980."""
    return _LEAP_COUNT[np.searchsorted(_LEAP_UNIX, np.asarray(unix_s, dtype=np.int64), side="right")]


def unix_ns_to_gps_ns(unix_ns, leap: int | None = None) -> np.ndarray:
    """GPS time [ns] (int64) of Unix UTC times [ns] (int64 array-like); leap: GPS - UTC [s]
    for every time instead of the table's."""
    u = np.asarray(unix_ns, dtype=np.int64)
    n = gps_minus_utc(u // NS) if leap is None else np.int64(leap)
    return u - np.int64(GPS_EPOCH_UNIX) * NS + n * NS


def unix_to_gps(t: Decimal, leap: int | None = None) -> Decimal:
    """GPS time [s] of Unix UTC time t [s], exactly."""
    n = int(gps_minus_utc(int(t // 1))) if leap is None else leap
    return _EXACT.add(_EXACT.subtract(t, GPS_EPOCH_UNIX), n)


def week_to_gps(week: int, tow: Decimal) -> Decimal:
    """GPS time [s] of GPS week `week` and time of week `tow` [s]."""
    return _EXACT.add(Decimal(week * WEEK), tow)


def utc_text(gps_ns: int) -> str:
    """'2024-03-18 14:49:11.206 UTC' of a GPS time [ns], for messages (ms shown, truncated)."""
    approx = (gps_ns // NS) + GPS_EPOCH_UNIX
    unix_ns = gps_ns + GPS_EPOCH_UNIX * NS - int(gps_minus_utc(approx - int(gps_minus_utc(approx)))) * NS
    stamp = dt.datetime(1970, 1, 1, tzinfo=dt.UTC) + dt.timedelta(microseconds=unix_ns // 1000)
    return stamp.strftime("%Y-%m-%d %H:%M:%S.") + f"{stamp.microsecond // 1000:03d} UTC"


def describe(gps_ns: int) -> str:
    """'GPS 1394805369.206 s (2024-03-18 14:49:11.206 UTC)' for messages."""
    ms = Decimal(int(gps_ns) // 1_000_000).scaleb(-3)
    return f"GPS {ms:f} s ({utc_text(gps_ns)})"
