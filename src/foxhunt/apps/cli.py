"""Command line: foxhunt demo | run | montecarlo (SPEC section 6) | sweep (studies) | locate | plan | ingest
| fly (flight data).

Exit codes: 0 success, 2 bad usage or input (one line on stderr naming the
problem, no traceback), 130 interrupted.
"""

from __future__ import annotations

import argparse
import errno
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from foxhunt import __version__, geodesy
from foxhunt import scenario as scenario_limits
from foxhunt.apps import sweep as sweeps
from foxhunt.apps.progress import progress as progress_report
from foxhunt.estimators import DEFAULT_ESTIMATOR, ESTIMATORS
from foxhunt.flight import flightlog, fly, ingest, plan_engine
from foxhunt.flight.flightlog import LogError
from foxhunt.models.tdoa import SPEED_OF_LIGHT
from foxhunt.outputs import export, files, waypoint_missions
from foxhunt.planning.criteria import CRITERIA
from foxhunt.planning.planners import PLANNERS
from foxhunt.scenario import BUILTIN, Scenario, ScenarioError, load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import (
    MAX_CHUNK,
    MAX_RUN_INDEX,
    MAX_RUNS,
    RMSE_THRESHOLD,
    Problem,
    configurations,
    default_chunk_size,
    fastloop,
    label,
    metrics,
    montecarlo,
    run_summary,
    simulate,
    study_row,
)
from foxhunt.sim.summary import add_efficiency, fit_text

DEMO_CONFIGS = [("gradient", "D"), ("gradient", "A"), ("gradient", "E"), ("straight", "D"), ("toward", "D"), ("orbit", "D")]
# After the paper's row: the whole-mission planner and the limit, on the first runs only (they
# cost milliseconds per run-step where the one-step planners cost microseconds).
DEMO_MISSION_CONFIGS = [("mission", "D"), ("clairvoyant", "D")]
DEMO_MISSION_RUNS = 10
SAVE_RUNS_DEFAULT = "runs.parquet"  # --save-runs without FILE: in the output folder


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage dump) and exit code 2."""

    def error(self, message: str):  # argparse API
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _int_at_least(lo: int, hi: int | None = None):
    """argparse type: a whole number >= lo (and <= hi)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be at least {lo}, got {v}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"must be at most {hi}, got {v}")
        return v

    return parse


_positive_int, _non_negative_int = _int_at_least(1), _int_at_least(0)
_run_count, _run_index = _int_at_least(1, MAX_RUNS), _int_at_least(0, MAX_RUN_INDEX)  # int64 run indices


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="foxhunt",
        description="Find a radio emitter with UAVs: TDOA extended Kalman filter and D/A/E-optimal path planning.",
        epilog=f"SCENARIO is a TOML file (every key: the README's section 'The scenario file') "
               f"or a built-in name: {', '.join(BUILTIN)}.",
    )
    p.add_argument("--version", action="version", version=f"foxhunt {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND")
    planners, crits, ests = sorted(PLANNERS), sorted(CRITERIA), list(ESTIMATORS)

    d = sub.add_parser(
        "demo",
        help="the default scenario with every criterion and the baselines; prints a table, writes plots",
        description="Run the built-in default scenario with the gradient planner for the D, A and E criteria "
        "and the straight, toward and orbit baselines, with the default estimator (gsf), and the paper's "
        "configuration (gradient, D, the EKF: row gradient-D-ekf), on common random numbers; print a comparison "
        "table and write metrics, summary and plots into DIR.",
    )
    d.add_argument("--out", type=Path, default=Path("foxhunt-demo"), metavar="DIR", help="output folder (default: %(default)s)")
    d.add_argument("--runs", type=_run_count, default=200, metavar="M", help="Monte Carlo runs (default: %(default)s)")
    d.add_argument("--mission-runs", type=_int_at_least(0, MAX_RUNS), default=DEMO_MISSION_RUNS, metavar="R",
                   help="runs (the first R of the M) of the whole-mission rows mission-D and clairvoyant-D, "
                        "printed after the paper's; 0 leaves them out (default: %(default)s)")
    d.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_backend_argument(d)

    r = sub.add_parser(
        "run",
        help="one closed-loop run: trajectory.csv, summary.json, plots",
        description="One closed-loop run of SCENARIO. Writes DIR/trajectory.csv (one row per step; columns "
        "in the README), DIR/summary.json and the plots trajectory.png and error.png.",
    )
    r.add_argument("scenario", metavar="SCENARIO", help="TOML file or built-in scenario name")
    r.add_argument("--out", type=Path, default=Path("foxhunt-run"), metavar="DIR", help="output folder (default: %(default)s)")
    r.add_argument("--planner", choices=planners, metavar="PLANNER", help=f"planner, overrides [planner] method ({', '.join(planners)})")
    r.add_argument("--criterion", choices=crits, metavar="CRITERION", help=f"criterion, overrides [planner] criterion ({', '.join(crits)})")
    r.add_argument("--seed", type=_non_negative_int, metavar="S", help="overrides the scenario seed")
    r.add_argument("--estimator", choices=ests, metavar="ESTIMATOR", help=f"estimator, overrides [estimator] method ({', '.join(ests)})")
    r.add_argument("--run-index", type=_run_index, default=0, metavar="m",
                   help="which run's random stream to use, at most 2^63 - 1; equals run m of `montecarlo` "
                   "(default: 0)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--qgc-plan", action="store_true",
                   help="also write DIR/uavI.plan, each UAV's track as a QGroundControl mission a fixed-wing can fly "
                   "(thinned waypoints, acceptance radius, geofence, optional takeoff and return: the scenario's "
                   "[mission] keys; needs [origin])")
    r.add_argument("--kml", action="store_true",
                   help="also write DIR/trajectory.kml (Google Earth: the tracks above mean sea level, the final "
                   "estimate and its 95 %% ellipse; needs [origin])")

    m = sub.add_parser(
        "montecarlo",
        help="many runs of several planners/criteria on common random numbers",
        description="Monte Carlo runs 0..M-1 of SCENARIO for every planner x criterion (planners that ignore "
        "the criterion run once), all on the same random numbers. Writes DIR/<config>/metrics.csv, "
        "DIR/summary.json and the plots rmse_vs_bound.png and trajectories.png; prints a table.",
    )
    m.add_argument("scenario", metavar="SCENARIO", help="TOML file or built-in scenario name")
    m.add_argument("--runs", type=_run_count, required=True, metavar="M", help="number of runs (at most 2^63 - 1)")
    m.add_argument("--out", type=Path, default=Path("foxhunt-montecarlo"), metavar="DIR", help="output folder (default: %(default)s)")
    m.add_argument("--planner", nargs="+", choices=planners, metavar="PLANNER", help=f"planners (default: the scenario's); {', '.join(planners)}")
    m.add_argument("--criterion", nargs="+", choices=crits, metavar="CRITERION", help=f"criteria (default: the scenario's); {', '.join(crits)}")
    m.add_argument("--seed", type=_non_negative_int, metavar="S", help="overrides the scenario seed")
    m.add_argument("--estimator", choices=ests, metavar="ESTIMATOR", help=f"estimator, overrides [estimator] method ({', '.join(ests)})")
    m.add_argument("--chunk-size", type=_positive_int, metavar="C",
                   help="runs simulated at once (default: chosen for memory, at most "
                   f"{MAX_CHUNK}); the results have the same bits for every C")
    m.add_argument("--save-runs", nargs="?", type=Path, const=True, metavar="FILE",
                   help="write every run's trajectory (trajectory.csv's columns plus config, planner, "
                   f"criterion_name, run) to one Parquet file (default: DIR/{SAVE_RUNS_DEFAULT}; inside DIR any "
                   "name but the study's own files); "
                   "needs pip install 'foxhunt[save]'")
    m.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_backend_argument(m)
    _add_sweep_parser(sub)
    _add_flight_commands(sub, planners, crits)
    _add_ingest_parser(sub)
    _add_fly_parser(sub, planners, crits)
    return p


