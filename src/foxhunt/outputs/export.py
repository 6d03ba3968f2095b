"""Map and mission files: GeoJSON, KML and QGroundControl .plan, each written atomically.

- GeoJSON (RFC 7946): a FeatureCollection; positions are [longitude, latitude, altitude]
  (WGS-84, degrees, metres), polygon rings closed and counter-clockwise. QGIS opens it.
- KML 2.2 (OGC): a Document of Placemarks; coordinates "lon,lat,alt". Google Earth opens it.
  UAV tracks use altitudeMode absolute with the ellipsoidal heights as given (KML means
  heights above mean sea level: they differ by the geoid undulation, tens of metres);
  the estimate and the ellipse are clamped to the ground.
- QGroundControl plan (JSON, fileType "Plan", version 1, mission version 2): one
  MAV_CMD_NAV_WAYPOINT (16) SimpleItem per waypoint in MAV_FRAME_GLOBAL_RELATIVE_ALT (3),
  params [hold 0, acceptance radius 0, pass-through 0, yaw null (= NaN, keep the yaw
  mode), latitude, longitude, altitude relative to home], as QGroundControl writes them.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from foxhunt.outputs.files import atomic_write, write_json

KML_NS = "http://www.opengis.net/kml/2.2"
MAV_CMD_NAV_WAYPOINT = 16
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_AUTOPILOT_GENERIC = 0
MAV_TYPE_FIXED_WING = 1


def _lonlatalt(points: np.ndarray) -> list[list[float]]:
    """(L, 2 or 3) rows of lat, lon[, alt] -> [[lon, lat(, alt)], ...] as plain floats."""
    p = np.asarray(points, dtype=float)
    out = [[float(r[1]), float(r[0])] + ([float(r[2])] if p.shape[1] > 2 else []) for r in p]
    return out


def geojson(
    tracks: dict[int, np.ndarray],
    estimate: Sequence[float] | np.ndarray,
    ellipse: np.ndarray,
    properties: dict[str, Any] | None = None,
) -> dict:
    """FeatureCollection of the UAV tracks (id -> (L, 3) lat, lon, alt), the estimate
    (lat, lon) and its error ellipse ((P, 2) lat, lon, closed and counter-clockwise)."""
    feats = [
        {"type": "Feature", "properties": {"kind": "uav_track", "uav": uid},
         "geometry": {"type": "LineString", "coordinates": _lonlatalt(tr)}}
        for uid, tr in tracks.items()
    ]
    feats.append({"type": "Feature", "properties": {"kind": "estimate", **(properties or {})},
                  "geometry": {"type": "Point", "coordinates": _lonlatalt(np.asarray(estimate)[None])[0]}})
    feats.append({"type": "Feature", "properties": {"kind": "error_ellipse_95"},
                  "geometry": {"type": "Polygon", "coordinates": [_lonlatalt(ellipse)]}})
    return {"type": "FeatureCollection", "features": feats}


def _coords(points: np.ndarray) -> str:
    return " ".join(",".join(repr(v) for v in c) for c in _lonlatalt(points))


def kml(tracks: dict[int, np.ndarray], estimate: Sequence[float] | np.ndarray, ellipse: np.ndarray, name: str, description: str = "") -> str:
    """KML 2.2 document text with the same content as `geojson`."""
    ET.register_namespace("", KML_NS)
    q = lambda tag: f"{{{KML_NS}}}{tag}"  # noqa: E731
    root = ET.Element(q("kml"))
    doc = ET.SubElement(root, q("Document"))
    ET.SubElement(doc, q("name")).text = name
    for sid, color in (("track", "ff00a5ff"), ("estimate", "ff0000ff"), ("ellipse", "ff0000ff")):
        style = ET.SubElement(doc, q("Style"), id=sid)
        ET.SubElement(ET.SubElement(style, q("LineStyle")), q("color")).text = color
        if sid == "ellipse":
            poly = ET.SubElement(style, q("PolyStyle"))
            ET.SubElement(poly, q("color")).text = "400000ff"

    def placemark(title: str, style: str) -> ET.Element:
        pm = ET.SubElement(doc, q("Placemark"))
        ET.SubElement(pm, q("name")).text = title
        ET.SubElement(pm, q("styleUrl")).text = f"#{style}"
        return pm

    for uid, tr in tracks.items():
        line = ET.SubElement(placemark(f"UAV {uid}", "track"), q("LineString"))
        ET.SubElement(line, q("altitudeMode")).text = "absolute"
        ET.SubElement(line, q("coordinates")).text = _coords(tr)
    pm = placemark("emitter estimate", "estimate")
    ET.SubElement(pm, q("description")).text = description
    ET.SubElement(ET.SubElement(pm, q("Point")), q("coordinates")).text = _coords(np.asarray(estimate)[None])
    poly = ET.SubElement(placemark("95 % error ellipse", "ellipse"), q("Polygon"))
    ring = ET.SubElement(ET.SubElement(poly, q("outerBoundaryIs")), q("LinearRing"))
    ET.SubElement(ring, q("coordinates")).text = _coords(ellipse)
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def write_geojson(path: str | Path, collection: dict) -> Path:
    return write_json(path, collection)


def write_text(path: str | Path, text: str) -> Path:
    def write(f: IO) -> None:
        f.write(text)

    return atomic_write(path, write)


def qgc_plan(
    waypoints: np.ndarray,
    home: Sequence[float] | np.ndarray,
    cruise_speed: float,
    vehicle_type: int = MAV_TYPE_FIXED_WING,
    firmware_type: int = MAV_AUTOPILOT_GENERIC,
    keep_out: Sequence[tuple[np.ndarray, float]] = (),
    keep_in: np.ndarray | None = None,
) -> dict:
    """A QGroundControl plan: waypoints (K, 3) latitude, longitude [deg], altitude above
    home [m]; home (3,) latitude, longitude, altitude [m, AMSL as QGC shows it];
    cruise_speed [m/s]. Every waypoint is a MAV_CMD_NAV_WAYPOINT SimpleItem.
    The geofence: keep-out circles (center (lat, lon), radius [m]) and a keep-in
    polygon (P, 2) of (lat, lon) vertices, both optional."""
    items = [
        {
            "type": "SimpleItem",
            "autoContinue": True,
            "command": MAV_CMD_NAV_WAYPOINT,
            "doJumpId": j + 1,
            "frame": MAV_FRAME_GLOBAL_RELATIVE_ALT,
            "params": [0, 0, 0, None, float(lat), float(lon), float(alt)],
        }
        for j, (lat, lon, alt) in enumerate(np.asarray(waypoints, dtype=float))
    ]
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "foxhunt",
        "mission": {
            "version": 2,
            "firmwareType": firmware_type,
            "vehicleType": vehicle_type,
            "cruiseSpeed": float(cruise_speed),
            "hoverSpeed": float(cruise_speed),
            "plannedHomePosition": [float(v) for v in home],
            "items": items,
        },
        "geoFence": {
            "version": 2,
            "circles": [
                {"version": 1, "inclusion": False, "circle": {"center": [float(c[0]), float(c[1])], "radius": float(r)}}
                for c, r in keep_out
            ],
            "polygons": [] if keep_in is None else [
                {"version": 1, "inclusion": True, "polygon": [[float(a), float(b)] for a, b in keep_in]}
            ],
        },
        "rallyPoints": {"version": 2, "points": []},
    }


def write_qgc_plan(path: str | Path, plan: dict) -> Path:
    def write(f: IO) -> None:
        json.dump(plan, f, indent=4, allow_nan=False)
        f.write("\n")

    return atomic_write(path, write)
