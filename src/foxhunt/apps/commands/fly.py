"""foxhunt fly: live guidance of MAVLink autopilots from a TOA stream (flight.fly)."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from foxhunt import __version__, geodesy
from foxhunt.apps import arguments
from foxhunt.apps.commands import view
from foxhunt.flight import fly, plan_engine
from foxhunt.outputs import files
from foxhunt.scenario import Scenario, ScenarioError, load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario

NAME = "fly"


def add_parser(sub) -> argparse.ArgumentParser:
    f = sub.add_parser(
        NAME,
        help="live guidance: MAVLink autopilots (ArduPlane, PX4) + a TOA stream -> the UAVs' next waypoints",
        description="Guide the scenario's UAVs live: connect to each autopilot as a ground station (one --mavlink "
        "CONN per UAV, UAV 1 first; wait for its HEARTBEAT and a GLOBAL_POSITION_INT fix), read TOAs from --toa "
        '(JSON lines {"gps_time": s, "uav": i, "toa": s}, on stdin with - or as UDP datagrams with '
        "udp:HOST:PORT), and every dt seconds (the scenario's) run the estimator and planner of `foxhunt plan` "
        "and send each UAV its next waypoint as COMMAND_INT MAV_CMD_DO_REPOSITION (MAV_FRAME_GLOBAL_INT, height "
        "above mean sea level, ground speed = the UAV's speed). Only a UAV that is armed and in a guided mode "
        "(ArduPilot GUIDED, PX4 Hold) is commanded, only with a waypoint that meets the scenario's constraints; "
        "a UAV without HEARTBEAT for --link-timeout seconds is lost and no longer commanded. One status line per "
        "step on stdout; DIR/log.csv (locate's flight log: `foxhunt locate DIR/log.csv --scenario SCENARIO` "
        "replays it) and DIR/decisions.jsonl (every step's answer and what was sent to whom), flushed every "
        "step, and DIR/scenario.json (the resolved scenario, for `foxhunt view DIR`). With --map P, the "
        "map of the flight on http://127.0.0.1:P/, updated every step. Runs for the scenario's duration; Ctrl-C or SIGTERM ends it with both files complete (exit "
        "code 130). The scenario needs an [origin]. Needs pip install 'foxhunt[mavlink]'. See the documentation: "
        "docs/reference/plan-and-fly.md and docs/tutorials/sitl.md.",
    )
    f.add_argument("scenario", metavar="SCENARIO", help="TOML file or built-in name, with an [origin]")
    f.add_argument(
        "--mavlink",
        nargs="+",
        required=True,
        metavar="CONN",
        help="one pymavlink connection per UAV, in order: udpin:0.0.0.0:14551, udpout:HOST:PORT, "
        "tcp:HOST:PORT, /dev/ttyUSB0 ...",
    )
    f.add_argument("--toa", required=True, metavar="SOURCE", help="- (stdin) or udp:HOST:PORT (listen there)")
    f.add_argument(
        "--out",
        required=True,
        type=Path,
        metavar="DIR",
        help="folder for log.csv, decisions.jsonl and scenario.json (log.csv and decisions.jsonl must not exist yet)",
    )
    f.add_argument(
        "--map",
        type=view.port_number,
        metavar="P",
        help="serve the live map of the flight on port P (0: any free one; the URL is on stderr): the page "
        "of `foxhunt view`, updated every step without a reload; it says so when the flight ends",
    )
    view.add_map_options(f)
    f.add_argument(
        "--sysid",
        type=arguments.int_at_least(1, 255),
        default=255,
        metavar="N",
        help="our MAVLink system id as a ground station, 1..255 (default: %(default)s)",
    )
    arguments.add_live_overrides(f)
    seconds = arguments.float_where(lambda v: 0 < v <= 3600, "in (0, 3600] s")
    f.add_argument(
        "--connect-timeout",
        type=seconds,
        default=fly.DEFAULT_CONNECT_TIMEOUT,
        metavar="S",
        help="wait at most S seconds for every vehicle's first HEARTBEAT and fix; one that does not "
        "answer is an error (exit code 2, nothing commanded) (default: %(default)s)",
    )
    f.add_argument(
        "--link-timeout",
        type=seconds,
        default=fly.DEFAULT_LINK_TIMEOUT,
        metavar="S",
        help="a UAV without HEARTBEAT for S seconds is lost for the rest of the flight (default: %(default)s)",
    )
    f.add_argument(
        "--toa-wait",
        type=seconds,
        default=fly.DEFAULT_TOA_WAIT,
        metavar="S",
        help="S seconds after its gps_time an emission still missing TOAs is used as it is (two UAVs or "
        "more) or dropped (default: %(default)s)",
    )
    f.add_argument(
        "--lead",
        type=arguments.float_where(lambda v: 0 <= v <= 3600, "in [0, 3600] s"),
        metavar="S",
        help="send each UAV a target S seconds of flight ahead along its planned heading (halved until "
        "it is safe to loiter at, down to the planned waypoint itself, one step ahead, as with 0; where "
        "none is, a point on the boundary's safe side or the last target sent), so that a fixed-wing "
        "autopilot flies the heading instead of circling a target it has reached (default: three turn "
        "radii, 3 speed / max_turn_rate)",
    )
    f.add_argument(
        "--heading",
        choices=["hdg", "track"],
        default="hdg",
        help="the UAV heading the planner starts from: hdg = GLOBAL_POSITION_INT's hdg (the nose), track = "
        "the direction of its ground velocity vx, vy, which in wind is what the planner's motion model "
        "means (the nose crabs into the wind) (default: %(default)s)",
    )
    f.add_argument(
        "--leap-seconds",
        type=arguments.int_at_least(0, 100),
        metavar="N",
        help="GPS-UTC [s] instead of the leap second table's (18 since 2017-01-01)",
    )
    return f


def run(args) -> int:
    sc = arguments.with_overrides(load_scenario(args.scenario), args.planner, args.criterion, estimator=args.estimator)
    origin = sc.geodetic_origin()
    if origin is None:
        raise ScenarioError(f"{args.scenario}: fly needs an [origin] table (the vehicles report latitude/longitude)")
    if len(args.mavlink) != len(sc.uav):
        raise ScenarioError(
            f"fly: {len(args.mavlink)} --mavlink connections for the scenario's {len(sc.uav)} UAVs "
            "(one per UAV, UAV 1 first)"
        )
    out = files.check_folder(args.out)
    with files.locked_folder(out):  # for the whole flight: a second writer into DIR is refused
        return _fly(args, sc, origin, out)


def stop_handler(stop: threading.Event):
    """The SIGINT/SIGTERM handler that sets `stop` from another thread.

    Why not stop.set() itself: a handler runs in the main thread, which may be inside stop.wait()
    (the flight's poll) holding the Event's lock, a plain Lock: set() would wait for it forever and
    fly would never stop (seen once in CI: a SIGTERM left fly running for 300 s)."""
    return lambda *_: threading.Thread(target=stop.set, name="fly-stop", daemon=True).start()


def _fly(args, sc: Scenario, origin: geodesy.Origin, out: Path) -> int:
    for name in ("log.csv", "decisions.jsonl"):
        if (out / name).exists():
            raise ScenarioError(
                f"fly: {out / name} exists: fly never writes over a flight's record (choose another --out)"
            )
    if sc.reference is not None and sc.estimator.model_clock_offsets:  # every step would fail without them
        raise ScenarioError(
            "fly: the scenario calibrates the clocks against its [reference] emitter, whose TOAs the "
            "--toa source does not carry; remove [reference] or set [estimator] model_clock_offsets = false"
        )
    files.optional_import("pymavlink.mavutil", "mavlink", "foxhunt fly")
    problem = problem_from_scenario(sc, truth=False)
    try:
        engine = plan_engine.PlanEngine(problem, sc.planner.method, sc.planner.criterion, origin)
    except ValueError as exc:  # a planner told the truth
        raise ScenarioError(f"fly: {exc}") from None
    # The map's port and the TOA port are bound at once: one in use is an error before anything else.
    server = view.open_server(out, args, live=True).start() if args.map is not None else None
    try:
        toa = fly.ToaSource(args.toa)
    except BaseException:
        if server is not None:
            server.close()
        raise
    if server is not None:
        print(f"foxhunt fly: the live map on {server.url}", file=sys.stderr, flush=True)
    stop = threading.Event()
    in_main = threading.current_thread() is threading.main_thread()
    # Ctrl-C and SIGTERM end the loop between two steps (not inside a write): the files stay whole.
    handler = stop_handler(stop)
    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)} if in_main else {}
    steps = 0
    try:
        settings = fly.Settings(
            args.connect_timeout, args.link_timeout, args.toa_wait, args.leap_seconds, args.lead, args.heading
        )
        links = fly.connect(args.mavlink, args.sysid, args.connect_timeout, stop)
        if links:
            print(
                f"foxhunt fly: {len(links)} UAVs answered; flying {problem.steps} steps of {problem.dt:g} s -> "
                f"{out}/log.csv, decisions.jsonl",
                file=sys.stderr,
                flush=True,
            )
            flight = fly.Flight(problem, engine, origin, links, toa, out, settings, sys.stdout, sys.stderr)
            try:
                files.write_json(out / "scenario.json", {"version": __version__, "scenario": sc.to_dict()})
                notify = None if server is None else server.notify
                steps = flight.run(stop, on_step=None if notify is None else lambda _: notify())
            finally:
                flight.close()
            print(f"foxhunt fly: {flight.summary(steps)}", file=sys.stderr)
    finally:
        toa.close()
        for s, h in previous.items():
            signal.signal(s, h)
        if server is not None:  # the pages left open say that the flight ended, then the server goes
            server.finish(f"after {steps} steps" + (" (interrupted)" if stop.is_set() else ""))
            server.close()
    if stop.is_set():
        print(
            "foxhunt: interrupted"
            + (f" after {steps} steps; log.csv and decisions.jsonl are complete" if steps else ""),
            file=sys.stderr,
        )
        return 130
    return 0
