"""foxhunt.geoid: EGM96 undulations against NGA's published check points and GeographicLib.

Reference values: NGA's EGM96 distribution (readme.txt of "WW15MGH.GRD" and "INTPT.F"),
the sample output OUTINTPT.DAT of NGA's interpolation program over its 15' grid:
latitude, longitude (0..360 E) [deg] -> geoid height [m].
"""

from __future__ import annotations

import hashlib
from importlib import resources

import numpy as np
import pytest

from foxhunt import geoid

NGA_OUTINTPT = [
    (38.6281550, 269.7791550, -31.628),
    (-14.6212170, 305.0211140, -2.969),
    (46.8743190, 102.4487290, -43.575),
    (-23.6174460, 133.8747120, 15.871),
    (38.6254730, 359.9995000, 50.066),
    (-0.4667440, 0.0023000, 17.329),
]
#: sha256 of GeographicLib's egm96-15.pgm (DateTime 2009-08-29 18:45:02), the grid shipped.
PGM_SHA256 = "2a12f13b6df65cdea52432c7fa1b43f34b007148eb817bf032af5af710905caa"


@pytest.mark.parametrize("lat, lon, n", NGA_OUTINTPT)
def test_nga_check_points(lat, lon, n):
    assert abs(geoid.undulation(lat, lon) - n) < 0.1
    # the same place with the longitude written west-negative, and one turn further east
    assert abs(geoid.undulation(lat, lon - 360.0) - n) < 0.1
    assert abs(geoid.undulation(lat, lon + 360.0) - n) < 0.1


def test_arrays_broadcast_and_scalars_stay_scalar():
    ref = np.array(NGA_OUTINTPT)
    n = geoid.undulation(ref[:, 0], ref[:, 1])
    assert n.shape == (6,)
    assert np.all(np.abs(n - ref[:, 2]) < 0.1)
    grid = geoid.undulation(ref[:, 0][:, None], ref[:, 1][None, :])
    assert grid.shape == (6, 6)
    np.testing.assert_allclose(np.diag(grid), n)
    assert np.ndim(geoid.undulation(47.0, 8.0)) == 0
    assert isinstance(geoid.undulation(47.0, 8.0), float)


def test_conversions_are_inverse_and_signed():
    lat, lon = np.array([47.0, -0.4667440]), np.array([8.0, 0.0023])
    n = geoid.undulation(lat, lon)
    assert 47.0 < n[0] < 50.0  # Switzerland: mean sea level is ~48 m above the ellipsoid
    h_ell = geoid.msl_to_ellipsoidal(np.array([500.0, 0.0]), lat, lon)
    np.testing.assert_allclose(h_ell, [500.0 + n[0], n[1]])
    np.testing.assert_allclose(geoid.ellipsoidal_to_msl(h_ell, lat, lon), [500.0, 0.0], atol=1e-9)
    # one height, many places
    assert geoid.ellipsoidal_to_msl(100.0, lat, lon).shape == (2,)


def test_poles_seam_nan_and_bad_latitude():
    # the grid's pole rows are constant: every longitude gives the same value there
    np.testing.assert_allclose(geoid.undulation(90.0, np.linspace(-180, 180, 7)), 13.605, atol=2e-3)
    np.testing.assert_allclose(geoid.undulation(-90.0, np.linspace(-180, 180, 7)), -29.535, atol=2e-3)
    # continuous across the 0/360 seam
    eps = 1e-7
    assert abs(geoid.undulation(10.0, -eps) - geoid.undulation(10.0, eps)) < 1e-4
    assert np.isnan(geoid.undulation(np.nan, 8.0))
    assert np.isnan(geoid.undulation(47.0, np.inf))
    with pytest.raises(ValueError, match="latitude"):
        geoid.undulation(90.5, 0.0)


def _pgm_bytes() -> bytes:
    """GeographicLib's egm96-15.pgm rebuilt from the shipped file."""
    with (
        resources.files("foxhunt.data").joinpath("egm96-15.npz").open("rb") as f,
        np.load(f, allow_pickle=False) as data,
    ):
        dlon, header = data["dlon"].astype(np.int32), str(data["pgm_header"])
    values = (np.cumsum(dlon, axis=1) + 32768).astype(">u2")
    return header.encode() + values.tobytes()


def test_shipped_grid_is_geographiclibs_egm96_15():
    assert hashlib.sha256(_pgm_bytes()).hexdigest() == PGM_SHA256


def test_against_geographiclib_cubic_on_the_same_grid(tmp_path):
    """pygeodesy's GeoidKarney is GeographicLib's Geoid class (its 12-point cubic fit) in Python:
    an independent interpolation of the same grid. The B-spline differs from it by centimetres."""
    pygeodesy = pytest.importorskip("pygeodesy")
    pgm = tmp_path / "egm96-15.pgm"
    pgm.write_bytes(_pgm_bytes())
    ref = pygeodesy.GeoidKarney(str(pgm))
    rng = np.random.default_rng(20240613)
    lat, lon = rng.uniform(-89.0, 89.0, 400), rng.uniform(-180.0, 180.0, 400)
    expected = np.array([ref.height(a, b) for a, b in zip(lat, lon)])
    diff = geoid.undulation(lat, lon) - expected
    assert np.max(np.abs(diff)) < 0.1
    assert np.sqrt(np.mean(diff**2)) < 0.015
