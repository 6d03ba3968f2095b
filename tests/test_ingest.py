"""`foxhunt ingest`: autopilot logs + the payload's TOA file -> locate's log.

UAV 1 flies on the real PX4 log tests/data/px4_sitl_sample.ulg (written by PX4, not by us);
UAVs 2 and 3 on an ArduPilot DataFlash log and a MAVLink tlog that these tests write with
pymavlink (its DataFlash format table and MAVLink encoders), on straight lines with known
positions, MSL heights (ellipsoidal - EGM96) and times. TOAs come from an emitter at a known
place and the logs' own positions at each reception instant, interpolated here with
np.interp on the logged (quantized) values; ranges are ECEF distances from pyproj.
"""

from __future__ import annotations

import csv
import json
import struct
from decimal import Decimal, localcontext
from pathlib import Path

import numpy as np
import pytest
from pyproj import Transformer

from _flight import invoke
from foxhunt import geoid
from foxhunt.flight import gpstime, ingest

pytest.importorskip("pyulog")
pytest.importorskip("pymavlink")
from pymavlink import DFReader
from pymavlink.dialects.v20 import common as mavlink2
from pyulog import ULog

ULG = Path(__file__).resolve().parent / "data" / "px4_sitl_sample.ulg"  # a copy of shared/data's, with its licence
C = 299_792_458.0
NS = 10**9
GPS_UNIX = 315_964_800
LEAP = 18  # s, GPS - UTC since 2017-01-01 (written here, not taken from foxhunt)
WEEK = 2306  # the GPS week of the sample log (2024-03-18)
T0 = 1_394_808_560 * NS  # GPS ns: the synthetic logs run from here ...
T1 = 1_394_808_610 * NS  # ... to here, around the ULog's 3-D fixes (GPS 1394808577.5 to 599.5)
H_EMITTER = 400.0  # m above the ellipsoid
EMITTER_XY = (4000.0, 3000.0)  # m east, north of UAV 1's first fix at H_EMITTER
SIGMA = 1e-9  # s

TO_ECEF = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)


def ecef(lat, lon, h) -> np.ndarray:
    x, y, z = TO_ECEF.transform(np.asarray(lon, dtype=float), np.asarray(lat, dtype=float), np.asarray(h, dtype=float))
    return np.stack([x, y, z], axis=-1)


# ---------------------------------------------------------------- writing logs with pymavlink

DF_FMT = DFReader.DFFormat(0x80, "FMT", 89, "BBnNZ", "Type,Length,Name,Format,Columns")
DF_GPS = DFReader.DFFormat(
    130, "GPS", 0, "QBBIHBcLLeffffB", "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U"
)


def df_format(f: DFReader.DFFormat) -> bytes:
    return struct.pack("BBB", 0xA3, 0x95, 0x80) + struct.pack(
        DF_FMT.msg_struct,
        f.type,
        struct.calcsize(f.msg_struct) + 3,
        f.name.encode(),
        f.format.encode(),
        ",".join(f.columns).encode(),
    )


def df_message(f: DFReader.DFFormat, *values) -> bytes:
    return struct.pack("BBB", 0xA3, 0x95, f.type) + struct.pack(f.msg_struct, *values)


def write_dataflash(path: Path, t_ns, lat_e7, lon_e7, alt_cm, status=None, extra_instance=True, boot_ns=None) -> Path:
    """ArduPilot's GPS message (GPS week GWk, ms of week GMS, Lat/Lng 1e-7 deg, Alt cm above MSL; the
    boot time TimeUS [us] 5 s at T0, or at the GPS times boot_ns)."""
    data = df_format(DF_FMT) + df_format(DF_GPS)
    for k, t in enumerate(t_ns):
        ms = int(t) // 1_000_000
        st = 3 if status is None else int(status[k])
        boot_us = 5_000_000 + (int(t if boot_ns is None else boot_ns[k]) - T0) // 1000
        data += df_message(
            DF_GPS,
            boot_us,
            0,
            st,
            ms % 604_800_000,
            ms // 604_800_000,
            12,
            70,
            int(lat_e7[k]),
            int(lon_e7[k]),
            int(alt_cm[k]),
            30.0,
            0.0,
            0.0,
            0.0,
            1,
        )
        if extra_instance:  # a second receiver (I = 1), far away: must not be read
            data += df_message(
                DF_GPS,
                boot_us,
                1,
                3,
                ms % 604_800_000,
                ms // 604_800_000,
                12,
                70,
                0,
                0,
                0,
                0.0,
                0.0,
                0.0,
                0.0,
                1,
            )
    path.write_bytes(data)
    return path


