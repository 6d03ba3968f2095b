"""`foxhunt plan`: driven by a simulated flight it reproduces `foxhunt run`; bad lines are
answered with an error naming the field and change nothing. Its three pieces (parse_message,
PlanEngine.step, serialize) on their own: the observations they read, the run they reproduce
without JSON, and a failed step that changes nothing."""

from __future__ import annotations

import dataclasses
import io as stdio
import json
import warnings
from typing import Any

import numpy as np
import pytest

from _flight import ORIGIN, THREE_UAVS, SimulatedFlight, enu_transformer, invoke, scenario_text
from foxhunt import geodesy
from foxhunt.flight import plan_engine
from foxhunt.flight.plan_engine import Command, Observation, PlanEngine, local_state, parse_message, serialize
from foxhunt.scenario import load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import sensor_errors, simulate


def messages(flight: SimulatedFlight, geodetic: bool = False) -> list[dict]:
    """Line k: the UAVs at row k (as reported) with the TOAs measured there (none at k = 0)."""
    tr = enu_transformer()
    out = []
    for k in range(flight.k + 1):
        uavs = []
        for i in range(flight.n):
            x, y, z = flight.pos[k, i]
            if geodetic:
                lon, lat, alt = tr.transform(x, y, z, direction="INVERSE")
                uavs.append({"id": i + 1, "lat": lat, "lon": lon, "alt": alt, "heading": flight.heading[k, i]})
            else:
                uavs.append({"id": i + 1, "x": x, "y": y, "heading": flight.heading[k, i]})
        msg = {"t": float(flight.rows[k]["t"]), "uavs": uavs[::-1]}  # any order
        if k:
            msg["toa"] = flight.toa(k)
        out.append(msg)
    return out


def drive(flight: SimulatedFlight, lines: list[str], *extra: str) -> list[dict]:
    code, out, err = invoke(["plan", str(flight.scenario), *extra], stdin="\n".join(lines) + "\n")
    assert code == 0 and err == "", err
    return [json.loads(line) for line in out.splitlines()]


def check_reproduces(
    flight: SimulatedFlight, answers: list[dict], atol_m: float, atol_deg: float = 1e-8, cov_rtol: float = 1e-9
) -> None:
    """Every answer against the run: measured on 300 steps, local states agree to 3e-9 m
    (estimates), 1.5e-10 m (waypoints), 2.3e-10 deg (1.5e-9 deg at one step of the 60 s flight
    with gsf's prune 1e-3, estimates within 5e-10 m there: the planner's heading amplifies the
    last bits of the TOA route); geodetic ones to 3.3e-8 m, 2e-8 m, 1.6e-9 deg."""
    assert len(answers) == flight.k + 1
    for k, a in enumerate(answers):
        assert a["k"] == k and a["t"] == float(flight.rows[k]["t"]) and a["measured"] == (k > 0)
        np.testing.assert_allclose([a["estimate"]["x"], a["estimate"]["y"]], flight.est[k], rtol=1e-12, atol=atol_m)
        np.testing.assert_allclose(a["covariance"], flight.cov[k], rtol=cov_rtol, atol=0)
        if k == flight.k:
            continue  # the run ends here; its next waypoints are not in trajectory.csv
        nxt = flight.rows[k + 1]
        wps = sorted(a["waypoints"], key=lambda w: w["id"])
        np.testing.assert_allclose([[w["x"], w["y"], w["z"]] for w in wps], flight.pos[k + 1], rtol=0, atol=atol_m)
        np.testing.assert_allclose([w["heading"] for w in wps], flight.heading[k + 1], rtol=0, atol=atol_deg)
        np.testing.assert_allclose(
            [[w["lat"], w["lon"]] for w in wps],
            [[float(nxt[f"uav{i}_lat"]), float(nxt[f"uav{i}_lon"])] for i in range(1, flight.n + 1)],
            rtol=0,
            atol=max(1e-11, 1e-5 * atol_m),
        )
        assert a["criterion"] == pytest.approx(float(nxt["criterion"]), rel=max(1e-8, 10 * cov_rtol))
        assert a["flags"] == (["infeasible"] if nxt["flags"] else [])
    last = flight.rows[-1]
    geo = max(1e-11, 1e-5 * atol_m)  # deg; 1e-5 deg is 1.1 m
    assert answers[-1]["estimate"]["lat"] == pytest.approx(float(last["est_lat"]), abs=geo)
    assert answers[-1]["estimate"]["lon"] == pytest.approx(float(last["est_lon"]), abs=geo)


@pytest.fixture(scope="module")
def flight2(tmp_path_factory):
    return SimulatedFlight(tmp_path_factory.mktemp("f2"), scenario_text(duration=60.0))


