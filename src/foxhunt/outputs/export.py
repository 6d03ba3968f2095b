"""Map and mission files: GeoJSON, KML and QGroundControl .plan, each written atomically.

- GeoJSON (RFC 7946): a FeatureCollection; positions are [longitude, latitude, altitude]
  (WGS-84, degrees, metres), polygon rings closed and counter-clockwise. QGIS opens it.
  Heights are above the WGS-84 ellipsoid, as RFC 7946 defines them (each track's
  properties say so: "height": GEOJSON_HEIGHTS).
- KML 2.2 (OGC): a Document of Placemarks; coordinates "lon,lat,alt". Google Earth opens it.
  Valid against the OGC KML 2.2 schema (element order included; the tests validate it with
  fastkml in strict mode). UAV tracks use altitudeMode absolute, which means metres above
  mean sea level: the ellipsoidal heights given are converted with the EGM96 geoid
  (foxhunt.geoid); the estimate and the ellipse are clamped to the ground. The Document's
  description says so.
- QGroundControl plan (JSON, fileType "Plan", version 1, mission version 2): optionally a
  MAV_CMD_NAV_TAKEOFF (22) SimpleItem, one MAV_CMD_NAV_WAYPOINT (16) SimpleItem per waypoint in
  MAV_FRAME_GLOBAL_RELATIVE_ALT (3), params [hold 0, acceptance radius, pass-through 0, yaw
  null (= NaN, keep the yaw mode), latitude, longitude, altitude relative to home], as
  QGroundControl writes them, optionally a MAV_CMD_NAV_RETURN_TO_LAUNCH (20) item in
  MAV_FRAME_MISSION (2); plannedHomePosition's altitude is above mean sea level (EGM96).
  `mission_items_int` gives the items as MAVLink MISSION_ITEM_INT fields. What goes into a
  mission (the thinning, the fence margin) is foxhunt.outputs.waypoint_missions's.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from foxhunt import geoid
from foxhunt.outputs.files import atomic_write, write_json

KML_NS = "http://www.opengis.net/kml/2.2"
MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_TAKEOFF = 22
MAV_FRAME_MISSION = 2
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
TAKEOFF_PITCH = 15.0  # deg: MAV_CMD_NAV_TAKEOFF param 1, the minimum pitch of a fixed-wing's climb-out
MAV_AUTOPILOT_GENERIC = 0
MAV_TYPE_FIXED_WING = 1


def _lonlatalt(points: np.ndarray) -> list[list[float]]:
    """(L, 2 or 3) rows of lat, lon[, alt] -> [[lon, lat(, alt)], ...] as plain floats."""
    p = np.asarray(points, dtype=float)
    out = [[float(r[1]), float(r[0])] + ([float(r[2])] if p.shape[1] > 2 else []) for r in p]
    return out


GEOJSON_HEIGHTS = "m above the WGS-84 ellipsoid"


def geojson(
    tracks: dict[int, np.ndarray],
    estimate: Sequence[float] | np.ndarray,
    ellipse: np.ndarray,
    properties: dict[str, Any] | None = None,
) -> dict:
    """FeatureCollection of the UAV tracks (id -> (L, 3) lat, lon, alt), the estimate
    (lat, lon) and its error ellipse ((P, 2) lat, lon, closed and counter-clockwise)."""
    feats = [
        {
            "type": "Feature",
            "properties": {"kind": "uav_track", "uav": uid, "height": GEOJSON_HEIGHTS},
            "geometry": {"type": "LineString", "coordinates": _lonlatalt(tr)},
        }
        for uid, tr in tracks.items()
    ]
    feats.append(
        {
            "type": "Feature",
            "properties": {"kind": "estimate", **(properties or {})},
            "geometry": {"type": "Point", "coordinates": _lonlatalt(np.asarray(estimate)[None])[0]},
        }
    )
    feats.append(
        {
            "type": "Feature",
            "properties": {"kind": "error_ellipse_95"},
            "geometry": {"type": "Polygon", "coordinates": [_lonlatalt(ellipse)]},
        }
    )
    return {"type": "FeatureCollection", "features": feats}


def _coords(points: np.ndarray) -> str:
    return " ".join(",".join(repr(v) for v in c) for c in _lonlatalt(points))


KML_HEIGHTS = (
    "Track heights (altitudeMode absolute) are metres above mean sea level (EGM96 geoid); "
    "the estimate and its 95 % error ellipse are on the ground."
)


def kml(
    tracks: dict[int, np.ndarray],
    estimate: Sequence[float] | np.ndarray,
    ellipse: np.ndarray,
    name: str,
    description: str = "",
) -> str:
    """KML 2.2 document text with the same content as `geojson`: tracks (id -> (L, 3) lat, lon
    [deg], height above the WGS-84 ellipsoid [m]) are written at their heights above mean sea
    level (EGM96); `description` goes to the estimate's Placemark."""
    ET.register_namespace("", KML_NS)
    q = lambda tag: f"{{{KML_NS}}}{tag}"
    root = ET.Element(q("kml"))
    doc = ET.SubElement(root, q("Document"))
    ET.SubElement(doc, q("name")).text = name
    ET.SubElement(doc, q("description")).text = KML_HEIGHTS
    for sid, color in (("track", "ff00a5ff"), ("estimate", "ff0000ff"), ("ellipse", "ff0000ff")):
        style = ET.SubElement(doc, q("Style"), id=sid)
        ET.SubElement(ET.SubElement(style, q("LineStyle")), q("color")).text = color
        if sid == "ellipse":
            poly = ET.SubElement(style, q("PolyStyle"))
            ET.SubElement(poly, q("color")).text = "400000ff"

    def placemark(title: str, style: str, text: str | None = None) -> ET.Element:
        # KML 2.2's schema fixes the order: name, ..., description, ..., styleUrl, ..., geometry
        pm = ET.SubElement(doc, q("Placemark"))
        ET.SubElement(pm, q("name")).text = title
        if text is not None:
            ET.SubElement(pm, q("description")).text = text
        ET.SubElement(pm, q("styleUrl")).text = f"#{style}"
        return pm

    for uid, tr in tracks.items():
        line = ET.SubElement(placemark(f"UAV {uid}", "track"), q("LineString"))
        ET.SubElement(line, q("altitudeMode")).text = "absolute"
        ET.SubElement(line, q("coordinates")).text = _coords(msl_track(tr))
    pm = placemark("emitter estimate", "estimate", description)
    ET.SubElement(ET.SubElement(pm, q("Point")), q("coordinates")).text = _coords(np.asarray(estimate)[None])
    poly = ET.SubElement(placemark("95 % error ellipse", "ellipse"), q("Polygon"))
    ring = ET.SubElement(ET.SubElement(poly, q("outerBoundaryIs")), q("LinearRing"))
    ET.SubElement(ring, q("coordinates")).text = _coords(ellipse)
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def msl_track(track: np.ndarray) -> np.ndarray:
    """(L, 3) lat, lon [deg], height above the WGS-84 ellipsoid [m] -> the same with the height
    above mean sea level (EGM96) [m]."""
    t = np.array(track, dtype=float)
    t[:, 2] = geoid.ellipsoidal_to_msl(t[:, 2], t[:, 0], t[:, 1])
    return t


