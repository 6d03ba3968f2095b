"""`foxhunt locate`: a log generated from a simulated run gives back the run's estimate;
bad rows are errors naming their line, or skipped and counted; GeoJSON and KML content."""

from __future__ import annotations

import json
import warnings
import xml.etree.ElementTree as ET
from typing import TypeVar

import numpy as np
import pytest
from pyproj import Transformer

from _flight import (
    ORIGIN,
    THREE_UAVS,
    SimulatedFlight,
    enu_transformer,
    invoke,
    scenario_text,
    write_log,
)
from foxhunt import geodesy, geoid
from foxhunt.flight import flightlog
from foxhunt.linalg import CHI2_95_2DOF, inv2

T = TypeVar("T")  # a line of a log: its text, or its cells

KML = "{http://www.opengis.net/kml/2.2}"


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return SimulatedFlight(tmp_path_factory.mktemp("flight"), scenario_text(duration=40.0))


@pytest.fixture(scope="module")
def located(flight, tmp_path_factory):
    d = tmp_path_factory.mktemp("locate")
    log = write_log(d / "log.csv", flight.log_rows())
    code, out, err = invoke(["locate", str(log), "--scenario", str(flight.scenario), "--out", str(d / "out")])
    # After 40 s the EKF is confidently wrong (428 m off, 95 % semi-major axis 137 m: its known
    # early bias), and the fit check says so: one warning line (test_fit.py), exit code 0.
    # (Whether it warns depends on the scenario's estimator, which may change.)
    assert code == 0 and fit_warning_only(err), err
    return d / "out", out


def fit_warning_only(err: str) -> bool:
    """stderr is empty or the one line of locate's fit warning."""
    return err == "" or (
        err.startswith("foxhunt locate: warning: the data do not fit the model") and err.count("\n") == 1
    )


def test_locate_recovers_the_runs_final_estimate(flight, located):
    out, text = located
    res = json.loads((out / "locate.json").read_text())
    # Same EKF on the same data: the TOA differences reproduce z to ~1e-12 m and the fixes,
    # written by pyproj and read by pymap3d, reproduce the positions to ~1e-9 m; measured
    # here: 2e-8 m in the estimate, 4e-12 relative in the covariance.
    np.testing.assert_allclose([res["estimate"]["x"], res["estimate"]["y"]], flight.est[-1], rtol=0, atol=1e-6)
    np.testing.assert_allclose(res["covariance"], flight.cov[-1], rtol=1e-8)
    est_lat, est_lon = float(flight.rows[-1]["est_lat"]), float(flight.rows[-1]["est_lon"])
    assert res["estimate"]["lat"] == pytest.approx(est_lat, abs=1e-11)  # 1e-11 deg ~ 1 um
    assert res["estimate"]["lon"] == pytest.approx(est_lon, abs=1e-11)
    assert res["emissions"] == flight.k and res["skipped_rows"] == 0
    # The 95 % ellipse: semi-axes sqrt(chi2 * eigenvalues), printed with the estimate.
    lam = np.linalg.eigvalsh(flight.cov[-1])
    axes = [res["ellipse95"]["semi_major"], res["ellipse95"]["semi_minor"]]
    assert axes == pytest.approx(np.sqrt(CHI2_95_2DOF * lam[::-1]), rel=1e-8)
    assert f"emitter at {est_lat:.7f}, {est_lon:.7f}" in text
    assert f"semi-axes {res['ellipse95']['semi_major']:.2f} m and {res['ellipse95']['semi_minor']:.2f} m" in text


