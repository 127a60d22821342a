"""The argoverse-api city vector maps (XML): a streaming parser, a lane grid index, a per-process cache.

Format (`pruned_argoverse_{MIA_10316,PIT_10314}_vector_map.xml`, root `<ArgoverseVectorMap>`):

- `<node id="…" x="…" y="…"/>`: a map point in city coordinates (metres; an optional `height` is ignored, the
  lane centerlines are 2-D, so z = 0);
- `<way lane_id="…">`: one lane segment, whose children are `<nd ref="node id"/>` (the centerline, in driving
  order) and `<tag k="…" v="…"/>`: `has_traffic_control`, `is_intersection` ("True"/"False"), `turn_direction`
  ("NONE"/"LEFT"/"RIGHT"), `l_neighbor_id`, `r_neighbor_id` (a lane id or "None"), and `predecessor` /
  `successor` (repeatable, one lane id each).

The parser is tolerant where real files vary: a missing tag means False / NONE / no link, "None" means no link,
nodes may come before or after the ways that use them, links may name lanes absent from the file (the maps are
"pruned"). It is strict where guessing would corrupt the map: a `<nd>` naming no node, a way without nodes or
lane_id, non-numeric coordinates or ids raise `MapFormatError` naming the file.

Parsing is the serial part of a run (bench/convert_av1.py), so it is fast twice over. Files in the exact layout
argoverse-api writes are read by whole-file regex passes and numpy (`_parse_fast`, faster than ElementTree); any other
layout, malformed files included, goes to a streaming `iterparse` reader that clears every finished element
(real files are ~50-100 MB) and words the errors; both give identical maps (tested). A city is parsed once per
process (`load_city_map` caches by path, size and mtime) because every worker converts many sequences of the
same two cities, and before a multi-worker run the parent parses the cities in parallel (`preload_city_maps`).
"""

from __future__ import annotations

import hashlib
import io
import math
import multiprocessing
import re
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
from smartpretrain.schema import EdgeType, TurnDirection

MAP_GLOB = "pruned_argoverse_*_vector_map.xml"
GRID_CELL_M = 64.0  # lane segments are ~10-60 m: each lands in 1-4 cells, a 100 m query touches ~25 cells
_LINK_TAGS = {"predecessor": EdgeType.PREDECESSOR, "successor": EdgeType.SUCCESSOR,
              "l_neighbor_id": EdgeType.LEFT_NEIGHBOR, "r_neighbor_id": EdgeType.RIGHT_NEIGHBOR}
