"""`foxhunt fly` over real MAVLink on the loopback interface.

Each flight runs `python -m foxhunt fly` as a subprocess against simulated vehicles and a
TOA feeder (tests/_mavsim.py) in this process, on ephemeral UDP ports. No assertion is on
timing: they are on what was sent, logged and decided. fly is clocked by the wall clock, so what
a flight does in a given time depends on the machine's speed and load; a test that needs so
many measured steps, or a loss and steps after it, flies a mission far longer than that and
stops it with SIGTERM once the decisions show it (`Flight.until`, a deadline only for a hang),
and the link timeout is long (`LINK_TIMEOUT`) but where a test loses a link on purpose.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from decimal import Decimal
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest

pytest.importorskip("pymavlink")

import _mavsim as ms
from foxhunt import geodesy, geoid
from foxhunt.apps import cli
from foxhunt.flight import flightlog, fly, gpstime, mavlink, plan_engine
from foxhunt.planning import motion
from foxhunt.scenario import parse_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import simulate

SRC = Path(__file__).resolve().parents[1] / "src"
LINK_TIMEOUT = 30.0  # s: no UAV lost, no fix too old, on however loaded a machine
LONG = 120.0  # s: the duration of a flight that `Flight.until` stops (600 steps of 0.2 s)
HANG = 300.0  # s: the deadline for what a test waits for (a hang, not a speed)


class Flight:
    """A fly subprocess, its simulated vehicles and its TOA feeder."""

    def __init__(
        self,
        tmp: Path,
        n_uav=2,
        dt=0.2,
        duration=2.0,
        vehicle_kw=None,
        feeder_kw=None,
        args=(),
        start_feeder=True,
        standoff=500.0,
        stdin=False,
        link_timeout=LINK_TIMEOUT,
        uavs=None,
    ):
        self.text = ms.scenario_text(n_uav, dt, duration, standoff=standoff, uavs=uavs)
        self.scenario = tmp / "s.toml"
        self.scenario.write_text(self.text, encoding="utf-8")
        self.sc = parse_scenario(self.text)
        origin = self.sc.geodetic_origin()
        assert origin is not None  # scenario_text gives the flight an origin
        self.origin = origin
        self.out = tmp / "out"
        ports = [ms.free_udp_port() for _ in self.sc.uav]
        self.toa_port = ms.free_udp_port()
        env = dict(os.environ, PYTHONPATH=str(SRC))
        toa = "-" if stdin else f"udp:127.0.0.1:{self.toa_port}"
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "foxhunt",
                "fly",
                str(self.scenario),
                "--mavlink",
                *[f"udpin:127.0.0.1:{p}" for p in ports],
                "--toa",
                toa,
                "--out",
                str(self.out),
                "--connect-timeout",
                "20",
                "--link-timeout",
                f"{link_timeout:g}",
                *args,
            ],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
        )
        vehicle_kw = vehicle_kw or {}
        self.vehicles = []
        for i, (port, u) in enumerate(zip(ports, self.sc.uav)):
            kw = {"gps_noise": 0.3, "seed": 10 + i, **vehicle_kw.get(i, {})}
            sysid = kw.pop("sysid", i + 1)
            self.vehicles.append(
                ms.SimVehicle(
                    port, sysid, self.origin, u.position, u.heading, u.speed, u.max_turn_rate, u.altitude, **kw
                )
            )
        for v in self.vehicles:
            v.start()
        feeder_kw = dict(feeder_kw or {})
        if stdin:
            feeder_kw["write"] = self._write_stdin
        self.feeder = ms.ToaFeeder(
            self.toa_port,
            self.vehicles,
            self.sc.emitter.position,
            self.sc.emitter.altitude,
            self.sc.measurement.sigma_toa,
            dt,
            **feeder_kw,
        )
        if start_feeder:
            self.feeder.start()
        self._read = 0  # decisions_so_far: bytes of decisions.jsonl read, their records
        self._so_far: list[dict] = []

    def _write_stdin(self, text: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(text)
        self.proc.stdin.flush()

    def wait(self, timeout=HANG) -> tuple[int, str, str]:
        """Wait for fly to exit, and for every vehicle to have read what fly sent it; -> (code, stdout, stderr)."""
        try:
            if self.proc.stdin is not None:  # communicate() would close it under the feeder
                deadline = time.monotonic() + timeout
                while self.proc.poll() is None and time.monotonic() < deadline:
                    time.sleep(0.05)
                self.feeder.stop()
            out, err = self.proc.communicate(timeout=timeout)
            self.settle()
        finally:
            self.stop()
        return self.proc.returncode, out, err

    def until(self, what: str, done, timeout=HANG) -> tuple[int, str, str]:
        """Let the flight go on until done(the decisions so far) is true, then end it with SIGTERM;
        -> wait()'s (code, stdout, stderr). A flight that ends first, or a timeout, fails the test."""
        deadline = time.monotonic() + timeout
        while not done(self.decisions_so_far()):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                code, _, err = self.wait()
                pytest.fail(f"no {what}: the flight ended (exit code {code}) or {timeout:g} s passed\n{err}")
            time.sleep(0.05)
        self.proc.send_signal(signal.SIGTERM)
        return self.wait()

    def settle(self, timeout=HANG) -> None:
        """Wait until every running vehicle has read all it was sent (two passes of its loop from now)."""
        start = [v.loops for v in self.vehicles]
        deadline = time.monotonic() + timeout
        while any(v.is_alive() and v.loops < n + 2 for v, n in zip(self.vehicles, start)):
            assert time.monotonic() < deadline, "a simulated vehicle hangs"
            time.sleep(0.01)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        for v in self.vehicles:
            v.stop()
        self.feeder.stop()

    def decisions_so_far(self) -> list[dict]:
        """decisions.jsonl's whole lines while fly writes it (each line parsed once)."""
        try:
            with open(self.out / "decisions.jsonl", "rb") as fh:
                fh.seek(self._read)
                data = fh.read()
        except FileNotFoundError:
            return self._so_far
        whole = data[: data.rfind(b"\n") + 1]
        self._read += len(whole)
        self._so_far += [json.loads(line) for line in whole.splitlines()]
        return self._so_far

    def decisions(self) -> list[dict]:
        return [json.loads(line) for line in (self.out / "decisions.jsonl").read_text(encoding="utf-8").splitlines()]

    def final_error(self) -> float:
        last = self.decisions()[-1]
        return math.hypot(
            last["estimate"]["x"] - self.sc.emitter.position[0], last["estimate"]["y"] - self.sc.emitter.position[1]
        )