def _add_backend_argument(p) -> None:
    p.add_argument("--backend", choices=["numpy", "numba"], default="numpy",
                   help="numba: the compiled closed loop on all cores for the gradient planner with two UAVs and --estimator ekf "
                   "(needs pip install 'foxhunt[fast]'; compiled on first use, ~5-10 s, and cached on disk; other "
                   "configurations, and --save-runs, run on numpy; "
                   "the metrics agree with numpy's to ~1e-12, not bit for bit) (default: %(default)s)")


def _backend_missing(backend: str) -> bool:
    if backend == "numba" and not fastloop.available():
        print("foxhunt: error: --backend numba needs numba: pip install 'foxhunt[fast]'", file=sys.stderr)
        return True
    return False


def _add_sweep_parser(sub) -> None:
    w = sub.add_parser(
        "sweep",
        help="a grid of Monte Carlo studies over scenario keys, on a Dask cluster (resumable)",
        description="Run every cell of SWEEP.toml's grid (scenario keys x planner x criterion), each a Monte "
        "Carlo of the file's runs, as Dask tasks over chunks of runs: on a new local cluster, or on the "
        "cluster whose scheduler is at --scheduler. Writes DIR/sweep.csv (one row per cell), a figure "
        "final_vs_KEY.png per varied key and DIR/cells/KEY/{metrics.csv,cell.json}; cells already in DIR "
        "are not recomputed. The sweep file format is in the README. Needs pip install 'foxhunt[cluster]'.",
    )
    w.add_argument("sweep", metavar="SWEEP.toml", help="the sweep file")
    w.add_argument("--out", type=Path, default=Path("foxhunt-sweep"), metavar="DIR",
                   help="output folder, and where finished cells are found again (default: %(default)s)")
    w.add_argument("--scheduler", metavar="ADDRESS",
                   help="address of a running Dask scheduler, e.g. tcp://10.0.0.5:8786 (default: start a local cluster)")
    w.add_argument("--workers", type=_positive_int, metavar="N",
                   help="worker processes of the local cluster, at most one per core (default: one per core; not with "
                   "--scheduler); they exit with this process, however it ends")
    w.add_argument("--chunk-size", type=_positive_int, default=sweeps.DEFAULT_CHUNK, metavar="C",
                   help="runs per Dask task (default: %(default)s); the results have the same bits for every C")
    w.add_argument("--no-progress", action="store_true", help="no progress bar")


def cmd_sweep(args) -> int:
    if args.scheduler is not None and args.workers is not None:
        print("foxhunt sweep: error: --workers is for the local cluster; not with --scheduler (see --help)",
              file=sys.stderr)
        return 2
    study = sweeps.load_sweep(args.sweep)  # every error before any output or cluster
    files.check_folder(args.out)
    cores = sweeps.usable_cores()
    if args.workers is not None and args.workers > cores:  # each worker is a process of ~125 MB
        print(f"foxhunt sweep: warning: --workers {args.workers} is more than the {cores} cores; using {cores}",
              file=sys.stderr)
        args.workers = cores
    with files.locked_folder(args.out):  # before the cluster: a second sweep into DIR is refused at once
        if sweeps.unfinished(study, args.out):
            with sweeps.dask_client(args.scheduler, args.workers) as client:
                done = sweeps.run_sweep(study, args.out, client, args.chunk_size, not args.no_progress)
        else:  # every cell is done: no cluster needed to redraw the table and figures
            done = sweeps.run_sweep(study, args.out, None, args.chunk_size, not args.no_progress)
    print(f"{len(study.cells)} cells ({done.computed} computed, {done.reused} already done) x {study.runs} runs "
          f"in {done.seconds:.1f} s -> {args.out}/sweep.csv")
    return 0


