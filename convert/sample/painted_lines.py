"""A simulated road's painted lines and kerbs as the long polylines real maps draw, for the writers whose format
keeps lines apart from lanes (WOMD road lines and road edges, INTERACTION's kerbs).

The simulator gives every lane segment its own two-point boundaries; a real map draws one line along the whole
road, shared by the lanes on both sides of it and continuing across the segments' joints (the real WOMD record's
road lines: a median of 76 points at ~0.5 m). So a line here follows a lane chain (each segment's boundary on one
side, continued into its successor's where the mark stays the same), and the chains that trace the same line
(the two lanes beside it, or the two directions of a centre line) become one line that every one of them refers to.
"""

from __future__ import annotations

import numpy as np
from smartpretrain.convert.sample.scene import SceneLane

_JOIN_M = 0.01  # boundary ends closer than this are one point
SIDES = ("left", "right")
_MIRRORED = {"DASH_SOLID_YELLOW": "SOLID_DASH_YELLOW", "DASH_SOLID_WHITE": "SOLID_DASH_WHITE"}


def _same_mark(mark: str) -> str:
    """A one-sided mark and its mirror are one painted line seen from its two sides."""
    return _MIRRORED.get(mark, mark)


def _bound(lane: SceneLane, side: str) -> np.ndarray:
    return lane.left_boundary if side == "left" else lane.right_boundary


def _mark(lane: SceneLane, side: str) -> str:
    return lane.left_mark if side == "left" else lane.right_mark


def _key(point: np.ndarray) -> tuple[int, int]:
    return int(round(float(point[0]) / _JOIN_M)), int(round(float(point[1]) / _JOIN_M))


def _continuations(lanes: list[SceneLane]) -> dict[tuple[int, str], tuple[int, str]]:
    """(lane, side) -> the (successor, side) its painted line continues into, where exactly one does."""
    by_id = {lane.lane_id: lane for lane in lanes}
    following: dict[tuple[int, str], tuple[int, str]] = {}
    incoming: dict[tuple[int, str], int] = {}
    for lane in lanes:
        for side in SIDES:
            if _mark(lane, side) == "NONE":
                continue
            end = _key(_bound(lane, side)[-1])
            nexts = [(s, side) for s in lane.successors if s in by_id
                     and _same_mark(_mark(by_id[s], side)) == _same_mark(_mark(lane, side))
                     and _key(_bound(by_id[s], side)[0]) == end]
            if len(nexts) == 1:
                following[(lane.lane_id, side)] = nexts[0]
                incoming[nexts[0]] = incoming.get(nexts[0], 0) + 1
    return {piece: nxt for piece, nxt in following.items() if incoming[nxt] == 1}


def painted_lines(lanes: list[SceneLane]) -> tuple[list[tuple[np.ndarray, str]], dict[tuple[int, str], int]]:
    """(the lines: points [n, 3] (the lanes' frame) and mark, in order of first use; (lane id, side) -> the index
    of the line that boundary is part of). Boundaries without paint (mark NONE) are in no line."""
    by_id = {lane.lane_id: lane for lane in lanes}
    following = _continuations(lanes)
    continued = set(following.values())
    pieces = [(lane.lane_id, side) for lane in lanes for side in SIDES if _mark(lane, side) != "NONE"]
    lines: list[tuple[np.ndarray, str]] = []
    line_of: dict[tuple[int, str], int] = {}
    ends: dict[tuple[tuple[int, int], tuple[int, int], str], int] = {}
    for start in [p for p in pieces if p not in continued] + pieces:  # chain heads first; then any cycle left
        if start in line_of:
            continue
        chain, piece = [start], following.get(start)
        while piece is not None and piece not in chain and piece not in line_of:
            chain.append(piece)
            piece = following.get(piece)
        points = np.concatenate([_bound(by_id[lane_id], side)[1 if k else 0:] for k, (lane_id, side) in
                                 enumerate(chain)])
        mark = _same_mark(_mark(by_id[start[0]], start[1]))
        key = (_key(points[0]), _key(points[-1]), mark)
        index = ends.get(key, ends.get((key[1], key[0], mark)))
        if index is None:  # a line no other chain traces
            index = len(lines)
            lines.append((points, _mark(by_id[start[0]], start[1])))
            ends[key] = index
        for p in chain:
            line_of[p] = index
    return lines, line_of


def _crosses(a: np.ndarray, b: np.ndarray, segments: np.ndarray) -> bool:
    """Whether segment a-b crosses any of `segments` [S, 2, 2]."""
    def side(p, q, r):
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])
    c, d = segments[:, 0], segments[:, 1]
    return bool(((side(a, b, c) * side(a, b, d) < 0) & (side(c, d, a) * side(c, d, b) < 0)).any())


def kerb_pieces(outline: np.ndarray, lanes: list[SceneLane]) -> list[np.ndarray]:
    """A closed drivable-area outline [n, k] cut wherever an edge crosses a lane centreline (where the outline
    runs across the road at the map's ends): the kerbs, as open polylines."""
    segments = np.concatenate([np.stack([lane.centerline[:-1, :2], lane.centerline[1:, :2]], axis=1)
                               for lane in lanes])
    closed = np.concatenate([outline, outline[:1]])
    pieces, current = [], [closed[0]]
    for a, b in zip(closed[:-1], closed[1:]):
        if _crosses(a[:2], b[:2], segments):
            pieces.append(np.array(current))
            current = [b]
        else:
            current.append(b)
    pieces.append(np.array(current))
    if len(pieces) > 1 and np.allclose(pieces[-1][-1], pieces[0][0]):  # the cut wrapped around the start
        pieces[0] = np.concatenate([pieces.pop()[:-1], pieces[0]])
    return [p for p in pieces if len(p) >= 2]