def test_geojson_has_tracks_estimate_and_ellipse_in_lon_lat_order(flight, located):
    out, _ = located
    fc = json.loads((out / "locate.geojson").read_text())
    assert fc["type"] == "FeatureCollection"
    kinds = [f["properties"]["kind"] for f in fc["features"]]
    assert kinds == ["uav_track", "uav_track", "estimate", "error_ellipse_95"]
    rows = flight.log_rows()
    for f, uid in zip(fc["features"][:2], (1, 2)):
        assert f["geometry"]["type"] == "LineString" and f["properties"]["uav"] == uid
        want = [[r[3], r[2], r[4]] for r in rows if r[1] == uid]  # [lon, lat, alt] (RFC 7946)
        assert f["geometry"]["coordinates"] == want
    point = fc["features"][2]["geometry"]
    res = json.loads((out / "locate.json").read_text())
    assert point["type"] == "Point" and point["coordinates"] == [res["estimate"]["lon"], res["estimate"]["lat"]]
    ring = np.array(fc["features"][3]["geometry"]["coordinates"][0])
    assert fc["features"][3]["geometry"]["type"] == "Polygon"
    assert ring[0].tolist() == ring[-1].tolist() and len(ring) >= 4
    lon, lat = ring[:, 0], ring[:, 1]
    assert 0.5 * np.sum(lon[:-1] * lat[1:] - lon[1:] * lat[:-1]) > 0  # counter-clockwise exterior ring
    # Every vertex lies on the 95 % ellipse of the final covariance (back in the local frame).
    # The ring is drawn at local up z = 0 (the emitter's altitude): find each vertex's
    # height there, then its local x, y (one fixed-point step is ample).
    tr = enu_transformer()
    x, y, _ = tr.transform(lon, lat, np.full(len(lon), ORIGIN[2]))
    h = tr.transform(x, y, np.zeros(len(x)), direction="INVERSE")[2]
    x, y, _ = tr.transform(lon, lat, h)
    d = np.stack([x, y], axis=-1) - [res["estimate"]["x"], res["estimate"]["y"]]
    m2 = np.einsum("pi,ij,pj->p", d, inv2(np.array(res["covariance"])), d)
    np.testing.assert_allclose(m2, CHI2_95_2DOF, rtol=1e-6)


def _find(element: ET.Element, path: str) -> ET.Element:
    found = element.find(path)
    assert found is not None, path
    return found


def _text(element: ET.Element, path: str) -> str:
    text = _find(element, path).text
    assert text is not None, path
    return text


def test_kml_is_kml_2_2_with_the_same_content(located):
    out, _ = located
    root = ET.parse(out / "locate.kml").getroot()
    assert root.tag == f"{KML}kml"
    marks = _find(root, f"{KML}Document").findall(f"{KML}Placemark")
    assert [_text(m, f"{KML}name") for m in marks] == ["UAV 1", "UAV 2", "emitter estimate", "95 % error ellipse"]
    fc = json.loads((out / "locate.geojson").read_text())
    for m, f in zip(marks, fc["features"]):
        geom = _text(m, f".//{KML}coordinates").split()
        coords = [[float(v) for v in c.split(",")] for c in geom]
        want = f["geometry"]["coordinates"]
        want = want[0] if f["geometry"]["type"] == "Polygon" else want
        want = [want] if f["geometry"]["type"] == "Point" else want
        if f["properties"]["kind"] == "uav_track":
            # the GeoJSON's heights are ellipsoidal (RFC 7946), the KML's above mean sea level
            # (altitudeMode absolute): they differ by the EGM96 undulation, 48.39 m at 47 N 8 E
            assert f["properties"]["height"] == "m above the WGS-84 ellipsoid"
            lon, lat, h = np.array(want).T
            np.testing.assert_allclose(np.array(coords)[:, 2], h - geoid.undulation(lat, lon), rtol=0, atol=1e-9)
            np.testing.assert_allclose(h - np.array(coords)[:, 2], 48.39, atol=0.05)
            coords, want = [c[:2] for c in coords], [w[:2] for w in want]
        assert coords == want  # "lon,lat[,alt]" tuples, the same numbers as the GeoJSON
    assert _text(marks[0], f".//{KML}altitudeMode") == "absolute"
    assert "above mean sea level" in _text(root, f"{KML}Document/{KML}description")