_LINK_TAGS_B = {k.encode(): int(v) for k, v in _LINK_TAGS.items()}
_TURNS = {"NONE": TurnDirection.NONE, "LEFT": TurnDirection.LEFT, "RIGHT": TurnDirection.RIGHT}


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
class LaneGrid:
    """Uniform grid over lane bounding boxes: cell -> lanes whose bbox overlaps it (CSR via sorted keys)."""

    cell: float
    x0: float
    y0: float
    nx: int
    ny: int
    keys: np.ndarray  # int64 [K] sorted cell keys (ix * ny + iy)
    lanes: np.ndarray  # int64 [K] lane index per key

    @classmethod
    def build(cls, bbox: np.ndarray, cell: float = GRID_CELL_M) -> LaneGrid:
        if len(bbox) == 0:
            empty = np.zeros(0, dtype=np.int64)
            return cls(cell, 0.0, 0.0, 1, 1, empty, empty)
        x0, y0 = float(bbox[:, 0].min()), float(bbox[:, 1].min())
        ix0 = np.floor((bbox[:, 0] - x0) / cell).astype(np.int64)
        iy0 = np.floor((bbox[:, 1] - y0) / cell).astype(np.int64)
        ix1 = np.floor((bbox[:, 2] - x0) / cell).astype(np.int64)
        iy1 = np.floor((bbox[:, 3] - y0) / cell).astype(np.int64)
        nx, ny = int(ix1.max()) + 1, int(iy1.max()) + 1
        wx, wy = ix1 - ix0 + 1, iy1 - iy0 + 1
        per_lane = wx * wy
        lane = np.repeat(np.arange(len(bbox)), per_lane)
        j = np.arange(int(per_lane.sum())) - np.repeat(np.cumsum(per_lane) - per_lane, per_lane)
        ix = ix0[lane] + j // wy[lane]
        iy = iy0[lane] + j % wy[lane]
        keys = ix * ny + iy
        order = np.argsort(keys, kind="stable")
        return cls(cell, x0, y0, nx, ny, keys[order], lane[order])

    def candidates(self, points_xy: np.ndarray, radius: float) -> np.ndarray:
        """Sorted lane indices in cells within `radius` of a point (a superset of the exact answer)."""
        if len(points_xy) == 0 or len(self.keys) == 0:
            return np.zeros(0, dtype=np.int64)
        ix = np.floor((points_xy[:, 0] - self.x0) / self.cell).astype(np.int64)
        iy = np.floor((points_xy[:, 1] - self.y0) / self.cell).astype(np.int64)
        k = math.ceil(radius / self.cell)
        inside = (ix >= -k) & (ix < self.nx + k) & (iy >= -k) & (iy < self.ny + k)
        span = self.ny + 2 * k + 1  # keys over the grid grown by k, so a 1-D unique finds the distinct cells
        cells = np.unique((ix[inside] + k) * span + (iy[inside] + k))
        cx, cy = cells // span - k, cells % span - k
        d = np.arange(-k, k + 1)
        ax = (cx[:, None] + np.repeat(d, len(d))[None, :]).ravel()
        ay = (cy[:, None] + np.tile(d, len(d))[None, :]).ravel()
        inside = (ax >= 0) & (ax < self.nx) & (ay >= 0) & (ay < self.ny)
        wanted = np.unique(ax[inside] * self.ny + ay[inside])
        lo = np.searchsorted(self.keys, wanted, side="left")
        hi = np.searchsorted(self.keys, wanted, side="right")
        n = hi - lo
        if n.sum() == 0:
            return np.zeros(0, dtype=np.int64)
        idx = np.repeat(lo - np.cumsum(n) + n, n) + np.arange(int(n.sum()))
        return np.unique(self.lanes[idx])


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
        return cand[_boxes_near_points(self.bbox[cand], points_xy, radius)]


CLUSTER_M = 10.0  # points are grouped in cells this size for the exact box-distance test


