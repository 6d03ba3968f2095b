"""foxhunt ingest: autopilot logs and the payload's TOA file -> locate's flight log (flight.ingest)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from foxhunt.apps import arguments
from foxhunt.flight import ingest
from foxhunt.outputs import files, writers

NAME = "ingest"
OUTPUTS = ["log.csv", "ingest.json"]


def add_parser(sub) -> argparse.ArgumentParser:
    g = sub.add_parser(
        NAME,
        help="autopilot logs (PX4 .ulg, ArduPilot .bin, MAVLink .tlog) + the payload's TOA file -> locate's log",
        description="Write DIR/log.csv, a flight log for `foxhunt locate` (columns time, uav, lat, lon, alt, toa), "
        "with time = the emission's GPS time [s], lat/lon [deg], alt [m above the WGS-84 ellipsoid] and toa [s, "
        "relative to time], and DIR/ingest.json (what was read and how) from one autopilot log per UAV (--uav-log, UAV 1 first: a PX4 ULog, an ArduPilot "
        "DataFlash .bin or a MAVLink .tlog; their 3-D GPS fixes) and the payload's TOA file TOA.csv, with the "
        "columns gps_time (the emission's time tag [s] in --time-base), uav (1..N, the --uav-log's place) and "
        "toa (the time of arrival [s], absolute on the same time base or relative to gps_time). Rows with the "
        "same gps_time are one emission; each UAV's fix is interpolated linearly to its reception instant, and "
        "an instant outside its log's fixes or in a gap longer than --max-gap is an error (or, with --skip-gaps, "
        "dropped). Times are converted "
        "to GPS time (seconds since 1980-01-06) with the log's own GPS or UTC time fields and the leap seconds "
        "(GPS-UTC = 18 s since 2017), exactly (decimal, not floats); heights to the WGS-84 ellipsoid (MSL "
        "heights + the EGM96 geoid). Needs pip install 'foxhunt[logs]'. See the documentation: "
        "docs/reference/flight-data.md and docs/tutorials/ingest.md.",
    )
    g.add_argument("toa_file", type=Path, metavar="TOA.csv", help="the payload's TOA file (gps_time, uav, toa)")
    g.add_argument(
        "--uav-log",
        action="append",
        required=True,
        type=Path,
        metavar="LOG",
        help="one autopilot log per UAV, in order: the first is UAV 1 (.ulg, .bin or .tlog, told by content); "
        "at least two",
    )
    g.add_argument(
        "--time-base",
        required=True,
        choices=ingest.TIME_BASES,
        help="what gps_time (and an absolute toa) counts: gps-week = seconds of the GPS week (the week "
        "from --gps-week or the logs), gps = seconds since the GPS epoch 1980-01-06 (no leap seconds), "
        "unix = POSIX UTC seconds since 1970 (as date +%%s)",
    )
    g.add_argument(
        "--gps-week",
        type=arguments.non_negative_int,
        metavar="W",
        help="with --time-base gps-week: the full GPS week number (default: the week that puts each "
        "time tag inside the logs)",
    )
    g.add_argument(
        "--toa",
        dest="toa_mode",
        choices=ingest.TOA_MODES,
        default="auto",
        help="toa is absolute (within 1 s of gps_time) or relative to gps_time (|toa| <= 1 s); auto tells "
        "them apart by value (default: %(default)s)",
    )
    g.add_argument(
        "--max-gap",
        type=arguments.float_where(lambda v: 0 < v <= 3600, "in (0, 3600] s"),
        default=ingest.DEFAULT_MAX_GAP,
        metavar="S",
        help="refuse a reception instant between two fixes more than S seconds apart (linear "
        "interpolation errs by about a S^2/8 for an acceleration a) (default: %(default)s)",
    )
    g.add_argument(
        "--match-tolerance",
        type=arguments.float_where(lambda v: 0 <= v <= 1, "in [0, 1] s"),
        default=0.0,
        metavar="S",
        help="rows whose gps_time lies within S seconds of a run's first are one emission (default: 0, equal tags)",
    )
    g.add_argument(
        "--skip-gaps",
        action="store_true",
        help="drop (and count) TOA rows outside the logs or in a gap instead of stopping",
    )
    g.add_argument(
        "--leap-seconds",
        type=arguments.int_at_least(0, 100),
        metavar="N",
        help="GPS-UTC [s] for every UTC time (ULog, tlog, --time-base unix) instead of the leap "
        "second table (18 s since 2017-01-01)",
    )
    g.add_argument(
        "--out", type=Path, default=Path("foxhunt-ingest"), metavar="DIR", help="output folder (default: %(default)s)"
    )
    return g


def run(args) -> int:
    files.check_folder(args.out)  # before reading anything
    if args.gps_week is not None and args.time_base != "gps-week":
        raise ingest.IngestError("foxhunt ingest: --gps-week is for --time-base gps-week only")
    report = ingest.ingest_report(
        args.toa_file,
        args.uav_log,
        args.time_base,
        args.gps_week,
        args.max_gap,
        args.toa_mode,
        args.match_tolerance,
        args.skip_gaps,
        args.leap_seconds,
    )
    out: Path = args.out
    with files.staged_folder(out) as stage:  # both files or none
        writers.write(stage.dir, report, OUTPUTS)
    res = report.result
    for i, t in enumerate(res.tracks, start=1):
        s = t.summary()
        print(
            f"UAV {i}: {t.path} ({t.format}, {t.source}): {s['fixes']} fixes from GPS {s['first_fix_gps_time']} "
            f"to {s['last_fix_gps_time']} s, longest gap {s['longest_gap']:g} s; heights: {t.height}"
        )
    weeks = f", GPS week {', '.join(map(str, res.weeks))}" if res.weeks else ""
    print(f"TOA file: time base {args.time_base}{weeks}, toa {res.toa}")
    dropped = ""
    once = [n for n in res.single if n not in set(res.gap_single)]
    if once:
        dropped += f", {len(once)} heard by one UAV only dropped (lines {arguments.line_list(once)})"
    if res.gaps:
        dropped += (
            f", {len(res.gaps)} rows outside the fixes or in gaps dropped (lines {arguments.line_list(res.gaps)})"
        )
    if res.gap_single:
        dropped += f", {len(res.gap_single)} emissions left with one UAV by them dropped"
    if res.gap_emissions:
        dropped += f", {res.gap_emissions} emissions with no UAV left by them dropped"
    print(f"{res.emissions} emissions ({len(res.rows)} rows){dropped} -> {out}/log.csv, ingest.json")
    print(f"next: foxhunt locate {out}/log.csv --uavs {len(res.tracks)} --sigma-toa S (or --scenario S)")
    for line in report.summary["warnings"]:  # what was lost or does not add up, where it cannot be missed
        print(f"foxhunt ingest: warning: {line}", file=sys.stderr)
    return 0