@pytest.fixture(scope="module")
def flight3(tmp_path_factory):
    text = scenario_text(duration=40.0).replace("[constraints]", THREE_UAVS + "\n[constraints]")
    text = text.replace("# max_separation = 20000.0", "max_separation = 6000.0")
    text = text.replace(
        "# no_fly = [{ center = [3000.0, 4000.0], radius = 800.0 }]",
        "no_fly = [{ center = [3000.0, 4000.0], radius = 800.0 }]",
    )
    return SimulatedFlight(tmp_path_factory.mktemp("f3"), text)


def test_plan_reproduces_run_two_uavs(flight2):
    answers = drive(flight2, [json.dumps(m) for m in messages(flight2)])
    check_reproduces(flight2, answers, atol_m=1e-6)


def test_plan_takes_absolute_gps_second_toas_exactly(flight2):
    """TOAs as absolute GPS seconds (1.4e9 s), written as exact decimals: the answers are the
    relative TOAs' (the reference's text is subtracted exactly); as doubles they would keep
    0.24 us (72 m)."""
    from decimal import Decimal

    from foxhunt.flight import gpstime

    epoch = Decimal("1394805369.123456789")
    lines, worst = [], 0.0
    for m in messages(flight2):
        toa = m.pop("toa", None)
        line = json.dumps(m)
        if toa is not None:
            texts = [gpstime.text(gpstime.add(epoch, Decimal(repr(v)))) for v in toa]
            line = line[:-1] + ', "toa": [' + ", ".join(texts) + "]}"
            worst = max(worst, abs((float(texts[0]) - float(texts[1])) - (toa[0] - toa[1])))
        lines.append(line)
    assert worst > 1e-8  # what floats would have done to the TDOA (3 m and more)
    check_reproduces(flight2, drive(flight2, lines), atol_m=1e-6)


def test_plan_reproduces_run_three_uavs_with_constraints(flight3):
    assert flight3.n == 3
    answers = drive(flight3, [json.dumps(m) for m in messages(flight3)])
    check_reproduces(flight3, answers, atol_m=1e-6)


def test_plan_takes_geodetic_states(flight2):
    # Fixes as latitude/longitude/ellipsoidal height (from pyproj): the same answers to ~1e-8 m.
    answers = drive(flight2, [json.dumps(m) for m in messages(flight2, geodetic=True)])
    check_reproduces(flight2, answers, atol_m=1e-6, atol_deg=1e-7)


BAD_LINES = [
    ("{not json", "line {n}: not JSON"),
    ("[1, 2]", "line {n}: message: must be a JSON object"),
    ('{"uavs": 3}', "line {n}: uavs: must be a list"),
    ('{"uavs": [], "toa": null}', "line {n}: uavs: must list all 2 UAVs, got 0"),
    (
        '{"uavs": [{"id": 1, "x": 0, "y": 0, "heading": 90}, {"id": 3, "x": 0, "y": 0, "heading": 90}]}',
        "line {n}: uavs[1].id: must be a UAV id 1..2, got 3",
    ),
    (
        '{"uavs": [{"id": 1, "x": 0, "y": 0, "heading": 90}, {"id": 1, "x": 0, "y": 0, "heading": 90}]}',
        "line {n}: uavs[1].id: UAV 1 is listed twice",
    ),
    (
        '{"uavs": [{"id": 1, "x": 0, "y": 0}, {"id": 2, "x": 0, "y": 0, "heading": 90}]}',
        "line {n}: uavs[0].heading: missing",
    ),
    (
        '{"uavs": [{"id": 1, "x": "a", "y": 0, "heading": 9}, {"id": 2, "x": 0, "y": 0, "heading": 90}]}',
        'line {n}: uavs[0].x: must be a finite number, got "a"',
    ),
    (
        '{"uavs": [{"id": 1, "x": 0, "y": 0, "heading": 9, "speed": 3}, {"id": 2, "x": 0, "y": 0, "heading": 90}]}',
        "line {n}: uavs[0].speed: unknown field",
    ),
    (
        '{"uavs": [{"id": 1, "x": 0, "y": 0, "heading": 9}, {"id": 2, "x": 0, "y": 0, "heading": 90}], "toa": [1e-5]}',
        "line {n}: toa: must be a list of 2 TOAs",
    ),
    (
        '{"uavs": [{"id": 1, "x": 0, "y": 0, "heading": 9}, {"id": 2, "x": 0, "y": 0, "heading": 90}], "toa": [1e-5, null]}',
        "line {n}: toa: need TOAs from at least two UAVs",
    ),
    (
        '{"uavs": [{"id": 1, "x": 0, "y": 0, "heading": 9}, {"id": 2, "x": 0, "y": 0, "heading": 90}], "toa": [1e-5, NaN]}',
        "line {n}: toa[1]: must be a finite number, got NaN",
    ),
    ('{"uav": []}', "line {n}: uav: unknown field"),
]


