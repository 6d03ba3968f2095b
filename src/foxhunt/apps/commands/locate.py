"""foxhunt locate: the emitter from a flight log (flight.locating), GeoJSON, KML, JSON and a picture out."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from foxhunt import scenario as scenario_limits
from foxhunt.apps import arguments
from foxhunt.apps.progress import progress as progress_report
from foxhunt.estimators import DEFAULT_ESTIMATOR
from foxhunt.flight import locating
from foxhunt.outputs import files, writers
from foxhunt.sim.summary import fit_text

NAME = "locate"
OUTPUTS = ["locate.geojson", "locate.kml", "locate.json", "locate.png"]

# locate's physical ranges, the scenario file's (foxhunt.scenario): beyond them the EKF's
# products over- or underflow (sigma_toa 1e-300, prior std 1e300) and no flight makes sense.
SIGMA_TOA_RANGE, PRIOR_STD_RANGE, MAX_EMITTER_ALTITUDE = scenario_limits.SIGMA_TOA_RANGE, (1.0, 1e7), 1e5
_sigma_toa = arguments.float_where(lambda v: SIGMA_TOA_RANGE[0] <= v <= SIGMA_TOA_RANGE[1], "in [1e-12, 1e-3] s")
_prior_std = arguments.float_where(lambda v: PRIOR_STD_RANGE[0] <= v <= PRIOR_STD_RANGE[1], "in [1, 1e7] m")
_emitter_altitude = arguments.float_where(lambda v: abs(v) <= MAX_EMITTER_ALTITUDE, "within +-1e5 m")


def add_parser(sub) -> argparse.ArgumentParser:
    ests = arguments.estimators()
    lo = sub.add_parser(
        NAME,
        help="locate the emitter from a flight log (CSV of TOAs and GPS fixes); GeoJSON, KML and a picture out",
        description="Run the estimator (the scenario's, or --estimator, default gsf) over the emissions of LOG.csv (columns time, uav, lat, lon, alt, toa; see "
        "docs/reference/flight-data.md) and print the estimate in latitude/longitude with its 95 % error ellipse. Writes "
        "DIR/locate.geojson (QGIS; heights above the WGS-84 ellipsoid), DIR/locate.kml (Google Earth; heights "
        "above mean sea level, EGM96), DIR/locate.json and the picture DIR/locate.png. The noise, prior, "
        "origin and UAV count come from --scenario; without one, the origin is the first fix, the prior "
        "is centred on the fixes, and --sigma-toa is required. A bad row is an error naming its line "
        "(exit 2, nothing written) unless --skip-bad.",
    )
    lo.add_argument("log", type=Path, metavar="LOG.csv", help="the flight log")
    lo.add_argument(
        "--scenario", metavar="SCENARIO", help="scenario with [origin]: origin, prior, sigma_toa, UAV count"
    )
    lo.add_argument(
        "--sigma-toa", type=_sigma_toa, metavar="S", help="TOA noise std [s], 1e-12..1e-3 (overrides the scenario's)"
    )
    lo.add_argument(
        "--uavs",
        type=arguments.int_at_least(2),
        metavar="N",
        help="UAV ids are 1..N (default: the scenario's UAVs, or 2)",
    )
    lo.add_argument(
        "--prior-std",
        type=_prior_std,
        metavar="M",
        help="prior N(centroid of the fixes, M^2 I) [m], 1..1e7, instead of the scenario's (default without a scenario: 20000)",
    )
    lo.add_argument(
        "--emitter-altitude",
        type=_emitter_altitude,
        metavar="H",
        help="emitter height above the WGS-84 ellipsoid [m], |H| <= 1e5 (default: the scenario's, or 0)",
    )
    lo.add_argument(
        "--estimator",
        choices=ests,
        metavar="ESTIMATOR",
        help=f"estimator, overrides the scenario's (default: the scenario's, or {DEFAULT_ESTIMATOR}); "
        f"{', '.join(ests)}",
    )
    lo.add_argument("--skip-bad", action="store_true", help="skip bad rows (and single-UAV emissions) and count them")
    lo.add_argument(
        "--out", type=Path, default=Path("foxhunt-locate"), metavar="DIR", help="output folder (default: %(default)s)"
    )
    lo.add_argument("--no-progress", action="store_true", help="no progress bar")
    return lo


def run(args) -> int:
    files.check_folder(args.out)  # before reading the log
    settings = locating.LocateSettings(
        args.scenario, args.sigma_toa, args.uavs, args.prior_std, args.emitter_altitude, args.estimator, args.skip_bad
    )
    report = locating.locate_log(
        args.log,
        settings,
        progress=lambda total: progress_report(total, not args.no_progress, "foxhunt locate", "emissions", "emission"),
    )
    out: Path = args.out
    with files.staged_folder(out) as stage:  # all four files or none
        writers.write(stage.dir, report, OUTPUTS)
    _print(report, args.skip_bad, out)
    return 0


def _print(report: locating.LocateReport, skip_bad: bool, out: Path) -> None:
    """The estimate, its ellipse and fit, the batch MAP and the counts, on stdout (a warning on stderr)."""
    est, ell, res, log, origin = (
        report.estimate["estimate"],
        report.estimate["ellipse95"],
        report.located,
        report.log,
        report.origin,
    )
    print(
        f"emitter at {est['lat']:.7f}, {est['lon']:.7f} (x {est['x']:.2f} m east, y {est['y']:.2f} m north of "
        f"{origin.latitude:.7f}, {origin.longitude:.7f})"
    )
    print(
        f"95 % error ellipse: semi-axes {ell['semi_major']:.2f} m and {ell['semi_minor']:.2f} m, major axis "
        f"{ell['orientation_deg']:.1f} deg counter-clockwise from east (bearing {ell['bearing_deg']:.1f} deg)"
    )
    print(f"fit: {fit_text(res.estimate_fit)}")
    b, b_ell, bmap = report.batch_map, report.batch_map["ellipse95"], report.batch
    print(
        f"batch MAP: {b['lat']:.7f}, {b['lon']:.7f} (x {b['x']:.2f} m, y {b['y']:.2f} m), 95 % semi-axes "
        f"{b_ell['semi_major']:.2f} m and {b_ell['semi_minor']:.2f} m, {fit_text(bmap.fit)}, "
        f"{float(np.linalg.norm(bmap.mean - res.mean)):.2f} m from the estimate"
    )
    if report.warning is not None:
        print(f"foxhunt locate: warning: {report.warning}", file=sys.stderr)
    skipped = ""
    if skip_bad:
        skipped = f", {log.skipped} bad rows skipped" + (
            f" (lines {arguments.line_list(log.skipped_lines)})" if log.skipped else ""
        )
    if res.impossible:
        skipped += (
            f", {res.impossible} physically impossible, not used (lines {arguments.line_list(res.impossible_lines)})"
        )
    print(f"{res.emissions} emissions{skipped} -> {out}/locate.geojson, locate.kml, locate.json, locate.png")