def _float_where(ok, requirement: str):
    """argparse type: a number for which ok(v) holds, else 'must be <requirement>'."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"must be {requirement}, got {text}")
        return v

    return parse


# locate's physical ranges, the scenario file's (foxhunt.scenario): beyond them the EKF's
# products over- or underflow (sigma_toa 1e-300, prior std 1e300) and no flight makes sense.
SIGMA_TOA_RANGE, PRIOR_STD_RANGE, MAX_EMITTER_ALTITUDE = scenario_limits.SIGMA_TOA_RANGE, (1.0, 1e7), 1e5
_sigma_toa = _float_where(lambda v: SIGMA_TOA_RANGE[0] <= v <= SIGMA_TOA_RANGE[1], "in [1e-12, 1e-3] s")
_prior_std = _float_where(lambda v: PRIOR_STD_RANGE[0] <= v <= PRIOR_STD_RANGE[1], "in [1, 1e7] m")
_emitter_altitude = _float_where(lambda v: abs(v) <= MAX_EMITTER_ALTITUDE, "within +-1e5 m")


def _add_flight_commands(sub, planners: list[str], crits: list[str]) -> None:
    """locate (a recorded flight log) and plan (the real-time JSON-lines step)."""
    lo = sub.add_parser(
        "locate",
        help="locate the emitter from a flight log (CSV of TOAs and GPS fixes); GeoJSON, KML and a picture out",
        description="Run the estimator (the scenario's, or --estimator, default gsf) over the emissions of LOG.csv (columns time, uav, lat, lon, alt, toa; see "
        "the README) and print the estimate in latitude/longitude with its 95 % error ellipse. Writes "
        "DIR/locate.geojson (QGIS; heights above the WGS-84 ellipsoid), DIR/locate.kml (Google Earth; heights "
        "above mean sea level, EGM96), DIR/locate.json and the picture DIR/locate.png. The noise, prior, "
        "origin and UAV count come from --scenario; without one, the origin is the first fix, the prior "
        "is centred on the fixes, and --sigma-toa is required. A bad row is an error naming its line "
        "(exit 2, nothing written) unless --skip-bad.",
    )
    lo.add_argument("log", type=Path, metavar="LOG.csv", help="the flight log")
    lo.add_argument("--scenario", metavar="SCENARIO", help="scenario with [origin]: origin, prior, sigma_toa, UAV count")
    lo.add_argument("--sigma-toa", type=_sigma_toa, metavar="S", help="TOA noise std [s], 1e-12..1e-3 (overrides the scenario's)")
    lo.add_argument("--uavs", type=_int_at_least(2), metavar="N", help="UAV ids are 1..N (default: the scenario's UAVs, or 2)")
    lo.add_argument("--prior-std", type=_prior_std, metavar="M",
                    help="prior N(centroid of the fixes, M^2 I) [m], 1..1e7, instead of the scenario's (default without a scenario: 20000)")
    lo.add_argument("--emitter-altitude", type=_emitter_altitude, metavar="H",
                    help="emitter height above the WGS-84 ellipsoid [m], |H| <= 1e5 (default: the scenario's, or 0)")
    lo.add_argument("--estimator", choices=list(ESTIMATORS), metavar="ESTIMATOR",
                    help=f"estimator, overrides the scenario's (default: the scenario's, or {DEFAULT_ESTIMATOR}); "
                    f"{', '.join(ESTIMATORS)}")
    lo.add_argument("--skip-bad", action="store_true", help="skip bad rows (and single-UAV emissions) and count them")
    lo.add_argument("--out", type=Path, default=Path("foxhunt-locate"), metavar="DIR", help="output folder (default: %(default)s)")
    lo.add_argument("--no-progress", action="store_true", help="no progress bar")

    pl = sub.add_parser(
        "plan",
        help="real-time step: JSON lines in (UAV states, TOAs), JSON lines out (estimate, next waypoints)",
        description="Read one JSON message per line on stdin (the UAVs' states and new TOAs) and answer each "
        "with one JSON line on stdout: the updated estimate, its covariance and every UAV's next waypoint "
        "(local, and latitude/longitude when SCENARIO has an [origin]). The filter state is kept between "
        "lines; a bad line is answered with {\"error\": ...} naming the field, and reading goes on. "
        "Schema in the README.",
    )
    pl.add_argument("scenario", nargs="?", default="default", metavar="SCENARIO",
                    help="TOML file or built-in name: fleet, constraints, prior, noise (default: %(default)s)")
    pl.add_argument("--planner", choices=planners, metavar="PLANNER", help=f"overrides [planner] method ({', '.join(planners)})")
    pl.add_argument("--criterion", choices=crits, metavar="CRITERION", help=f"overrides [planner] criterion ({', '.join(crits)})")
    pl.add_argument("--estimator", choices=list(ESTIMATORS), metavar="ESTIMATOR",
                    help=f"overrides [estimator] method ({', '.join(ESTIMATORS)})")


def _add_ingest_parser(sub) -> None:
    g = sub.add_parser(
        "ingest",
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
        "heights + the EGM96 geoid). Needs pip install 'foxhunt[logs]'. See the README's section 'Autopilot "
        "logs: foxhunt ingest'.",
    )
    g.add_argument("toa_file", type=Path, metavar="TOA.csv", help="the payload's TOA file (gps_time, uav, toa)")
    g.add_argument("--uav-log", action="append", required=True, type=Path, metavar="LOG",
                   help="one autopilot log per UAV, in order: the first is UAV 1 (.ulg, .bin or .tlog, told by content); "
                   "at least two")
    g.add_argument("--time-base", required=True, choices=ingest.TIME_BASES,
                   help="what gps_time (and an absolute toa) counts: gps-week = seconds of the GPS week (the week "
                   "from --gps-week or the logs), gps = seconds since the GPS epoch 1980-01-06 (no leap seconds), "
                   "unix = POSIX UTC seconds since 1970 (as date +%%s)")
    g.add_argument("--gps-week", type=_non_negative_int, metavar="W",
                   help="with --time-base gps-week: the full GPS week number (default: the week that puts each "
                   "time tag inside the logs)")
    g.add_argument("--toa", dest="toa_mode", choices=ingest.TOA_MODES, default="auto",
                   help="toa is absolute (within 1 s of gps_time) or relative to gps_time (|toa| <= 1 s); auto tells "
                   "them apart by value (default: %(default)s)")
    g.add_argument("--max-gap", type=_float_where(lambda v: 0 < v <= 3600, "in (0, 3600] s"),
                   default=ingest.DEFAULT_MAX_GAP, metavar="S",
                   help="refuse a reception instant between two fixes more than S seconds apart (linear "
                   "interpolation errs by about a S^2/8 for an acceleration a) (default: %(default)s)")
    g.add_argument("--match-tolerance", type=_float_where(lambda v: 0 <= v <= 1, "in [0, 1] s"), default=0.0,
                   metavar="S",
                   help="rows whose gps_time lies within S seconds of a run's first are one emission (default: 0, "
                   "equal tags)")
    g.add_argument("--skip-gaps", action="store_true",
                   help="drop (and count) TOA rows outside the logs or in a gap instead of stopping")
    g.add_argument("--leap-seconds", type=_int_at_least(0, 100), metavar="N",
                   help="GPS-UTC [s] for every UTC time (ULog, tlog, --time-base unix) instead of the leap "
                   "second table (18 s since 2017-01-01)")
    g.add_argument("--out", type=Path, default=Path("foxhunt-ingest"), metavar="DIR",
                   help="output folder (default: %(default)s)")


def _add_fly_parser(sub, planners: list[str], crits: list[str]) -> None:
    f = sub.add_parser(
        "fly",
        help="live guidance: MAVLink autopilots (ArduPlane, PX4) + a TOA stream -> the UAVs' next waypoints",
        description="Guide the scenario's UAVs live: connect to each autopilot as a ground station (one --mavlink "
        "CONN per UAV, UAV 1 first; wait for its HEARTBEAT and a GLOBAL_POSITION_INT fix), read TOAs from --toa "
        "(JSON lines {\"gps_time\": s, \"uav\": i, \"toa\": s}, on stdin with - or as UDP datagrams with "
        "udp:HOST:PORT), and every dt seconds (the scenario's) run the estimator and planner of `foxhunt plan` "
        "and send each UAV its next waypoint as COMMAND_INT MAV_CMD_DO_REPOSITION (MAV_FRAME_GLOBAL_INT, height "
        "above mean sea level, ground speed = the UAV's speed). Only a UAV that is armed and in a guided mode "
        "(ArduPilot GUIDED, PX4 Hold) is commanded, only with a waypoint that meets the scenario's constraints; "
        "a UAV without HEARTBEAT for --link-timeout seconds is lost and no longer commanded. One status line per "
        "step on stdout; DIR/log.csv (locate's flight log: `foxhunt locate DIR/log.csv --scenario SCENARIO` "
        "replays it) and DIR/decisions.jsonl (every step's answer and what was sent to whom), flushed every "
        "step. Runs for the scenario's duration; Ctrl-C or SIGTERM ends it with both files complete (exit "
        "code 130). The scenario needs an [origin]. Needs pip install 'foxhunt[mavlink]'. See the README's "
        "section on live guidance.",
    )
    f.add_argument("scenario", metavar="SCENARIO", help="TOML file or built-in name, with an [origin]")
    f.add_argument("--mavlink", nargs="+", required=True, metavar="CONN",
                   help="one pymavlink connection per UAV, in order: udpin:0.0.0.0:14551, udpout:HOST:PORT, "
                   "tcp:HOST:PORT, /dev/ttyUSB0 ...")
    f.add_argument("--toa", required=True, metavar="SOURCE", help="- (stdin) or udp:HOST:PORT (listen there)")
    f.add_argument("--out", required=True, type=Path, metavar="DIR",
                   help="folder for log.csv and decisions.jsonl (which must not exist yet)")
    f.add_argument("--sysid", type=_int_at_least(1, 255), default=255, metavar="N",
                   help="our MAVLink system id as a ground station, 1..255 (default: %(default)s)")
    f.add_argument("--planner", choices=planners, metavar="PLANNER", help=f"overrides [planner] method ({', '.join(planners)})")
    f.add_argument("--criterion", choices=crits, metavar="CRITERION", help=f"overrides [planner] criterion ({', '.join(crits)})")
    f.add_argument("--estimator", choices=list(ESTIMATORS), metavar="ESTIMATOR",
                   help=f"overrides [estimator] method ({', '.join(ESTIMATORS)})")
    seconds = _float_where(lambda v: 0 < v <= 3600, "in (0, 3600] s")
    f.add_argument("--connect-timeout", type=seconds, default=fly.DEFAULT_CONNECT_TIMEOUT, metavar="S",
                   help="wait at most S seconds for every vehicle's first HEARTBEAT and fix; one that does not "
                   "answer is an error (exit code 2, nothing commanded) (default: %(default)s)")
    f.add_argument("--link-timeout", type=seconds, default=fly.DEFAULT_LINK_TIMEOUT, metavar="S",
                   help="a UAV without HEARTBEAT for S seconds is lost for the rest of the flight (default: %(default)s)")
    f.add_argument("--toa-wait", type=seconds, default=fly.DEFAULT_TOA_WAIT, metavar="S",
                   help="S seconds after its gps_time an emission still missing TOAs is used as it is (two UAVs or "
                   "more) or dropped (default: %(default)s)")
    f.add_argument("--lead", type=_float_where(lambda v: 0 <= v <= 3600, "in [0, 3600] s"), metavar="S",
                   help="send each UAV a target S seconds of flight ahead along its planned heading (halved until "
                   "it is safe to loiter at; 0: the planned waypoint itself, one step ahead), so that a fixed-wing "
                   "autopilot flies the heading instead of circling a target it has reached (default: three turn "
                   "radii, 3 speed / max_turn_rate)")
    f.add_argument("--heading", choices=["hdg", "track"], default="hdg",
                   help="the UAV heading the planner starts from: hdg = GLOBAL_POSITION_INT's hdg (the nose), track = "
                   "the direction of its ground velocity vx, vy, which in wind is what the planner's motion model "
                   "means (the nose crabs into the wind) (default: %(default)s)")
    f.add_argument("--leap-seconds", type=_int_at_least(0, 100), metavar="N",
                   help="GPS-UTC [s] instead of the leap second table's (18 since 2017-01-01)")


def cmd_fly(args) -> int:
    sc = _with_overrides(load_scenario(args.scenario), args.planner, args.criterion, estimator=args.estimator)
    origin = sc.geodetic_origin()
    if origin is None:
        raise ScenarioError(f"{args.scenario}: fly needs an [origin] table (the vehicles report latitude/longitude)")
    if len(args.mavlink) != len(sc.uav):
        raise ScenarioError(f"fly: {len(args.mavlink)} --mavlink connections for the scenario's {len(sc.uav)} UAVs "
                            "(one per UAV, UAV 1 first)")  # fmt: skip
    out = files.check_folder(args.out)
    with files.locked_folder(out):  # for the whole flight: a second writer into DIR is refused
        return _fly(args, sc, origin, out)


def _fly(args, sc: Scenario, origin: geodesy.Origin, out: Path) -> int:
    for name in ("log.csv", "decisions.jsonl"):
        if (out / name).exists():
            raise ScenarioError(f"fly: {out / name} exists: fly never writes over a flight's record (choose another --out)")
    if sc.reference is not None and sc.estimator.model_clock_offsets:  # every step would fail without them
        raise ScenarioError("fly: the scenario calibrates the clocks against its [reference] emitter, whose TOAs the "
                            "--toa source does not carry; remove [reference] or set [estimator] model_clock_offsets = false")  # fmt: skip
    files.optional_import("pymavlink.mavutil", "mavlink", "foxhunt fly")
    problem = problem_from_scenario(sc)
    try:
        engine = plan_engine.PlanEngine(problem, sc.planner.method, sc.planner.criterion, origin)
    except ValueError as exc:  # a planner told the truth
        raise ScenarioError(f"fly: {exc}") from None
    toa = fly.ToaSource(args.toa)  # listens at once: a port in use is an error before anything else
    stop = threading.Event()
    in_main = threading.current_thread() is threading.main_thread()
    # Ctrl-C and SIGTERM end the loop between two steps (not inside a write): the files stay whole.
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)} if in_main else {}
    try:
        settings = fly.Settings(args.connect_timeout, args.link_timeout, args.toa_wait, args.leap_seconds, args.lead,
                                args.heading)
        links = fly.connect(args.mavlink, args.sysid, args.connect_timeout, stop)
        steps = 0
        if links:
            print(f"foxhunt fly: {len(links)} UAVs answered; flying {problem.steps} steps of {problem.dt:g} s -> "
                  f"{out}/log.csv, decisions.jsonl", file=sys.stderr, flush=True)
            flight = fly.Flight(problem, engine, origin, links, toa, out, settings, sys.stdout, sys.stderr)
            try:
                steps = flight.run(stop)
            finally:
                flight.close()
            print(f"foxhunt fly: {flight.summary(steps)}", file=sys.stderr)
    finally:
        toa.close()
        for s, h in previous.items():
            signal.signal(s, h)
    if stop.is_set():
        print("foxhunt: interrupted" + (f" after {steps} steps; log.csv and decisions.jsonl are complete" if steps else ""),
              file=sys.stderr)
        return 130
    return 0


def cmd_ingest(args) -> int:
    files.check_folder(args.out)  # before reading anything
    if args.gps_week is not None and args.time_base != "gps-week":
        raise ingest.IngestError("foxhunt ingest: --gps-week is for --time-base gps-week only")
    res = ingest.ingest(args.toa_file, args.uav_log, args.time_base, args.gps_week, args.max_gap, args.toa_mode,
                        args.match_tolerance, args.skip_gaps, args.leap_seconds)
    out: Path = args.out
    with files.staged_folder(out) as stage:  # both files or none
        ingest.write_log(stage.dir / "log.csv", res)
        files.write_json(stage.dir / "ingest.json", {
            "version": __version__,
            **ingest.report(res, args.toa_file, args.time_base, args.max_gap, args.match_tolerance, args.leap_seconds),
        })
    for i, t in enumerate(res.tracks, start=1):
        s = t.summary()
        print(f"UAV {i}: {t.path} ({t.format}, {t.source}): {s['fixes']} fixes from GPS {s['first_fix_gps_time']} "
              f"to {s['last_fix_gps_time']} s, longest gap {s['longest_gap']:g} s; heights: {t.height}")
    weeks = f", GPS week {', '.join(map(str, res.weeks))}" if res.weeks else ""
    print(f"TOA file: time base {args.time_base}{weeks}, toa {res.toa}")
    dropped = ""
    if res.single:
        dropped += f", {len(res.single)} heard by one UAV only dropped (lines {_lines(res.single)})"
    if res.gaps:
        dropped += f", {len(res.gaps)} rows outside the fixes or in gaps dropped (lines {_lines(res.gaps)})"
    print(f"{res.emissions} emissions ({len(res.rows)} rows){dropped} -> {out}/log.csv, ingest.json")
    print(f"next: foxhunt locate {out}/log.csv --uavs {len(res.tracks)} --sigma-toa S (or --scenario S)")
    return 0


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def format_table(rows: list[dict], threshold: float = RMSE_THRESHOLD) -> str:
    """The comparison table (Markdown) of `study_row` rows."""
    key = metrics.first_time_key(threshold)
    head = ["config", "estimator", "runs", "final RMSE [m]", "final bound [m]", "RMSE/bound", "efficiency",
            "final ANEES", f"first t RMSE<{threshold:g} m [s]", "plan [µs/run-step]", "plan [ms/step]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---:" if i else ":---" for i in range(len(head))) + "|"]
    for r in rows:
        cells = [r["label"], r["estimator"], str(r["runs"]), _fmt(r["final_rmse"], ".2f"), _fmt(r["final_bound"], ".2f"),
                 _fmt(r["final_rmse"] / r["final_bound"], ".2f"), _fmt(r.get("efficiency"), ".2f"),
                 _fmt(r["final_anees"], ".2f"),
                 _fmt(r[key], ".0f"), _fmt(r["plan_us_per_run_step"], ".1f"), _fmt(r["plan_ms_per_step"], ".2f")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _with_overrides(sc: Scenario, planner=None, criterion=None, seed=None, estimator=None) -> Scenario:
    upd: dict = {}
    if planner or criterion:
        upd["planner"] = {k: v for k, v in (("method", planner), ("criterion", criterion)) if v}
    if seed is not None:
        upd["seed"] = seed
    if estimator:
        upd["estimator"] = {"method": estimator}
    return sc.with_overrides(**upd) if upd else sc


def cmd_run(args) -> int:
    from foxhunt.outputs import plots  # matplotlib: imported by the commands that draw

    sc = _with_overrides(load_scenario(args.scenario), args.planner, args.criterion, args.seed, args.estimator)
    origin = sc.geodetic_origin()
    for flag, wanted in (("--qgc-plan", args.qgc_plan), ("--kml", args.kml)):
        if wanted and origin is None:
            raise ScenarioError(f"{args.scenario}: {flag} needs an [origin] table (latitude, longitude, altitude)")
    problem = problem_from_scenario(sc)
    mission_settings = None
    if args.qgc_plan:  # the [mission] keys checked against the fleet before the run
        mission_settings = waypoint_missions.settings(sc.mission, problem.world.fleet, problem.world.constraints,
                                            str(args.scenario))
    out: Path = args.out
    with files.staged_folder(out) as stage:  # --out checked before the run; all files or none
        d = stage.dir
        bar = progress_report(problem.steps, not args.no_progress, "foxhunt run", f"run {args.run_index}")
        try:
            res = simulate(problem, sc.planner.method, sc.planner.criterion, [args.run_index], progress=bar.update)
        finally:
            bar.close()
        tr = res.trajectories
        assert tr is not None  # simulate keeps them by default
        t = problem.times
        world = problem.world
        rows = files.trajectory_rows(tr, t, world.fleet.altitude, world.truth)
        header = files.trajectory_columns(problem.n_uav)
        if origin is not None:  # appended columns, the SPEC's stay as they are
            uav_ll = geodesy.xy_to_latlon(tr.positions[0], world.fleet.altitude, origin)
            est_ll = geodesy.xy_to_latlon(tr.est[0], world.emitter_altitude, origin)
            header = header + files.trajectory_geodetic_columns(problem.n_uav)
            rows = [row + extra for row, extra in zip(rows, files.trajectory_geodetic_values(uav_ll, est_ll))]
        files.write_csv(d / "trajectory.csv", header, rows)
        summary = {"version": __version__, "scenario": sc.to_dict(), "seed": sc.seed, "run_index": args.run_index,
                   **run_summary(res, problem)}  # fmt: skip
        if summary.get("height_warning"):
            print(f"foxhunt: warning: {summary['height_warning']}", file=sys.stderr)
        if origin is not None:
            summary["final_estimate_lat"], summary["final_estimate_lon"] = (float(v) for v in est_ll[-1])
        if args.qgc_plan:
            assert origin is not None and mission_settings is not None  # checked above
            plans = waypoint_missions.qgc_plans(tr.positions[0], world.fleet, world.constraints, origin, mission_settings)
            summary["qgc_plans"] = [export.write_qgc_plan(d / f"uav{i + 1}.plan", plan).name
                                    for i, plan in enumerate(plans)]
        if args.kml:
            assert origin is not None  # checked above
            _write_run_kml(d / "trajectory.kml", problem, tr, origin, f"{sc.name}: {label(sc.planner.method, sc.planner.criterion)}")
        title = f"{sc.name}: {label(sc.planner.method, sc.planner.criterion)}, run {args.run_index}"
        fig_tr, fig_err = plots.run_figures(
            t, tr.positions[0], tr.est[0], tr.cov[0], world.truth, tr.bound[0], world.constraints, title
        )
        plots.save_figure(fig_tr, d / "trajectory.png")
        plots.save_figure(fig_err, d / "error.png")
        files.write_json(d / "summary.json", summary)
    print(
        f"{title}: final error {summary['final_error']:.2f} m, sqrt(trace P) {summary['final_sqrt_trace_p']:.2f} m, "
        f"bound {summary['final_bound']:.2f} m, {summary['infeasible_steps']} infeasible steps -> {out}/"
    )
    return 0


def _montecarlo(sc: Scenario, configs, runs: int, out: Path, progress: bool, chunk_size: int | None = None,
                save_runs: Path | bool | None = None, backend: str = "numpy", paper: bool = False,
                after: tuple[list, int] | None = None) -> list[dict]:  # fmt: skip
    """The Monte Carlo study behind `montecarlo` and `demo`; save_runs: a file, True for DIR/runs.parquet;
    paper: also the paper's configuration (gradient, D, the EKF) on the same runs, as DIR/gradient-D-ekf;
    after: (configs, R), configurations run on the first R runs only, listed last."""

    t_start = time.perf_counter()
    problem = problem_from_scenario(sc)
    chunk_size = chunk_size or default_chunk_size(problem, keep_trajectories=save_runs is not None)
    runs_file = out / SAVE_RUNS_DEFAULT if save_runs is True else save_runs if isinstance(save_runs, Path) else None
    if runs_file is not None:
        labels = [label(p, c) for p, c in [*configs, *(after[0] if after else [])]] + ["gradient-D-ekf"] * paper
        _check_runs_file(runs_file, out, ["summary.json", "rmse_vs_bound.png", "trajectories.png",
                                          *(f"{name}/metrics.csv" for name in labels)])
    with files.staged_folder(out) as stage:  # the output paths checked before any run; all files or none
        d = stage.dir
        runs_tmp = None if runs_file is None else stage.path(runs_file)
        rows = _montecarlo_files(sc, problem, configs, runs, d, progress, chunk_size, runs_tmp, backend, paper, after)
        files.write_json(d / "summary.json", {
            "version": __version__,
            "scenario": sc.to_dict(),
            "seed": sc.seed,
            "runs": runs,
            "chunk_size": chunk_size,
            "runs_file": None if runs_file is None else str(runs_file),
            "anees_95_interval": list(metrics.anees_interval(runs)),
            "configs": rows,
            "run_time": time.perf_counter() - t_start,
        })
    print(format_table(rows))
    print(f"{len(rows)} configurations x {runs} runs -> {out}/")
    return rows


def _check_runs_file(runs_file: Path, out: Path, outputs: list[str]) -> None:
    """--save-runs FILE may be inside --out (DIR/runs.parquet by default), but not one of the study's
    own files there (`outputs`, relative to out), nor a folder holding some, nor inside one of them:
    raises FileExistsError naming FILE."""
    files.check_file(runs_file)
    real = Path(os.path.realpath(runs_file))
    try:
        rel = real.relative_to(os.path.realpath(out))
    except ValueError:
        return
    for name in [*outputs, files.LOCK_NAME]:
        own = Path(name)
        if rel == own or own.is_relative_to(rel) or rel.is_relative_to(own):
            raise FileExistsError(errno.EEXIST, f"--save-runs would replace the study's own {name} in --out {out}",
                                  str(runs_file))


def _montecarlo_files(sc: Scenario, problem: Problem, configs, runs: int, d: Path, progress: bool, chunk_size: int,
                      runs_file: Path | None, backend: str, paper: bool = False,
                      after: tuple[list, int] | None = None) -> list[dict]:  # fmt: skip
    """_montecarlo's runs, metrics files and figures, written into d; the summary rows."""
    from foxhunt.outputs import plots

    ekf = None
    if paper and problem.estimation.method != "ekf":
        ekf = problem_from_scenario(sc.with_overrides(estimator={"method": "ekf"}))
    late, late_runs = after or ([], 0)
    total = ((len(configs) + (ekf is not None)) * runs + len(late) * late_runs) * problem.steps
    bar = progress_report(total, progress, "foxhunt demo" if paper else "foxhunt montecarlo",
                    f"{len(configs) + (ekf is not None) + len(late)} configs x {runs} runs", "run-step")  # fmt: skip
    try:
        if runs_file is None:
            results = montecarlo(problem, configs, runs, progress=bar.update, chunk_size=chunk_size, backend=backend)
        else:
            meta = {"version": __version__, "scenario": sc.to_dict(), "seed": sc.seed, "runs": runs}
            origin = sc.geodetic_origin()
            with files.RunsWriter(runs_file, problem.n_uav, meta, geodetic=origin is not None) as writer:
                results = montecarlo(problem, configs, runs, progress=bar.update, chunk_size=chunk_size,
                                     on_chunk=lambda res: _save_chunk(writer, problem, res, origin))
        papers = [] if ekf is None else montecarlo(ekf, [("gradient", "D")], runs, progress=bar.update,
                                                     chunk_size=chunk_size, backend=backend)  # fmt: skip
        lates = montecarlo(problem, late, late_runs, progress=bar.update, chunk_size=chunk_size) if late else []
    finally:
        bar.close()
    rows, tables = [], {}
    pairs = [(r, problem, "") for r in results]
    if ekf is not None:
        pairs += [(r, ekf, "-ekf") for r in papers]
    pairs += [(r, problem, "") for r in lates]
    for res, pr, suffix in pairs:
        row = study_row(res, pr)
        if row.get("height_warning"):
            print(f"foxhunt: warning: {row['label']}: {row['height_warning']}", file=sys.stderr)
        row["label"] += suffix
        tables[row["label"]] = tab = res.sums.table(problem.dt)
        files.write_metrics_csv(d / row["label"] / "metrics.csv", tab)
        row["metrics_file"] = f"{row['label']}/metrics.csv"
        rows.append(row)
    add_efficiency(rows)
    t = problem.times
    interval = metrics.anees_interval(runs)
    fig = plots.comparison_figure(
        t, {k: v["rmse"] for k, v in tables.items()}, {k: v["bound"] for k, v in tables.items()},
        {k: v["anees"] for k, v in tables.items()}, interval, f"{sc.name}: {runs} runs",
    )
    plots.save_figure(fig, d / "rmse_vs_bound.png")
    # Run 0 again alone for the trajectory panels: bit-identical to run 0 of the batch.
    panels = {}
    for p, c in list(configs) + list(late):
        tr = simulate(problem, p, c, [0]).trajectories
        assert tr is not None
        panels[f"{label(p, c)} (run 0)"] = (tr.positions[0], tr.est[0], tr.cov[0])
    world = problem.world
    plots.save_figure(plots.trajectories_figure(panels, world.truth, world.constraints), d / "trajectories.png")
    return rows