def test_row_order_within_an_emission_does_not_matter(flight, tmp_path):
    rows = flight.log_rows()
    swapped = [r for k in range(0, len(rows), 2) for r in (rows[k + 1], rows[k])]
    a = flightlog.parse_rows([["time", "uav", "lat", "lon", "alt", "toa"]] + [[repr(c) for c in r] for r in rows], 2)
    reordered = [[repr(r[i]) for i in (1, 0, 5, 2, 3, 4)] for r in swapped]  # columns in another order too
    b = flightlog.parse_rows([["uav", "time", "toa", "lat", "lon", "alt"]] + reordered, 2)
    o = geodesy.Origin(*ORIGIN)
    ra = flightlog.locate(a, o, np.array([5000.0, 5000.0]), 9e6 * np.eye(2), 1e-8)
    rb = flightlog.locate(b, o, np.array([5000.0, 5000.0]), 9e6 * np.eye(2), 1e-8)
    assert ra.mean.tolist() == rb.mean.tolist() and ra.cov.tolist() == rb.cov.tolist()


def good_text(flight) -> list[str]:
    rows = flight.log_rows()[:10]  # 5 emissions, lines 2..11
    return ["time,uav,lat,lon,alt,toa"] + [",".join(repr(c) for c in r) for r in rows]


def edit(lines: list[T], line_no: int, new: T | None) -> list[T]:
    out = list(lines)
    if new is None:
        del out[line_no - 1]
    else:
        out[line_no - 1] = new
    return out


def cells(lines, line_no, **changes) -> str:
    names = lines[0].split(",")
    vals = lines[line_no - 1].split(",")
    for k, v in changes.items():
        vals[names.index(k)] = v
    return ",".join(vals)


BAD = [
    # (description, lines -> bad lines, line number in the message, message part, rows skipped, emissions left)
    ("unsorted", lambda L: L[:3] + [L[5], L[6], L[3], L[4]] + L[7:], 6, "is before the previous row's", 2, 4),
    ("unknown id", lambda L: edit(L, 5, cells(L, 5, uav="3")), 5, "unknown UAV id '3' (ids are 1..2)", 2, 4),
    ("missing cell", lambda L: edit(L, 7, cells(L, 7, toa="")), 7, "missing toa", 2, 4),
    ("nan cell", lambda L: edit(L, 8, cells(L, 8, lat="nan")), 8, "lat is nan", 2, 4),
    ("single uav", lambda L: edit(L, 9, None), 8, "has a TOA from UAV 1 only", 1, 4),
    ("short row", lambda L: edit(L, 3, "1.0,2,47.0"), 3, "malformed row: 3 cells, expected 6", 2, 4),
    ("not a number", lambda L: edit(L, 4, cells(L, 4, alt="high")), 4, "alt is not a number: 'high'", 2, 4),
    ("twice", lambda L: edit(L, 3, cells(L, 3, uav="1")), 3, "UAV 1 appears twice", 2, 4),
    (
        "huge cell",
        lambda L: edit(L, 4, cells(L, 4, alt="h" * 100_000)),
        4,
        f"alt is not a number: '{'h' * 80}'... (100000 characters)",
        2,
        4,
    ),
    (
        "huge id",
        lambda L: edit(L, 5, cells(L, 5, uav="9" * 300)),
        5,
        f"unknown UAV id '{'9' * 80}'... (300 characters) (ids are 1..2)",
        2,
        4,
    ),
    (
        "huge number",
        lambda L: edit(L, 5, cells(L, 5, uav="9" * 100_000)),
        5,
        f"uav is '{'9' * 80}'... (100000 characters) (must be a finite number)",
        2,
        4,
    ),
]


@pytest.mark.parametrize("name, make, line, part, skipped, left", BAD, ids=[b[0] for b in BAD])
def test_bad_rows_name_their_line_and_skip_bad_counts_them(flight, tmp_path, name, make, line, part, skipped, left):
    lines = make(good_text(flight))
    log = tmp_path / "bad.csv"
    log.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    code, stdout, err = invoke(["locate", str(log), "--scenario", str(flight.scenario), "--out", str(out)])
    assert code == 2 and stdout == ""
    assert err.startswith(f"foxhunt: error: {log}: line {line}: ") and part in err, err
    assert err.count("\n") == 1 and not out.exists()  # one line, nothing written
    code, stdout, err = invoke(
        ["locate", str(log), "--scenario", str(flight.scenario), "--out", str(out), "--skip-bad"]
    )
    assert code == 0, err
    res = json.loads((out / "locate.json").read_text())
    # A bad row spoils its emission's other row too (it is left alone: a single-UAV emission).
    assert res["skipped_rows"] == skipped and res["emissions"] == left
    assert line in res["skipped_lines"]
    assert f"{left} emissions, {skipped} bad rows skipped" in stdout