def write_geojson(path: str | Path, collection: dict) -> Path:
    return write_json(path, collection)


def write_text(path: str | Path, text: str) -> Path:
    def write(f: IO) -> None:
        f.write(text)

    return atomic_write(path, write)


def _item(j: int, command: int, frame: int, params: list) -> dict:
    return {
        "type": "SimpleItem",
        "autoContinue": True,
        "command": command,
        "doJumpId": j,
        "frame": frame,
        "params": params,
    }


def qgc_plan(
    waypoints: np.ndarray,
    home: Sequence[float] | np.ndarray,
    cruise_speed: float,
    vehicle_type: int = MAV_TYPE_FIXED_WING,
    firmware_type: int = MAV_AUTOPILOT_GENERIC,
    keep_out: Sequence[tuple[np.ndarray, float]] = (),
    keep_in: np.ndarray | None = None,
    acceptance_radius: float = 0.0,
    takeoff_altitude: float | None = None,
    return_to_launch: bool = False,
    info: dict[str, Any] | None = None,
) -> dict:
    """A QGroundControl plan: waypoints (K, 3) latitude, longitude [deg], altitude above
    home [m]; home (3,) latitude, longitude [deg], altitude [m above mean sea level, as QGC
    and MAVLink take it]; cruise_speed [m/s]. Every waypoint is a MAV_CMD_NAV_WAYPOINT
    SimpleItem with `acceptance_radius` [m] (param 2); with `takeoff_altitude` [m above home]
    a MAV_CMD_NAV_TAKEOFF item (minimum pitch TAKEOFF_PITCH, at home) comes first, with
    `return_to_launch` a MAV_CMD_NAV_RETURN_TO_LAUNCH item last. The geofence: keep-out
    circles (center (lat, lon), radius [m]) and a keep-in polygon (P, 2) of (lat, lon)
    vertices, both optional. `info` (JSON-ready) goes under the top-level key "foxhunt"."""
    items = []
    if takeoff_altitude is not None:
        items.append(
            _item(
                1,
                MAV_CMD_NAV_TAKEOFF,
                MAV_FRAME_GLOBAL_RELATIVE_ALT,
                [TAKEOFF_PITCH, 0, 0, None, float(home[0]), float(home[1]), float(takeoff_altitude)],
            )
        )
    for lat, lon, alt in np.asarray(waypoints, dtype=float):
        items.append(
            _item(
                len(items) + 1,
                MAV_CMD_NAV_WAYPOINT,
                MAV_FRAME_GLOBAL_RELATIVE_ALT,
                [0, float(acceptance_radius), 0, None, float(lat), float(lon), float(alt)],
            )
        )
    if return_to_launch:
        items.append(_item(len(items) + 1, MAV_CMD_NAV_RETURN_TO_LAUNCH, MAV_FRAME_MISSION, [0, 0, 0, 0, 0, 0, 0]))
    plan = {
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
            "polygons": []
            if keep_in is None
            else [{"version": 1, "inclusion": True, "polygon": [[float(a), float(b)] for a, b in keep_in]}],
        },
        "rallyPoints": {"version": 2, "points": []},
    }
    if info is not None:
        plan["foxhunt"] = info
    return plan


