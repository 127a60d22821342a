"""A drive's GeoJSON map (format.py) -> the schema's map arrays: lane centrelines with their successor,
predecessor and neighbour links, and crosswalk outlines, resampled by SmartPretrain's `MapBuilder`.

A link to a lane the map does not hold is kept as an external edge (by lane id), as the built-in readers do.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.errors import SkipScenario
from smartpretrain.convert.map_builder import MapBuilder
from smartpretrain.schema import EdgeType, PolylineType

_LINKS = (("successors", EdgeType.SUCCESSOR), ("predecessors", EdgeType.PREDECESSOR))
_NEIGHBOURS = (("left_neighbor", EdgeType.LEFT_NEIGHBOR), ("right_neighbor", EdgeType.RIGHT_NEIGHBOR))


def _xyz(coordinates: list, what: str) -> np.ndarray:
    points = np.asarray(coordinates, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] not in (2, 3) or len(points) == 0 or not np.isfinite(points).all():
        raise ValueError(f"{what}: coordinates must be a non-empty list of finite [x, y] or [x, y, z]")
    return np.pad(points, ((0, 0), (0, 3 - points.shape[1])))


def read_map(path: Path, origin: np.ndarray, config: ConvertConfig) -> dict[str, np.ndarray]:
    """The map arrays of `path`, relative to `origin`; SkipScenario("missing map" / "malformed map") otherwise."""
    try:
        features = json.loads(Path(path).read_bytes())["features"]
    except FileNotFoundError as exc:
        raise SkipScenario("missing map", f"{path} does not exist") from exc
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SkipScenario("malformed map", f"{path}: {type(exc).__name__}: {exc}") from exc
    builder = MapBuilder()
    try:
        lanes = [f for f in features if f["properties"]["kind"] == "lane"]
        crosswalks = [f for f in features if f["properties"]["kind"] == "crosswalk"]
        index = {}
        for lane in lanes:
            if lane["geometry"]["type"] != "LineString":
                raise ValueError(f"lane {lane['properties']['id']} is a {lane['geometry']['type']}, not a LineString")
            lane_id = int(lane["properties"]["id"])
            index[lane_id] = builder.add(_xyz(lane["geometry"]["coordinates"], f"lane {lane_id}"),
                                         PolylineType.LANE_CENTERLINE, lane_id)
        for lane in lanes:
            _link(builder, index, lane["properties"])
        for crosswalk in crosswalks:
            cid = int(crosswalk["properties"]["id"])
            ring = _xyz(crosswalk["geometry"]["coordinates"][0], f"crosswalk {cid}")
            builder.add(ring, PolylineType.CROSSWALK, cid)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise SkipScenario("malformed map", f"{path}: {type(exc).__name__}: {exc}") from exc
    return builder.build(origin, config.map_spacing_m, config.map_tolerance_m)


def _link(builder: MapBuilder, index: dict[int, int], properties: dict) -> None:
    source = index[int(properties["id"])]
    targets = [(relation, int(t)) for key, relation in _LINKS for t in properties.get(key) or ()]
    targets += [(relation, int(properties[key])) for key, relation in _NEIGHBOURS if properties.get(key) is not None]
    for relation, target in targets:
        if target in index:
            builder.link(source, relation, index[target])
        else:
            builder.link_external(source, relation, target)
