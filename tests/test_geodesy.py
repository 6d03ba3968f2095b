"""Geodesy (WGS-84 <-> local ENU) against pyproj, round trips, and the scenario's geodetic keys."""

from __future__ import annotations

from importlib import resources

import numpy as np
import pytest
from pyproj import Transformer

from foxhunt import geodesy
from foxhunt.scenario import ScenarioError, parse_scenario, validate_scenario

ORIGINS = [geodesy.Origin(47.0, 8.0, 400.0), geodesy.Origin(-33.9, 151.2, -20.0), geodesy.Origin(69.6, -18.9, 0.0)]


def pyproj_enu(origin: geodesy.Origin) -> Transformer:
    """An independent geodetic -> ENU: PROJ's cart + topocentric pipeline (lon, lat order)."""
    return Transformer.from_pipeline(
        "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={origin.latitude} +lon_0={origin.longitude} +h_0={origin.altitude}"
    )


def points(origin: geodesy.Origin, rng: np.random.Generator, count: int = 200):
    """Geodetic points up to ~30 km from the origin, heights -100..3000 m."""
    lat = origin.latitude + rng.uniform(-0.25, 0.25, count)
    lon = origin.longitude + rng.uniform(-0.25, 0.25, count)
    alt = rng.uniform(-100.0, 3000.0, count)
    return lat, lon, alt


@pytest.mark.parametrize("origin", ORIGINS)
def test_to_local_agrees_with_pyproj(origin):
    lat, lon, alt = points(origin, np.random.default_rng(1))
    e, n, u = geodesy.to_local(lat, lon, alt, origin)
    pe, pn, pu = pyproj_enu(origin).transform(lon, lat, alt)
    # Two implementations of the same exact transform: agreement far below a millimetre.
    np.testing.assert_allclose(e, pe, rtol=0, atol=1e-6)
    np.testing.assert_allclose(n, pn, rtol=0, atol=1e-6)
    np.testing.assert_allclose(u, pu, rtol=0, atol=1e-6)


@pytest.mark.parametrize("origin", ORIGINS)
def test_to_geodetic_agrees_with_pyproj_and_round_trips(origin):
    rng = np.random.default_rng(2)
    x, y, z = rng.uniform(-30e3, 30e3, 200), rng.uniform(-30e3, 30e3, 200), rng.uniform(-100, 3000, 200)
    lat, lon, alt = geodesy.to_geodetic(x, y, z, origin)
    plon, plat, palt = pyproj_enu(origin).transform(x, y, z, direction="INVERSE")
    np.testing.assert_allclose(lat, plat, rtol=0, atol=1e-10)  # deg: 1e-10 deg ~ 0.01 mm
    np.testing.assert_allclose(lon, plon, rtol=0, atol=1e-10)
    np.testing.assert_allclose(alt, palt, rtol=0, atol=1e-6)
    back = geodesy.to_local(lat, lon, alt, origin)
    np.testing.assert_allclose(np.stack(back), np.stack([x, y, z]), rtol=0, atol=1e-6)


def test_local_frame_is_east_north_up():
    o = ORIGINS[0]
    # 0.01 deg north is ~1112 m north; a point straight above the origin has x = y = 0.
    e, n, u = geodesy.to_local(o.latitude + 0.01, o.longitude, o.altitude, o)
    assert abs(e) < 1e-6 and 1100 < n < 1120 and -0.2 < u < 0
    e, n, u = geodesy.to_local(o.latitude, o.longitude + 0.01, o.altitude, o)
    assert 750 < e < 770 and abs(n) < 0.1  # cos(47 deg) * 1113 m
    e, n, u = geodesy.to_local(o.latitude, o.longitude, o.altitude + 500.0, o)
    assert abs(e) < 1e-9 and abs(n) < 1e-9 and u == pytest.approx(500.0, abs=1e-9)
    ll = geodesy.xy_to_latlon(np.array([[0.0, 0.0], [1000.0, 0.0]]), 1000.0, o)
    np.testing.assert_allclose(ll[0], [o.latitude, o.longitude], atol=1e-12)
    assert ll[1, 1] > o.longitude and ll[1, 0] == pytest.approx(o.latitude, abs=1e-4)


def default_text() -> str:
    return resources.files("foxhunt").joinpath("scenarios/default.toml").read_text(encoding="utf-8")


ORIGIN_TOML = "\n[origin]\nlatitude = 47.0\nlongitude = 8.0\naltitude = 400.0\n"


def geo_text(**replace: str) -> str:
    text = default_text() + ORIGIN_TOML
    for old, new in replace.items():
        assert text.count(old) == 1
        text = text.replace(old, new)
    return text


