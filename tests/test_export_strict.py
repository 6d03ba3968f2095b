"""Field-ready files, checked with the software users open them in.

- every KML foxhunt writes (`locate.kml`, `run --kml`'s `trajectory.kml`) parses with fastkml
  in its default strict mode, which validates against the OGC KML 2.2 schema;
- `locate.geojson` passes the `geojson` package's validation;
- every item of every `run --qgc-plan` mission goes through pymavlink's MISSION_ITEM_INT
  encoding and decoding unchanged, with the commands and frames MAVLink defines;
- the missions are flyable by the rules of foxhunt.outputs.waypoint_missions (spacing, acceptance
  radius, fence margin, takeoff and return), and bad `[mission]` keys are one-line errors;
- `locate.png` shows the tracks, the emissions used and not used, the estimate and its ellipse.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import re
import struct
from importlib import resources

import numpy as np
import pytest

from _flight import ORIGIN_TOML, SimulatedFlight, invoke, read_rows, scenario_text, write_log
from foxhunt import geoid
from foxhunt.outputs import export, waypoint_missions

fastkml = pytest.importorskip("fastkml")
geojson = pytest.importorskip("geojson")
mavlink = pytest.importorskip("pymavlink.dialects.v20.common")

MISSION = "\n[mission]\ntakeoff = true\ntakeoff_altitude = 60.0\nreturn_to_launch = true\n"


@pytest.fixture(scope="module")
def located(tmp_path_factory):
    """`foxhunt locate` of a simulated 40 s flight, one emission's TOA made 1 s late (impossible)."""
    d = tmp_path_factory.mktemp("strict-locate")
    flight = SimulatedFlight(d, scenario_text(duration=40.0))
    rows = flight.log_rows()
    rows[20][5] += 1.0  # the emission of step 11, UAV 1: 300 000 km of excess path
    log = write_log(d / "log.csv", rows)
    code, out, err = invoke(["locate", str(log), "--scenario", str(flight.scenario), "--out", str(d / "out")])
    assert code == 0, err
    assert "1 physically impossible" in out and "locate.png" in out
    return d / "out"


@pytest.fixture(scope="module")
def tight_run(tmp_path_factory):
    """`run --qgc-plan --kml` of the built-in `tight` (a no-fly circle, an area the UAVs ride
    along, 2 deg/s turns) with an origin, takeoff and return-to-launch."""
    d = tmp_path_factory.mktemp("strict-run")
    text = resources.files("foxhunt").joinpath("scenarios/tight.toml").read_text(encoding="utf-8")
    (d / "tight.toml").write_text(text + ORIGIN_TOML + MISSION, encoding="utf-8")
    code, _out, err = invoke(
        ["run", str(d / "tight.toml"), "--out", str(d / "out"), "--qgc-plan", "--kml", "--no-progress"]
    )
    assert code == 0, err
    return d / "out"


def kml_files(located, tight_run):
    return [located / "locate.kml", tight_run / "trajectory.kml"]


# --- KML: fastkml strict mode (the KML 2.2 schema) ------------------------------------------


@pytest.mark.parametrize("which", ["locate.kml", "trajectory.kml"])
def test_every_kml_parses_in_fastkml_strict_mode(located, tight_run, which):
    path = (located if which == "locate.kml" else tight_run) / which
    doc = fastkml.KML.parse(path)  # strict=True by default: validated against ogckml22.xsd
    assert fastkml.validator.validate(file_to_validate=path) is True
    (document,) = doc.features
    marks = list(document.features)
    assert [m.name for m in marks] == ["UAV 1", "UAV 2", "emitter estimate", "95 % error ellipse"]
    assert "above mean sea level" in document.description


