"""One parsed argoverse-api city vector map (`CityMap`), where its files are, and their fingerprint.

Format (`pruned_argoverse_{MIA_10316,PIT_10314}_vector_map.xml`, root `<ArgoverseVectorMap>`):

- `<node id="…" x="…" y="…"/>`: a map point in city coordinates (metres; an optional `height` is ignored, the
  lane centerlines are 2-D, so z = 0);
- `<way lane_id="…">`: one lane segment, whose children are `<nd ref="node id"/>` (the centerline, in driving
  order) and `<tag k="…" v="…"/>`: `has_traffic_control`, `is_intersection` ("True"/"False"), `turn_direction`
  ("NONE"/"LEFT"/"RIGHT"), `l_neighbor_id`, `r_neighbor_id` (a lane id or "None"), and `predecessor` /
  `successor` (repeatable, one lane id each).

`map_xml` parses a file into a `CityMap`, `map_cache` keeps one per city per process, `lane_grid` finds the lanes
near a scenario's agents.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from smartpretrain.convert.lane_grid import LaneGrid, boxes_near_points

MAP_GLOB = "pruned_argoverse_*_vector_map.xml"
DEFAULT_MAP_RADIUS_M = 100.0  # lanes within this distance of any observed agent position are kept


class MapFormatError(ValueError):
    """A city map file that cannot be read as an argoverse-api vector map."""


def city_map_path(map_dir: Path, city: str) -> Path | None:
    """The map file of `city` (e.g. MIA -> pruned_argoverse_MIA_10316_vector_map.xml), or None."""
    matches = sorted(Path(map_dir).glob(f"pruned_argoverse_{city}_*_vector_map.xml"))
    return matches[0] if matches else None


def map_fingerprint(map_dir: Path) -> str:
    """16 hex chars over the sorted city-map file names and sizes: other maps give other shards."""
    digest = hashlib.sha256()
    for path in sorted(Path(map_dir).glob(MAP_GLOB)):
        digest.update(f"{path.name}\0{path.stat().st_size}\n".encode())
    return digest.hexdigest()[:16]


@dataclass
class CityMap:
    """All lane segments of one city: centerlines (flat, CSR), attributes, links (CSR by source lane), grid."""

    city: str
    path: Path
    lane_ids: np.ndarray  # int64 [L]
    points: np.ndarray  # float64 [P,3], z = 0
    offsets: np.ndarray  # int64 [L+1]
    is_intersection: np.ndarray  # bool [L]
    turn_direction: np.ndarray  # uint8 [L] (TurnDirection)
    has_traffic_control: np.ndarray  # bool [L]
    link_offsets: np.ndarray  # int64 [L+1]: links of lane i are link_*[link_offsets[i]:link_offsets[i+1]]
    link_type: np.ndarray  # uint8 [K] (EdgeType)
    link_target_id: np.ndarray  # int64 [K] lane id the link names
    link_target: np.ndarray  # int64 [K] its lane index, -1 when the lane is not in this map
    bbox: np.ndarray  # float64 [L,4] min x, min y, max x, max y
    grid: LaneGrid

    @property
    def num_lanes(self) -> int:
        return len(self.lane_ids)

    def centerline(self, lane: int) -> np.ndarray:
        return self.points[self.offsets[lane]: self.offsets[lane + 1]]

    def lanes_near(self, points_xy: np.ndarray, radius: float) -> np.ndarray:
        """Sorted indices of the lanes whose bounding box lies within `radius` metres of any of the points."""
        points_xy = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        cand = self.grid.candidates(points_xy, radius)
        if len(cand) == 0:
            return cand
        return cand[boxes_near_points(self.bbox[cand], points_xy, radius)]

