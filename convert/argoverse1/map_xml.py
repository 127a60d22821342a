"""Parsing an argoverse-api city vector map file (format: city_map.py) into a `CityMap`.

The parser is tolerant where real files vary: a missing tag means False / NONE / no link, "None" means no link,
nodes may come before or after the ways that use them, links may name lanes absent from the file (the maps are
"pruned"). It is strict where guessing would corrupt the map: a `<nd>` naming no node, a way without nodes or
lane_id, non-numeric coordinates or ids raise `MapFormatError` naming the file.

Parsing is the serial part of a run (bench/convert_av1.py), so it is fast twice over. Files in the exact layout
argoverse-api writes are read by whole-file regex passes and numpy (`_parse_fast`, faster than ElementTree); any other
layout, malformed files included, goes to a streaming `iterparse` reader that clears every finished element
(real files are ~50-100 MB) and words the errors; both give identical maps (tested).
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from smartpretrain.convert.argoverse1.city_map import CityMap, MapFormatError
from smartpretrain.convert.lane_grid import LaneGrid
from smartpretrain.schema import EdgeType, TurnDirection

_LINK_TAGS = {"predecessor": EdgeType.PREDECESSOR, "successor": EdgeType.SUCCESSOR,
              "l_neighbor_id": EdgeType.LEFT_NEIGHBOR, "r_neighbor_id": EdgeType.RIGHT_NEIGHBOR}
_LINK_TAGS_B = {k.encode(): int(v) for k, v in _LINK_TAGS.items()}
_TURNS = {"NONE": TurnDirection.NONE, "LEFT": TurnDirection.LEFT, "RIGHT": TurnDirection.RIGHT}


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