def _save_chunk(writer, problem: Problem, res, origin) -> None:
    """Append a chunk's trajectories to the --save-runs file (with lat/lon when there is an origin)."""
    tr = res.trajectories
    assert tr is not None  # simulate keeps them by default
    world = problem.world
    cols = files.trajectory_arrays(tr, problem.times, world.fleet.altitude, world.truth)
    if origin is not None:  # as cmd_run's trajectory.csv
        uav_ll = geodesy.xy_to_latlon(tr.positions, world.fleet.altitude, origin)
        est_ll = geodesy.xy_to_latlon(tr.est, world.emitter_altitude, origin)
        cols.update(files.trajectory_geodetic_arrays(uav_ll, est_ll))
    writer.write(label(res.planner, res.criterion), res.planner, res.criterion, res.run_indices, cols)


def cmd_montecarlo(args) -> int:
    if _backend_missing(args.backend):
        return 2
    sc = _with_overrides(load_scenario(args.scenario), seed=args.seed, estimator=args.estimator)
    configs = configurations(args.planner or [sc.planner.method], args.criterion or [sc.planner.criterion])
    if args.save_runs is not None:
        files.optional_import("pyarrow.parquet", "save", "--save-runs")  # before any work
    _montecarlo(sc, configs, args.runs, args.out, not args.no_progress, args.chunk_size, args.save_runs, args.backend)
    return 0