@pytest.fixture
def flight(tmp_path):
    made = []

    def make(**kw) -> Flight:
        f = Flight(tmp_path, **kw)
        made.append(f)
        return f

    yield make
    for f in made:
        f.stop()


def no_traceback(err: str) -> None:
    assert "Traceback" not in err, err


def measured(n: int):
    """done() of Flight.until: n steps measured (an emission's TOAs in the step)."""
    return lambda decisions: sum(bool(d.get("measured")) for d in decisions) >= n


def used(n: int):
    """done() of Flight.until: n emissions used (measured, or absorbed before a newer one)."""
    return lambda decisions: (
        sum(1 + sum("error" not in a for a in d["emission"]["absorbed_before"]) for d in decisions if d.get("measured"))
        >= n
    )


def interrupted(code: int, err: str) -> None:
    """fly ended by Flight.until's SIGTERM, as it should be."""
    assert code == 130, err
    no_traceback(err)
    assert "log.csv and decisions.jsonl are complete" in err


# -- pieces without a network ----------------------------------------------------------
def test_toa_lines_are_exact_decimals_absolute_gps_seconds_lose_nothing():
    rel = Decimal("0.000033440035123")
    t = Decimal("1394805369.123456789")
    absolute = gpstime.add(t, rel)
    assert fly.parse_toa_line(f'{{"gps_time": {t}, "uav": 2, "toa": {absolute}}}', 3) == (t, 2, rel)
    assert fly.parse_toa_line(f'{{"gps_time": {t}, "uav": 2, "toa": {rel}}}', 3) == (t, 2, rel)
    # A float would have kept 2.4e-7 s of it (72 m of light):
    assert abs(float(absolute) - float(t) - float(rel)) > 1e-9


@pytest.mark.parametrize(
    "line, what",
    [
        ("{", "not JSON"),
        ("[1, 2]", "JSON object"),
        ('{"gps_time": 1, "uav": 1}', "toa: missing"),
        ('{"gps_time": 1, "uav": 3, "toa": 0}', "uav: must be a UAV id 1..2"),
        ('{"gps_time": 1, "uav": 1.5, "toa": 0}', "uav"),
        ('{"gps_time": 1, "uav": true, "toa": 0}', "uav"),
        ('{"gps_time": "x", "uav": 1, "toa": 0}', "gps_time: must be a number"),
        ('{"gps_time": NaN, "uav": 1, "toa": 0}', "not a number"),
        ('{"gps_time": 1e400, "uav": 1, "toa": 0}', "out of range"),
        ('{"gps_time": 1000, "uav": 1, "toa": 5}', "toa: neither"),
        ('{"gps_time": 1, "uav": 1, "toa": 0, "snr": 3}', "snr: unknown field"),
        ("[" * 100000 + "]" * 100000, "longer than"),
        ('{"gps_time": ' + "[" * 1500 + "]" * 1500 + "}", "not JSON"),
    ],
)
def test_bad_toa_lines_name_the_problem(line, what):
    with pytest.raises(ValueError, match=what):
        fly.parse_toa_line(line, 2)


def test_heading_and_modes_are_decoded_per_autopilot():
    assert mavlink.heading_of(0, 0, 0) == pytest.approx(math.pi / 2)  # compass north = 90 deg from east
    assert mavlink.heading_of(9000, 0, 0) == pytest.approx(0.0)  # east
    assert mavlink.heading_of(22500, 0, 0) == pytest.approx(math.radians(-135))  # south-west
    assert mavlink.heading_of(65535, 0, 500) == pytest.approx(0.0)  # unknown: the velocity, 5 m/s east
    assert mavlink.heading_of(65535, -500, 0) == pytest.approx(-math.pi / 2)  # south
    assert math.isnan(mavlink.heading_of(65535, 10, 10))  # too slow to say
    fixed_wing, flags = 1, mavlink.CUSTOM_MODE_ENABLED
    assert mavlink.guided_mode(3, fixed_wing, flags, 15) == (True, "GUIDED")
    assert mavlink.guided_mode(3, fixed_wing, flags, 12) == (False, "LOITER")
    assert mavlink.guided_mode(12, fixed_wing, flags, ms.PX4_HOLD) == (True, "HOLD")
    assert mavlink.guided_mode(12, fixed_wing, flags, ms.PX4_MISSION) == (False, "MISSION")
    assert not mavlink.guided_mode(3, fixed_wing, 0, 15)[0]  # custom mode flag not set
    assert not mavlink.guided_mode(8, fixed_wing, flags, 15)[0]  # not an autopilot


def test_emissions_group_by_exact_time_and_refuse_late_toas():
    em = fly.Emissions(2)
    t = Decimal("1394805369.1")
    assert em.add(t, 1, Decimal("1e-5")) is None
    assert em.add(Decimal("1394805369.10"), 2, Decimal("2e-5")) is None  # the same time, written otherwise
    assert "twice" in str(em.add(t, 2, Decimal("3e-5")))
    (e,) = em.take(t)
    assert e.toa == {0: Decimal("1e-5"), 1: Decimal("2e-5")}
    assert str(em.add(t, 1, Decimal("1e-5"))).startswith("late")