def test_skipping_equals_leaving_the_emission_out(flight):
    lines = good_text(flight)
    rows = [line.split(",") for line in lines]
    o = geodesy.Origin(*ORIGIN)
    skipped = flightlog.parse_rows(edit(rows, 5, None), 2, skip_bad=True)
    removed = flightlog.parse_rows(rows[:3] + rows[5:], 2)  # emission 2 (lines 4, 5) left out
    assert skipped.skipped == 1 and skipped.skipped_lines == [4]
    a = flightlog.locate(skipped, o, np.array([5000.0, 5000.0]), 9e6 * np.eye(2), 1e-8)
    b = flightlog.locate(removed, o, np.array([5000.0, 5000.0]), 9e6 * np.eye(2), 1e-8)
    assert a.mean.tolist() == b.mean.tolist() and a.emissions == b.emissions == 4


@pytest.mark.parametrize(
    "header, message",
    [
        ("time,uav,lat,lon,alt", "line 1: bad header: missing column(s) toa"),
        ("time,uav,lat,lon,alt,toa,snr", "line 1: bad header: unknown column(s) snr"),
    ],
)
def test_a_bad_header_is_an_error_even_with_skip_bad(flight, tmp_path, header, message):
    log = write_log(tmp_path / "h.csv", [], header=header)
    code, _, err = invoke(["locate", str(log), "--sigma-toa", "1e-8", "--skip-bad", "--out", str(tmp_path / "o")])
    assert code == 2 and message in err


def test_a_duplicated_column_is_named(tmp_path):
    log = write_log(tmp_path / "h.csv", [], header="time,uav,lat,lon,alt,toa,toa")
    code, out, err = invoke(["locate", str(log), "--sigma-toa", "1e-8", "--skip-bad", "--out", str(tmp_path / "o")])
    assert code == 2 and out == "" and not (tmp_path / "o").exists()
    assert err == (
        f"foxhunt: error: {log}: line 1: bad header: duplicated column(s) toa (expected time,uav,lat,lon,alt,toa)\n"
    )


def test_a_byte_order_mark_is_accepted(flight, located, tmp_path):
    # As spreadsheet programs save CSV ("UTF-8 with BOM"): the same answer as without.
    log = write_log(tmp_path / "bom.csv", flight.log_rows())
    log.write_bytes(b"\xef\xbb\xbf" + log.read_bytes())
    code, _, err = invoke(["locate", str(log), "--scenario", str(flight.scenario), "--out", str(tmp_path / "o")])
    assert code == 0 and fit_warning_only(err), err
    mine, theirs = (json.loads((d / "locate.json").read_text()) for d in (tmp_path / "o", located[0]))
    assert mine.pop("log") != theirs.pop("log") and mine == theirs


