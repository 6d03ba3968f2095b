"""`foxhunt run` with an [origin]: latitude/longitude columns and summary keys, and the
QGroundControl mission plans (--qgc-plan) checked against the .plan format's required fields."""

from __future__ import annotations

import json

import numpy as np
import pytest

from _flight import ORIGIN, enu_transformer, invoke, read_rows, scenario_text
from foxhunt.outputs.files import trajectory_columns

NO_FLY = "no_fly = [{ center = [3000.0, 4000.0], radius = 800.0 }]"
AREA = "area = [[-5000.0, -5000.0], [20000.0, 20000.0]]"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("qgc")
    text = scenario_text(duration=30.0).replace(f"# {NO_FLY}", NO_FLY).replace(f"# {AREA}", AREA)
    (d / "s.toml").write_text(text)
    code, out, err = invoke(["run", str(d / "s.toml"), "--out", str(d / "out"), "--qgc-plan"])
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
    assert header[len(spec):] == ["uav1_lat", "uav1_lon", "uav2_lat", "uav2_lon", "est_lat", "est_lon"]
    tr = enu_transformer()
    for r in read_rows(run_dir / "trajectory.csv"):
        for i in (1, 2):
            lon, lat, _ = tr.transform(float(r[f"uav{i}_x"]), float(r[f"uav{i}_y"]), float(r[f"uav{i}_z"]), direction="INVERSE")
            assert (float(r[f"uav{i}_lat"]), float(r[f"uav{i}_lon"])) == pytest.approx((lat, lon), abs=1e-11)
        lon, lat, _ = tr.transform(float(r["est_x"]), float(r["est_y"]), 0.0, direction="INVERSE")
        assert (float(r["est_lat"]), float(r["est_lon"])) == pytest.approx((lat, lon), abs=1e-11)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["final_estimate_lat"] == float(r["est_lat"]) and summary["final_estimate_lon"] == float(r["est_lon"])
    assert summary["qgc_plans"] == ["uav1.plan", "uav2.plan"]
    assert summary["scenario"]["origin"] == {"latitude": 47.0, "longitude": 8.0, "altitude": 400.0}


@pytest.mark.parametrize("uav", [1, 2])
def test_qgc_plan_has_the_required_fields(run_dir, uav):
    plan = strict_json(run_dir / f"uav{uav}.plan")
    # Top level (QGC plan file format, version 1).
    assert plan["fileType"] == "Plan" and plan["version"] == 1 and isinstance(plan["groundStation"], str)
    assert set(plan) == {"fileType", "version", "groundStation", "mission", "geoFence", "rallyPoints"}
    mission = plan["mission"]
    assert mission["version"] == 2
    for key in ("firmwareType", "vehicleType"):
        assert isinstance(mission[key], int) and not isinstance(mission[key], bool)
    assert mission["cruiseSpeed"] == 40.0 and mission["hoverSpeed"] > 0
    home = mission["plannedHomePosition"]
    assert isinstance(home, list) and len(home) == 3 and all(isinstance(v, float) for v in home)
    rows = read_rows(run_dir / "trajectory.csv")
    assert home == [float(rows[0][f"uav{uav}_lat"]), float(rows[0][f"uav{uav}_lon"]), ORIGIN[2]]
    items = mission["items"]
    assert len(items) == len(rows) - 1 == 30
    for j, (item, row) in enumerate(zip(items, rows[1:]), start=1):
        assert item["type"] == "SimpleItem" and item["autoContinue"] is True
        assert item["command"] == 16 and item["frame"] == 3 and item["doJumpId"] == j  # NAV_WAYPOINT, GLOBAL_RELATIVE_ALT
        p = item["params"]
        assert len(p) == 7 and all(v is None or isinstance(v, (int, float)) for v in p[:4])
        assert p[4:] == [float(row[f"uav{uav}_lat"]), float(row[f"uav{uav}_lon"]), float(row[f"uav{uav}_z"])]
    # Geofence: the no-fly circle keeps out, the area keeps in; rally points empty.
    fence = plan["geoFence"]
    assert fence["version"] == 2 and plan["rallyPoints"] == {"version": 2, "points": []}
    tr = enu_transformer()
    (circle,) = fence["circles"]
    lon, lat, _ = tr.transform(3000.0, 4000.0, 0.0, direction="INVERSE")
    assert circle["inclusion"] is False and circle["version"] == 1
    assert circle["circle"]["center"] == pytest.approx([lat, lon], abs=1e-11) and circle["circle"]["radius"] == 800.0
    (poly,) = fence["polygons"]
    assert poly["inclusion"] is True and poly["version"] == 1 and len(poly["polygon"]) == 4
    corners = [tr.transform(x, y, 0.0, direction="INVERSE")[1::-1] for x, y in
               [(-5000, -5000), (20000, -5000), (20000, 20000), (-5000, 20000)]]
    np.testing.assert_allclose(poly["polygon"], corners, rtol=0, atol=1e-11)


def test_waypoints_are_one_step_apart_on_the_ground(run_dir):
    # Consecutive waypoints are v T = 40 m apart at the UAV's ellipsoidal height h (origin
    # 400 m + altitude 1000 m); their latitude/longitude are its nadir, so on the WGS-84
    # ellipsoid (pyproj's geodesic, not the package's frame) they are 40 R / (R + h) apart,
    # R the radius of curvature along the track, 6.367e6 to 6.389e6 m at 47 deg: a ratio
    # 1 - 2.195e-4 to within 1e-6 (the tangent plane's departure over 2 km is ~1e-7).
    from pyproj import Geod

    geod = Geod(ellps="WGS84")
    items = strict_json(run_dir / "uav1.plan")["mission"]["items"]
    want = 40.0 * (1.0 - 1400.0 / 6.378e6)
    for a, b in zip(items, items[1:]):
        (la1, lo1), (la2, lo2) = a["params"][4:6], b["params"][4:6]
        assert geod.inv(lo1, la1, lo2, la2)[2] == pytest.approx(want, rel=3e-6)


def test_qgc_plan_needs_an_origin(tmp_path):
    code, out, err = invoke(["run", "default", "--out", str(tmp_path / "o"), "--qgc-plan"])
    assert code == 2 and out == ""
    assert err == "foxhunt: error: default: --qgc-plan needs an [origin] table (latitude, longitude, altitude)\n"
    assert not (tmp_path / "o").exists()