class _Sent:
    """A link that keeps the DO_REPOSITIONs it is asked to send (Flight._command needs no more)."""

    def __init__(self) -> None:
        self.targets: list[tuple[float, float, float]] = []
        self.acks: dict[int, int] = {}  # none answered: Flight._held is the last target sent
        self.accepted_tag = None

    def reposition(self, lat: float, lon: float, alt_msl: float, ground_speed: float, tag=None) -> dict:
        self.targets.append((lat, lon, alt_msl))
        return {}

    def close(self) -> None:
        pass


class _NoToa:
    def close(self) -> None:
        pass


def test_the_stop_handler_works_when_the_signal_comes_inside_the_events_wait():
    """A signal handler runs in the main thread, maybe while it holds the Event's lock inside
    stop.wait(): the handler must not take that lock itself (stop.set() would wait for it forever)."""
    from foxhunt.apps.commands import fly as fly_command

    stop = threading.Event()
    handler = fly_command.stop_handler(stop)
    returned = threading.Event()

    def signalled_inside_wait() -> None:
        with stop._cond:  # type: ignore[attr-defined]  # where the signal finds the waiting main thread
            handler(signal.SIGTERM, None)
        returned.set()

    threading.Thread(target=signalled_inside_wait, daemon=True).start()
    assert returned.wait(10.0), "the handler blocked on the lock its own thread holds"
    assert stop.wait(10.0)


def test_path_clearance_is_the_segments_distance_from_each_no_fly_circle():
    cons = motion.Constraints(no_fly_centers=np.array([[5.0, 3.0], [-5.0, 0.0]]), no_fly_radii=np.array([2.0, 2.0]))
    start = np.array([0.0, 0.0])
    got = fly.path_clearance(start, np.array([[10.0, 0.0], [0.0, 10.0], [5.0, 3.0]]), cons)
    # to (10, 0): 3 - 2 from the first (its foot inside the segment), 5 - 2 from the second (at start)
    # to (0, 10): the first's foot (0, 3) at 5 - 2 = 3; to (5, 3): into the first's centre
    np.testing.assert_allclose(got, [1.0, 3.0, -2.0], atol=1e-12)
    inside = fly.path_clearance(np.array([5.0, 2.0]), np.array([[5.0, 20.0]]), cons)  # out of the first
    np.testing.assert_allclose(inside, [math.hypot(10.0, 2.0) - 2.0])
    assert fly.path_clearance(start, np.array([[1.0, 1.0]]), motion.Constraints())[0] == math.inf


def test_a_target_beyond_a_no_fly_circle_is_not_sent(tmp_path):
    """The longest lead along the planned heading clears the no-fly circle with its loiter circle but
    its straight path goes through the circle: the next shorter safe lead is sent (path_clearance)."""
    text = ms.scenario_text(2, uavs=[([0.0, 0.0], 0.0)] * 2).replace(
        "min_separation = 200.0", "min_separation = 200.0\nno_fly = [{ center = [0.0, 2000.0], radius = 300.0 }]"
    )
    sc = parse_scenario(text)
    origin = sc.geodetic_origin()
    assert origin is not None
    pb = problem_from_scenario(sc, truth=False)
    links = [_Sent() for _ in range(2)]
    flight = fly.Flight(
        pb, cast(Any, None), origin, cast(Any, links), cast(Any, _NoToa()), tmp_path, fly.Settings(lead=2000.0),
        io.StringIO(), io.StringIO(),
    )  # fmt: skip
    try:
        wp = np.array([[-992.0, 2000.0], [-3000.0, -2000.0]])
        cmd = plan_engine.Command(
            0, 0.0, False, np.array([3000.0, -3000.0]), np.eye(2), wp, np.zeros(2), np.full(2, 600.0), 0.0, ()
        )
        positions = wp - [8.0, 0.0]  # heading east, toward the circle
        sent, _ = flight._command(cmd, positions, [None, None], set())
        first = next(s for s in sent if s["id"] == 1)
        points, leads = flight._along(cmd, positions, 0)
        r = float(pb.world.fleet.turn_radius[0])
        loiter_clear = np.hypot(points[:, 0], points[:, 1] - 2000.0) >= 300.0 + r
        path_clear = points[:, 0] <= -300.0  # along y = 2000 from x = -1000: short of the circle
        assert (loiter_clear & ~path_clear).any()  # a longer lead that would loiter clear but fly through
        best = leads[np.flatnonzero(loiter_clear & path_clear)[0]]
        assert first["target"] == "lead" and first["lead"] == best < leads[np.flatnonzero(loiter_clear)[0]], first
        assert fly.path_clearance(positions[0], np.array([[first["x"], first["y"]]]), pb.world.constraints)[0] >= 0
    finally:
        flight.close()