GLOBAL_FRAMES = (0, MAV_FRAME_GLOBAL_RELATIVE_ALT, 5, 6, 10, 11)  # MAV_FRAME_GLOBAL*, also *_INT and TERRAIN


def mission_items_int(plan: dict) -> list[dict[str, Any]]:
    """The plan's items as the fields of MAVLink MISSION_ITEM_INT messages (seq from 0 in item
    order, mission_type 0, autocontinue 1, current 0): param1..4 (null -> NaN), x, y = latitude,
    longitude in degrees x 1e7 (int32) in a global frame, z = altitude [m]."""
    out = []
    for seq, item in enumerate(plan["mission"]["items"]):
        p = [float("nan") if v is None else float(v) for v in item["params"]]
        glob = item["frame"] in GLOBAL_FRAMES
        out.append(
            {
                "seq": seq,
                "frame": item["frame"],
                "command": item["command"],
                "current": 0,
                "autocontinue": int(bool(item["autoContinue"])),
                "param1": p[0],
                "param2": p[1],
                "param3": p[2],
                "param4": p[3],
                "x": round(p[4] * 1e7) if glob else int(p[4]),
                "y": round(p[5] * 1e7) if glob else int(p[5]),
                "z": p[6],
                "mission_type": 0,
            }
        )
    return out


def write_qgc_plan(path: str | Path, plan: dict) -> Path:
    def write(f: IO) -> None:
        json.dump(plan, f, indent=4, allow_nan=False)
        f.write("\n")

    return atomic_write(path, write)