def test_scenario_latlon_resolves_to_the_local_position():
    text = geo_text(
        **{
            "position = [6000.0, 8000.0]   # m, truth": "latlon = [47.07, 8.08]\naltitude = 35.0",
            "altitude = 0.0\n": "",
            "mean = [5000.0, 5000.0]": "latlon = [47.05, 8.06]",
            "position = [2000.0, 0.0]": "latlon = [47.0, 8.02]",
        }
    )
    sc = parse_scenario(text, "geo.toml")
    o = sc.geodetic_origin()
    assert o == geodesy.Origin(47.0, 8.0, 400.0)
    pe, pn, _ = pyproj_enu(o).transform(8.08, 47.07, 435.0)
    assert sc.emitter.position == pytest.approx([pe, pn], abs=1e-6)
    pe, pn, _ = pyproj_enu(o).transform(8.06, 47.05, 435.0)  # the prior at the emitter's altitude
    assert sc.prior.mean == pytest.approx([pe, pn], abs=1e-6)
    pe, pn, _ = pyproj_enu(o).transform(8.02, 47.0, 1400.0)  # UAV 2 at its altitude above the origin
    assert sc.uav[1].position == pytest.approx([pe, pn], abs=1e-6)
    assert sc.uav[0].position == [0.0, 0.0] and sc.uav[0].latlon is None
    # The resolved scenario (as summary.json has it) validates again to the same scenario.
    assert validate_scenario(sc.to_dict()) == sc
    assert sc.with_overrides(seed=4).emitter == sc.emitter


def test_overrides_resolve_latlon_again():
    text = geo_text(
        **{
            "position = [6000.0, 8000.0]   # m, truth": "latlon = [47.07, 8.08]",
            "position = [2000.0, 0.0]": "latlon = [47.0, 8.02]",
        }
    )
    sc = parse_scenario(text, "geo.toml")
    moved = sc.with_overrides(origin={"latitude": 47.01})  # a new origin moves every latlon point
    o = moved.geodetic_origin()
    assert o is not None
    pe, pn, _ = pyproj_enu(o).transform(8.08, 47.07, 400.0)
    assert moved.emitter.position == pytest.approx([pe, pn], abs=1e-6)
    pe, pn, _ = pyproj_enu(o).transform(8.02, 47.0, 1400.0)
    assert moved.uav[1].position == pytest.approx([pe, pn], abs=1e-6)
    assert moved.uav[0].position == [0.0, 0.0]  # given locally: it stays
    # Setting the local position replaces the latlon.
    local = sc.with_overrides(emitter={"position": [100.0, 200.0]})
    assert local.emitter.position == [100.0, 200.0] and local.emitter.latlon is None


@pytest.mark.parametrize(
    "replace, message",
    [
        (
            {"position = [6000.0, 8000.0]   # m, truth": "latlon = [47.07, 8.08]", ORIGIN_TOML: ""},
            "geo.toml: emitter.latlon: needs an [origin] table",
        ),
        (
            {"position = [6000.0, 8000.0]   # m, truth": "latlon = [47.07, 8.08]\nposition = [1.0, 2.0]"},
            "geo.toml: emitter: give exactly one of 'position' and 'latlon'",
        ),
        (
            {"mean = [5000.0, 5000.0]": "mean = [1.0, 2.0]\nlatlon = [47.07, 8.08]"},
            "geo.toml: prior: give exactly one of 'mean' and 'latlon'",
        ),
        (
            {"position = [2000.0, 0.0]": "latlon = [95.0, 8.0]"},
            "geo.toml: uav[2].latlon: must be [latitude, longitude]",
        ),
        ({"position = [2000.0, 0.0]": 'latlon = [47.0, "8"]'}, "geo.toml: uav[2].latlon: must be two numbers"),
        ({"position = [2000.0, 0.0]": "latlon = [47.0]"}, "geo.toml: uav[2].latlon: must be two numbers"),
        ({"latitude = 47.0": "latitude = 91.0"}, "geo.toml: origin.latitude: Input should be less than or equal to 90"),
        ({"longitude = 8.0\n": ""}, "geo.toml: origin.longitude: missing required key"),
        ({"altitude = 400.0\n": "altitude = 400.0\nheight = 3.0\n"}, "geo.toml: origin.height: unknown key"),
    ],
)
def test_scenario_geodetic_errors_name_the_key(replace, message):
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(geo_text(**replace), "geo.toml")
    assert str(exc.value).startswith(message), str(exc.value)
    assert "\n" not in str(exc.value)
