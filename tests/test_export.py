"""`foxhunt run` with an [origin]: latitude/longitude columns and summary keys, and the
QGroundControl mission plans (--qgc-plan) checked against the .plan format's required fields
and the mission rules (thinned waypoints, acceptance radius, fence margin, home above sea level)."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from _flight import ORIGIN, enu_transformer, invoke, read_rows, scenario_text
from foxhunt import geoid
from foxhunt.outputs import waypoint_missions as mission_mod
from foxhunt.outputs.files import trajectory_columns

NO_FLY = "no_fly = [{ center = [3000.0, 4000.0], radius = 800.0 }]"
AREA = "area = [[-5000.0, -5000.0], [20000.0, 20000.0]]"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("qgc")
    text = scenario_text(duration=30.0).replace(f"# {NO_FLY}", NO_FLY).replace(f"# {AREA}", AREA)
    (d / "s.toml").write_text(text)
    code, _out, err = invoke(["run", str(d / "s.toml"), "--out", str(d / "out"), "--qgc-plan"])
    assert code == 0, err
    return d / "out"


def strict_json(path):
    def no_constant(name):
        raise ValueError(f"{path.name}: {name} is not JSON")

    return json.loads(path.read_text(), parse_constant=no_constant)


def test_trajectory_gains_lat_lon_columns_after_the_spec_ones(run_dir):
    header = (run_dir / "trajectory.csv").read_text().splitlines()[0].split(",")
    spec = trajectory_columns(2)
    assert header[: len(spec)] == spec  # the SPEC's columns, untouched, first
    assert header[len(spec) :] == ["uav1_lat", "uav1_lon", "uav2_lat", "uav2_lon", "est_lat", "est_lon"]
    tr = enu_transformer()
    for r in read_rows(run_dir / "trajectory.csv"):
        for i in (1, 2):
            lon, lat, _ = tr.transform(
                float(r[f"uav{i}_x"]), float(r[f"uav{i}_y"]), float(r[f"uav{i}_z"]), direction="INVERSE"
            )
            assert (float(r[f"uav{i}_lat"]), float(r[f"uav{i}_lon"])) == pytest.approx((lat, lon), abs=1e-11)
        lon, lat, _ = tr.transform(float(r["est_x"]), float(r["est_y"]), 0.0, direction="INVERSE")
        assert (float(r["est_lat"]), float(r["est_lon"])) == pytest.approx((lat, lon), abs=1e-11)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["final_estimate_lat"] == float(r["est_lat"]) and summary["final_estimate_lon"] == float(r["est_lon"])
    assert summary["qgc_plans"] == ["uav1.plan", "uav2.plan"]
    assert summary["scenario"]["origin"] == {"latitude": 47.0, "longitude": 8.0, "altitude": 400.0}


def planned_track(rows, uav):
    return np.array([[float(r[f"uav{uav}_x"]), float(r[f"uav{uav}_y"])] for r in rows])


@pytest.mark.parametrize("uav", [1, 2])
def test_qgc_plan_has_the_required_fields(run_dir, uav):
    plan = strict_json(run_dir / f"uav{uav}.plan")
    # Top level (QGC plan file format, version 1), and foxhunt's own record of the settings.
    assert plan["fileType"] == "Plan" and plan["version"] == 1 and isinstance(plan["groundStation"], str)
    assert set(plan) == {"fileType", "version", "groundStation", "mission", "geoFence", "rallyPoints", "foxhunt"}
    info = plan["foxhunt"]
    assert "above mean sea level" in info["heights"]
    radius = 40.0 / np.deg2rad(6.0)  # the default scenario's turn radius, 382 m
    assert info["waypoint_spacing"] == pytest.approx(radius, rel=1e-12)
    assert info["acceptance_radius"] == pytest.approx(radius / 4, rel=1e-12) == info["fence_margin"]
    mission = plan["mission"]
    assert mission["version"] == 2
    for key in ("firmwareType", "vehicleType"):
        assert isinstance(mission[key], int) and not isinstance(mission[key], bool)
    assert mission["cruiseSpeed"] == 40.0 and mission["hoverSpeed"] > 0
    home = mission["plannedHomePosition"]
    assert isinstance(home, list) and len(home) == 3 and all(isinstance(v, float) for v in home)
    rows = read_rows(run_dir / "trajectory.csv")
    lat0, lon0 = float(rows[0][f"uav{uav}_lat"]), float(rows[0][f"uav{uav}_lon"])
    # home: the start at the origin's height, above mean sea level (EGM96 N = 48.39 m at 47 N 8 E)
    assert home[:2] == [lat0, lon0] and home[2] == pytest.approx(ORIGIN[2] - 48.39, abs=0.05)
    assert home[2] == pytest.approx(ORIGIN[2] - float(geoid.undulation(lat0, lon0)), abs=1e-9)
    # the waypoints: the planned track thinned to one every waypoint_spacing metres along it
    idx = mission_mod.thin(planned_track(rows, uav), info["waypoint_spacing"], [[3000.0, 4000.0]], [800.0])
    items = mission["items"]
    assert len(items) == len(idx) == info["waypoints"] and 2 <= len(idx) < 30 and idx[-1] == 30
    for j, (item, k) in enumerate(zip(items, idx), start=1):
        row = rows[k]
        assert item["type"] == "SimpleItem" and item["autoContinue"] is True
        assert (
            item["command"] == 16 and item["frame"] == 3 and item["doJumpId"] == j
        )  # NAV_WAYPOINT, GLOBAL_RELATIVE_ALT
        p = item["params"]
        assert len(p) == 7 and all(v is None or isinstance(v, (int, float)) for v in p[:4])
        assert p[:4] == [0, info["acceptance_radius"], 0, None]
        assert p[4:] == [float(row[f"uav{uav}_lat"]), float(row[f"uav{uav}_lon"]), float(row[f"uav{uav}_z"])]
    # Geofence: the no-fly circle keeps out, the area keeps in, each fence_margin beyond the
    # planner's limits (the circle shrunk, the box grown); rally points empty.
    m = info["fence_margin"]
    fence = plan["geoFence"]
    assert fence["version"] == 2 and plan["rallyPoints"] == {"version": 2, "points": []}
    tr = enu_transformer()
    (circle,) = fence["circles"]
    lon, lat, _ = tr.transform(3000.0, 4000.0, 0.0, direction="INVERSE")
    assert circle["inclusion"] is False and circle["version"] == 1
    assert circle["circle"]["center"] == pytest.approx([lat, lon], abs=1e-11)
    assert circle["circle"]["radius"] == pytest.approx(800.0 - m, rel=1e-12)
    (poly,) = fence["polygons"]
    assert poly["inclusion"] is True and poly["version"] == 1 and len(poly["polygon"]) == 4
    corners = [
        tr.transform(x, y, 0.0, direction="INVERSE")[1::-1]
        for x, y in [(-5000 - m, -5000 - m), (20000 + m, -5000 - m), (20000 + m, 20000 + m), (-5000 - m, 20000 + m)]
    ]
    np.testing.assert_allclose(poly["polygon"], corners, rtol=0, atol=1e-11)


def test_waypoints_are_a_spacing_apart_on_the_ground(run_dir):
    # Consecutive mission waypoints (and the start before them) are the planned positions
    # given; their latitude/longitude are the nadir of points at the UAV's ellipsoidal height
    # h (origin 400 m + altitude 1000 m), so on the WGS-84 ellipsoid (pyproj's geodesic, not
    # the package's frame) they are d R / (R + h) apart, d their local distance and R the
    # radius of curvature, 6.367e6 to 6.389e6 m at 47 deg: a ratio 1 - 2.195e-4 to within
    # 1e-6 (the tangent plane's departure over 2 km is ~1e-7). d is at least the spacing
    # along a track whose turns are limited to the turn radius r = spacing: a chord of an arc
    # of length r on a circle of radius r is 2 r sin(1/2) = 0.959 r.
    from pyproj import Geod

    geod = Geod(ellps="WGS84")
    plan = strict_json(run_dir / "uav1.plan")
    rows = read_rows(run_dir / "trajectory.csv")
    track = planned_track(rows, 1)
    spacing = plan["foxhunt"]["waypoint_spacing"]
    idx = [0, *mission_mod.thin(track, spacing, [[3000.0, 4000.0]], [800.0])]
    ll = [[float(rows[0]["uav1_lat"]), float(rows[0]["uav1_lon"])]] + [
        it["params"][4:6] for it in plan["mission"]["items"]
    ]
    for (a, b), (pa, pb) in zip(itertools.pairwise(idx), itertools.pairwise(ll)):
        d = float(np.linalg.norm(track[b] - track[a]))
        assert d >= 0.95 * spacing
        assert geod.inv(pa[1], pa[0], pb[1], pb[0])[2] == pytest.approx(d * (1.0 - 1400.0 / 6.378e6), rel=3e-6)


def test_qgc_plan_needs_an_origin(tmp_path):
    code, out, err = invoke(["run", "default", "--out", str(tmp_path / "o"), "--qgc-plan"])
    assert code == 2 and out == ""
    assert err == "foxhunt: error: default: --qgc-plan needs an [origin] table (latitude, longitude, altitude)\n"
    assert not (tmp_path / "o").exists()
    code, out, err = invoke(["run", "default", "--out", str(tmp_path / "o"), "--kml"])
    assert code == 2 and out == ""
    assert err == "foxhunt: error: default: --kml needs an [origin] table (latitude, longitude, altitude)\n"
    assert not (tmp_path / "o").exists()