def test_bad_lines_get_an_error_naming_the_field_and_change_nothing(flight2):
    good = [json.dumps(m) for m in messages(flight2)][: len(BAD_LINES) + 2]
    lines: list[str] = []
    expected: list[str | None] = []  # the error's start, or None for a good line's answer
    for j, msg in enumerate(good):
        if j == 2:
            lines.append("   ")  # a blank line is skipped, unanswered, but counted
        if j < len(BAD_LINES):
            bad, err = BAD_LINES[j]
            lines.append(bad)
            expected.append(err.format(n=len(lines)))
        lines.append(msg)
        expected.append(None)
    code, out, err = invoke(["plan", str(flight2.scenario)], stdin="\n".join(lines) + "\n")
    assert code == 0 and err == ""
    answers = [json.loads(line) for line in out.splitlines()]
    assert len(answers) == len(expected)
    for a, e in zip(answers, expected):
        if e is not None:
            assert set(a) == {"error"} and a["error"].startswith(e), (a, e)
    assert [a for a, e in zip(answers, expected) if e is None] == drive(flight2, good)  # no state changed


def _with(msg: dict, uav: int | None = None, **changes) -> str:
    """msg as a JSON line with changes to UAV `uav`'s state (its index in msg["uavs"]) or to the message."""
    msg = json.loads(json.dumps(msg))
    (msg["uavs"][uav] if uav is not None else msg).update(changes)
    return json.dumps(msg)


HOSTILE: list[
    tuple[dict[str, Any], str]
] = [  # each of these killed `foxhunt plan` (traceback, exit 1, the filter state lost)
    (dict(uav=0, x=1e300), "uavs[0].x: out of range (at most 1e7 m in magnitude), got 1e+300"),
    (dict(uav=1, z=1e300), "uavs[1].z: out of range (at most 1e7 m in magnitude), got 1e+300"),
    (dict(toa=[1e300, 0.0]), "toa[0]: out of range (at most 1e10 s in magnitude), got 1e+300"),
    (dict(toa=[1e200, -1e200]), "toa[0]: out of range (at most 1e10 s in magnitude), got 1e+200"),
    (
        dict(toa=[3e-5, 2.00003]),
        "toa[1]: differs from toa[0] by 2 s (at most 1 s: c dt would exceed any range difference)",
    ),
    (
        dict(uav=0, y=10**400),
        f"uavs[0].y: out of range (at most 1e7 m in magnitude), got {'1' + '0' * 199}... (401 characters)",
    ),
    (dict(t=10**400), f"t: out of range (beyond a double), got {'1' + '0' * 199}... (401 characters)"),
    (
        dict(uav=0, heading="h" * 1_000_000),
        f'uavs[0].heading: must be a finite number, got "{"h" * 199}... (1000002 characters)',
    ),
]


def test_hostile_lines_get_an_error_and_change_nothing(flight2):
    good = [json.dumps(m) for m in messages(flight2)][: len(HOSTILE) + 4]
    lines: list[str] = []
    expected: list[dict[str, str] | None] = []
    for j, line in enumerate(good):
        if 2 <= j < len(HOSTILE) + 2:  # after two good lines, with TOAs on the second
            changes, err = HOSTILE[j - 2]
            lines.append(_with(json.loads(line), **changes))
            expected.append({"error": f"line {len(lines)}: {err}"})
        lines.append(line)
        expected.append(None)
    lines += ["[" * 100_000, '{"t": ' + "9" * 5000 + "}"]
    expected += [
        {"error": f"line {len(lines) - 1}: not JSON: nested too deeply"},
        {"error": f"line {len(lines)}: not JSON: a number with too many digits"},
    ]
    with warnings.catch_warnings(record=True) as caught:  # pytest would swallow them, not stderr
        warnings.simplefilter("always")
        code, out, err = invoke(["plan", str(flight2.scenario)], stdin="\n".join(lines) + "\n")
    assert code == 0 and err == "" and not caught, (err, [str(w.message) for w in caught])
    answers = [json.loads(line) for line in out.splitlines()]
    assert len(answers) == len(expected)
    for a, e in zip(answers, expected):
        if e is not None:
            assert a == e
    # The good lines' answers are those of an engine that never saw the bad ones.
    assert [a for a, e in zip(answers, expected) if e is None] == drive(flight2, good)