def _box_distance(box: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Distance from boxes [C,1,4] to points [1,K] (broadcast), 0 inside."""
    dx = np.maximum(np.maximum(box[..., 0] - px, px - box[..., 2]), 0.0)
    dy = np.maximum(np.maximum(box[..., 1] - py, py - box[..., 3]), 0.0)
    return np.hypot(dx, dy)


def _boxes_near_points(box: np.ndarray, points: np.ndarray, radius: float) -> np.ndarray:
    """Mask [C]: box within `radius` of at least one point (exact).

    The points are grouped into 10 m cells, each with its tight bounding box Q: a lane box is near every point
    of Q when it is near Q's farthest corner (distance to a box is convex, so its maximum over Q is at a corner),
    near none when it is farther than `radius` from Q itself; only the few undecided (lane, Q) pairs are checked
    point by point. That keeps the test at ~C x clusters instead of C x points.
    """
    near = np.zeros(len(box), dtype=bool)
    if len(box) == 0 or len(points) == 0:
        return near
    key = np.floor(points / CLUSTER_M).astype(np.int64)
    key = key[:, 0] * 1_000_003 + key[:, 1]
    order = np.argsort(key, kind="stable")
    pts, key = points[order], key[order]
    starts = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
    q = np.stack([np.minimum.reduceat(pts[:, 0], starts), np.minimum.reduceat(pts[:, 1], starts),
                  np.maximum.reduceat(pts[:, 0], starts), np.maximum.reduceat(pts[:, 1], starts)], axis=1)
    b = box[:, None, :]
    # box-to-box distance (lower bound) and distance to the farthest corner of Q (upper bound)
    gx = np.maximum(np.maximum(b[..., 0] - q[None, :, 2], q[None, :, 0] - b[..., 2]), 0.0)
    gy = np.maximum(np.maximum(b[..., 1] - q[None, :, 3], q[None, :, 1] - b[..., 3]), 0.0)
    lower = np.hypot(gx, gy)
    upper = np.maximum(np.maximum(_box_distance(b, q[None, :, 0], q[None, :, 1]),
                                  _box_distance(b, q[None, :, 2], q[None, :, 3])),
                       np.maximum(_box_distance(b, q[None, :, 0], q[None, :, 3]),
                                  _box_distance(b, q[None, :, 2], q[None, :, 1])))
    near = (upper <= radius).any(axis=1)
    undecided = (lower <= radius) & ~near[:, None]
    lanes, clusters = np.nonzero(undecided)
    if len(lanes):
        ends = np.append(starts[1:], len(pts))
        n = ends[clusters] - starts[clusters]
        point = np.repeat(starts[clusters] - np.cumsum(n) + n, n) + np.arange(int(n.sum()))
        lane = np.repeat(lanes, n)
        d = _box_distance(box[lane], pts[point, 0], pts[point, 1])
        near[np.unique(lane[d <= radius])] = True
    return near


def _bool(value: str | None) -> bool:
    return value is not None and value.strip().lower() == "true"


def _lane_ref(value: str | None) -> int | None:
    """A lane id from a link tag; None for "None", empty or missing."""
    if value is None or value.strip() in ("", "None", "none"):
        return None
    return int(value)


# The fast path reads exactly the layout argoverse-api (and our writer) emits, attribute order included. Anything
# else in a file (another attribute order, comments, entities, single quotes, a malformed element) makes the
# element counts disagree and the file is read by the streaming XML parser instead, so the result never depends
# on which path read it; the tests check both paths agree.
_NODE_RE = re.compile(rb'<node id="(-?\d+)" x="([-+.0-9eE]+)" y="([-+.0-9eE]+)"(?: height="[^"<>&]*")?\s*/>')
_WAY_RE = re.compile(rb'<way lane_id="(-?\d+)">(.*?)</way>', re.DOTALL)
_ND_RE = re.compile(rb'<nd ref="(-?\d+)"\s*/>')
_TAG_RE = re.compile(rb'<tag k="([^"<>&]*)" v="([^"<>&]*)"\s*/>')
_DECL_RE = re.compile(rb'\s*<\?xml[^<>]*\?>')
_ROOT = (b"<ArgoverseVectorMap>", b"</ArgoverseVectorMap>")


def parse_city_map(path: Path, city: str = "") -> CityMap:
    """Parse one city map file; raises MapFormatError naming the file for anything malformed.

    Why two parsers: ElementTree makes one Python object per element, slow on 50-100 MB files, and the parse is
    serial work before the workers start. The regex reader takes whole-file passes in C and turns the numbers
    into arrays with numpy; files it does not recognise, malformed ones included, go to the streaming parser,
    which also words the errors.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MapFormatError(f"{path}: cannot read: {exc}") from exc
    fields = _parse_fast(data)
    if fields is None:
        return parse_city_map_streaming(path, city)
    return _assemble(path, city, *fields)


def _last_per_lane(lane_of: np.ndarray, mask: np.ndarray, values: np.ndarray, num_lanes: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(lanes that have the tag, its last value in each): the streaming parser's dict keeps the last one too."""
    index = np.flatnonzero(mask)
    lanes = lane_of[index]
    last = np.ones(len(index), dtype=bool)
    last[:-1] = lanes[1:] != lanes[:-1]
    return lanes[last], values[index[last]]


def _tag_values(lanes: np.ndarray, values: np.ndarray, num_lanes: int, default: object, convert) -> list:
    """Per lane: convert(value) of its tag, `default` for lanes without one (each distinct value converted once)."""
    out = [default] * num_lanes
    if len(values):
        distinct, inverse = np.unique(values, return_inverse=True)
        converted = [convert(v) for v in distinct.tolist()]
        for lane, k in zip(lanes.tolist(), inverse.tolist()):
            out[lane] = converted[k]
    return out


def _parse_fast(data: bytes) -> tuple | None:
    """The `_assemble` arguments of a file in the writer's exact layout, or None for anything else.

    Whole-file regex passes (C loops), C-level int/float over the captured bytes, numpy for the tags; per lane
    only three byte counts, which check that every '<' of the file is a recognised, well-formed element.
    """
    decl = _DECL_RE.match(data)
    body_start = decl.end() if decl else 0
    head = data[body_start:body_start + 64].lstrip()
    if not head.startswith(_ROOT[0]) or not data.rstrip().endswith(_ROOT[1]) or b"&" in data:
        return None
    ways = _WAY_RE.findall(data)
    num_lanes = len(ways)
    counts = [body.count(b"<nd ") for _, body in ways]
    tag_counts = [body.count(b"<tag ") for _, body in ways]
    inner = sum(body.count(b"<") for _, body in ways)
    nodes = _NODE_RE.findall(data)
    refs = _ND_RE.findall(data)
    tags = _TAG_RE.findall(data)
    # Every '<' is a recognised element: nodes outside the ways, only nd and tag inside them, each well-formed.
    if (num_lanes and min(counts) == 0) or inner != sum(counts) + sum(tag_counts) or len(refs) != sum(counts) \
            or len(tags) != sum(tag_counts) or data.count(b"<") != len(nodes) + 2 * num_lanes + inner + 2 + (
            decl is not None):
        return None  # (a lane without nodes included: the streaming parser words that error)
    tag_lane = np.repeat(np.arange(num_lanes), tag_counts)
    try:  # int() and float() of the bytes: the streaming parser's own conversions
        if nodes:
            ids_b, xs_b, ys_b = zip(*nodes)
            node_xy = np.empty((len(nodes), 2))
            node_xy[:, 0] = list(map(float, xs_b))
            node_xy[:, 1] = list(map(float, ys_b))
            node_ids = np.array(list(map(int, ids_b)), dtype=np.int64)
        else:
            node_ids, node_xy = np.zeros(0, dtype=np.int64), np.zeros((0, 2))
        ref = np.array(list(map(int, refs)), dtype=np.int64)
        lane_ids = np.array([int(lane) for lane, _ in ways], dtype=np.int64)
        tag_table = np.array(tags, dtype=bytes).reshape(-1, 2)
        keys, values = tag_table[:, 0], tag_table[:, 1]
        link_type = np.full(len(keys), -1, dtype=np.int64)
        for key, relation in _LINK_TAGS_B.items():
            link_type[keys == key] = relation
        is_link = np.flatnonzero(link_type >= 0)
        targets = [_lane_ref(v.decode()) for v in values[is_link].tolist()]
    except (ValueError, UnicodeDecodeError, OverflowError):
        return None
    named = np.array([t is not None for t in targets], dtype=bool)
    link_index = is_link[named]
    link_target = [t for t in targets if t is not None]
    is_true = lambda v: v.strip().lower() == b"true"  # noqa: E731
    inter = _tag_values(*_last_per_lane(tag_lane, keys == b"is_intersection", values, num_lanes), num_lanes,
                        False, is_true)
    control = _tag_values(*_last_per_lane(tag_lane, keys == b"has_traffic_control", values, num_lanes), num_lanes,
                          False, is_true)
    turn = _tag_values(*_last_per_lane(tag_lane, keys == b"turn_direction", values, num_lanes), num_lanes,
                       int(TurnDirection.NONE),
                       lambda v: int(_TURNS.get(v.decode().strip().upper(), TurnDirection.UNKNOWN)))
    return (node_ids, node_xy, lane_ids, ref, counts, inter, turn, control, tag_lane[link_index],
            link_type[link_index], link_target)


def parse_city_map_streaming(path: Path, city: str = "") -> CityMap:
    """Stream-parse one city map file with ElementTree (any valid XML layout); errors name the file."""
    path = Path(path)
    node_ids: list[int] = []
    node_xy: list[float] = []
    lane_ids: list[int] = []
    refs: list[int] = []
    counts: list[int] = []
    inter: list[bool] = []
    turn: list[int] = []
    control: list[bool] = []
    link_src: list[int] = []
    link_type: list[int] = []
    link_target: list[int] = []
    lane = ""
    try:
        context = ET.iterparse(path, events=("start", "end"))
        _, root = next(context)
        for event, elem in context:
            if event != "end":
                continue
            tag = elem.tag
            if tag == "node":
                node_ids.append(int(elem.attrib["id"]))
                node_xy.append(float(elem.attrib["x"]))
                node_xy.append(float(elem.attrib["y"]))
                root.clear()
            elif tag == "way":
                lane = elem.attrib.get("lane_id", "")
                if not lane:
                    raise MapFormatError(f"{path}: a <way> has no lane_id attribute")
                index = len(lane_ids)
                lane_ids.append(int(lane))
                tags: dict[str, str] = {}
                n = 0
                for child in elem:
                    if child.tag == "nd":
                        refs.append(int(child.attrib["ref"]))
                        n += 1
                    elif child.tag == "tag":
                        k, v = child.attrib.get("k", ""), child.attrib.get("v")
                        relation = _LINK_TAGS.get(k)
                        if relation is not None:
                            target = _lane_ref(v)
                            if target is not None:
                                link_src.append(index)
                                link_type.append(int(relation))
                                link_target.append(target)
                        elif v is not None:
                            tags[k] = v
                if n == 0:
                    raise MapFormatError(f"{path}: lane {lane} has no <nd> nodes")
                counts.append(n)
                inter.append(_bool(tags.get("is_intersection")))
                control.append(_bool(tags.get("has_traffic_control")))
                turn.append(int(_TURNS.get(tags.get("turn_direction", "NONE").strip().upper(),
                                           TurnDirection.UNKNOWN)))
                root.clear()
    except MapFormatError:
        raise
    except ET.ParseError as exc:
        raise MapFormatError(f"{path}: malformed XML: {exc}") from exc
    except (KeyError, ValueError) as exc:
        where = f" (lane {lane})" if lane else ""
        raise MapFormatError(f"{path}: bad node or lane{where}: {type(exc).__name__}: {exc}") from exc
    return _assemble(path, city, node_ids, node_xy, lane_ids, refs, counts, inter, turn, control, link_src,
                     link_type, link_target)


def _assemble(path: Path, city: str, node_ids: list[int], node_xy: list[float], lane_ids: list[int],
              refs: list[int], counts: list[int], inter: list[bool], turn: list[int], control: list[bool],
              link_src: list[int], link_type: list[int], link_target: list[int]) -> CityMap:
    """Resolve node refs and link targets with numpy (sorted lookups), then index the lanes."""
    ids = np.asarray(node_ids, dtype=np.int64)
    xy = np.asarray(node_xy, dtype=np.float64).reshape(-1, 2)
    order = np.argsort(ids, kind="stable")
    sorted_ids = ids[order]
    if len(sorted_ids) > 1 and np.any(sorted_ids[1:] == sorted_ids[:-1]):
        dup = int(sorted_ids[1:][sorted_ids[1:] == sorted_ids[:-1]][0])
        raise MapFormatError(f"{path}: node id {dup} appears twice")
    ref = np.asarray(refs, dtype=np.int64)
    pos = np.searchsorted(sorted_ids, ref)
    pos_c = np.minimum(pos, max(len(sorted_ids) - 1, 0))
    found = (pos < len(sorted_ids)) & (sorted_ids[pos_c] == ref) if len(sorted_ids) else np.zeros(len(ref), bool)
    lanes = np.asarray(lane_ids, dtype=np.int64)
    cnt = np.asarray(counts, dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(cnt)]).astype(np.int64)
    if not found.all():
        bad = int(np.flatnonzero(~found)[0])
        owner = int(np.searchsorted(offsets, bad, side="right")) - 1
        raise MapFormatError(f"{path}: lane {int(lanes[owner])} names node {int(ref[bad])}, which is not in the file")
    points = np.zeros((len(ref), 3), dtype=np.float64)
    points[:, :2] = xy[order[pos_c]]
    if not np.isfinite(points).all():
        raise MapFormatError(f"{path}: non-finite node coordinates")
    lane_order = np.argsort(lanes, kind="stable")
    sorted_lanes = lanes[lane_order]
    if len(sorted_lanes) > 1 and np.any(sorted_lanes[1:] == sorted_lanes[:-1]):
        dup = int(sorted_lanes[1:][sorted_lanes[1:] == sorted_lanes[:-1]][0])
        raise MapFormatError(f"{path}: lane id {dup} appears twice")

    src = np.asarray(link_src, dtype=np.int64)
    target_id = np.asarray(link_target, dtype=np.int64)
    lpos = np.searchsorted(sorted_lanes, target_id)
    lpos_c = np.minimum(lpos, max(len(sorted_lanes) - 1, 0))
    hit = (lpos < len(sorted_lanes)) & (sorted_lanes[lpos_c] == target_id) if len(lanes) else np.zeros(0, bool)
    target = np.where(hit, lane_order[lpos_c] if len(lanes) else 0, -1).astype(np.int64)
    link_counts = np.bincount(src, minlength=len(lanes)) if len(src) else np.zeros(len(lanes), dtype=np.int64)
    # Links were appended lane by lane, so they are already grouped by source in lane order.
    link_offsets = np.concatenate([[0], np.cumsum(link_counts)]).astype(np.int64)

    if len(lanes):
        seg = np.repeat(np.arange(len(lanes)), cnt)
        bbox = np.empty((len(lanes), 4))
        for col, (fn, axis) in enumerate(((np.minimum, 0), (np.minimum, 1), (np.maximum, 0), (np.maximum, 1))):
            bbox[:, col] = fn.reduceat(points[:, axis], offsets[:-1]) if len(seg) else 0.0
    else:
        bbox = np.zeros((0, 4))
    return CityMap(
        city=city,
        path=path,
        lane_ids=lanes,
        points=points,
        offsets=offsets,
        is_intersection=np.asarray(inter, dtype=bool),
        turn_direction=np.asarray(turn, dtype=np.uint8),
        has_traffic_control=np.asarray(control, dtype=bool),
        link_offsets=link_offsets,
        link_type=np.asarray(link_type, dtype=np.uint8),
        link_target_id=target_id,
        link_target=target,
        bbox=bbox,
        grid=LaneGrid.build(bbox),
    )


# (resolved path, size, mtime_ns) -> parsed map or the error it raised; one entry per city file per process.
_CACHE: dict[tuple[str, int, int], CityMap | MapFormatError] = {}


def load_city_map(map_dir: Path, city: str) -> CityMap | None:
    """The parsed map of `city` in `map_dir` (cached per process), None when the folder has no file for it.

    A file rewritten in place (other size or mtime) is parsed again; a malformed one raises MapFormatError every
    time it is asked for, without being re-parsed.
    """
    path = city_map_path(map_dir, city)
    if path is None:
        return None
    key = _cache_key(path)
    cached = _CACHE.get(key)
    if cached is None:
        try:
            cached = parse_city_map(path, city)
        except MapFormatError as exc:
            cached = exc
        _CACHE[key] = cached
    if isinstance(cached, MapFormatError):
        raise cached
    return cached


def _cache_key(path: Path) -> tuple[str, int, int]:
    stat = path.stat()
    return str(path.resolve()), stat.st_size, stat.st_mtime_ns


def _map_to_bytes(city_map: CityMap) -> bytes:
    """A parsed map as .npz bytes (arrays and scalars only, never pickle), to hand it from one process to another."""
    grid = city_map.grid
    arrays = {f.name: getattr(city_map, f.name) for f in fields(CityMap) if f.name not in ("city", "path", "grid")}
    arrays |= {f"grid_{f.name}": np.asarray(getattr(grid, f.name)) for f in fields(LaneGrid)}
    buffer = io.BytesIO()
    np.savez(buffer, city=np.array(city_map.city), path=np.array(str(city_map.path)), **arrays)
    return buffer.getvalue()


def _map_from_bytes(data: bytes) -> CityMap:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        grid = LaneGrid(float(z["grid_cell"]), float(z["grid_x0"]), float(z["grid_y0"]), int(z["grid_nx"]),
                        int(z["grid_ny"]), z["grid_keys"], z["grid_lanes"])
        arrays = {f.name: z[f.name] for f in fields(CityMap) if f.name not in ("city", "path", "grid")}
        return CityMap(city=str(z["city"]), path=Path(str(z["path"])), grid=grid, **arrays)


def _parse_in_child(path: Path, city: str, conn) -> None:
    """Child side of `preload_city_maps`: parse one file and send it back (b"E" + message for a format error)."""
    try:
        conn.send_bytes(b"M" + _map_to_bytes(parse_city_map(path, city)))
    except MapFormatError as exc:
        conn.send_bytes(b"E" + str(exc).encode())
    finally:
        conn.close()


def _city_of(path: Path) -> str:
    return path.name.split("_")[2]  # pruned_argoverse_<CITY>_<id>_vector_map.xml


def preload_city_maps(map_dir: Path) -> None:
    """Fill the per-process cache with every city map in `map_dir` (errors are cached too and raised per scenario).

    Called in the parent before the workers fork. The files are parsed in parallel, one forked process per city
    beyond the first, because this parse is the serial part of a run that Amdahl's law charges to every worker
    count. The forked parsers return their map as .npz bytes over a pipe. Where fork is unsafe (polars is loaded
    here: its thread pool does not survive a fork) or unavailable, the files are parsed one after another.
    """
    paths = [p for p in sorted(Path(map_dir).glob(MAP_GLOB)) if _CACHE.get(_cache_key(p)) is None]
    children = []
    if len(paths) > 1 and "polars" not in sys.modules and "fork" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("fork")
        for path in paths[1:]:
            receive, send = context.Pipe(duplex=False)
            child = context.Process(target=_parse_in_child, args=(path, _city_of(path), send), daemon=True)
            child.start()
            send.close()
            children.append((path, child, receive))
        paths = paths[:1]
    for path in paths:
        try:
            load_city_map(map_dir, _city_of(path))
        except MapFormatError:
            pass
    for path, child, receive in children:
        try:
            message = receive.recv_bytes()
        except EOFError:  # the child died without an answer: parse here instead
            message = b""
        finally:
            receive.close()
            child.join()
        if message[:1] == b"M":
            _CACHE[_cache_key(path)] = _map_from_bytes(message[1:])
        elif message[:1] == b"E":
            _CACHE[_cache_key(path)] = MapFormatError(message[1:].decode())
        else:
            try:
                load_city_map(map_dir, _city_of(path))
            except MapFormatError:
                pass