def test_strict_mode_rejects_the_old_element_order(located, tmp_path):
    """The test can fail: description after styleUrl (what foxhunt wrote before) is rejected."""
    text = (located / "locate.kml").read_text(encoding="utf-8")
    m = re.search(r"(\s*<description>95[^<]*</description>)(\s*<styleUrl>#estimate</styleUrl>)", text)
    assert m is not None
    bad = tmp_path / "bad.kml"
    bad.write_text(text[: m.start()] + m.group(2) + m.group(1) + text[m.end() :], encoding="utf-8")
    with pytest.raises(AssertionError, match="description"), contextlib.redirect_stdout(io.StringIO()):
        fastkml.KML.parse(bad)  # fastkml also prints the schema error


def test_run_kml_tracks_are_the_missions_heights_above_sea_level(tight_run):
    rows = read_rows(tight_run / "trajectory.csv")
    doc = fastkml.KML.parse(tight_run / "trajectory.kml")
    track = next(iter(doc.features[0].features)).geometry
    coords = np.array(track.coords)  # lon, lat, alt
    lat, lon = np.array([[float(r["uav1_lat"]), float(r["uav1_lon"])] for r in rows]).T
    np.testing.assert_array_equal(coords[:, :2], np.column_stack([lon, lat]))
    # origin 400 m (ellipsoidal) + altitude 1000 m above it, minus the EGM96 undulation (~48.4 m)
    np.testing.assert_allclose(coords[:, 2], 1400.0 - geoid.undulation(lat, lon), atol=1e-9)
    assert 1351.0 < coords[:, 2].min() and coords[:, 2].max() < 1352.5


# --- GeoJSON: the geojson package's validation ------------------------------------------------


def test_locate_geojson_is_valid(located):
    obj = geojson.loads((located / "locate.geojson").read_text(encoding="utf-8"))
    assert isinstance(obj, geojson.FeatureCollection)
    assert obj.is_valid, obj.errors()
    kinds = [f["geometry"]["type"] for f in obj["features"]]
    assert kinds == ["LineString", "LineString", "Point", "Polygon"]
    for f in obj["features"]:
        assert geojson.Feature(**f).is_valid
    # the validation can fail: an open ring is invalid
    ring = obj["features"][3]["geometry"]["coordinates"][0]
    assert not geojson.Polygon([ring[:-1]]).is_valid


# --- QGroundControl plans through pymavlink's MISSION_ITEM_INT --------------------------------


def plans(folder):
    return [json.loads((folder / f"uav{i}.plan").read_text()) for i in (1, 2)]


def test_every_mission_item_survives_mavlinks_mission_item_int(tight_run):
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    known = {mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH}
    for plan in plans(tight_run):
        items, fields = plan["mission"]["items"], export.mission_items_int(plan)
        assert len(fields) == len(items) > 3
        for item, f in zip(items, fields):
            assert f["command"] in known and f["frame"] in (
                mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                mavlink.MAV_FRAME_MISSION,
            )
            msg = mavlink.MAVLink_mission_item_int_message(1, 1, **f)
            decoded = mav.decode(bytearray(msg.pack(mav)))  # raises on an int32 overflow or a bad CRC
            assert decoded.get_type() == "MISSION_ITEM_INT"
            for name in ("seq", "frame", "command", "current", "autocontinue", "x", "y", "mission_type"):
                assert getattr(decoded, name) == f[name], name
            for name in ("param1", "param2", "param3", "param4", "z"):
                want, got = np.float32(f[name]), np.float32(getattr(decoded, name))
                assert (np.isnan(want) and np.isnan(got)) or want == got, name
            if f["frame"] == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT:
                lat, lon = item["params"][4:6]
                assert abs(decoded.x * 1e-7 - lat) <= 0.5e-7 and abs(decoded.y * 1e-7 - lon) <= 0.5e-7
                assert -90 <= lat <= 90 and -180 <= lon <= 180
        # the order: takeoff, the waypoints, return to launch
        cmds = [f["command"] for f in fields]
        assert cmds[0] == mavlink.MAV_CMD_NAV_TAKEOFF and cmds[-1] == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH
        assert set(cmds[1:-1]) == {mavlink.MAV_CMD_NAV_WAYPOINT}
        assert fields[0]["z"] == 60.0 and fields[0]["param1"] == export.TAKEOFF_PITCH