def test_a_line_too_long_is_refused_unread_and_changes_nothing(flight2):
    limit = 2**20  # plan_engine.MAX_LINE, characters
    good = [json.dumps(m) for m in messages(flight2)][:4]
    huge = good[2][:-1] + ', "x": "' + "h" * limit + '"}'  # a message a runaway sender padded
    refused = {"error": f"line 3: longer than {limit} characters ({len(huge)}): refused unread"}

    class Stream(stdio.StringIO):  # records the longest piece read at once
        longest = 0

        def readline(self, size=-1):
            line = super().readline(size)
            Stream.longest = max(Stream.longest, len(line))
            return line

    for lines in (Stream("\n".join(good[:2] + [huge] + good[2:]) + "\n"), good[:2] + [huge] + good[2:]):
        out = stdio.StringIO()
        assert plan_engine.serve(engine_of(flight2.scenario), lines, out) == (5, 1)
        answers = [json.loads(line) for line in out.getvalue().splitlines()]
        assert answers[2] == refused
        assert answers[:2] + answers[3:] == drive(flight2, good)
    assert Stream.longest <= limit + 2
    assert plan_engine.MAX_LINE == limit


def _at(msg: dict, t: float) -> str:
    return json.dumps({**msg, "t": t})


def test_a_repeated_or_out_of_order_t_is_an_error_line_and_changes_nothing(flight2):
    # A UDP retransmit (the same t again) or a late message (an earlier t) would be taken in as news.
    msgs = messages(flight2)[:6]
    lines = [json.dumps(m) for m in msgs[:3]] + [json.dumps(msgs[2]), _at(msgs[3], msgs[1]["t"])]
    lines += [json.dumps(m) for m in msgs[3:]]
    code, out, err = invoke(["plan", str(flight2.scenario)], stdin="\n".join(lines) + "\n")
    assert code == 0 and err == ""
    answers = [json.loads(line) for line in out.splitlines()]
    assert answers[3] == {
        "error": "line 4: t: 2.0 repeats the last answered message's t = 2.0 (a duplicate or out of order): ignored"
    }
    assert answers[4] == {
        "error": "line 5: t: 1.0 is before the last answered message's t = 2.0 (a duplicate or out of order): ignored"
    }
    assert answers[:3] + answers[5:] == drive(flight2, [json.dumps(m) for m in msgs])
    # Messages without t are not checked; the next one with t is checked against the last t given.
    untimed = [json.dumps({k: v for k, v in m.items() if k != "t"}) for m in msgs]
    answers = drive(flight2, [json.dumps(msgs[0]), untimed[1], untimed[1], _at(msgs[2], 0.0), json.dumps(msgs[2])])
    assert [("error" in a) for a in answers] == [False, False, False, True, False]
    # absorb (foxhunt fly's extra emissions of a step) takes the step's t, not an earlier one
    engine, obs = engine_of(flight2.scenario), observations(flight2)[:3]
    engine.step(obs[0])
    engine.step(obs[1])
    assert engine.absorb(obs[1]) == []
    with pytest.raises(plan_engine.MessageError, match="t: 0.0 is before the last answered message's t = 1.0"):
        engine.absorb(dataclasses.replace(obs[2], t=0.0))
    with pytest.raises(plan_engine.MessageError, match="t: 1.0 repeats"):
        engine.step(obs[1])


def test_a_jump_in_t_is_flagged_and_taken_in_as_usual(flight2):
    msgs = messages(flight2)[:6]
    dt = load_scenario(flight2.scenario).dt
    later = [json.dumps(m) for m in msgs[:3]] + [_at(m, m["t"] + 5.5 * dt) for m in msgs[3:]]
    just = [json.dumps(m) for m in msgs[:3]] + [_at(m, m["t"] + 4 * dt) for m in msgs[3:]]  # 5 dt: not flagged
    usual = drive(flight2, [json.dumps(m) for m in msgs])
    for lines, gap in ((later, True), (just, False)):
        answers = drive(flight2, lines)
        assert [a["flags"] for a in answers] == [
            f + ["gap"] * (gap and k == 3) for k, f in enumerate(a["flags"] for a in usual)
        ]
        for a, b in zip(answers, usual):  # the numbers are those of the stream without the jump
            assert {**a, "t": 0, "flags": 0} == {**b, "t": 0, "flags": 0}