@pytest.mark.parametrize(
    "option, value, message",
    [
        ("--sigma-toa", "1e-300", "argument --sigma-toa: must be in [1e-12, 1e-3] s, got 1e-300"),
        ("--sigma-toa", "0.01", "argument --sigma-toa: must be in [1e-12, 1e-3] s, got 0.01"),
        ("--prior-std", "1e300", "argument --prior-std: must be in [1, 1e7] m, got 1e300"),
        ("--prior-std", "0.5", "argument --prior-std: must be in [1, 1e7] m, got 0.5"),
        ("--emitter-altitude", "1e300", "argument --emitter-altitude: must be within +-1e5 m, got 1e300"),
        ("--emitter-altitude=-2e5", None, "argument --emitter-altitude: must be within +-1e5 m, got -2e5"),
    ],
)
def test_locate_options_out_of_range_are_one_line_errors(flight, tmp_path, option, value, message):
    # Each of the first values crashed mid-run (OverflowError, NaN in locate.json).
    log = write_log(tmp_path / "log.csv", flight.log_rows()[:6])
    argv = ["locate", str(log), "--sigma-toa", "1e-8", "--out", str(tmp_path / "o"), option] + (
        [value] if value else []
    )
    code, out, err = invoke(argv)
    assert code == 2 and out == "" and err == f"foxhunt locate: error: {message} (see --help)\n"
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "column, value, message",
    [
        ("toa", "1e300", "toa 1e300 out of range (at most 1e4 s in magnitude)"),
        ("toa", "-10000.5", "toa -10000.5 out of range (at most 1e4 s in magnitude)"),
        ("alt", "1e300", "alt 1e300 out of range (at most 1e7 m in magnitude)"),
    ],
)
def test_log_cells_out_of_range_name_their_line(flight, tmp_path, column, value, message):
    lines = edit(good_text(flight), 4, cells(good_text(flight), 4, **{column: value}))
    log = tmp_path / "bad.csv"
    log.write_text("\n".join(lines) + "\n")
    code, out, err = invoke(["locate", str(log), "--scenario", str(flight.scenario), "--out", str(tmp_path / "o")])
    assert code == 2 and out == "" and err == f"foxhunt: error: {log}: line 4: {message}\n"
    assert not (tmp_path / "o").exists()
    code, out, err = invoke(
        ["locate", str(log), "--scenario", str(flight.scenario), "--out", str(tmp_path / "o"), "--skip-bad"]
    )
    assert code == 0 and err == "" and "4 emissions, 2 bad rows skipped (lines 4, 5)" in out


def test_locate_at_the_range_limits_runs_without_warnings(flight, tmp_path):
    log = write_log(tmp_path / "log.csv", flight.log_rows())
    for extra in (
        ["--sigma-toa", "1e-12", "--prior-std", "299"],
        ["--sigma-toa", "1e-3", "--prior-std", "1"],
        ["--sigma-toa", "1e-12", "--prior-std", "1", "--emitter-altitude", "1e5"],
        ["--sigma-toa", "1e-3", "--prior-std", "1e7", "--emitter-altitude=-1e5"],
        ["--sigma-toa", "3.4e-5", "--prior-std", "1e7"],
    ):
        with warnings.catch_warnings(record=True) as caught:  # pytest would swallow them, not stderr
            warnings.simplefilter("always")
            code, _, err = invoke(["locate", str(log), "--out", str(tmp_path / "o"), *extra])
        assert code == 0 and fit_warning_only(err) and not caught, (extra, err, [str(w.message) for w in caught])
        res = json.loads((tmp_path / "o" / "locate.json").read_text())
        assert np.all(np.isfinite(res["covariance"]))