def cmd_demo(args) -> int:
    if _backend_missing(args.backend):
        return 2
    _montecarlo(load_scenario("default"), DEMO_CONFIGS, args.runs, args.out, not args.no_progress,
                backend=args.backend, paper=True,
                after=(DEMO_MISSION_CONFIGS, min(args.runs, args.mission_runs)) if args.mission_runs else None)
    return 0


def _write_run_kml(path: Path, problem: Problem, tr, origin: geodesy.Origin, name: str) -> Path:
    """trajectory.kml of run 0 of `tr`: each UAV's track at the origin's height plus its altitude
    (as its mission flies it), the final estimate and its 95 % ellipse."""
    from foxhunt.linalg import ellipse_points

    world = problem.world
    tracks = {}
    for i in range(problem.n_uav):
        ll = geodesy.xy_to_latlon(tr.positions[0][:, i], world.fleet.altitude[i], origin)
        tracks[i + 1] = np.column_stack([ll, np.full(len(ll), origin.altitude + world.fleet.altitude[i])])
    est, cov = tr.est[0][-1], tr.cov[0][-1]
    est_ll = geodesy.xy_to_latlon(est, world.emitter_altitude, origin)
    ring = geodesy.xy_to_latlon(ellipse_points(est, cov), world.emitter_altitude, origin)
    desc = f"final estimate after {problem.steps} steps; the truth is at x {world.truth[0]:g} m, y {world.truth[1]:g} m"
    return export.write_text(path, export.kml(tracks, est_ll, ring, name, desc))