def write_tlog(
    path: Path, t_ns, lat_e7, lon_e7, alt_mm, unix_time=False, boot_offset_us=None, clock=None, sysid=1
) -> Path:
    """GPS_RAW_INT (time_usec as boot time with SYSTEM_TIME pairs, or as Unix time) as a tlog."""
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    unix_us = [(int(t) // 1000) + (GPS_UNIX - LEAP) * 1_000_000 for t in t_ns]
    off = boot_offset_us if boot_offset_us is not None else unix_us[0] - 30_000_000  # booted 30 s before
    data = b""

    def put(m, msg):
        nonlocal data
        data += struct.pack(">Q", unix_us[0]) + msg.pack(m)
        m.seq = (m.seq + 1) % 256

    for k, u in enumerate(unix_us):
        boot = u - off
        if k % 5 == 0:  # SYSTEM_TIME at 1 Hz: the vehicle's, and a ground station's with its own clock
            pairs = clock(boot) if clock else (boot // 1000, boot // 1000 * 1000 + off)
            put(mav, mav.system_time_encode(pairs[1], pairs[0]))
            put(gcs, gcs.system_time_encode(pairs[1] + 7_000_000, 0))
        put(
            mav,
            mav.gps_raw_int_encode(
                u if unix_time else boot, 3, int(lat_e7[k]), int(lon_e7[k]), int(alt_mm[k]), 70, 90, 3000, 0, 12
            ),
        )
        put(mav, mav.heartbeat_encode(1, 3, 0, 0, 4, 3))
    path.write_bytes(data)
    return path


# ---------------------------------------------------------------- the flight


class Line:
    """A synthetic UAV on a straight line in latitude, longitude, ellipsoidal height, sampled at 5 Hz."""

    def __init__(self, lat0, lon0, h0, dlat, dlon, dh, t_ns=None):
        self.t = np.arange(T0, T1 + 1, 200_000_000, dtype=np.int64) if t_ns is None else np.asarray(t_ns, np.int64)
        s = (self.t - T0) / NS
        lat, lon, h = lat0 + dlat * s, lon0 + dlon * s, h0 + dh * s
        self.lat_e7, self.lon_e7 = np.round(lat * 1e7).astype(np.int64), np.round(lon * 1e7).astype(np.int64)
        self.lat, self.lon = self.lat_e7 * 1.0e-7, self.lon_e7 * 1.0e-7  # as logged (and as pymavlink scales)
        self.n = geoid.undulation(self.lat, self.lon)
        self.msl_cm = np.round((h - self.n) * 100).astype(np.int64)  # DataFlash: cm above MSL
        self.h = self.msl_cm / 100 + self.n  # the ellipsoidal height the log says, written to cm

    def at(self, t: Decimal) -> tuple[float, float, float]:
        s = float((t * NS - T0) / NS)
        x = (self.t - T0) / NS
        return np.interp(s, x, self.lat), np.interp(s, x, self.lon), np.interp(s, x, self.h)


def ulog_fixes():
    """The sample log's 3-D fixes as PX4 wrote them: GPS ns (time_utc_usec + 18 s), lat, lon, ellipsoidal h."""
    d = ULog(str(ULG), ["vehicle_gps_position"]).data_list[0].data
    ok = d["fix_type"] >= 3
    t = d["time_utc_usec"][ok].astype(np.int64) * 1000 - GPS_UNIX * NS + LEAP * NS
    return t, d["latitude_deg"][ok], d["longitude_deg"][ok], d["altitude_ellipsoid_m"][ok]


class Flight:
    """Three UAVs (ULog, DataFlash, tlog), one emitter, the emissions and their TOAs."""

    def __init__(self, folder: Path):
        self.dir = folder
        self.ut, self.ulat, self.ulon, self.uh = ulog_fixes()
        lat0, lon0 = float(self.ulat[0]), float(self.ulon[0])
        self.uav2 = Line(lat0 + 0.0002, lon0 + 0.0265, 600.0, 2.7e-4, 0.0, 0.5)  # 2 km east, north at 30 m/s
        self.uav3 = Line(lat0 + 0.018, lon0 - 0.003, 650.0, 0.0, 3.98e-4, -0.3)  # 2 km north, east at 30 m/s
        self.bin = write_dataflash(
            folder / "uav2.bin", self.uav2.t, self.uav2.lat_e7, self.uav2.lon_e7, self.uav2.msl_cm
        )
        self.tlog = write_tlog(
            folder / "uav3.tlog", self.uav3.t, self.uav3.lat_e7, self.uav3.lon_e7, self.uav3.msl_cm * 10
        )
        to_enu = Transformer.from_pipeline(
            "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step +proj=cart +ellps=WGS84 "
            f"+step +proj=topocentric +ellps=WGS84 +lat_0={lat0} +lon_0={lon0} +h_0={H_EMITTER}"
        )
        lon_e, lat_e, h_e = to_enu.transform(*EMITTER_XY, 0.0, direction="INVERSE")
        self.emitter = ecef(lat_e, lon_e, h_e)
        rng = np.random.default_rng(20240318)
        # Emission k reaches UAV 1 at its fix 2k + 2 (the measured toa is 1 ns off, noise); UAVs 2 and 3
        # hear it a few us apart. (Not at the first and last fix: the noise may put them outside.)
        self.emissions = []  # (tag [GPS s, Decimal], [(uav, arrival [GPS s, Decimal], noisy toa - tag)])
        with localcontext() as ctx:
            ctx.prec = 60
            self.fix_of = list(range(2, len(self.ut) - 1, 2))
            for i in self.fix_of:
                arrival1 = Decimal(int(self.ut[i])) / NS
                r1 = np.linalg.norm(ecef(self.ulat[i], self.ulon[i], self.uh[i]) - self.emitter)
                t_emit = arrival1 - Decimal(float(r1 / C))
                tag = t_emit.quantize(Decimal("0.000001"))  # the payload's time tag, within 1 us of the emission
                rows = [(1, arrival1)]
                for uav, line in ((2, self.uav2), (3, self.uav3)):
                    arrival = t_emit
                    for _ in range(3):  # the UAV moves ~1 mm while the signal flies: a fixed point
                        arrival = t_emit + Decimal(float(np.linalg.norm(ecef(*line.at(arrival)) - self.emitter) / C))
                    rows.append((uav, arrival))
                self.emissions.append(
                    (
                        tag,
                        [
                            (u, a, (a - tag + Decimal(float(SIGMA * rng.standard_normal()))).quantize(Decimal("1e-18")))
                            for u, a in rows
                        ],
                    )
                )

    def logs(self) -> list[str]:
        return ["--uav-log", str(ULG), "--uav-log", str(self.bin), "--uav-log", str(self.tlog)]

    def toa_file(self, name: str, base: str = "gps-week", absolute: bool = False, rows=None) -> Path:
        lines = ["gps_time,uav,toa,snr"]
        with localcontext() as ctx:
            ctx.prec = 60
            for tag, recs in self.emissions if rows is None else rows:
                t = {"gps-week": tag - WEEK * 604_800, "gps": tag, "unix": tag + GPS_UNIX - LEAP}[base]
                for uav, _, rel in recs:
                    toa = t + rel if absolute else rel
                    lines.append(f"{t},{uav},{toa},12.5")
        path = self.dir / name
        path.write_text("\n".join(lines) + "\n", encoding="utf-8")
        return path


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return Flight(tmp_path_factory.mktemp("ingest"))


def read(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def run_ingest(flight: Flight, toa: Path, out: Path, *extra: str, base: str = "gps-week"):
    return invoke(["ingest", str(toa), *flight.logs(), "--time-base", base, "--out", str(out), *extra])


@pytest.fixture(scope="module")
def ingested(flight):
    out = flight.dir / "out"
    code, stdout, err = run_ingest(flight, flight.toa_file("toa.csv"), out)
    assert code == 0 and err == "", err
    return out, stdout


@pytest.fixture(scope="module")
def located(flight, ingested):
    out, _ = ingested
    code, _stdout, err = invoke(
        [
            "locate",
            str(out / "log.csv"),
            "--uavs",
            "3",
            "--sigma-toa",
            repr(SIGMA),
            "--emitter-altitude",
            repr(H_EMITTER),
            "--prior-std",
            "10000",
            "--out",
            str(flight.dir / "located"),
        ]
    )
    assert code == 0 and err == "", err
    return json.loads((flight.dir / "located" / "locate.json").read_text())


# ---------------------------------------------------------------- the round trip on the real ULog


def test_round_trip_real_ulog_gives_the_emitter_back_within_the_noise(located):
    est = located["estimate"]
    err = np.array([est["x"], est["y"]]) - EMITTER_XY
    cov = np.array(located["covariance"])
    assert err @ np.linalg.solve(cov, err) < 13.8  # chi2(2) 0.999 quantile: the truth inside the ellipse
    assert np.hypot(*err) < 3.0  # m (the 95 % semi-major axis is about 1 m)
    assert located["fit"]["p_value"] > 0.001 and located["emissions"] == len(range(2, 422, 2))


def test_round_trip_from_the_default_20_km_prior_is_not_confidently_wrong(flight, ingested):
    """locate as docs/reference/flight-data.md shows it (no --prior-std: 20 km): the default estimator must keep the
    emitter's component (gsf split along the least-informed axis only, as for one range difference,
    left it 45 m off after the first update with a weight of 1e-4: with prune 1e-4 it ended 21.5 m
    off with a 1.7 m ellipse here)."""
    out, _ = ingested
    code, _, err = invoke(
        [
            "locate",
            str(out / "log.csv"),
            "--uavs",
            "3",
            "--sigma-toa",
            repr(SIGMA),
            "--emitter-altitude",
            repr(H_EMITTER),
            "--out",
            str(flight.dir / "located20"),
        ]
    )
    assert code == 0 and err == "", err
    located = json.loads((flight.dir / "located20" / "locate.json").read_text())
    est = located["estimate"]
    e = np.array([est["x"], est["y"]]) - EMITTER_XY
    assert e @ np.linalg.solve(np.array(located["covariance"]), e) < 13.8 and np.hypot(*e) < 3.0


def test_ulog_fixes_and_gps_time_are_read_as_px4_wrote_them(flight, ingested):
    rows = read(ingested[0] / "log.csv")
    uav1 = [r for r in rows if r["uav"] == "1"]
    assert len(uav1) == len(flight.emissions)
    for i, r, (tag, recs) in zip(flight.fix_of, uav1, flight.emissions):
        # UAV 1 received the emission at its fix i (within the 1 ns of TOA noise: 3e-8 m at 30 m/s)
        assert Decimal(r["time"]) == tag
        assert float(r["lat"]) == pytest.approx(flight.ulat[i], abs=1e-12)
        assert float(r["lon"]) == pytest.approx(flight.ulon[i], abs=1e-12)
        assert float(r["alt"]) == pytest.approx(flight.uh[i], abs=1e-6)
        assert float(r["toa"]) == float(recs[0][2])  # the payload's toa relative to its tag, as written
    # Were the leap seconds (or the UTC field) wrong, the same instants would land on other fixes:
    # the track climbs ~2 m in the log, so the heights would differ.
    assert np.ptp(flight.uh) > 2.0
    report = json.loads((ingested[0] / "ingest.json").read_text())
    u1 = report["uavs"][0]
    assert (u1["source"], u1["height"], u1["fixes"], u1["unused_fixes"]) == (
        "vehicle_gps_position",
        "altitude_ellipsoid_m",
        423,
        160,
    )  # 160 fixes before the 3-D fix
    assert Decimal(u1["first_fix_gps_time"]) == Decimal(int(flight.ut[0])) / NS
    # PX4's software-in-the-loop clock is UTC itself here: GPS time - boot time is 18 s at every fix
    assert u1["clock_check"] == {
        "clock": "vehicle_gps_position.timestamp + timestamp_time_relative",
        "largest_change": 0.0,
        "jumps": [],
        "jump_count": 0,
    }
    assert u1["integrity"] == {"corrupt": False, "dropouts": 0, "dropout_ms": 0}
    assert report["uavs"][1]["clock_check"]["jump_count"] == 0 and report["warnings"] == []
    assert report["gps_weeks"] == [WEEK] and report["toa"] == "relative" and report["ignored_columns"] == ["snr"]


def test_dataflash_and_tlog_positions_are_interpolated_with_geoid_heights(flight, ingested):
    rows = read(ingested[0] / "log.csv")
    for uav, line in ((2, flight.uav2), (3, flight.uav3)):
        mine = [r for r in rows if r["uav"] == str(uav)]
        assert len(mine) == len(flight.emissions)
        for r, (tag, recs) in zip(mine, flight.emissions):
            arrival = next(a for u, a, _ in recs if u == uav)
            lat, lon, h = line.at(arrival)
            assert abs(float(r["lat"]) - lat) < 1e-12 and abs(float(r["lon"]) - lon) < 1e-12
            assert abs(float(r["alt"]) - h) < 1e-6
    # ellipsoidal = MSL + N, N = +48 m here (the logs hold MSL heights 48 m below the ones written out)
    n = geoid.undulation(flight.uav2.lat[0], flight.uav2.lon[0])
    assert 46.0 < n < 50.0
    first = next(r for r in rows if r["uav"] == "2")
    climbed = 0.5 * float(Decimal(first["time"]) - Decimal(T0) / NS)  # m: UAV 2 climbs at 0.5 m/s from 600 m
    assert abs(float(first["alt"]) - (600.0 + climbed)) < 0.01  # ellipsoidal, not the logged MSL height (-48 m)


def test_interpolation_at_a_midpoint_is_the_mean_of_the_two_fixes(flight, tmp_path):
    line = flight.uav2
    # An emission heard by UAV 1 at its fix 10 and by UAV 2 midway between two of its fixes.
    tag = Decimal(int(flight.ut[10])) / NS
    k = int(np.searchsorted(line.t, int(flight.ut[10])))
    mid = Decimal(int(line.t[k]) + int(line.t[k + 1])) / 2 / NS
    toa = tmp_path / "mid.csv"
    toa.write_text(f"gps_time,uav,toa\n{tag},1,0\n{tag},2,{mid - tag}\n", encoding="utf-8")
    code, _, err = run_ingest(flight, toa, tmp_path / "o", base="gps")
    assert code == 0, err
    r1, r = read(tmp_path / "o" / "log.csv")
    assert (float(r1["lat"]), float(r1["lon"]), float(r1["alt"])) == (flight.ulat[10], flight.ulon[10], flight.uh[10])
    assert float(r["lat"]) == pytest.approx((line.lat[k] + line.lat[k + 1]) / 2, abs=1e-13)
    assert float(r["alt"]) == pytest.approx((line.h[k] + line.h[k + 1]) / 2, abs=1e-9)


def test_a_unix_time_base_is_gps_time_minus_the_18_leap_seconds(flight, ingested, tmp_path):
    code, _, err = run_ingest(flight, flight.toa_file("unix.csv", base="unix"), tmp_path / "unix", base="unix")
    assert code == 0, err
    assert (tmp_path / "unix" / "log.csv").read_bytes() == (ingested[0] / "log.csv").read_bytes()
    # Stated otherwise (17 s), every UTC time moves by 1 s: the TOA tags and the ULog's and tlog's fixes
    # together, so the rows fall on other fixes of the DataFlash log (GPS time) and UAV 2 moves 30 m.
    code, _, err = run_ingest(
        flight, flight.toa_file("unix.csv", base="unix"), tmp_path / "u17", "--leap-seconds", "17", base="unix"
    )
    assert code == 0, err
    a, b = read(ingested[0] / "log.csv"), read(tmp_path / "u17" / "log.csv")
    assert Decimal(a[0]["time"]) - Decimal(b[0]["time"]) == 1
    assert abs(float(b[1]["lat"]) - float(a[1]["lat"])) * 111_200 == pytest.approx(30.0, rel=0.01)


def test_tlog_with_unix_time_usec_reads_as_the_dataflash_of_the_same_track(flight, tmp_path):
    line = flight.uav2
    tlog = write_tlog(tmp_path / "unix.tlog", line.t, line.lat_e7, line.lon_e7, line.msl_cm * 10, unix_time=True)
    a, b = ingest.read_track(flight.bin), ingest.read_track(tlog)
    assert np.array_equal(a.t, b.t)  # GPS time from GPS week and ms = from UTC + 18 s
    for x, y in ((a.lat, b.lat), (a.lon, b.lon), (a.alt, b.alt)):
        assert np.allclose(x, y, atol=1e-9, rtol=0)
    assert b.time.startswith("time_usec (UTC)")


def test_tlog_boot_time_maps_through_the_vehicles_system_time_after_a_clock_step(flight, tmp_path):
    line = flight.uav3
    first_boot: list[int | None] = [None]

    def clock(boot_us):  # the first 3 SYSTEM_TIMEs carry a clock 5 s off (before the GPS set it)
        first = first_boot[0] = first_boot[0] if first_boot[0] is not None else boot_us
        off = line_off + (5_000_000 if boot_us < first + 3_000_000 else 0)
        return boot_us // 1000, boot_us // 1000 * 1000 + off

    line_off = (int(line.t[0]) // 1000 + (GPS_UNIX - LEAP) * 1_000_000) - 30_000_000
    tlog = write_tlog(
        tmp_path / "step.tlog", line.t, line.lat_e7, line.lon_e7, line.msl_cm * 10, boot_offset_us=line_off, clock=clock
    )
    good, stepped = ingest.read_track(flight.tlog), ingest.read_track(tlog)
    # The fixes before the step cannot be timed and are left out; the others are timed as without the step.
    assert (
        stepped.unused == 11 and np.array_equal(stepped.t, good.t[11:]) and np.array_equal(stepped.lat, good.lat[11:])
    )
    # ... and said: the step (at the 4th SYSTEM_TIME, with fix 15) and the fixes lost to it
    assert stepped.clock == {
        "clock": "SYSTEM_TIME.time_boot_ms",
        "largest_change": 5.0,
        "jumps": [{"gps_time": gpstime.text(Decimal(int(line.t[15])) / NS), "by": -5.0}],
        "jump_count": 1,
        "untimed_fixes": 11,
    }
    assert good.clock is not None and good.clock["jump_count"] == good.clock["untimed_fixes"] == 0
    (warning,) = ingest.warnings(ingest.Ingested([], 0, [stepped], "relative", [], []), "toa.csv")
    assert warning.startswith(f"{tlog}: 11 3-D fixes before SYSTEM_TIME's last clock step ") and (
        "jumps by -5.000 s at GPS" in warning
    ), warning


def test_absolute_gps_times_give_the_estimate_of_relative_ones_to_1_mm(flight, ingested, located, tmp_path):
    code, _, err = run_ingest(
        flight, flight.toa_file("abs.csv", base="gps", absolute=True), tmp_path / "abs", base="gps"
    )
    assert code == 0, err
    # toa - gps_time is exact, so the log is the same to the bit as from relative TOAs ...
    assert (tmp_path / "abs" / "log.csv").read_bytes() == (ingested[0] / "log.csv").read_bytes()
    # ... where floats would have lost up to 0.12 us (36 m) per TOA near 1.4e9 s:
    lost = [abs((float(tag + rel) - float(tag)) - float(rel)) for tag, recs in flight.emissions for _, _, rel in recs]
    assert max(lost) > 3e-8
    # locate's time column: the same emissions shifted by ~1.4e9 s (relative time tags) locate the same.
    rows = read(ingested[0] / "log.csv")
    t0 = Decimal(rows[0]["time"])
    rel = tmp_path / "relative.csv"
    with open(rel, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows([{**r, "time": str(Decimal(r["time"]) - t0)} for r in rows])
    code, _, err = invoke(
        [
            "locate",
            str(rel),
            "--uavs",
            "3",
            "--sigma-toa",
            repr(SIGMA),
            "--emitter-altitude",
            repr(H_EMITTER),
            "--prior-std",
            "10000",
            "--out",
            str(tmp_path / "loc"),
        ]
    )
    assert code == 0, err
    shifted = json.loads((tmp_path / "loc" / "locate.json").read_text())["estimate"]
    assert np.hypot(shifted["x"] - located["estimate"]["x"], shifted["y"] - located["estimate"]["y"]) < 1e-3


def test_time_of_week_without_gps_week_takes_the_logs_week_and_a_stated_week_is_used(flight, ingested, tmp_path):
    code, _, err = run_ingest(flight, flight.toa_file("toa.csv"), tmp_path / "w", "--gps-week", str(WEEK))
    assert code == 0, err
    assert (tmp_path / "w" / "log.csv").read_bytes() == (ingested[0] / "log.csv").read_bytes()
    code, _, err = run_ingest(flight, flight.toa_file("toa.csv"), tmp_path / "w1", "--gps-week", str(WEEK - 1))
    assert code == 2 and "is outside the 3-D fixes of" in err


def test_matching_by_time_tag_drops_emissions_heard_once_and_tolerates_stated_offsets(flight, tmp_path):
    tag, recs = flight.emissions[5]
    with localcontext() as ctx:
        ctx.prec = 60
        # UAV 2 tagged the emission 40 us later than UAV 1 and 3, with its toa relative to its own tag
        rows = [
            (tag, [recs[0], recs[2]]),
            (tag + Decimal("0.00004"), [(2, recs[1][1], recs[1][2] - Decimal("0.00004"))]),
            flight.emissions[6],
        ]
    toa = flight.toa_file("offset.csv", base="gps", rows=rows)
    code, out, err = run_ingest(flight, toa, tmp_path / "exact", base="gps")
    assert code == 0, err
    assert "1 heard by one UAV only dropped" in out and len(read(tmp_path / "exact" / "log.csv")) == 2 + 3
    code, out, err = run_ingest(flight, toa, tmp_path / "tol", "--match-tolerance", "0.0001", base="gps")
    assert code == 0, err
    got = read(tmp_path / "tol" / "log.csv")
    full = flight.toa_file("full.csv", base="gps", rows=flight.emissions[5:7])
    code, _, err = run_ingest(flight, full, tmp_path / "full", base="gps")
    assert got == read(tmp_path / "full" / "log.csv")


def gap_logs(flight: Flight, folder: Path) -> list[str]:
    line = flight.uav2
    keep = (line.t < T0 + 25 * NS) | (line.t > T0 + 28 * NS)  # no fix from 24.8 s to 28.2 s
    gap = write_dataflash(folder / "gap.bin", line.t[keep], line.lat_e7[keep], line.lon_e7[keep], line.msl_cm[keep])
    return ["--uav-log", str(ULG), "--uav-log", str(gap), "--uav-log", str(flight.tlog)]


def test_a_reception_in_a_gap_longer_than_max_gap_is_refused(flight, tmp_path):
    toa = flight.toa_file("toa.csv")
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    argv = ["ingest", str(toa), *gap_logs(flight, tmp_path), "--time-base", "gps-week", "--out", str(out)]
    code, stdout, err = invoke(argv)
    assert code == 2 and stdout == "" and err.count("\n") == 1 and "Traceback" not in err
    assert "toa.csv: line " in err and "UAV 2's reception at GPS 13948085" in err
    assert "falls in a gap of 3.4 s between two fixes of " in err and "gap.bin" in err and "--max-gap is 1 s" in err
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]  # --out as it was
    code, _, err = invoke(argv + ["--max-gap", "4"])
    assert code == 0, err
    code, stdout, err = invoke(argv + ["--skip-gaps"])
    assert code == 0, err
    report = json.loads((out / "ingest.json").read_text())
    # UAV 2's 33 rows in the 3.4 s gap go (an emission every 0.104 s); their emissions stay, heard by UAVs 1 and 3
    assert report["gap_rows"] == 33 and report["emissions"] == len(flight.emissions)
    assert report["rows"] == 3 * len(flight.emissions) - 33 and len(read(out / "log.csv")) == report["rows"]
    assert f"{report['gap_rows']} rows outside the fixes or in gaps dropped" in stdout


def test_receptions_outside_the_3d_fixes_are_refused(flight, tmp_path):
    tag = Decimal(int(flight.ut[0]) - 2 * NS) / NS  # 2 s before the ULog's first 3-D fix (it had no fix then)
    toa = tmp_path / "early.csv"
    toa.write_text(f"gps_time,uav,toa\n{tag},1,0.00003\n{tag},2,0.00002\n", encoding="utf-8")
    code, _, err = run_ingest(flight, toa, tmp_path / "o", base="gps")
    assert code == 2 and "line 2: UAV 1's reception" in err and "is outside the 3-D fixes of" in err
    assert "px4_sitl_sample.ulg" in err and not (tmp_path / "o").exists()


def garbage(path: Path, data: bytes) -> str:
    path.write_bytes(data)
    return str(path)


@pytest.mark.parametrize(
    "name, make, message",
    [
        (
            "text.ulg",
            lambda p: garbage(p, b"time,uav\n1,2\n"),
            "not a PX4 ULog (.ulg), an ArduPilot DataFlash log (.bin) or a MAVLink telemetry log (.tlog)",
        ),
        ("empty.bin", lambda p: garbage(p, b""), "(empty file)"),
        ("cut.ulg", lambda p: garbage(p, ULG.read_bytes()[:3000]), "no vehicle_gps_position or sensor_gps topic"),
        ("nogps.bin", lambda p: garbage(p, df_format(DF_FMT)), "no GPS message (the GPS fixes) in this DataFlash log"),
        (
            "nofix.bin",
            lambda p: str(write_dataflash(p, [T0], [0], [0], [0], status=[1])),
            "GPS (instance 0) has no 3-D GPS fix",
        ),
        (
            "nogps.tlog",
            lambda p: garbage(
                p,
                struct.pack(">Q", 1)
                + mavlink2.MAVLink(None, 1, 1).heartbeat_encode(1, 3, 0, 0, 4, 3).pack(mavlink2.MAVLink(None, 1, 1)),
            ),
            "no GPS_RAW_INT message",
        ),
        (
            "noclock.tlog",
            lambda p: str(write_tlog(p, [T0, T0 + NS], [1, 1], [1, 1], [0, 0], clock=lambda b: (b // 1000, 0))),
            "GPS_RAW_INT times are boot times and the log has no SYSTEM_TIME with a UTC time",
        ),
        (
            "jump.bin",
            lambda p: str(write_dataflash(p, [T0, T0 + NS // 5], [473977420, 474977420], [85455940] * 2, [50000] * 2)),
            "are 11132 m apart (faster than 1000 m/s): a damaged log?",
        ),
        ("missing.bin", lambda p: str(p), "cannot read"),
    ],
)
def test_bad_logs_are_one_line_errors_naming_the_file(flight, tmp_path, name, make, message):
    bad = make(tmp_path / name)
    out = tmp_path / "out"
    code, stdout, err = invoke(
        [
            "ingest",
            str(flight.toa_file("toa.csv")),
            "--uav-log",
            str(ULG),
            "--uav-log",
            str(flight.bin),
            "--uav-log",
            bad,
            "--time-base",
            "gps-week",
            "--out",
            str(out),
        ]
    )
    assert code == 2 and stdout == "" and err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"foxhunt: error: {bad}: ") and message in err, err
    assert not out.exists()


@pytest.mark.parametrize(
    "text, message",
    [
        ("gps_time,toa\n1,2\n", "line 1: bad header: missing column(s) uav (expected gps_time,uav,toa)"),
        ("", "line 1: empty file"),
        ("gps_time,uav,toa\n139777.5,1,abc\n", "line 2: toa is not a number: 'abc'"),
        ("gps_time,uav,toa\n139777.5,1,nan\n", "line 2: toa is not a finite number: 'nan'"),
        ("gps_time,uav,toa\n139777.5,1\n", "line 2: malformed row: 2 cells, expected 3"),
        ("gps_time,uav,toa\n139777.5,4,0.1\n", "line 2: unknown UAV id '4' (the 3 --uav-log files are UAVs 1..3)"),
        ("gps_time,uav,toa\n139777.5,1.5,0.1\n", "line 2: unknown UAV id '1.5'"),
        (
            "gps_time,uav,toa\n139777.5,1." + "0" * 300 + "1,0.1\n",
            (f"line 2: unknown UAV id '1.{'0' * 78}'... (303 characters) (the 3 --uav-log files"),
        ),
        ("gps_time,uav,toa\n139777.5,1,\n", "line 2: missing toa"),
        (
            "gps_time,uav,toa\n139777.5,1,0.1\n139777.5,1,0.2\n",
            "line 3: UAV 1 appears twice in the emission at gps_time 139777.5 (also line 2)",
        ),
        (
            "gps_time,uav,toa\n139777.5,1,0.1\n139777.5,2,139777.6\n",
            "line 3: toa 139777.6 is not at most 1 s in magnitude (relative to gps_time)",
        ),
        (
            "gps_time,uav,toa\n1710773370.5,1,0.1\n1710773370.5,2,0.2\n",
            "gps_time 1710773370.5 is not a time of week (0 <= gps_time < 604800 s): is --time-base right?",
        ),
        ("gps_time,uav,toa\n0.5,1,0.1\n0.5,2,0.2\n", "cannot tell whether toa is absolute or relative"),
        (
            "gps_time,uav,toa\n139777.5,1,0.1\n",
            "no emission heard by two UAVs at fixes of their logs (1 emissions heard by one UAV only",
        ),
    ],
)
def test_bad_toa_files_are_one_line_errors_naming_the_line(flight, tmp_path, text, message):
    toa = tmp_path / "bad.csv"
    toa.write_text(text, encoding="utf-8")
    code, stdout, err = run_ingest(flight, toa, tmp_path / "out")
    assert code == 2 and stdout == "" and err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"foxhunt: error: {toa}: ") and message in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--uav-log", "a.ulg"], "give at least two --uav-log files"),
        (
            ["--uav-log", "a.ulg", "--uav-log", "b.bin", "--gps-week", "2306", "--time-base", "gps"],
            "--gps-week is for --time-base gps-week only",
        ),
        (
            ["--uav-log", "a.ulg", "--uav-log", "b.bin", "--time-base", "gps", "--max-gap", "0"],
            "argument --max-gap: must be in (0, 3600] s, got 0",
        ),
        (["--uav-log", "a.ulg", "--uav-log", "b.bin"], "the following arguments are required: --time-base"),
    ],
)
def test_bad_options_are_one_line_errors(tmp_path, argv, message):
    toa = tmp_path / "t.csv"
    toa.write_text("gps_time,uav,toa\n1,1,0\n", encoding="utf-8")
    argv = argv if "--time-base" in argv or "required" in message else argv + ["--time-base", "gps"]
    code, _stdout, err = invoke(["ingest", str(toa), *argv, "--out", str(tmp_path / "o")])
    assert code == 2 and err.count("\n") == 1 and message in err, err


def test_a_missing_extra_names_it(flight, tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "pyulog", None)  # import pyulog -> ImportError
    code, _, err = run_ingest(flight, flight.toa_file("toa.csv"), tmp_path / "o")
    assert code == 2 and err == (
        "foxhunt: error: foxhunt ingest of a PX4 ULog needs the Python package 'pyulog': pip install 'foxhunt[logs]'\n"
    )


def test_leap_second_table():
    utc = lambda *d: __import__("calendar").timegm((*d, 0, 0, 0))
    assert gpstime.gps_minus_utc(utc(1980, 1, 6)) == 0
    assert gpstime.gps_minus_utc(utc(2016, 12, 31) + 86399) == 17
    assert gpstime.gps_minus_utc(utc(2017, 1, 1)) == 18 == gpstime.gps_minus_utc(utc(2026, 12, 1))
    assert gpstime.unix_to_gps(Decimal("1710773359.526")) == Decimal("1394808577.526")
    assert gpstime.seconds("1.4e9") == 1_400_000_000 and gpstime.text(Decimal("1.40E+9")) == "1400000000"


def two_uav_toa_file(flight: Flight, name: str) -> Path:
    """The flight's TOAs of UAVs 1 and 2 only."""
    return flight.toa_file(name, rows=[(tag, [r for r in recs if r[0] <= 2]) for tag, recs in flight.emissions])


@pytest.mark.parametrize("how", ["same path", "another path to it", "a copy", "a cut copy"])
def test_one_log_given_for_two_uavs_is_refused(flight, tmp_path, how):
    """The same ULog as UAV 1's and UAV 2's (by its path, another path to the same file, a copy of
    its bytes, or a copy cut short, i.e. the same fixes) would put both UAVs at one place: refused
    with one line naming both, nothing written."""
    toa = two_uav_toa_file(flight, "toa12.csv")
    second = tmp_path / "second.ulg"
    if how == "same path":
        second = ULG
    elif how == "another path to it":
        second = tmp_path / ".." / tmp_path.name / ".." / tmp_path.name / "link.ulg"
        (tmp_path / "link.ulg").symlink_to(ULG)
    elif how == "a copy":
        second.write_bytes(ULG.read_bytes())
    else:  # pyulog reads a ULog cut short up to its last whole message: fewer fixes, the same ones
        data = ULG.read_bytes()
        second.write_bytes(data[: int(0.7 * len(data))])
    out = tmp_path / "out"
    code, stdout, err = invoke(
        [
            "ingest",
            str(toa),
            "--uav-log",
            str(ULG),
            "--uav-log",
            str(second),
            "--time-base",
            "gps-week",
            "--out",
            str(out),
        ]
    )
    assert code == 2 and stdout == "" and err.count("\n") == 1 and "Traceback" not in err, err
    assert "UAV 2's" in err and "UAV 1's" in err and str(second) in err, err
    assert ("same file" if how in ("same path", "another path to it") else "GPS track is UAV 1's") in err, err
    assert not out.exists()


def test_two_different_logs_are_accepted(flight, tmp_path):
    """The check compares positions, not formats or times alone: UAV 1's ULog and UAV 2's DataFlash log pass."""
    code, _, err = invoke(
        [
            "ingest",
            str(two_uav_toa_file(flight, "toa12.csv")),
            "--uav-log",
            str(ULG),
            "--uav-log",
            str(flight.bin),
            "--time-base",
            "gps-week",
            "--out",
            str(tmp_path / "out"),
        ]
    )
    assert code == 0 and err == "", err


# ---------------------------------------------------------------- nothing dropped without saying so


def warnings_of(err: str) -> list[str]:
    """ingest's warning lines on stderr (each 'foxhunt ingest: warning: ...')."""
    lines = err.splitlines()
    assert all(line.startswith("foxhunt ingest: warning: ") for line in lines), err
    return [line.removeprefix("foxhunt ingest: warning: ") for line in lines]


def test_skip_gaps_counts_the_emissions_left_with_one_uav_by_a_truncated_dataflash_log(flight, tmp_path):
    """UAV 2's DataFlash log cut short (mid-message, as a power loss leaves it): with --skip-gaps its
    rows after the last whole fix go, and with only UAVs 1 and 2 in the TOA file each of their
    emissions is left with UAV 1 alone: dropped too, and counted as such (in ingest.json and on stderr)."""
    msg = 3 + struct.calcsize(DF_GPS.msg_struct)  # each fix: an I = 0 and an I = 1 message
    header = len(df_format(DF_FMT) + df_format(DF_GPS))
    whole = 160  # fixes left: the last at T0 + 31.8 s, inside the ULog's fixes (GPS ...577.5 to ...599.5)
    cut = tmp_path / "cut.bin"
    cut.write_bytes(flight.bin.read_bytes()[: header + whole * 2 * msg + msg // 2])
    last = int(flight.uav2.t[whole - 1])
    late = [tag for tag, recs in flight.emissions if next(a for u, a, _ in recs if u == 2) * NS > last]
    assert 50 < len(late) < len(flight.emissions) - 50
    toa = two_uav_toa_file(flight, "toa12.csv")
    out = tmp_path / "out"
    argv = ["ingest", str(toa), "--uav-log", str(ULG), "--uav-log", str(cut), "--time-base", "gps-week"]
    code, stdout, err = invoke([*argv, "--out", str(out), "--skip-gaps"])
    assert code == 0, err
    report = json.loads((out / "ingest.json").read_text())
    n = len(flight.emissions)
    assert report["uavs"][1]["fixes"] == whole
    # the half message at the end: no skipped range, and too short to warn of (a logger pads its last block)
    assert report["uavs"][1]["integrity"] == {
        "bytes": header + whole * 2 * msg + msg // 2,
        "skipped_bytes": 0,
        "skipped_ranges": [],
        "trailing_bytes": msg // 2,
    }
    assert (report["emissions"], report["rows"]) == (n - len(late), 2 * (n - len(late)))
    assert report["gap_rows"] == len(late) and report["single_uav_emissions"] == len(late)
    assert report["gap_single_uav_emissions"] == len(late) and report["gap_emissions"] == 0
    assert len(report["single_uav_lines"]) == len(late) and not set(report["single_uav_lines"]) & set(
        report["gap_lines"]
    )
    # every row and emission of the TOA file is accounted for
    assert report["toa_rows"] == 2 * n == report["rows"] + report["gap_rows"] + report["single_uav_emissions"]
    assert (
        report["toa_emissions"] == n == report["emissions"] + report["single_uav_emissions"] + report["gap_emissions"]
    )
    (line,) = warnings_of(err)
    assert line.startswith(f"{toa}: dropped {len(late)} rows outside the fixes or in gaps") and (
        f"{len(late)} emissions left with one UAV by them" in line
    ), line
    assert report["warnings"] == [line]
    assert f"{n - len(late)} emissions ({2 * (n - len(late))} rows)" in stdout


def tlog_records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, length, message id) of each record of a tlog of unsigned MAVLink 2 frames (8-byte
    timestamp, then magic, len, incompat, compat, seq, sys, comp, 3-byte id, payload, 2-byte checksum)."""
    out, o = [], 0
    while o < len(data):
        assert data[o + 8] == 0xFD
        n = 8 + 12 + data[o + 9]
        out.append((o, n, int.from_bytes(data[o + 15 : o + 18], "little")))
        o += n
    return out


def test_garbage_inside_a_tlog_is_counted_with_the_fix_it_destroyed(flight, tmp_path):
    """3000 random bytes inside a GPS_RAW_INT frame of UAV 3's tlog (written by pymavlink's encoder)
    and 500 between two records: pymavlink reads past both (one BAD_DATA, the rest skipped looking
    for the next timestamp); ingest.json names both byte ranges and the fix lost, stderr says so."""
    data = flight.tlog.read_bytes()
    records = tlog_records(data)
    gps = [r for r in records if r[2] == mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT]
    assert len(gps) == len(flight.uav3.t)
    o, n, _ = gps[150]  # a fix at T0 + 30 s
    between = next(r for r in records if r[0] > o + 1000)[0]  # a record boundary after it
    rng = np.random.default_rng(5)
    junk, junk2 = rng.integers(0, 256, 3000, dtype=np.uint8).tobytes(), rng.integers(0, 256, 500, dtype=np.uint8)
    bad = tmp_path / "garbage.tlog"
    bad.write_bytes(data[: o + 28] + junk + data[o + 28 : between] + junk2.tobytes() + data[between:])
    track = ingest.read_track(bad)
    good = np.ones(len(flight.uav3.t), bool)
    good[150] = False
    assert np.array_equal(track.t, ingest.read_track(flight.tlog).t[good])  # that fix, and only it, is gone
    assert track.integrity == {
        "bytes": len(data) + 3500,
        "skipped_bytes": n + 3000 + 500,
        "skipped_ranges": [[o, n + 3000], [between + 3000, 500]],  # the record with the fix, then the 500 bytes
        "bad_data_messages": 2,
        "unknown_messages": 0,
        "lost_fixes": 1,
        "missing_messages": 1,  # the vehicle's sequence numbers skip the lost frame
    }
    assert ingest.read_track(flight.tlog).integrity["skipped_bytes"] == 0
    out = tmp_path / "out"
    code, _, err = invoke(
        [
            "ingest",
            str(flight.toa_file("toa.csv")),
            "--uav-log",
            str(ULG),
            "--uav-log",
            str(flight.bin),
            "--uav-log",
            str(bad),
            "--time-base",
            "gps-week",
            "--out",
            str(out),
        ]
    )
    assert code == 0, err
    (line,) = warnings_of(err)
    assert line.startswith(f"{bad}: {n + 3500} bytes unreadable in 2 ranges (at byte {o} ({n + 3000} bytes), "), line
    assert "1 GPS_RAW_INT fixes lost in them" in line and "1 messages of the vehicle missing" in line, line
    report = json.loads((out / "ingest.json").read_text())
    assert report["uavs"][2]["integrity"] == track.integrity and report["warnings"] == [line]
    assert report["uavs"][2]["fixes"] == len(flight.uav3.t) - 1


def test_garbage_inside_a_dataflash_log_is_counted(flight, tmp_path):
    """3000 random bytes between two messages of UAV 2's DataFlash log (no checksums: only the lost
    message headers show where) and 2000 at its end: ingest.json names the range and the tail, stderr both."""
    msg = 3 + struct.calcsize(DF_GPS.msg_struct)
    o = len(df_format(DF_FMT) + df_format(DF_GPS)) + 100 * 2 * msg  # before fix 100
    rng = np.random.default_rng(7)
    data = flight.bin.read_bytes()
    bad = tmp_path / "garbage.bin"
    bad.write_bytes(data[:o] + rng.integers(0, 256, 3000, dtype=np.uint8).tobytes() + data[o:] + bytes(2000))
    out = tmp_path / "out"
    argv = ["ingest", str(two_uav_toa_file(flight, "toa12.csv")), "--uav-log", str(ULG), "--uav-log", str(bad)]
    code, _, err = invoke([*argv, "--time-base", "gps-week", "--out", str(out)])
    assert code == 0, err
    report = json.loads((out / "ingest.json").read_text())
    assert report["uavs"][1]["fixes"] == len(flight.uav2.t)  # read past the garbage: every fix
    assert report["uavs"][1]["integrity"] == {
        "bytes": len(data) + 5000,
        "skipped_bytes": 3000,
        "skipped_ranges": [[o, 3000]],
        "trailing_bytes": 2000,
    }
    (line,) = warnings_of(err)
    assert line.startswith(f"{bad}: 3000 bytes unreadable in 1 range (at byte {o} (3000 bytes); ") and (
        "the last 2000 bytes are no whole message" in line
    ), line


def rewritten_ulog(path: Path, change) -> Path:
    """A copy of the real ULog with change(ulog) applied, written by pyulog's own writer."""
    log = ULog(str(ULG))
    change(log)
    log.write_ulog(str(path))
    return path


def run_with_uav1(flight: Flight, log: Path, out: Path, *extra: str):
    return invoke(
        [
            "ingest",
            str(two_uav_toa_file(flight, "toa12.csv")),
            "--uav-log",
            str(log),
            "--uav-log",
            str(flight.bin),
            "--time-base",
            "gps-week",
            "--out",
            str(out),
            *extra,
        ]
    )


def test_a_ulog_whose_utc_jumps_by_one_second_against_its_own_clock_is_a_warning(flight, tmp_path):
    """The real ULog with time_utc_usec 1 s behind until its 300th GPS sample (a receiver that learned
    the leap seconds late): GPS time - boot time jumps by +1 s there. The copy written unchanged by
    the same writer passes without a word (the negative control: the warning is the jump's)."""
    k = 300

    def late_utc(log):
        for d in log.data_list:
            if d.name in ("vehicle_gps_position", "sensor_gps"):
                utc = d.data["time_utc_usec"]
                utc[: k if d.name == "vehicle_gps_position" else 10] -= 1_000_000

    same = rewritten_ulog(tmp_path / "same.ulg", lambda log: None)
    code, _, err = run_with_uav1(flight, same, tmp_path / "same")
    assert code == 0 and err == "", err
    jumped = rewritten_ulog(tmp_path / "jump.ulg", late_utc)
    out = tmp_path / "out"
    code, _, err = run_with_uav1(flight, jumped, out, "--max-gap", "2")  # the 1.052 s between fix k - 1 and k
    assert code == 0, err
    d = ULog(str(ULG), ["vehicle_gps_position"]).data_list[0].data
    at = Decimal(int(d["time_utc_usec"][k])) / 10**6 - GPS_UNIX + LEAP  # GPS time of fix k (unchanged)
    (line,) = warnings_of(err)
    assert line.startswith(
        f"{jumped}: GPS time - boot time (vehicle_gps_position.timestamp + timestamp_time_relative) jumps by +1.000 s at GPS {at} s: "
    ), line
    check = json.loads((out / "ingest.json").read_text())["uavs"][0]["clock_check"]
    assert check["jumps"] == [{"gps_time": str(at), "by": 1.0}] and check["jump_count"] == 1
    assert check["largest_change"] == 1.0


def test_a_damaged_ulog_and_the_loggers_dropouts_are_warnings(flight, tmp_path):
    """3000 random bytes inside the real ULog's data (pyulog finds the next message and goes on), and a
    copy with two logger dropouts (written by pyulog): each counted in ingest.json and a warning."""
    data = ULG.read_bytes()
    o = int(0.6 * len(data))
    bad = tmp_path / "bad.ulg"
    bad.write_bytes(data[:o] + np.random.default_rng(3).integers(0, 256, 3000, dtype=np.uint8).tobytes() + data[o:])
    code, _, err = run_with_uav1(flight, bad, tmp_path / "bad")
    assert code == 0, err
    assert json.loads((tmp_path / "bad" / "ingest.json").read_text())["uavs"][0]["integrity"]["corrupt"] is True
    (line,) = warnings_of(err)
    assert line.startswith(f"{bad}: pyulog found it corrupt"), line

    def drop(log):
        gps = next(d for d in log.data_list if d.name == "vehicle_gps_position")
        t0 = int(gps.data["timestamp"][300])  # during the 3-D fixes
        log.dropouts.extend(ULog.MessageDropout(struct.pack("<H", ms), None, t0 + ms) for ms in (350, 120))

    dropped = rewritten_ulog(tmp_path / "dropped.ulg", drop)
    code, _, err = run_with_uav1(flight, dropped, tmp_path / "dropped")
    assert code == 0, err
    integrity = json.loads((tmp_path / "dropped" / "ingest.json").read_text())["uavs"][0]["integrity"]
    assert integrity == {"corrupt": False, "dropouts": 2, "dropout_ms": 470}
    assert warnings_of(err) == [f"{dropped}: the logger dropped data 2 times (470 ms in all; fixes then are not in it)"]


def test_a_dataflash_gps_time_that_jumps_against_its_boot_time_is_a_warning(flight, tmp_path):
    """UAV 2's GPS week time 1 s ahead from fix 101 on (TimeUS, the boot time, as flown; fix 100 removed
    so the times stay in order): GPS - boot time jumps by +1 s there; the log as written has no jump."""
    line = flight.uav2
    keep = np.arange(len(line.t)) != 100
    t = line.t + np.where(np.arange(len(line.t)) > 100, NS, 0)
    log = write_dataflash(
        tmp_path / "jump.bin", t[keep], line.lat_e7[keep], line.lon_e7[keep], line.msl_cm[keep], boot_ns=line.t[keep]
    )
    track = ingest.read_track(log)
    assert track.clock == {
        "clock": "GPS.TimeUS",
        "largest_change": 1.0,
        "jumps": [{"gps_time": gpstime.text(Decimal(int(t[101])) / NS), "by": 1.0}],
        "jump_count": 1,
    }
    assert ingest.read_track(flight.bin).clock == {
        "clock": "GPS.TimeUS",
        "largest_change": 0.0,
        "jumps": [],
        "jump_count": 0,
    }


def test_skip_gaps_that_leaves_no_emission_says_why(flight, tmp_path):
    """UAV 2's log cut before UAV 1's first 3-D fix: with --skip-gaps every UAV 2 row goes and no
    emission is left; the one-line error says that --skip-gaps dropped them, not that the tags differ."""
    msg = 3 + struct.calcsize(DF_GPS.msg_struct)
    cut = tmp_path / "early.bin"
    cut.write_bytes(flight.bin.read_bytes()[: len(df_format(DF_FMT) + df_format(DF_GPS)) + 20 * 2 * msg])
    toa = two_uav_toa_file(flight, "toa12.csv")
    argv = ["ingest", str(toa), "--uav-log", str(ULG), "--uav-log", str(cut), "--time-base", "gps-week"]
    code, stdout, err = invoke([*argv, "--out", str(tmp_path / "out"), "--skip-gaps"])
    assert code == 2 and stdout == "" and err.count("\n") == 1, err
    assert err == (
        f"foxhunt: error: {toa}: no emission heard by two UAVs at fixes of their logs ({len(flight.emissions)} rows "
        "outside the fixes or in gaps dropped with --skip-gaps)\n"
    )