def test_without_a_scenario_sigma_is_required_and_the_origin_is_the_first_fix(flight, tmp_path):
    log = write_log(tmp_path / "log.csv", flight.log_rows())
    code, _, err = invoke(["locate", str(log), "--out", str(tmp_path / "o")])
    assert code == 2 and "give --sigma-toa" in err
    code, _out, err = invoke(
        [
            "locate",
            str(log),
            "--sigma-toa",
            "1e-8",
            "--prior-std",
            "3000",
            "--emitter-altitude",
            "400",
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert code == 0, err
    res = json.loads((tmp_path / "o" / "locate.json").read_text())
    first = flight.log_rows()[0]
    assert res["origin"] == {"latitude": first[2], "longitude": first[3], "altitude": 400.0}
    # The prior is centred on the fixes, in the first fix's frame at 400 m (pyproj, independently).
    tr = Transformer.from_pipeline(
        "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={first[2]} +lon_0={first[3]} +h_0=400"
    )
    rows = np.array(flight.log_rows())
    x, y, _ = tr.transform(rows[:, 3], rows[:, 2], rows[:, 4])
    np.testing.assert_allclose(res["prior"]["mean"], [x.mean(), y.mean()], rtol=0, atol=1e-6)
    assert res["prior"]["covariance"] == [[9e6, 0.0], [0.0, 9e6]]
    # From that poor prior, 40 emissions move the estimate towards the truth.
    lat_t, lon_t, h_t = geodesy.to_geodetic(6000.0, 8000.0, 0.0, geodesy.Origin(*ORIGIN))
    truth = tr.transform(lon_t, lat_t, h_t)[:2]
    est = [res["estimate"]["x"], res["estimate"]["y"]]
    assert np.hypot(*np.subtract(est, truth)) < 0.8 * np.hypot(*np.subtract(res["prior"]["mean"], truth))


def test_unreadable_log_and_scenario_without_origin_are_one_line_errors(flight, tmp_path):
    code, _, err = invoke(["locate", str(tmp_path / "nope.csv"), "--sigma-toa", "1e-8", "--out", str(tmp_path / "o")])
    assert (
        code == 2 and err.startswith(f"foxhunt: error: {tmp_path / 'nope.csv'}: cannot read") and err.count("\n") == 1
    )
    log = write_log(tmp_path / "log.csv", flight.log_rows()[:4])
    code, _, err = invoke(["locate", str(log), "--scenario", "default", "--out", str(tmp_path / "o")])
    assert (
        code == 2
        and err == "foxhunt: error: default: locate needs an [origin] table to relate the scenario to GPS fixes\n"
    )
    code, _, err = invoke(["locate", str(log), "--sigma-toa", "-1", "--out", str(tmp_path / "o")])
    assert code == 2 and "--sigma-toa: must be in [1e-12, 1e-3] s, got -1" in err
    assert not (tmp_path / "o").exists()


def test_error_ellipse_axes_and_points_against_eigh():
    from foxhunt.linalg import ellipse_points, error_ellipse_axes

    assert CHI2_95_2DOF == pytest.approx(-2.0 * np.log(0.05), rel=1e-15)  # chi-square(2) quantile
    rng = np.random.default_rng(5)
    a = rng.normal(size=(50, 2, 2))
    cov = a @ np.swapaxes(a, -1, -2) + 1e-3 * np.eye(2)
    major, minor, angle = error_ellipse_axes(cov)
    w, v = np.linalg.eigh(cov)
    np.testing.assert_allclose(major, np.sqrt(CHI2_95_2DOF * w[:, 1]), rtol=1e-12)
    np.testing.assert_allclose(minor, np.sqrt(CHI2_95_2DOF * w[:, 0]), rtol=1e-9)
    # The major axis is the top eigenvector (up to sign), the angle in [-90, 90) deg.
    np.testing.assert_allclose(np.abs(np.cos(angle) * v[:, 0, 1] + np.sin(angle) * v[:, 1, 1]), 1.0, rtol=1e-12)
    assert np.all((-np.pi / 2 <= angle) & (angle < np.pi / 2))
    mean = rng.normal(size=(50, 2)) * 100
    pts = ellipse_points(mean, cov, count=16)
    d = pts - mean[:, None, :]
    m2 = np.einsum("mpi,mij,mpj->mp", d, np.linalg.inv(cov), d)
    np.testing.assert_allclose(m2, CHI2_95_2DOF, rtol=1e-9)
    assert np.array_equal(pts[:, 0], pts[:, -1])  # a closed ring
    cross = d[:, :-1, 0] * d[:, 1:, 1] - d[:, :-1, 1] * d[:, 1:, 0]
    assert np.all(cross > 0)  # counter-clockwise


@pytest.fixture(scope="module")
def flight3(tmp_path_factory):
    text = scenario_text(duration=25.0).replace("[constraints]", THREE_UAVS + "\n[constraints]")
    return SimulatedFlight(tmp_path_factory.mktemp("flight3"), text)


def test_locate_recovers_a_three_uav_run(flight3, tmp_path):
    assert flight3.n == 3
    log = write_log(tmp_path / "log.csv", flight3.log_rows())
    code, _, err = invoke(["locate", str(log), "--scenario", str(flight3.scenario), "--out", str(tmp_path / "o")])
    assert code == 0, err
    res = json.loads((tmp_path / "o" / "locate.json").read_text())
    np.testing.assert_allclose([res["estimate"]["x"], res["estimate"]["y"]], flight3.est[-1], rtol=0, atol=1e-6)
    np.testing.assert_allclose(res["covariance"], flight3.cov[-1], rtol=1e-8)


def test_an_emission_without_uav_1_uses_the_lowest_id_as_reference(flight3):
    # UAVs 2 and 3 alone, as ids 2, 3 of a 3-UAV log or as ids 1, 2 of a 2-UAV log: the same EKF.
    rows = [r for r in flight3.log_rows() if r[1] != 1]
    as_23 = flightlog.parse_rows(
        [["time", "uav", "lat", "lon", "alt", "toa"]] + [[repr(c) for c in r] for r in rows], 3
    )
    as_12 = flightlog.parse_rows(
        [["time", "uav", "lat", "lon", "alt", "toa"]] + [[repr(c) for c in [r[0], r[1] - 1, *r[2:]]] for r in rows], 2
    )
    o = geodesy.Origin(*ORIGIN)
    a = flightlog.locate(as_23, o, np.array([5000.0, 5000.0]), 9e6 * np.eye(2), 1e-8)
    b = flightlog.locate(as_12, o, np.array([5000.0, 5000.0]), 9e6 * np.eye(2), 1e-8)
    assert a.mean.tolist() == b.mean.tolist() and a.cov.tolist() == b.cov.tolist()
    assert a.emissions == flight3.k and list(a.track_geodetic) == [2, 3]


@pytest.mark.parametrize("method", ["ukf", "pf"])
def test_locate_uses_the_scenarios_estimator(tmp_path, method):
    extra = f'\n[estimator]\nmethod = "{method}"\ngate = 0.999\nparticles = 300\n'
    fl = SimulatedFlight(tmp_path, scenario_text(duration=30.0, extra=extra))
    log = write_log(tmp_path / "log.csv", fl.log_rows())
    code, _, err = invoke(["locate", str(log), "--scenario", str(fl.scenario), "--out", str(tmp_path / "out")])
    assert code == 0 and err == "", err
    res = json.loads((tmp_path / "out" / "locate.json").read_text())
    # the run's own estimator on the same data (to the round trip of the fixes, as above)
    np.testing.assert_allclose([res["estimate"]["x"], res["estimate"]["y"]], fl.est[-1], rtol=0, atol=1e-6)
    np.testing.assert_allclose(res["covariance"], fl.cov[-1], rtol=1e-8)


def test_locate_refuses_a_prior_too_wide_for_the_noise(flight, tmp_path):
    """As a scenario's: a prior more than 1e6 times the range noise c sigma_toa is refused (the filters
    break down in double precision there), in one line naming --prior-std, nothing written."""
    log = write_log(tmp_path / "log.csv", flight.log_rows())
    code, _, err = invoke(["locate", str(log), "--sigma-toa", "1e-11", "--out", str(tmp_path / "o")])  # 20 km prior
    assert code == 2 and len(err.splitlines()) == 1 and "more than 1e+06 times" in err and "--prior-std" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("estimator", ["ekf", "gsf", "pf"])
def test_no_usable_emission_is_an_error(flight, tmp_path, estimator):
    """UAV 2's fixes the same as UAV 1's (what one autopilot log given for both UAVs gives): every
    range difference is beyond their zero distance, impossible; with no emission taken in, the
    "estimate" would be the prior mean. One line saying so, exit 2, nothing written."""
    rows = flight.log_rows()
    for r1, r2 in zip(rows[0::2], rows[1::2]):
        r2[2:5] = r1[2:5]
    log = write_log(tmp_path / "same.csv", rows)
    out = tmp_path / "o"
    code, stdout, err = invoke(["locate", str(log), "--sigma-toa", "1e-8", "--estimator", estimator, "--out", str(out)])
    assert code == 2 and stdout == "" and err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"foxhunt: error: {log}: no usable emission: all {flight.k} have physically impossible"), err
    assert not out.exists()
    with pytest.raises(flightlog.LogError, match="^no usable emission: all"):  # the Python API too
        parsed = flightlog.read_log(log, 2)
        flightlog.locate(
            parsed, parsed.first_fix(), flightlog.centroid(parsed, parsed.first_fix()), 1e6 * np.eye(2), 1e-8
        )


def test_no_usable_emission_names_what_happened_to_them():
    assert flightlog._no_usable_emission(9, 4, 3, 2) == (
        "no usable emission: of 9, 4 have physically impossible "
        "TOAs, 3 were rejected by the gate, 2 made the estimator "
        "degenerate"
    )