def _locate_settings(args):
    """The scenario (or None), the UAV count and the noise of `foxhunt locate`."""
    sc = load_scenario(args.scenario) if args.scenario else None
    if sc is not None and sc.origin is None:
        raise ScenarioError(f"{args.scenario}: locate needs an [origin] table to relate the scenario to GPS fixes")
    if sc is None and args.sigma_toa is None:
        raise ScenarioError("locate: give --sigma-toa S (the TOA noise std in seconds) or --scenario")
    n_uav = args.uavs or (len(sc.uav) if sc else 2)
    return sc, n_uav


def cmd_locate(args) -> int:
    files.check_folder(args.out)  # before reading the log
    sc, n_uav = _locate_settings(args)
    if sc is not None and args.estimator:
        sc = _with_overrides(sc, estimator=args.estimator)
    log = flightlog.read_log(args.log, n_uav, skip_bad=args.skip_bad)
    if sc is not None:
        origin = sc.geodetic_origin()
        sigma = args.sigma_toa or sc.measurement.sigma_toa
        c, q = sc.propagation_speed, sc.estimator.process_noise
        z_e = sc.emitter.altitude if args.emitter_altitude is None else args.emitter_altitude - origin.altitude
    else:
        first = log.first_fix()
        h = 0.0 if args.emitter_altitude is None else args.emitter_altitude
        origin = geodesy.Origin(first.latitude, first.longitude, h)
        sigma, c, q, z_e = args.sigma_toa, SPEED_OF_LIGHT, 0.0, 0.0
    if sc is not None and args.prior_std is None:
        prior_mean, prior_cov = np.array(sc.prior.mean, dtype=float), sc.prior.matrix()
    else:
        std = args.prior_std or 20000.0
        prior_mean, prior_cov = flightlog.centroid(log, origin), std**2 * np.eye(2)
    est_kw = {} if sc is None else {"estimator": sc.estimator.method, "params": sc.estimator.params(),
                                    "gate": sc.estimator.gate, "seed": sc.seed,
                                    "gate_patience": sc.estimator.gate_patience}  # fmt: skip
    if sc is None and args.estimator:
        est_kw = {"estimator": args.estimator}
    if sc is not None:  # the scenario's error models and an unknown emitter height, as `run` has them
        override_z = None if args.emitter_altitude is None else z_e
        est_kw["model"], est_kw["height"] = flightlog.scenario_model(sc, args.sigma_toa or None, override_z)
    widest, noise = math.sqrt(float(np.linalg.eigvalsh(prior_cov)[-1])), c * sigma
    if widest > scenario_limits.MAX_PRIOR_TO_NOISE * noise:  # as for a scenario: the filters break down
        raise ScenarioError(f"locate: the prior ({widest:g} m) is more than {scenario_limits.MAX_PRIOR_TO_NOISE:g} "
                            f"times as wide as the range noise c x sigma_toa = {noise:g} m: give --prior-std")  # fmt: skip
    try:
        with progress_report(len(log.emissions), not args.no_progress, "foxhunt locate", "emissions", "emission") as bar:
            res = flightlog.locate(log, origin, prior_mean, prior_cov, sigma, c, z_e, q, **est_kw, progress=bar.update)
    except LogError as exc:  # no usable emission: say which log
        raise LogError(f"{args.log}: {exc}") from None
    report, ring = flightlog.summary(res, origin, z_e)
    # Within the validated ranges this should not happen; if the numerics still degenerate,
    # say so before anything is written (NaN is no JSON).
    if not all(np.all(np.isfinite(a)) for a in (res.mean, res.cov, ring)):
        raise LogError(f"{args.log}: the estimate came out non-finite (the TOAs and fixes fit no emitter position)")
    bmap = flightlog.locate_batch(res, prior_mean, prior_cov)
    if not (np.all(np.isfinite(bmap.mean)) and np.all(np.isfinite(bmap.cov))):
        raise LogError(f"{args.log}: the batch MAP came out non-finite (the TOAs and fixes fit no emitter position)")
    batch_report, warning = flightlog.batch_summary(bmap, origin, z_e), flightlog.fit_warning(res, bmap)
    est, ell = report["estimate"], report["ellipse95"]
    out: Path = args.out
    latlon = [est["lat"], est["lon"]]
    desc = (f"95 % ellipse {ell['semi_major']:.1f} m x {ell['semi_minor']:.1f} m, major axis bearing "
            f"{ell['bearing_deg']:.1f} deg; {res.emissions} emissions")
    props = {**est, "semi_major_m": ell["semi_major"], "semi_minor_m": ell["semi_minor"],
             "orientation_deg": ell["orientation_deg"], "emissions": res.emissions}
    fig = _locate_figure(log, res, bmap, origin, f"foxhunt locate {args.log.name}: {res.emissions} emissions")
    with files.staged_folder(out) as stage:  # all four files or none
        d = stage.dir
        export.write_geojson(d / "locate.geojson", export.geojson(res.track_geodetic, latlon, ring, props))
        export.write_text(d / "locate.kml", export.kml(res.track_geodetic, latlon, ring, f"foxhunt: {args.log.name}",
                                                       desc))
        files.write_json(d / "locate.json", {
            "version": __version__,
            "log": str(args.log),
            "origin": {"latitude": origin.latitude, "longitude": origin.longitude, "altitude": origin.altitude},
            **report,
            "prior": {"mean": prior_mean.tolist(), "covariance": prior_cov.tolist()},
            "sigma_toa": sigma,
            "emissions": res.emissions,
            "skipped_rows": log.skipped,
            "skipped_lines": log.skipped_lines,
            "impossible_emissions": res.impossible,
            "impossible_lines": res.impossible_lines,
            "batch_map": batch_report,
            "warning": warning,
        })
        from foxhunt.outputs import plots

        plots.save_figure(fig, d / "locate.png")
    print(f"emitter at {est['lat']:.7f}, {est['lon']:.7f} (x {est['x']:.2f} m east, y {est['y']:.2f} m north of "
          f"{origin.latitude:.7f}, {origin.longitude:.7f})")
    print(f"95 % error ellipse: semi-axes {ell['semi_major']:.2f} m and {ell['semi_minor']:.2f} m, major axis "
          f"{ell['orientation_deg']:.1f} deg counter-clockwise from east (bearing {ell['bearing_deg']:.1f} deg)")
    print(f"fit: {fit_text(res.estimate_fit)}")
    b, b_ell = batch_report, batch_report["ellipse95"]
    print(f"batch MAP: {b['lat']:.7f}, {b['lon']:.7f} (x {b['x']:.2f} m, y {b['y']:.2f} m), 95 % semi-axes "
          f"{b_ell['semi_major']:.2f} m and {b_ell['semi_minor']:.2f} m, {fit_text(bmap.fit)}, "
          f"{float(np.linalg.norm(bmap.mean - res.mean)):.2f} m from the estimate")
    if warning is not None:
        print(f"foxhunt locate: warning: {warning}", file=sys.stderr)
    skipped = ""
    if args.skip_bad:
        skipped = f", {log.skipped} bad rows skipped" + (f" (lines {_lines(log.skipped_lines)})" if log.skipped else "")
    if res.impossible:
        skipped += f", {res.impossible} physically impossible, not used (lines {_lines(res.impossible_lines)})"
    print(f"{res.emissions} emissions{skipped} -> {out}/locate.geojson, locate.kml, locate.json, locate.png")
    return 0


