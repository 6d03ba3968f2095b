"""WGS-84 latitude/longitude/altitude <-> the local frame of the model.

The local frame is east-north-up (ENU) at an origin (latitude, longitude,
altitude above the WGS-84 ellipsoid): x = east, y = north, z = up [m]. The
flat-frame model of SPEC section 1 is applied in that frame as it stands:
positions are (x, y), altitudes are the up coordinate z. The Earth's curvature
is therefore not modelled beyond the ENU tangent plane: a point at the
ellipsoid height of the origin, 10 km away, has z = -7.8 m (d^2 / 2R), and
the model takes the exact slant range in the tangent-plane coordinates.

Conversions are pymap3d's geodetic2enu / enu2geodetic (WGS-84), vectorized
over any array shape; angles in degrees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymap3d


@dataclass(frozen=True)
class Origin:
    """The origin of the local ENU frame: latitude, longitude [deg], altitude [m, WGS-84 ellipsoid]."""

    latitude: float
    longitude: float
    altitude: float = 0.0


def to_local(lat, lon, alt, origin: Origin) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(east, north, up) [m] of geodetic points lat, lon [deg], alt [m] (arrays of one shape)."""
    e, n, u = pymap3d.geodetic2enu(
        np.asarray(lat, dtype=float),
        np.asarray(lon, dtype=float),
        np.asarray(alt, dtype=float),
        origin.latitude,
        origin.longitude,
        origin.altitude,
    )
    return np.asarray(e), np.asarray(n), np.asarray(u)


def to_geodetic(x, y, z, origin: Origin) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(latitude, longitude [deg], altitude [m]) of local points x east, y north, z up [m]."""
    lat, lon, alt = pymap3d.enu2geodetic(
        np.asarray(x, dtype=float),
        np.asarray(y, dtype=float),
        np.asarray(z, dtype=float),
        origin.latitude,
        origin.longitude,
        origin.altitude,
    )
    return np.asarray(lat), np.asarray(lon), np.asarray(alt)


def latlon_to_xy(latlon, up: float, origin: Origin) -> list[float]:
    """`[x, y]` [m] of a `[latitude, longitude]` given at the local height `up` [m] above the origin.

    The point converted is (lat, lon, origin.altitude + up); its east and north
    coordinates are returned (its up coordinate differs from `up` by the
    curvature drop, which the flat-frame model does not carry; see the module doc).
    """
    e, n, _ = to_local(latlon[0], latlon[1], origin.altitude + up, origin)
    return [float(e), float(n)]


def xy_to_latlon(xy: np.ndarray, z, origin: Origin) -> np.ndarray:
    """`[latitude, longitude]` [deg] of local points xy (..., 2) at up z (broadcast) [m]; -> (..., 2)."""
    xy = np.asarray(xy, dtype=float)
    lat, lon, _ = to_geodetic(xy[..., 0], xy[..., 1], np.broadcast_to(z, xy.shape[:-1]), origin)
    return np.stack([lat, lon], axis=-1)


def tracks_latlon(
    positions: np.ndarray, altitudes, est: np.ndarray, emitter_altitude: float, origin: Origin
) -> tuple[np.ndarray, np.ndarray]:
    """UAV tracks and estimates in latitude/longitude, for the outputs with geodetic columns.

    positions (..., N, 2) [m] at up altitudes (N,) [m], est (..., 2) [m] at up emitter_altitude [m]
    -> (uav (..., N, 2), est (..., 2)) [deg].
    """
    return xy_to_latlon(positions, altitudes, origin), xy_to_latlon(est, emitter_altitude, origin)


def estimate_latlon(mean: np.ndarray, cov: np.ndarray, z: float, origin: Origin) -> tuple[np.ndarray, np.ndarray]:
    """An estimate and its 95 % error ellipse in latitude/longitude, for the maps (KML, GeoJSON).

    mean (2,) [m], cov (2, 2) [m^2], at up z [m] -> (latlon (2,), ring (P, 2)) [deg], the ring
    closed and counter-clockwise (linalg.ellipse_points).
    """
    from foxhunt.linalg import ellipse_points

    return xy_to_latlon(mean, z, origin), xy_to_latlon(ellipse_points(mean, cov), z, origin)