def test_a_target_whose_loiter_circle_breaks_a_constraint_is_never_sent(tmp_path):
    """Flight._command on a no-fly circle, the area, the separations (loiter circles of v / omega_max
    around each target), without a network: a point on the boundary's safe side, else the last target
    sent if still safe, else nothing; each said once on stderr when it changes, and an event."""
    text = ms.scenario_text(3, uavs=[([0.0, 0.0], 0.0)] * 3).replace(
        "min_separation = 200.0",
        "min_separation = 200.0\nno_fly = [{ center = [0.0, 2000.0], radius = 300.0 }]\n"
        "area = [[-5000.0, -5000.0], [5000.0, 5000.0]]",
    )
    sc = parse_scenario(text)
    origin = sc.geodetic_origin()
    assert origin is not None
    pb = problem_from_scenario(sc, truth=False)
    links = [_Sent() for _ in range(3)]
    err = io.StringIO()
    flight = fly.Flight(
        pb, cast(Any, None), origin, cast(Any, links), cast(Any, _NoToa()), tmp_path, fly.Settings(lead=0.0),
        io.StringIO(), err,
    )  # fmt: skip
    r, step = 40.0 / math.radians(20.0), 8.0  # the loiter radius v / omega_max, the step v dt
    try:

        def command(waypoints, why_not=(None, None, None)):
            wp = np.array(waypoints, dtype=float)
            cmd = plan_engine.Command(
                0, 0.0, False, np.array([3000.0, -3000.0]), np.eye(2), wp, np.zeros(3), np.full(3, 600.0), 0.0, ()
            )
            events: set[str] = set()
            positions = wp - [step, 0.0]  # every UAV heads east
            sent, not_sent = flight._command(cmd, positions, list(why_not), events)
            for s in sent:  # safe to loiter at, whatever was sent: the loiter circle clear of every zone
                x, y = s["x"], s["y"]
                assert math.hypot(x - 3000.0, y + 3000.0) >= 500.0 + r - 1e-6  # the standoff
                assert math.hypot(x, y - 2000.0) >= 300.0 + r - 1e-6  # the no-fly circle
                assert max(abs(x), abs(y)) <= 5000.0 - r + 1e-6  # the area
            return {s["id"]: s for s in sent}, {n["id"]: n["reason"] for n in not_sent}, events

        # UAV 1 passes north of the no-fly circle (the waypoint rule holds: its left turn circle clears
        # it) but a loiter around the waypoint crosses it: pushed north onto its safe side. UAV 2's
        # loiter circle, clear of UAV 1's around its waypoint, is too close to UAV 1's around the target
        # sent: pushed away from it. UAV 3, far off, flies on.
        sent, not_sent, events = command([[0.0, 2320.0], [0.0, 2760.0], [-3000.0, 0.0]])
        assert not_sent == {} and [sent[i]["target"] for i in (1, 2, 3)] == ["boundary", "boundary", "lead"]
        assert (sent[1]["x"], sent[1]["y"]) == pytest.approx((0.0, 2000.0 + 300.0 + r), abs=0.01)
        assert sent[1]["unsafe"] == (
            "no point along the planned heading is safe to loiter at: its loiter circle of 115 m around "
            f"the waypoint misses the no-fly zone by {r - 20.0:.1f} m"
        )
        assert "misses the separation by" in sent[2]["unsafe"]
        d12 = math.hypot(sent[2]["x"] - sent[1]["x"], sent[2]["y"] - sent[1]["y"])
        assert d12 == pytest.approx(200.0 + 2 * r, abs=0.01)
        assert events == {"target-boundary"} and "unsafe" not in sent[3]
        # UAV 1 along the area's north wall: pushed inside by the loiter radius
        sent, _, events = command([[0.0, 4900.0], [-2000.0, 0.0], [-3000.0, 0.0]])
        assert sent[1]["target"] == "boundary" and sent[1]["y"] == pytest.approx(5000.0 - r, abs=0.01)
        assert "misses the area by" in sent[1]["unsafe"] and [sent[i]["target"] for i in (2, 3)] == ["lead"] * 2
        # UAV 3 between where UAVs 1 and 2 go (not commanded: the last targets they were sent), 300 m from
        # each: no push along the line between them helps, and it was never sent a target: not sent,
        # twice, said once
        flight.last_sent[:2] = [np.array([-300.0, -1000.0]), np.array([300.0, -1000.0])]
        flight.last_sent[2] = None
        between = [[-2000.0, 0.0], [2000.0, 0.0], [0.0, -1000.0]]
        for _ in range(2):
            sent, not_sent, events = command(between, ("not armed", "not armed", None))
            assert sent == {} and events == {"not-sent-unsafe"}
            assert not_sent[3].endswith(
                "neither a point on the safe side of the boundary nor the last target sent is safe"
            )
        # ... its last target sent, still safe: sent again
        flight.last_sent[2] = np.array([0.0, -1600.0])
        sent, _, events = command(between, ("not armed", "not armed", None))
        assert sent[3]["target"] == "last-safe" and (sent[3]["x"], sent[3]["y"]) == (0.0, -1600.0)
        assert events == {"target-last-safe"}
        # and back along the planned heading
        sent, _, events = command([[-2000.0, 0.0], [-1000.0, 0.0], [0.0, 0.0]])
        assert [s["target"] for s in sent.values()] == ["lead"] * 3 and events == set()
        # The estimate has jumped: UAV 1's waypoint is deep inside the standoff (infeasible), and so is
        # the last target it was sent: a point on the standoff's safe side. Next step, that target is
        # still safe: nothing sent, the UAV keeps it.
        flight.last_sent[0] = np.array([3000.0, -2400.0])
        inside = [[3000.0, -2700.0], [-2000.0, 0.0], [-1000.0, 0.0]]
        sent, _, events = command(inside)
        assert sent[1]["target"] == "boundary" and events == {"target-boundary"}
        assert math.hypot(sent[1]["x"] - 3000.0, sent[1]["y"] + 3000.0) == pytest.approx(500.0 + r, abs=0.01)
        assert re.fullmatch(
            r"infeasible: the waypoint misses a constraint by [\d.]+ m, and the last target sent is no longer safe",
            sent[1]["unsafe"],
        )
        sent, not_sent, events = command(inside)
        assert (
            1 not in sent
            and not_sent[1].startswith("infeasible: the waypoint misses")
            and "no longer" not in not_sent[1]
        )
        assert events == {"not-sent-infeasible"}
    finally:
        flight.close()
    said = err.getvalue().splitlines()
    assert [line.split(": ", 2)[1] for line in said] == [
        "UAV 1", "UAV 2", "UAV 2", "UAV 3", "UAV 3", "UAV 1", "UAV 3", "UAV 1",
    ]  # fmt: skip
    assert said[0].endswith("sent a point on the safe side of the boundary instead (target-boundary)")
    assert said[3].endswith("not sent (not-sent-unsafe); it keeps the target it had")
    assert said[4].endswith("sent the last target sent again, still safe (target-last-safe)")
    assert said[5] == "foxhunt fly: UAV 1: a point along the planned heading is safe to loiter at again"
    assert said[7].startswith("foxhunt fly: UAV 1: infeasible: the waypoint misses a constraint by")
    # the same commanded height for every target
    assert {t[2] for link in links for t in link.targets} == {flight.height_msl[0]}


