"""`foxhunt plan`: driven by a simulated flight it reproduces `foxhunt run`; bad lines are
answered with an error naming the field and change nothing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from _flight import THREE_UAVS, SimulatedFlight, enu_transformer, invoke, scenario_text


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


def check_reproduces(flight: SimulatedFlight, answers: list[dict], atol_m: float, atol_deg: float = 1e-9,
                     cov_rtol: float = 1e-9) -> None:  # fmt: skip
    """Every answer against the run: measured on 300 steps, local states agree to 3e-9 m
    (estimates), 1.5e-10 m (waypoints), 2.3e-10 deg; geodetic ones to 3.3e-8 m, 2e-8 m, 1.6e-9 deg."""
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
        np.testing.assert_allclose([[w["lat"], w["lon"]] for w in wps],
                                   [[float(nxt[f"uav{i}_lat"]), float(nxt[f"uav{i}_lon"])] for i in range(1, flight.n + 1)],
                                   rtol=0, atol=max(1e-11, 1e-5 * atol_m))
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
    text = text.replace("# no_fly = [{ center = [3000.0, 4000.0], radius = 800.0 }]",
                        "no_fly = [{ center = [3000.0, 4000.0], radius = 800.0 }]")
    return SimulatedFlight(tmp_path_factory.mktemp("f3"), text)


def test_plan_reproduces_run_two_uavs(flight2):
    answers = drive(flight2, [json.dumps(m) for m in messages(flight2)])
    check_reproduces(flight2, answers, atol_m=1e-6)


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
    ('[1, 2]', "line {n}: message: must be a JSON object"),
    ('{"uavs": 3}', "line {n}: uavs: must be a list"),
    ('{"uavs": [], "toa": null}', "line {n}: uavs: must list all 2 UAVs, got 0"),
    ('{"uavs": [{"id": 1, "x": 0, "y": 0, "heading": 90}, {"id": 3, "x": 0, "y": 0, "heading": 90}]}',
     "line {n}: uavs[1].id: must be a UAV id 1..2, got 3"),
    ('{"uavs": [{"id": 1, "x": 0, "y": 0, "heading": 90}, {"id": 1, "x": 0, "y": 0, "heading": 90}]}',
     "line {n}: uavs[1].id: UAV 1 is listed twice"),
    ('{"uavs": [{"id": 1, "x": 0, "y": 0}, {"id": 2, "x": 0, "y": 0, "heading": 90}]}', "line {n}: uavs[0].heading: missing"),
    ('{"uavs": [{"id": 1, "x": "a", "y": 0, "heading": 9}, {"id": 2, "x": 0, "y": 0, "heading": 90}]}',
     'line {n}: uavs[0].x: must be a finite number, got "a"'),
    ('{"uavs": [{"id": 1, "x": 0, "y": 0, "heading": 9, "speed": 3}, {"id": 2, "x": 0, "y": 0, "heading": 90}]}',
     "line {n}: uavs[0].speed: unknown field"),
    ('{"uavs": [{"id": 1, "x": 0, "y": 0, "heading": 9}, {"id": 2, "x": 0, "y": 0, "heading": 90}], "toa": [1e-5]}',
     "line {n}: toa: must be a list of 2 TOAs"),
    ('{"uavs": [{"id": 1, "x": 0, "y": 0, "heading": 9}, {"id": 2, "x": 0, "y": 0, "heading": 90}], "toa": [1e-5, null]}',
     "line {n}: toa: need TOAs from at least two UAVs"),
    ('{"uavs": [{"id": 1, "x": 0, "y": 0, "heading": 9}, {"id": 2, "x": 0, "y": 0, "heading": 90}], "toa": [1e-5, NaN]}',
     "line {n}: toa[1]: must be a finite number, got NaN"),
    ('{"uav": []}', "line {n}: uav: unknown field"),
]


def test_bad_lines_get_an_error_naming_the_field_and_change_nothing(flight2):
    good = [json.dumps(m) for m in messages(flight2)][:len(BAD_LINES) + 2]
    lines, expected = [], []  # expected: the error's start, or None for a good line's answer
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


def test_plan_without_origin_gives_local_answers_and_rejects_lat_lon(tmp_path):
    start = {"uavs": [{"id": 1, "x": 0.0, "y": 0.0, "heading": 90.0}, {"id": 2, "lat": 47.0, "lon": 8.0, "heading": 90.0}]}
    local = {"uavs": [{"id": 1, "x": 0.0, "y": 0.0, "heading": 90.0}, {"id": 2, "x": 2000.0, "y": 0.0, "heading": 90.0}]}
    code, out, err = invoke(["plan", "default"], stdin=json.dumps(start) + "\n" + json.dumps(local) + "\n")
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