def test_mission_item_int_encoding_can_fail():
    """An item out of MAVLink's ranges does not pack: the check above is not vacuous."""
    mav = mavlink.MAVLink(None)
    plan = export.qgc_plan(np.array([[47.0, 8.0, 100.0]]), [47.0, 8.0, 350.0], 40.0)
    (f,) = export.mission_items_int(plan)
    assert mav.decode(bytearray(mavlink.MAVLink_mission_item_int_message(1, 1, **f).pack(mav))).x == f["x"]
    f["x"] = int(300.0 * 1e7)  # beyond int32
    with pytest.raises(struct.error, match="format requires -2147483648 <= number <= 2147483647"):
        mavlink.MAVLink_mission_item_int_message(1, 1, **f).pack(mav)


def test_tight_missions_are_flyable(tight_run):
    rows = read_rows(tight_run / "trajectory.csv")
    r = 40.0 / np.deg2rad(2.0)  # tight's turn radius, 1146 m
    center, radius = np.array([3000.0, 4000.0]), 1200.0
    (x0, y0), (x1, y1) = (-3000.0, -2000.0), (14000.0, 14000.0)
    for uav, plan in zip((1, 2), plans(tight_run)):
        info = plan["foxhunt"]
        assert info["waypoint_spacing"] == pytest.approx(r) and info["acceptance_radius"] == pytest.approx(r / 4)
        margin = info["fence_margin"]
        track = np.array([[float(q[f"uav{uav}_x"]), float(q[f"uav{uav}_y"])] for q in rows])
        # The planner rides the area's edge (within 5 m for dozens of steps): a fence on the
        # box would be breached by any tracking error. The fence lies `margin` outside it.
        edge = np.min([track[:, 0] - x0, x1 - track[:, 0], track[:, 1] - y0, y1 - track[:, 1]], axis=0)
        assert np.sum(edge < 5.0) > 20 and margin == pytest.approx(r / 4)
        idx = waypoint_missions.thin(track, info["waypoint_spacing"], [center], [radius])
        legs = np.array([track[0], *track[idx]])
        steps = np.linalg.norm(np.diff(legs, axis=0), axis=1)
        assert steps.min() >= 0.95 * info["waypoint_spacing"] and steps.max() <= 1.5 * info["waypoint_spacing"] + 40.0
        # every acceptance circle is clear of the next one
        assert 2 * info["acceptance_radius"] < steps.min()
        # no leg cuts into the no-fly circle; the planned points stay within the legs' reach
        for a, b in itertools.pairwise(legs):
            assert waypoint_missions._segment_distance(a, b, center[None])[0] >= radius
        assert info["max_offset_from_planned_track"] == pytest.approx(waypoint_missions.track_offset(track, idx))
        assert info["max_offset_from_planned_track"] < r * (1 - np.cos(0.75))  # the chord of a 1.5 r arc
        fence = plan["geoFence"]
        assert fence["circles"][0]["circle"]["radius"] == pytest.approx(radius - margin)
        # home: the start at the origin's height, above mean sea level
        home = plan["mission"]["plannedHomePosition"]
        assert home[2] == pytest.approx(400.0 - geoid.undulation(home[0], home[1]), abs=1e-9)


def test_thin_keeps_legs_out_of_a_no_fly_circle():
    # a track hugging a circle of radius 1000 m at 1010 m, 40 m steps: with a 1500 m spacing
    # the straight legs would cut 280 m into it; thinning shortens them instead
    t = np.arange(0, 160) * 40.0 / 1010.0
    track = 1010.0 * np.column_stack([np.cos(t), np.sin(t)])
    idx = waypoint_missions.thin(track, 1500.0, [[0.0, 0.0]], [1000.0])
    legs = np.array([track[0], *track[idx]])
    for a, b in itertools.pairwise(legs):
        assert waypoint_missions._segment_distance(a, b, np.zeros((1, 2)))[0] >= 1000.0 - 1e-9
    free = waypoint_missions.thin(track, 1500.0)  # without the circle: the full spacing
    assert len(free) < len(idx) and idx[-1] == free[-1] == len(track) - 1