def test_a_degenerate_step_is_an_error_line_and_changes_nothing(flight2, monkeypatch):
    # Should the numerics still give a non-finite estimate or waypoint, the line gets an
    # error and the engine goes on as if it had not seen it (NaN would not even be JSON).
    msgs = messages(flight2)[:6]
    real = plan_engine.plan_step
    calls = []

    def nan_on_third(*args):
        planned = real(*args)
        calls.append(1)
        if len(calls) == 3:
            return planned._replace(positions=np.full_like(planned.positions, np.nan))
        return planned

    engine = engine_of(flight2.scenario)  # before the patch: its start-up plan calls plan_step too
    monkeypatch.setattr(plan_engine, "plan_step", nan_on_third)
    got = [plan_engine.handle_line(engine, json.dumps(m), n) for n, m in enumerate(msgs[:3] + msgs[2:], start=1)]
    monkeypatch.setattr(plan_engine, "plan_step", real)
    assert json.loads(got[2]) == {
        "error": "line 3: waypoints: not finite after this observation (the observation is ignored)"
    }
    reference = engine_of(flight2.scenario)
    want = [plan_engine.handle_line(reference, json.dumps(m), 0) for m in msgs]
    assert got[:2] + got[3:] == want


def test_plan_without_origin_gives_local_answers_and_rejects_lat_lon(tmp_path):
    start = {
        "uavs": [{"id": 1, "x": 0.0, "y": 0.0, "heading": 90.0}, {"id": 2, "lat": 47.0, "lon": 8.0, "heading": 90.0}]
    }
    local = {
        "uavs": [{"id": 1, "x": 0.0, "y": 0.0, "heading": 90.0}, {"id": 2, "x": 2000.0, "y": 0.0, "heading": 90.0}]
    }
    code, out, _err = invoke(["plan", "default"], stdin=json.dumps(start) + "\n" + json.dumps(local) + "\n")
    assert code == 0
    first, second = (json.loads(line) for line in out.splitlines())
    assert first == {"error": "line 1: uavs[1].lat: lat/lon need a scenario with an [origin]"}
    assert second["k"] == 0 and "lat" not in second["estimate"] and "lat" not in second["waypoints"][0]
    assert second["estimate"] == {"x": 5000.0, "y": 5000.0} and second["covariance"] == [[9e6, 0.0], [0.0, 9e6]]


@pytest.mark.parametrize("method", ["iekf", "ukf", "pf"])
def test_plan_reproduces_run_with_every_estimator(tmp_path, method):
    # the engine uses the scenario's estimator (and its gate), like `foxhunt run`
    # (the IEKF iterated to convergence: a stop on a 1 mm step would let rounding decide the count)
    extra = f'\n[estimator]\nmethod = "{method}"\ngate = 0.999\nparticles = 300\niterations = 100\ntolerance = 1e-9\n'
    flight = SimulatedFlight(tmp_path, scenario_text(duration=30.0, extra=extra))
    answers = drive(flight, [json.dumps(m) for m in messages(flight)])
    # The TOAs' round trip through trajectory.csv perturbs z by ~1e-9 relative. The UKF and
    # the PF (whose resampling decisions it could in principle flip; here it does not) agree
    # to 1e-9 m; the IEKF's damped Gauss-Newton path (halvings are discrete) moves by up to
    # 2.4e-4 m on this run, so it gets 1 mm and 1e-6 relative.
    if method == "iekf":
        check_reproduces(flight, answers, atol_m=1e-3, atol_deg=1e-4, cov_rtol=1e-6)
    else:
        check_reproduces(flight, answers, atol_m=1e-6)


def test_plan_reproduces_run_with_range_dependent_noise(tmp_path):
    # the engine's filter and planner use the scenario's noise model, as `foxhunt run`;
    # the flight's TOA errors grow with the range as the run's do
    text = scenario_text(duration=30.0)
    assert text.count("sigma_toa = 1e-8          # s") == 1
    flight = SimulatedFlight(
        tmp_path,
        text.replace(
            "sigma_toa = 1e-8          # s", "sigma_toa = 1e-8\npath_loss_exponent = 4.0\nreference_range = 8000.0"
        ),
    )
    d = flight.pos[1:, :, :2] - np.array(flight.truth)
    r = np.sqrt(np.sum(d * d, axis=-1) + (flight.pos[1:, :, 2] - flight.z_e) ** 2)
    flight.noise = flight.noise * (r / 8000.0) ** 2.0
    answers = drive(flight, [json.dumps(m) for m in messages(flight)])
    check_reproduces(flight, answers, atol_m=1e-6)