def invoke(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, out.getvalue(), err.getvalue()


def test_bad_usage_is_one_line_and_leaves_out_alone(tmp_path):
    plain = tmp_path / "plain.toml"
    plain.write_text(ms.scenario_text().replace("[origin]\nlatitude = 47.0\nlongitude = 8.0\naltitude = 448.4\n", ""))
    geo = tmp_path / "geo.toml"
    geo.write_text(ms.scenario_text())
    out = tmp_path / "out"
    cases = [
        ([str(plain), "--mavlink", "udpin:127.0.0.1:1", "udpin:127.0.0.1:2"], "needs an [origin]"),
        ([str(geo), "--mavlink", "udpin:127.0.0.1:1"], "1 --mavlink connections for the scenario's 2"),
        ([str(geo), "--mavlink", "udpin:127.0.0.1:1", "udpin:127.0.0.1:2", "--planner", "clairvoyant"], "told"),
    ]
    for argv, what in cases:
        code, _, err = invoke(["fly", *argv, "--toa", "-", "--out", str(out)])
        assert code == 2 and what in err and len(err.strip().splitlines()) == 1, err
    code, _, err = invoke(
        ["fly", str(geo), "--mavlink", "udpin:127.0.0.1:1", "udpin:127.0.0.1:2", "--toa", "tcp:x", "--out", str(out)]
    )
    assert code == 2 and "--toa tcp:x" in err
    assert not out.exists()
    out.mkdir()
    (out / "log.csv").write_text("a flight before\n")
    code, _, err = invoke(
        ["fly", str(geo), "--mavlink", "udpin:127.0.0.1:1", "udpin:127.0.0.1:2", "--toa", "-", "--out", str(out)]
    )
    assert code == 2 and "never writes over" in err
    assert (out / "log.csv").read_text() == "a flight before\n"


def test_without_pymavlink_fly_names_the_extra(tmp_path, monkeypatch):
    geo = tmp_path / "geo.toml"
    geo.write_text(ms.scenario_text())
    monkeypatch.setitem(sys.modules, "pymavlink", None)  # import pymavlink raises ImportError
    monkeypatch.setitem(sys.modules, "pymavlink.mavutil", None)
    code, _, err = invoke(
        [
            "fly",
            str(geo),
            "--mavlink",
            "udpin:127.0.0.1:1",
            "udpin:127.0.0.1:2",
            "--toa",
            "-",
            "--out",
            str(tmp_path / "out"),
        ]
    )
    assert code == 2 and err.strip() == (
        "foxhunt: error: foxhunt fly needs the Python package 'pymavlink': pip install 'foxhunt[mavlink]'"
    )
    assert not (tmp_path / "out").exists()


# -- flights -----------------------------------------------------------------------------
def test_a_flight_commands_logs_and_replays_through_locate(flight, tmp_path):
    f = flight(duration=LONG, vehicle_kw={1: {"autopilot": "px4"}})
    code, out, err = f.until("6 measured steps", measured(6))
    interrupted(code, err)
    decisions = f.decisions()
    assert len(decisions) == len(out.splitlines())
    # Every COMMAND_INT as pymavlink decodes it on the vehicle, against what fly says it sent.
    for i, v in enumerate(f.vehicles):
        sent = [s for d in decisions for s in d["sent"] if s["id"] == i + 1]
        assert len(v.commands) == len(sent) >= len(decisions) - 1
        for c, s in zip(v.commands, sent):
            m = c["msg"]
            assert m["command"] == 192 and m["frame"] == 5  # MAV_CMD_DO_REPOSITION, MAV_FRAME_GLOBAL_INT
            assert (m["target_system"], m["target_component"]) == (i + 1, 1)
            assert m["param1"] == 40.0 and m["param2"] == (1.0 if i == 1 else 0.0) and math.isnan(m["param4"])
            assert (m["x"], m["y"]) == (round(s["lat"] * 1e7), round(s["lon"] * 1e7))
            # z: the scenario's 600 m above the origin (448.4 m ellipsoidal) above mean sea level
            o = f.origin
            msl = float(geoid.ellipsoidal_to_msl(o.altitude, o.latitude, o.longitude)) + 600.0
            assert m["z"] == pytest.approx(msl, abs=1e-3) and m["z"] == pytest.approx(1000.0, abs=0.5)
            assert c["result"] == 0  # MAV_RESULT_ACCEPTED
    # Every target sent is safe to loiter at: a circle of the turn radius around it keeps the
    # standoff from the estimate the step steered by.
    radius = 40.0 / math.radians(20.0)
    for d in decisions:
        for s in d["sent"]:
            away = math.hypot(s["x"] - d["estimate"]["x"], s["y"] - d["estimate"]["y"])
            assert away >= 500.0 + radius - 1e-6
    # The log replays through locate, close to the live estimate.
    log = flightlog.read_log(f.out / "log.csv", 2)
    assert len(log.emissions) >= sum(d["measured"] for d in decisions)
    code, out, err = invoke(
        ["locate", str(f.out / "log.csv"), "--scenario", str(f.scenario), "--out", str(tmp_path / "loc")]
    )
    assert code == 0, err
    located = json.loads((tmp_path / "loc" / "locate.json").read_text())["estimate"]
    last = decisions[-1]["estimate"]
    assert (
        math.hypot(located["x"] - last["x"], located["y"] - last["y"])
        < 0.5 * decisions[-1]["ellipse95"]["semi_major"] + 5
    )


def test_a_vehicle_in_the_wrong_mode_is_not_commanded_and_estimating_goes_on(flight):
    f = flight(duration=LONG, vehicle_kw={1: {"mode": ms.ARDUPLANE_LOITER}})
    code, _, err = f.until("5 measured steps", measured(5))
    interrupted(code, err)
    assert "UAV 2 is in LOITER, not a guided mode: not commanded (estimating goes on)" in err
    assert f.vehicles[1].commands == []
    decisions = f.decisions()
    assert len(f.vehicles[0].commands) == sum(len(d["sent"]) for d in decisions) >= len(decisions) - 1
    assert all(d["not_sent"] == [{"id": 2, "reason": "in LOITER, not a guided mode"}] for d in decisions)


def test_toas_on_stdin(flight):
    f = flight(stdin=True, duration=LONG)
    code, _, err = f.until("5 measured steps", measured(5))
    interrupted(code, err)
    assert sum(d["measured"] for d in f.decisions()) >= 5


def test_an_infeasible_waypoint_is_not_sent(flight):
    """... and a flight not interrupted flies every step of the mission, then exits with 0."""
    f = flight(standoff=2500.0)  # both UAVs start inside the standoff circle around the prior mean
    code, out, err = f.wait()
    assert code == 0, err
    no_traceback(err)
    decisions = f.decisions()
    assert [d["k"] for d in decisions] == list(range(f.sc.steps + 1)) and len(out.splitlines()) == len(decisions)
    first = decisions[0]  # from the prior: every waypoint inside the standoff
    assert first["sent"] == [] and "not-sent-infeasible" in first["events"] and "infeasible" in first["flags"]
    assert [n["id"] for n in first["not_sent"]] == [1, 2]
    assert all(n["reason"].startswith("infeasible: the waypoint misses a constraint by") for n in first["not_sent"])
    for i, v in enumerate(f.vehicles):  # what arrived is what fly says it sent, nothing else
        assert len(v.commands) == sum(1 for d in decisions for s in d["sent"] if s["id"] == i + 1)


@pytest.mark.parametrize("n_uav", [3, pytest.param(2, marks=pytest.mark.slow)])
def test_a_link_dropped_mid_flight_is_lost_and_the_others_go_on(flight, n_uav):
    last = n_uav - 1

    def lost_at(decisions: list[dict]) -> int | None:
        return next((k for k, d in enumerate(decisions) if d["uavs"][last]["lost"]), None)

    def enough_after(decisions: list[dict]) -> bool:  # 5 steps after the loss, 1 measured if it can be
        k = lost_at(decisions)
        return k is not None and len(decisions) - k >= 5 and (n_uav == 2 or measured(1)(decisions[k + 1 :]))

    # The lost link's timeout is short (the others' fixes come 4 times a second)
    f = flight(n_uav=n_uav, duration=LONG, vehicle_kw={last: {"drop_after": 3}}, link_timeout=4.0)
    code, _, err = f.until(f"the loss of UAV {n_uav} and 5 steps after it", enough_after)
    interrupted(code, err)
    assert f"UAV {n_uav} lost: no HEARTBEAT for" in err
    decisions = f.decisions()
    lost = lost_at(decisions)
    assert lost is not None
    after = decisions[lost:]
    others = set(range(1, n_uav))
    assert all({s["id"] for s in d["sent"]} == others for d in after)
    assert all(d["not_sent"] == [{"id": n_uav, "reason": "lost"}] for d in after)
    measured_after = [d for d in after[1:] if d["measured"]]
    if n_uav == 3:  # its TOAs no longer expected: the other two measure on
        assert measured_after and all(d["emission"]["uavs"] == [1, 2] for d in measured_after)
    else:  # one UAV left: no TDOA, the filter predicts (but for an emission both heard before the loss)
        assert len(measured_after) <= 1
    for v in f.vehicles[:last]:
        assert len(v.commands) > lost


def test_a_vehicle_that_never_answers_is_one_line_and_nothing_written(flight):
    # UAV 1 must answer in time (it sends its HEARTBEAT once a second): a generous timeout
    f = flight(vehicle_kw={1: {"silent": True}}, args=["--connect-timeout", "8"], start_feeder=False)
    code, _out, err = f.wait()
    assert code == 2
    no_traceback(err)
    assert err.strip().splitlines() == [
        (
            f"foxhunt: error: UAV 2 (--mavlink {f.proc.args[7]}): no HEARTBEAT within 8 s; nothing was commanded "
            "(fly needs every UAV of the scenario; check the link, or leave the UAV out of the scenario)"
        )
    ]
    assert f.vehicles[0].commands == [] and not f.out.exists()


def test_two_connections_to_one_vehicle_are_refused(flight):
    f = flight(vehicle_kw={1: {"sysid": 1}}, start_feeder=False)
    code, _, err = f.wait()
    assert code == 2
    no_traceback(err)
    assert "are the same vehicle, system 1: one connection per UAV" in err and len(err.strip().splitlines()) == 1
    assert not f.out.exists()


GARBAGE = [
    '{"gps_time": 99999999999, "uav": 1, "toa": 0.00001}',  # 3000 years ahead
    '{"gps_time": 5, "uav": 2, "toa": 0.00001}',  # 1980
    "{",
    "not json at all",
    '{"gps_time": "1", "uav": 1, "toa": 0}',
    '{"gps_time": 1, "uav": 7, "toa": 0}',
    '{"gps_time": 1, "uav": -1, "toa": 0}',
    '{"gps_time": 1e999, "uav": 1, "toa": 0}',
    '{"gps_time": NaN, "uav": 1, "toa": Infinity}',
    '{"gps_time": 1, "uav": 1, "toa": 12345678901234567890}',
    "[" * 50000,
    '{"gps_time": ' + "9" * 5000 + ', "uav": 1, "toa": 0}',
    "\x00\xff\xfe garbage",
    '{"gps_time": 1.5, "uav": 1, "toa": 0.001, "extra": {"deep": [1, 2, 3]}}',
    "null",
    "[]",
    '""',
]


def test_garbage_on_the_toa_stream_is_reported_and_changes_nothing(flight):
    count = iter(range(10**6))
    spoil = {1: lambda line: line.replace('"toa": ', '"toa": "') + '"' if next(count) % 4 == 3 else line}
    f = flight(duration=LONG, feeder_kw={"garbage": list(GARBAGE), "extra": spoil})

    def after_the_garbage(decisions: list[dict]) -> bool:
        # An emission used that the feeder sent after the last garbage line: fly read every line
        # before it (one UDP socket, one queue, drained whole at every poll).
        until = f.feeder.garbage_until
        return (
            until is not None
            and measured(3)(decisions)
            and any(d["emission"] is not None and Decimal(d["emission"]["gps_time"]) > until for d in decisions)
        )

    code, _, err = f.until("an emission used after all the garbage", after_the_garbage)
    interrupted(code, err)
    assert "TOA line ignored:" in err
    assert "s from the host's GPS time (at most 10 s ahead, 600 s behind): is the payload on GPS time" in err
    summary = re.search(r"(\d+) malformed and \d+ late TOA lines", err)
    assert summary and int(summary[1]) >= len(GARBAGE), err
    decisions = f.decisions()
    assert any("toa-malformed" in d["events"] for d in decisions)
    assert all(np.isfinite(d["estimate"]["x"]) for d in decisions)


def test_sigterm_leaves_complete_logs(flight):
    f = flight(duration=LONG)
    code, out, err = f.until("6 steps, 2 measured", lambda decisions: len(decisions) >= 6 and measured(2)(decisions))
    interrupted(code, err)
    records = f.decisions()  # every line whole JSON
    assert 6 <= len(records) < f.sc.steps and len(out.splitlines()) == len(records)
    assert (f.out / "log.csv").read_text().endswith("\n")
    flightlog.read_log(f.out / "log.csv", 2)  # whole rows only


@pytest.mark.slow
def test_the_closed_loop_localizes_about_as_well_as_run(flight, tmp_path):
    """fly against the simulated vehicles, on the scenario of `foxhunt run`: the final error of
    the closed loop against run's (and with wind and command latency), each flight stopped once
    it has used as many emissions as run has steps."""
    duration = 12.0
    sc = parse_scenario(ms.scenario_text(2, 0.2, duration))
    problem = problem_from_scenario(sc)
    res = simulate(problem, sc.planner.method, sc.planner.criterion, [0])
    tr = res.kept_trajectories()
    run_error = float(np.hypot(*(tr.est[0][-1] - problem.world.truth)))
    run_spread = float(np.sqrt(np.trace(tr.cov[0][-1])))
    errors = {}
    windy = {"hold": True, "wind": (6.0, -4.0), "latency": 0.3}
    for name, kw, args in (
        ("calm", {"hold": True}, []),
        ("wind+latency", windy, []),
        ("wind+latency, --heading track", windy, ["--heading", "track"]),
    ):
        sub = tmp_path / name.replace(" ", "_").replace(",", "")
        sub.mkdir()
        f = Flight(sub, duration=LONG, vehicle_kw={0: kw, 1: kw}, args=args)
        try:
            code, _, err = f.until(f"{sc.steps} emissions used", used(sc.steps))
        finally:
            f.stop()
        interrupted(code, err)
        last = f.decisions()[-1]
        errors[name] = (f.final_error(), math.sqrt(last["covariance"][0][0] + last["covariance"][1][1]))
    print(
        f"run: error {run_error:.1f} m, sqrt(trace P) {run_spread:.1f} m; fly: "
        + ", ".join(f"{k} error {e:.1f} m, sqrt(trace P) {s:.1f} m" for k, (e, s) in errors.items())
    )
    for e, s in errors.values():
        assert e < max(3 * s, 3 * run_spread, 3 * run_error)
        assert s < 4 * run_spread


def _loiter_radius(f: Flight) -> float:
    u = f.sc.uav[0]
    return u.speed / math.radians(u.max_turn_rate)


def test_every_target_sent_is_safe_to_loiter_at_and_a_fallback_is_reported(flight):
    """--planner toward against a 3000 m standoff: the UAVs fly at the estimate and then along the
    standoff, where no point along the planned heading is safe to loiter at; fly sends a point on the
    standoff's safe side instead of the bare waypoint, and says so."""
    standoff = 3000.0
    uavs = [([-2400.0, 2300.0], 0.0), ([1100.0, -1500.0], 90.0)]  # 3.4-4.1 km from the prior mean and the emitter
    f = flight(duration=LONG, standoff=standoff, uavs=uavs, args=["--planner", "toward"])
    radius = _loiter_radius(f)

    def close(d: dict) -> bool:  # a waypoint whose own loiter circle would cross the standoff
        est = d.get("estimate")
        return est is not None and any(
            math.hypot(w["x"] - est["x"], w["y"] - est["y"]) < standoff + radius for w in d["waypoints"]
        )

    def done(ds: list[dict]) -> bool:  # and a fallback, or enough steps that one should have come
        fallback = any(s.get("unsafe", "").startswith("no point along") for d in ds for s in d["sent"])
        return sum(map(close, ds)) >= 40 and measured(10)(ds) and (fallback or len(ds) >= 400)

    code, out, err = f.until("40 steps along the standoff, 10 measured", done)
    interrupted(code, err)
    decisions = f.decisions()
    sent = [(d, s) for d in decisions for s in d["sent"]]
    assert sent
    for d, s in sent:  # the loiter circle of every target sent keeps the standoff from the estimate
        away = math.hypot(s["x"] - d["estimate"]["x"], s["y"] - d["estimate"]["y"])
        assert away >= standoff + radius - 1e-6, (d["k"], s)
    fallbacks = [(d, s) for d, s in sent if s["target"] == "boundary"]
    assert fallbacks, "no step sent a point on the boundary's safe side"
    along = "no point along the planned heading is safe to loiter at: its loiter circle"
    for d, s in fallbacks:  # the case, or an infeasible waypoint and a last target no longer safe
        assert "target-boundary" in d["events"]
        assert (s["unsafe"].startswith(along) and "standoff" in s["unsafe"]) or s["unsafe"].endswith(
            "and the last target sent is no longer safe"
        ), s["unsafe"]
    assert any(s["unsafe"].startswith(along) for _, s in fallbacks)
    assert any("target-boundary" in line for line in out.splitlines())
    assert "a point on the safe side of the boundary" in err
    for i, v in enumerate(f.vehicles):  # what arrived is what fly says it sent
        assert len(v.commands) == sum(1 for _, s in sent if s["id"] == i + 1)


def test_the_commanded_height_is_constant_above_mean_sea_level(flight):
    """z of DO_REPOSITION is the origin's height above mean sea level plus the scenario's altitude,
    however far the target (the UAVs start 6.5 and 10.5 km out and stay beyond 4 and 8 km on a loaded
    machine, where a tangent-plane height would be at least 1.3 and 5 m higher); lat, lon are the target's."""
    f = flight(duration=LONG, uavs=[([6500.0, 0.0], 150.0), ([0.0, 10500.0], -100.0)])
    code, _, err = f.until("5 steps", lambda ds: len(ds) >= 5)
    interrupted(code, err)
    o = f.origin
    expected = float(geoid.ellipsoidal_to_msl(o.altitude, o.latitude, o.longitude)) + 600.0
    decisions = f.decisions()
    for i, v in enumerate(f.vehicles):
        sent = [s for d in decisions for s in d["sent"] if s["id"] == i + 1]
        assert len(v.commands) == len(sent) >= 4
        for c, s in zip(v.commands, sent):
            assert math.hypot(s["x"], s["y"]) > (4000.0, 8000.0)[i]
            assert c["msg"]["z"] == pytest.approx(expected, abs=1e-3)  # a float32 on the wire
            assert s["alt_msl"] == s["command_int"]["z"] == pytest.approx(expected, abs=1e-9)
            lat, lon, _ = geodesy.to_geodetic(s["x"], s["y"], 600.0, o)
            assert (c["msg"]["x"], c["msg"]["y"]) == (round(float(lat) * 1e7), round(float(lon) * 1e7))


def test_a_vehicle_that_answers_no_command_is_an_event_and_answering_again_is_said(flight):
    """UAV 1 acknowledges none of its first 40 DO_REPOSITIONs (at dt 0.2 s, 8 s: more than
    fly.UNANSWERED_COUNT commands and UNANSWERED_SECONDS), then accepts: one `command-unanswered` (stderr,
    status line, decisions.jsonl events), one line when it answers again, the count in the summary."""
    f = flight(duration=LONG, vehicle_kw={0: {"answer": lambda n: ms.NO_ANSWER if n < 40 else None}})
    code, out, err = f.until("50 commands to UAV 1", lambda ds: sum(s["id"] == 1 for d in ds for s in d["sent"]) >= 50)
    interrupted(code, err)
    decisions = f.decisions()
    silent = [d for d in decisions if "command-unanswered" in d["events"]]
    assert len(silent) == 1, [d["events"] for d in decisions if d["events"]]
    sent_before = sum(s["id"] == 1 for d in decisions if d["k"] <= silent[0]["k"] for s in d["sent"])
    assert fly.UNANSWERED_COUNT <= sent_before <= 40
    said = [line for line in err.splitlines() if "has answered none" in line]
    assert len(said) == 1 and said[0].startswith("foxhunt fly: UAV 1 has answered none of its last "), err
    assert err.count("UAV 1 answers DO_REPOSITION again") == 1 and "UAV 2 has answered" not in err
    assert err.index("has answered none") < err.index("answers DO_REPOSITION again")
    status = [line for line in out.splitlines() if "command-unanswered" in line]
    assert len(status) == 1 and status[0].startswith(f"k {silent[0]['k']} ")
    assert re.search(r"DO_REPOSITION unanswered: UAV 1 4[0-2] of \d+", err), err  # the last may be in flight
    assert "refused" not in err


def test_a_refused_command_is_an_event_once_per_change(flight):
    """UAV 1 refuses its first 4 DO_REPOSITIONs, accepts the next 4 and refuses from then on: two
    refusals reported (stderr, status line, decisions.jsonl events), one acceptance, not every step."""
    denied = ms.mav.MAV_RESULT_DENIED
    f = flight(duration=LONG, vehicle_kw={0: {"answer": lambda n: denied if n < 4 or n >= 8 else None}})
    code, out, err = f.until("12 commands to UAV 1", lambda ds: sum(s["id"] == 1 for d in ds for s in d["sent"]) >= 12)
    interrupted(code, err)
    decisions = f.decisions()
    refused = [d for d in decisions if "command-refused" in d["events"]]
    assert len(refused) == 2 and refused[0]["k"] < refused[1]["k"]
    assert [line for line in err.splitlines() if "refused" in line and "UAV 1" in line][:2] == [
        "foxhunt fly: UAV 1 refused DO_REPOSITION: MAV_RESULT_DENIED (2); it keeps the target it had",
    ] * 2
    assert err.count("UAV 1 accepts DO_REPOSITION again") == 1
    assert "UAV 2" not in " ".join(line for line in err.splitlines() if "DO_REPOSITION" in line)
    status = [line for line in out.splitlines() if "command-refused" in line]
    assert len(status) == 2 and all(line.startswith(f"k {d['k']} ") for line, d in zip(status, refused))
    assert all(d["uavs"][0]["last_ack"] == denied for d in refused)
    assert re.search(r"DO_REPOSITION refused: UAV 1 \d+ of \d+", err), err
    # Where UAV 1 flies (uavs[].target_held): from its 9th command on (refused) the 8th's target, the last
    # it accepted, not the last sent (a few steps on, when the 8th's COMMAND_ACK has long come).
    to_1 = [(d["k"], (s["x"], s["y"])) for d in decisions for s in d["sent"] if s["id"] == 1]
    held = {d["k"]: d["uavs"][0]["target_held"] for d in decisions}
    eighth = {"x": to_1[7][1][0], "y": to_1[7][1][1]}
    assert held[decisions[-1]["k"]] == eighth and to_1[-1][1] != to_1[7][1]
    assert all(held[k] == eighth for k, _ in to_1[10:])