def test_thin_on_a_straight_track():
    track = np.column_stack([np.arange(0, 31) * 40.0, np.zeros(31)])  # 1200 m
    np.testing.assert_array_equal(waypoint_missions.thin(track, 400.0), [10, 20, 30])
    np.testing.assert_array_equal(
        waypoint_missions.thin(track, 500.0), [13, 30]
    )  # 1200 = 520 + 680: the end replaces none
    np.testing.assert_array_equal(waypoint_missions.thin(track, 10.0), np.arange(1, 31))  # below a step: every point
    np.testing.assert_array_equal(
        waypoint_missions.thin(track, 1000.0), [30]
    )  # the last 200 m < 500 m: the end replaces it


@pytest.mark.parametrize(
    "keys, message",
    [
        (
            "waypoint_spacing = 400.0\nacceptance_radius = 250.0",
            "mission.acceptance_radius: must be less than half the waypoint_spacing (400 m), got 250",
        ),
        (
            "acceptance_radius = 300.0",
            "mission.acceptance_radius: must be less than half the waypoint spacing of uav[1] (381.972 m, its turn radius), got 300",
        ),
        (
            "fence_margin = 900.0",
            "mission.fence_margin: 900 m leaves nothing of the keep-out circle of "
            "constraints.no_fly[1] (radius 800 m); set a smaller margin",
        ),
        ("spacing = 300.0", "mission.spacing: unknown key"),
        ("takeoff = 1", "mission.takeoff: Input should be a valid boolean"),
        ("fence_margin = -1.0", "mission.fence_margin: Input should be greater than or equal to 0"),
        ("takeoff_altitude = 0.0", "mission.takeoff_altitude: Input should be greater than 0"),
    ],
)
def test_bad_mission_keys_are_one_line_errors(tmp_path, keys, message):
    no_fly = "no_fly = [{ center = [3000.0, 4000.0], radius = 800.0 }]"
    text = scenario_text(duration=5.0).replace(f"# {no_fly}", no_fly) + f"\n[mission]\n{keys}\n"
    (tmp_path / "s.toml").write_text(text, encoding="utf-8")
    code, out, err = invoke(["run", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o"), "--qgc-plan"])
    assert code == 2 and out == "" and err.count("\n") == 1 and "Traceback" not in err
    assert message in err, err
    assert not (tmp_path / "o").exists()


# --- locate.png ---------------------------------------------------------------------------------


def test_locate_writes_its_picture(located):
    png = (located / "locate.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


def test_locate_figure_shows_the_emissions_used_and_not():
    from foxhunt.outputs import plots

    tracks = {
        1: np.array([[-5000.0, -8000.0], [-4000.0, -7000.0]]),
        2: np.array([[-3000.0, -8000.0], [-2000.0, -7500.0]]),
    }
    used, unused = np.array([[-5000.0, -8000.0], [-3000.0, -8000.0]]), np.array([[-4000.0, -7000.0]])
    cov = np.array([[900.0, 300.0], [300.0, 400.0]])
    fig = plots.locate_figure(tracks, used, unused, cov, np.array([3.0, -2.0]), "t")
    whole, close = fig.axes
    legend = whole.get_legend()
    assert legend is not None
    labels = [t.get_text() for t in legend.get_texts()]
    assert labels == [
        "UAV 1",
        "UAV 2",
        "fixes of the emissions used (2)",
        "fixes of emissions not used (1)",
        "95 % ellipse",
        "batch MAP",
        "estimate",
    ]
    assert whole.get_xlabel() == "east of the estimate [m]" and whole.get_ylabel() == "north of the estimate [m]"
    half = 1.6 * np.sqrt(5.991464547107979 * np.linalg.eigvalsh(cov)[-1])
    assert close.get_xlim() == pytest.approx((-half, half)) and close.get_ylim() == pytest.approx((-half, half))