@pytest.mark.parametrize("method", ["gsf", "ekf"])
def test_plan_reproduces_run_with_a_modelled_gnss_bias(tmp_path, method):
    # the engine carries the bias states (estimators.gnss_bias) as `foxhunt run` does; the run measured at
    # the true positions, the reported ones minus its GNSS errors (sim.sensor_errors, run 0's stream)
    errors = "max_turn_rate = 6.0\nposition_std = 2.0\nposition_bias_std = 8.0\nposition_bias_tau = 60.0"
    text = scenario_text(duration=30.0, extra=f'\n[estimator]\nmethod = "{method}"\n')
    assert text.count("max_turn_rate = 6.0") == 2
    flight = SimulatedFlight(tmp_path, text.replace("max_turn_rate = 6.0", errors))
    pr = problem_from_scenario(load_scenario(flight.scenario))
    pe = pr.world.position_errors
    assert pe is not None and pr.estimation.bias is not None
    offsets = sensor_errors.draw_offsets(pr.seed, np.array([0]), flight.k, pr.dt, pe)[0]  # (K, N, 2)
    reported = flight.pos.copy()
    flight.pos[1:, :, :2] -= offsets  # where the UAVs were, for the TOAs
    lines = []
    for k, msg in enumerate(messages(flight)):
        if k:
            for u in msg["uavs"]:  # the positions as reported
                u["x"], u["y"] = reported[k, u["id"] - 1, :2]
        lines.append(json.dumps(msg))
    flight.pos = reported
    answers = drive(flight, lines)
    check_reproduces(flight, answers, atol_m=1e-6)


# -- the three pieces ----------------------------------------------------------------------
def engine_of(scenario) -> PlanEngine:
    """The engine `foxhunt plan SCENARIO` runs."""
    sc = load_scenario(scenario)
    return PlanEngine(problem_from_scenario(sc), sc.planner.method, sc.planner.criterion, sc.geodetic_origin())


def observations(flight: SimulatedFlight, geodetic: bool = False) -> list[Observation]:
    """What messages(flight) says, built without JSON (the fixes from pyproj if geodetic)."""
    tr, origin = enu_transformer(), geodesy.Origin(*ORIGIN)
    out = []
    for k in range(flight.k + 1):
        pos, psi = flight.pos[k], np.radians(flight.heading[k])
        toa, t = (np.array(flight.toa(k)) if k else None), float(flight.rows[k]["t"])
        if geodetic:
            lon, lat, alt = tr.transform(pos[:, 0], pos[:, 1], pos[:, 2], direction="INVERSE")
            out.append(Observation.from_geodetic(lat, lon, psi, origin, pos[:, 2], alt=alt, toa=toa, t=t))
        else:
            out.append(Observation(pos[:, :2], psi, pos[:, 2], toa, t))
    return out


def test_parse_message_of_local_states():
    msg = {
        "t": 3.5,
        "toa": [2e-5, None, 3e-5],
        "uavs": [
            {"id": 3, "x": -1.5, "y": 2.0, "heading": 180.0, "z": 650.0},
            {"id": 1, "x": 10.0, "y": -20.0, "heading": 90.0},
            {"id": 2, "x": 0, "y": 7, "heading": -45},
        ],
    }
    obs = parse_message(msg, 3, np.array([1000.0, 1100.0, 900.0]), None)
    assert obs.t == 3.5 and obs.n_uav == 3
    np.testing.assert_array_equal(obs.positions, [[10.0, -20.0], [0.0, 7.0], [-1.5, 2.0]])
    np.testing.assert_array_equal(obs.headings, np.radians([90.0, -45.0, 180.0]))
    np.testing.assert_array_equal(obs.altitudes, [1000.0, 1100.0, 650.0])  # the scenario's where no z
    np.testing.assert_array_equal(obs.toa, [2e-5, np.nan, 3e-5])
    bare = parse_message({"uavs": msg["uavs"]}, 3, np.array([1000.0, 1100.0, 900.0]), None)
    assert bare.toa is None and bare.t is None


