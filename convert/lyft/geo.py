"""Lyft map coordinates -> the dataset's world frame: a GeoFrame's local centimetre offsets -> ECEF -> world.

A map element stores its points as centimetre deltas in the local frame of its `GeoFrame` (road_network.proto):
the frame's origin is a WGS84 latitude/longitude, its axes east-north-up turned by `bearing_degrees` (the angle
from true north clockwise to the frame's y axis), and an optional altitude lifts the origin along "up". The
scenes' world frame is tied to ECEF by `meta.json`'s `world_to_ecef` (4x4), so a local point goes
local -> ENU (bearing) -> ECEF (WGS84) -> world (inverse of world_to_ecef). l5kit's MapAPI does the same with
`pymap3d.enu2ecef(x, y, z, lat, lng, 0)`: it ignores the bearing and the altitude, which agree with this where a
frame has neither (bearing 0 and no altitude: the frames its maps are read with). The inverse (`world_to_local`)
is what the sample writer uses to store generated lanes the way the real map stores them.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

WGS84_A = 6378137.0  # equatorial radius, m
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
E7 = 1e7


class MetaError(ValueError):
    """A meta.json that does not give a usable world_to_ecef."""


def read_world_to_ecef(path: Path) -> np.ndarray:
    """The 4x4 `world_to_ecef` of a Lyft `meta.json`, checked (finite, invertible, affine)."""
    try:
        matrix = np.array(json.loads(Path(path).read_text())["world_to_ecef"], dtype=np.float64)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise MetaError(f"{path}: no readable world_to_ecef ({type(exc).__name__}: {exc})") from exc
    if matrix.shape != (4, 4) or not np.isfinite(matrix).all() or not np.allclose(matrix[3], [0, 0, 0, 1]):
        raise MetaError(f"{path}: world_to_ecef must be a finite 4x4 affine matrix, got shape {matrix.shape}")
    if abs(np.linalg.det(matrix[:3, :3])) < 1e-9:
        raise MetaError(f"{path}: world_to_ecef is not invertible")
    return matrix


def enu_axes(lat: float, lng: float) -> np.ndarray:
    """Columns east, north, up of the local tangent frame at geodetic (lat, lng) radians, in ECEF."""
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lng), math.cos(lng)
    return np.array([[-so, -sl * co, cl * co],
                     [co, -sl * so, cl * so],
                     [0.0, cl, sl]])


def geodetic_to_ecef(lat: float, lng: float, height: float = 0.0) -> np.ndarray:
    """ECEF point [3] of WGS84 geodetic latitude/longitude (radians) and ellipsoidal height (m)."""
    sl, cl = math.sin(lat), math.cos(lat)
    normal = WGS84_A / math.sqrt(1.0 - WGS84_E2 * sl * sl)
    return np.array([(normal + height) * cl * math.cos(lng), (normal + height) * cl * math.sin(lng),
                     (normal * (1.0 - WGS84_E2) + height) * sl])


def frame_to_world(lat_e7: int, lng_e7: int, bearing_degrees: float, altitude_cm: int, ecef_to_world: np.ndarray
                   ) -> np.ndarray:
    """The 4x4 affine map from a GeoFrame's local metres to world metres."""
    lat, lng = math.radians(lat_e7 / E7), math.radians(lng_e7 / E7)
    axes = enu_axes(lat, lng)
    b = math.radians(bearing_degrees)
    # local x = cos(b) east - sin(b) north, local y = sin(b) east + cos(b) north, z = up (road_network.proto)
    local_axes = axes @ np.array([[math.cos(b), math.sin(b), 0.0], [-math.sin(b), math.cos(b), 0.0],
                                  [0.0, 0.0, 1.0]])
    local_to_ecef = np.eye(4)
    local_to_ecef[:3, :3] = local_axes
    local_to_ecef[:3, 3] = geodetic_to_ecef(lat, lng, altitude_cm / 100.0)
    return ecef_to_world @ local_to_ecef


def deltas_to_world(dx_cm, dy_cm, dz_cm, frame_matrix: np.ndarray) -> np.ndarray:
    """World points [n,3] of centimetre deltas (the first from the frame origin, each next from the previous);
    a missing z is 0."""
    dx = np.asarray(dx_cm, dtype=np.float64)
    n = len(dx)
    dy = np.asarray(dy_cm, dtype=np.float64)
    dz = np.asarray(dz_cm, dtype=np.float64) if len(dz_cm) else np.zeros(n)
    if len(dy) != n or len(dz) != n:
        raise ValueError(f"point deltas of unequal length: x {n}, y {len(dy)}, z {len(dz)}")
    local = np.stack([np.cumsum(dx), np.cumsum(dy), np.cumsum(dz)], axis=1) / 100.0
    return local @ frame_matrix[:3, :3].T + frame_matrix[:3, 3]


def ecef_to_geodetic(point: np.ndarray) -> tuple[float, float, float]:
    """(lat, lng radians, height m) of an ECEF point (Bowring's iteration; sub-millimetre after a few rounds)."""
    x, y, z = (float(v) for v in point)
    lng = math.atan2(y, x)
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1.0 - WGS84_E2))
    height = 0.0
    for _ in range(8):
        sl = math.sin(lat)
        normal = WGS84_A / math.sqrt(1.0 - WGS84_E2 * sl * sl)
        height = p / math.cos(lat) - normal
        lat = math.atan2(z, p * (1.0 - WGS84_E2 * normal / (normal + height)))
    return lat, lng, height


def world_to_local_frame(world_point: np.ndarray, world_to_ecef: np.ndarray) -> tuple[int, int, np.ndarray]:
    """A GeoFrame for a point of the world (bearing 0, no altitude, like the real map's): (lat_e7, lng_e7, the
    4x4 map from world metres to that frame's local metres)."""
    ecef = world_to_ecef[:3, :3] @ np.asarray(world_point, dtype=np.float64) + world_to_ecef[:3, 3]
    lat, lng, _ = ecef_to_geodetic(ecef)
    lat_e7, lng_e7 = int(round(math.degrees(lat) * E7)), int(round(math.degrees(lng) * E7))
    to_world = frame_to_world(lat_e7, lng_e7, 0.0, 0, np.linalg.inv(world_to_ecef))
    return lat_e7, lng_e7, np.linalg.inv(to_world)