def _locate_figure(log, res, bmap, origin: geodesy.Origin, title: str):
    """locate.png's figure: tracks and fixes in metres east and north of the estimate."""
    from foxhunt.outputs import plots  # matplotlib: imported by the commands that draw

    def local(lat, lon, alt) -> np.ndarray:
        x, y, _ = geodesy.to_local(lat, lon, alt, origin)
        return np.stack([np.ravel(x), np.ravel(y)], axis=-1) - res.mean

    tracks = {uid: local(t[:, 0], t[:, 1], t[:, 2]) for uid, t in res.track_geodetic.items()}
    fixes = local(*log.fixes())
    mask = np.repeat(res.used_mask, [len(e.uav) for e in log.emissions])  # per fix: was its emission used?
    used, unused = fixes[mask], fixes[~mask]
    return plots.locate_figure(tracks, used, unused, res.cov, bmap.mean - res.mean, title)


def _lines(numbers: list[int], most: int = 10) -> str:
    """'4, 9, 12' of the first `most` line numbers, then ', ...'."""
    return ", ".join(map(str, numbers[:most])) + (", ..." if len(numbers) > most else "")


def cmd_plan(args) -> int:
    sc = _with_overrides(load_scenario(args.scenario), args.planner, args.criterion, estimator=args.estimator)
    try:
        engine = plan_engine.PlanEngine(problem_from_scenario(sc), sc.planner.method, sc.planner.criterion,
                                     sc.geodetic_origin())  # fmt: skip
    except ValueError as exc:  # a planner told the truth (the scenario is validated already)
        raise ScenarioError(f"plan: {exc}") from None
    plan_engine.serve(engine, sys.stdin, sys.stdout)
    return 0


COMMANDS = {"demo": cmd_demo, "run": cmd_run, "montecarlo": cmd_montecarlo, "locate": cmd_locate, "plan": cmd_plan,
            "sweep": cmd_sweep, "ingest": cmd_ingest, "fly": cmd_fly}


def _terminated(signum, frame):
    raise KeyboardInterrupt  # so that SIGTERM unwinds like Ctrl-C: the temporary files go, exit 130


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    in_main = threading.current_thread() is threading.main_thread()  # signal handlers only there
    previous = signal.signal(signal.SIGTERM, _terminated) if in_main else None
    try:
        return COMMANDS[args.command](args)
    except (ScenarioError, LogError, files.MissingDependency, files.OutputInUse, fly.FlyError) as exc:
        print(f"foxhunt: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"foxhunt: error: cannot write output: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("foxhunt: interrupted", file=sys.stderr)
        return 130
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