def test_parse_message_of_geodetic_states_against_pyproj():
    tr, origin = enu_transformer(), geodesy.Origin(*ORIGIN)
    default = np.array([1000.0, 1200.0])
    # UAV 1 reports its ellipsoidal height; UAV 2, 9 km out, none: it is taken at the
    # ellipsoid height origin + its scenario altitude, and keeps that altitude (not the up
    # coordinate pyproj gives there, lower by the curvature drop).
    lon1, lat1, alt1 = tr.transform(1500.0, -2500.0, 987.5, direction="INVERSE")
    lat2, lon2 = 47.05, 8.09
    msg = {
        "uavs": [
            {"id": 2, "lat": lat2, "lon": lon2, "heading": 10.0},
            {"id": 1, "lat": lat1, "lon": lon1, "alt": alt1, "heading": 20.0},
        ]
    }
    obs = parse_message(msg, 2, default, origin)
    e2, n2, u2 = tr.transform(lon2, lat2, ORIGIN[2] + default[1])
    np.testing.assert_allclose(obs.positions, [[1500.0, -2500.0], [e2, n2]], rtol=0, atol=1e-6)
    assert obs.altitudes[0] == pytest.approx(987.5, abs=1e-6) and obs.altitudes[1] == default[1]
    assert default[1] - u2 > 5.0  # the drop the default altitude leaves out
    np.testing.assert_array_equal(obs.headings, np.radians([20.0, 10.0]))
    # the same conversion for a whole fleet at once (alt NaN: not reported), as a MAVLink adapter would
    s, alt = local_state([lat1, lat2], [lon1, lon2], [alt1, np.nan], origin, default)
    np.testing.assert_allclose(s, obs.positions, rtol=0, atol=1e-9)
    np.testing.assert_allclose(alt, obs.altitudes, rtol=0, atol=1e-9)
    fleet = Observation.from_geodetic(
        [lat1, lat2], [lon1, lon2], np.radians([20.0, 10.0]), origin, default, alt=[alt1, np.nan]
    )
    np.testing.assert_allclose(fleet.positions, obs.positions, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(fleet.altitudes[1], default[1])


GOOD_OBSERVATION: dict[str, Any] = {
    "positions": np.zeros((2, 2)),
    "headings": np.zeros(2),
    "altitudes": np.full(2, 1000.0),
}


def test_observation_is_read_only():
    obs = Observation(**GOOD_OBSERVATION, toa=np.array([1e-5, 2e-5]))
    with pytest.raises(ValueError):
        obs.positions[0, 0] = 1.0  # a copy of the caller's array, read-only
    assert GOOD_OBSERVATION["positions"].flags.writeable


@pytest.mark.parametrize(
    "change",
    [
        {"positions": np.zeros((2, 3))},
        {"headings": np.zeros(3)},
        {"altitudes": [1000.0, np.nan]},
        {"toa": [1e-5]},
        {"toa": [1e-5, np.inf]},
        {"toa": [1e-5, np.nan]},
        {"t": np.nan},
    ],
)
def test_observation_checks_its_arrays(change):
    with pytest.raises(ValueError, match=f"^{next(iter(change))}: "):
        Observation(**{**GOOD_OBSERVATION, **change})


def check_commands(flight: SimulatedFlight, commands: list[Command], atol_m: float, atol_deg: float = 1e-8) -> None:
    """Commands against the run, as check_reproduces does for the JSON answers (and its tolerances)."""
    assert len(commands) == flight.k + 1
    for k, cmd in enumerate(commands):
        assert cmd.k == k and cmd.t == float(flight.rows[k]["t"]) and cmd.measured == (k > 0)
        np.testing.assert_allclose(cmd.estimate, flight.est[k], rtol=1e-12, atol=atol_m)
        np.testing.assert_allclose(cmd.covariance, flight.cov[k], rtol=1e-9, atol=0)
        if k == flight.k:
            continue
        nxt = flight.rows[k + 1]
        np.testing.assert_allclose(cmd.waypoints, flight.pos[k + 1, :, :2], rtol=0, atol=atol_m)
        np.testing.assert_array_equal(cmd.altitudes, flight.pos[k + 1, :, 2])
        np.testing.assert_allclose(np.degrees(cmd.headings), flight.heading[k + 1], rtol=0, atol=atol_deg)
        assert cmd.criterion == pytest.approx(float(nxt["criterion"]), rel=1e-8)
        assert cmd.flags == (("infeasible",) if nxt["flags"] else ())


@pytest.mark.parametrize("geodetic", [False, True])
def test_step_on_observations_reproduces_run(flight2, geodetic):
    engine = engine_of(flight2.scenario)
    commands = [engine.step(obs) for obs in observations(flight2, geodetic)]
    check_commands(flight2, commands, atol_m=1e-6, atol_deg=1e-7 if geodetic else 1e-8)


def test_step_on_observations_reproduces_run_three_uavs_with_constraints(flight3):
    engine = engine_of(flight3.scenario)
    check_commands(flight3, [engine.step(obs) for obs in observations(flight3)], atol_m=1e-6)


def test_serialize_of_step_of_parse_is_the_plan_answer(flight3):
    msgs = messages(flight3, geodetic=True)
    msgs[1]["toa"][0] = None  # a UAV that heard nothing
    msgs[2].pop("t")
    lines = [json.dumps(m) for m in msgs]
    code, out, err = invoke(["plan", str(flight3.scenario)], stdin="\n".join(lines) + "\n")
    assert code == 0 and err == ""
    engine = engine_of(flight3.scenario)
    pb = engine.problem
    mine = []
    for line in lines:
        obs = parse_message(json.loads(line), pb.n_uav, pb.world.fleet.altitude, engine.origin)
        mine.append(json.dumps(serialize(engine.step(obs), engine.origin, pb.world.emitter_altitude), allow_nan=False))
    assert mine == out.splitlines()
    first, third = json.loads(mine[0]), json.loads(mine[2])
    assert list(first) == [
        "k",
        "t",
        "measured",
        "estimate",
        "covariance",
        "ellipse95",
        "waypoints",
        "criterion",
        "fit",
        "flags",
    ]
    assert "t" not in third and list(first["estimate"]) == ["x", "y", "lat", "lon"]
    assert list(first["waypoints"][0]) == ["id", "x", "y", "z", "heading", "lat", "lon", "alt"]


def test_failed_step_leaves_the_engine_unchanged(flight2, tmp_path, monkeypatch):
    # A gated particle filter: its state holds the generators it draws from, its gate a count.
    path = tmp_path / "pf.toml"
    path.write_text(
        flight2.scenario.read_text(encoding="utf-8")
        + '\n[estimator]\nmethod = "pf"\nparticles = 200\ngate = 0.9\ngate_patience = 2\n',
        encoding="utf-8",
    )
    obs = observations(flight2)[:8]
    # 900 m late: an outlier, but possible (3e-5 s, 9 km, would be impossible)
    assert obs[3].toa is not None
    obs[3] = Observation(obs[3].positions, obs[3].headings, obs[3].altitudes, obs[3].toa + [0.0, 3e-6], obs[3].t)
    reference = engine_of(path)
    want = [reference.step(o) for o in obs]
    assert want[3].flags == ("rejected",)  # an outlier: a second rejection in a row would restart
    engine = engine_of(path)
    got = [engine.step(o) for o in obs[:3]]
    three = Observation(np.zeros((3, 2)), np.zeros(3), np.full(3, 1000.0))
    with pytest.raises(ValueError, match="observation: has 3 UAVs, the scenario 2"):
        engine.step(three)
    with pytest.raises(TypeError):
        engine.step(json.loads(json.dumps(messages(flight2)[3])))  # a message, not an Observation
    # A failure inside the planner, after the gate took in an outlier and the filter drew.
    real = plan_engine.plan_step

    def fail_after(*args):
        real(*args)
        raise RuntimeError("planner failed")

    monkeypatch.setattr(plan_engine, "plan_step", fail_after)
    with pytest.raises(RuntimeError):
        engine.step(obs[3])
    monkeypatch.setattr(plan_engine, "plan_step", real)
    assert engine.k == 3
    got += [engine.step(o) for o in obs[3:]]
    for a, b in zip(got, want):
        assert a.k == b.k and a.flags == b.flags and a.criterion == b.criterion
        for name in ("estimate", "covariance", "waypoints", "headings"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_plan_reproduces_run_with_the_mission_planner(tmp_path):
    """`plan` steps the whole-mission planner as `run` does (its plan kept from answer to answer);
    the TOAs' round trip through trajectory.csv moves the estimate's last bits, which the
    optimizer's accept/refuse decisions may amplify (more with its 24 iterations per step than
    with 8, which kept it within 1 mm and 1e-4 deg; with the localization deadline one step of
    this flight differs by 0.012 deg, estimates within 5e-10 m, decaying to 1e-5 deg in 4 steps):
    1 cm and 0.03 deg."""
    text = scenario_text(duration=20.0).replace('method = "gradient"', 'method = "mission"')
    flight = SimulatedFlight(tmp_path, text)
    answers = drive(flight, [json.dumps(m) for m in messages(flight)])
    check_reproduces(flight, answers, atol_m=1e-2, atol_deg=3e-2, cov_rtol=1e-6)


def test_the_live_engine_is_built_without_the_truth(flight2, monkeypatch):
    """`plan` hands its engine a world without the emitter's true position (a real flight has none;
    that plan still reproduces run is checked above), and a simulation refuses such a world."""
    seen = []
    real = plan_engine.PlanEngine.__init__

    def spy(self, problem, *args, **kwargs):
        seen.append(problem)
        real(self, problem, *args, **kwargs)

    monkeypatch.setattr(plan_engine.PlanEngine, "__init__", spy)
    lines = [json.dumps(m) for m in messages(flight2)]
    assert len(drive(flight2, lines)) == len(lines)
    assert len(seen) == 1 and seen[0].world.truth is None
    with pytest.raises(ValueError, match="no truth"):
        simulate(seen[0], "gradient", "D", [0])
