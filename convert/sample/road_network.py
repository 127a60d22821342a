"""The junction's road network: arms, lanes with their marks and links, connectors, crosswalks, drivable areas,
and the routes lane followers drive along.

A signalised 4-way or T-junction, 2 lanes per direction, optional bike/bus lanes and parking, lane segments of
18-45 m with links that leave the local map (as AV2's per-scenario maps have), all on a gently undulating ground.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from smartpretrain.convert.sample.curves import (
    MotionPath,
    angle_diff,
    arc_length,
    bezier,
    resample_jittered,
    rot90,
    tangents,
)
from smartpretrain.convert.sample.ground import Ground
from smartpretrain.convert.sample.scene import SceneArea, SceneCrosswalk, SceneLane

_LANE_STEP, _LANE_JITTER = 1.95, 0.012  # real AV2 centrelines: ~1.95 m median spacing, never above ~2.0 m


class IdSequence:
    """Increasing ids with random gaps, like AV2 map element ids."""

    def __init__(self, rng: np.random.Generator, lo: int, hi: int) -> None:
        self._rng = rng
        self._next = int(rng.integers(lo, hi))

    def take(self) -> int:
        value = self._next
        self._next += int(self._rng.integers(1, 40))
        return value


LANE_KINDS = ("inner", "outer", "bike")


@dataclass
class Arm:
    """One road leaving the junction: `u` points away from the centre, `n` is its left normal."""

    angle: float
    u: np.ndarray
    n: np.ndarray
    length: float
    hw: float  # half-width of the paved road (lanes + bike lane + parking shoulder)
    offsets: dict[str, float]  # lateral offset (along n) of the incoming lanes; outgoing lanes use the negative
    widths: dict[str, float]
    parking: bool
    road: int  # arms 0/2 and 1/3 of the layout form one road (shared bike/parking/bus choices)
    phase: int = 0
    in_chain: dict[str, list[int]] = field(default_factory=dict)  # lane indices, far -> near
    out_chain: dict[str, list[int]] = field(default_factory=dict)  # near -> far


@dataclass
class Route:
    """A drivable route: approach lane -> connector -> exit lane (or an exit lane alone)."""

    path: MotionPath
    group: int  # agents in one group share the s coordinate (same approach lane) and follow each other
    arm: int  # arm whose light governs the stop line, -1 for none
    s_stop: float
    s_exit: float
    v_turn: float
    turn: str
    yield_arm: int = -1  # left turns give way to traffic from this (opposing) arm


@dataclass
class RoadNetwork:
    lanes: list[SceneLane]
    crosswalks: list[SceneCrosswalk]
    areas: list[SceneArea]
    arms: list[Arm]
    r_stop: float
    r_cross: tuple[float, float]
    routes: list[Route]
    in_routes: dict[tuple[int, str], list[int]]
    out_routes: dict[tuple[int, str], int]
    lane_width: float


def _mirror_mark(mark: str) -> str:
    """The same painted line seen from the opposite direction."""
    return {"DASH_SOLID_YELLOW": "SOLID_DASH_YELLOW", "SOLID_DASH_YELLOW": "DASH_SOLID_YELLOW"}.get(mark, mark)


def _straight_geometry(
    a: tuple[float, float], b: tuple[float, float], width: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centreline (<= 2 m, jittered) and two-point boundaries of a straight lane; real AV2 straight boundaries
    carry only their end points. Plain float arithmetic: this runs for most lanes of every scene."""
    (ax, ay), (bx, by) = a, b
    dx, dy = bx - ax, by - ay
    length = math.hypot(dx, dy)
    n = max(2, math.ceil(length / _LANE_STEP - 1e-9) + 1)
    t = np.arange(n) / (n - 1)
    if n > 2:
        t[1:-1] += rng.uniform(-_LANE_JITTER, _LANE_JITTER, n - 2) / (n - 1)
    center = np.empty((n, 2))
    center[:, 0] = ax + dx * t
    center[:, 1] = ay + dy * t
    k = 0.5 * width / max(length, 1e-9)
    sx, sy = -dy * k, dx * k
    left = np.array([[ax + sx, ay + sy], [bx + sx, by + sy]])
    right = np.array([[ax - sx, ay - sy], [bx - sx, by - sy]])
    return center, left, right


def _curved_geometry(
    dense: np.ndarray, width: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centreline resampled at <= 2 m from a dense curve, boundaries offset at every centreline point."""
    center = resample_jittered(dense, _LANE_STEP, rng, _LANE_JITTER)
    side = 0.5 * width * rot90(tangents(center))
    return center, center + side, center - side


def _make_lane(
    lane_id: int,
    geometry: tuple[np.ndarray, np.ndarray, np.ndarray],
    *,
    marks: tuple[str, str],
    lane_type: str,
    is_intersection: bool = False,
    turn: str = "NONE",
    control: bool = False,
) -> SceneLane:
    """A lane record from 2-D (centre, left, right) polylines; z is added for all lanes at once later."""
    center, left, right = geometry
    return SceneLane(
        lane_id=lane_id,
        centerline=center,
        left_boundary=left,
        right_boundary=right,
        left_mark=marks[0],
        right_mark=marks[1],
        lane_type=lane_type,
        is_intersection=is_intersection,
        turn_direction=turn,
        has_traffic_control=control,
        predecessors=[],
        successors=[],
        left_neighbor=None,
        right_neighbor=None,
    )


def _lift_lanes(lanes: list[SceneLane], ground: Ground) -> None:
    """Give every lane polyline its z in one ground evaluation (one call is much cheaper than hundreds)."""
    parts = [x for lane in lanes for x in (lane.centerline, lane.left_boundary, lane.right_boundary)]
    xyz = ground.lift(np.concatenate(parts))
    chunks = np.split(xyz, np.cumsum([len(x) for x in parts])[:-1])
    for i, lane in enumerate(lanes):
        lane.centerline, lane.left_boundary, lane.right_boundary = chunks[3 * i : 3 * i + 3]


def _cuts(rng: np.random.Generator, r0: float, r1: float) -> list[float]:
    """Radial split points of an arm into lane segments of 18-45 m (AV2 segments are short)."""
    cuts = [r0]
    while True:
        nxt = cuts[-1] + float(rng.uniform(18.0, 45.0))
        if r1 - nxt < 12.0:
            break
        cuts.append(nxt)
    cuts.append(r1)
    return cuts


def _line_hit(p: np.ndarray, d: np.ndarray, q: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Intersection of lines p + t d and q + s e (falls back to the midpoint when parallel)."""
    m = np.column_stack([d, -e])
    if abs(np.linalg.det(m)) < 1e-6:
        return 0.5 * (p + q)
    t = np.linalg.solve(m, q - p)
    return p + t[0] * d


def _edge_points(a: np.ndarray, b: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Irregularly spaced points strictly between a and b (outline vertices every 8-25 m)."""
    length = float(np.hypot(*(b - a)))
    ts: list[float] = []
    t = float(rng.uniform(8.0, 25.0))
    while t < length - 5.0:
        ts.append(t / length)
        t += float(rng.uniform(8.0, 25.0))
    if not ts:
        return np.zeros((0, 2))
    return a + np.array(ts)[:, None] * (b - a)


def _outline(arms: list[Arm], r_in: float, rng: np.random.Generator) -> np.ndarray:
    """Counter-clockwise drivable-area outline around all arms, with rounded kerb corners."""
    pts: list[np.ndarray] = []
    m = len(arms)
    for i, arm in enumerate(arms):
        nxt = arms[(i + 1) % m]
        far_left = arm.length * arm.u + arm.hw * arm.n
        pts += [arm.length * arm.u - arm.hw * arm.n, far_left]
        gap = (nxt.angle - arm.angle) % (2 * math.pi)
        far_right_next = nxt.length * nxt.u - nxt.hw * nxt.n
        if gap < 0.75 * math.pi:
            corner = _line_hit(arm.hw * arm.n, arm.u, -nxt.hw * nxt.n, nxt.u)
            f = float(rng.uniform(4.0, 8.0))
            a, b = corner + f * arm.u, corner + f * nxt.u
            pts.append(_edge_points(far_left, a, rng))
            t = np.linspace(0.0, 1.0, 7)[:, None]
            pts.append((1 - t) ** 2 * a + 2 * (1 - t) * t * corner + t**2 * b)
            pts.append(_edge_points(b, far_right_next, rng))
        else:  # straight side of a T-junction: the kerb runs across
            a = r_in * arm.u + arm.hw * arm.n
            b = r_in * nxt.u - nxt.hw * nxt.n
            pts += [_edge_points(far_left, a, rng), a[None], _edge_points(a, b, rng), b[None]]
            pts.append(_edge_points(b, far_right_next, rng))
    out = np.concatenate([np.atleast_2d(p) for p in pts if len(p)])
    keep = np.concatenate([[True], np.hypot(*np.diff(out, axis=0).T) > 0.05])
    return out[keep]


def build_network(rng: np.random.Generator, ground: Ground) -> RoadNetwork:
    """Lay out a signalised 4-way or T-junction with lanes, connectors, crosswalks and drivable areas."""
    ids = (IdSequence(rng, 100_000_000, 480_000_000), IdSequence(rng, 10_000_000, 40_000_000),
           IdSequence(rng, 10_000_000, 40_000_000))
    layout = _Layout.draw(rng)
    lanes: list[SceneLane] = []
    for arm in layout.arms:
        for direction in ("in", "out"):
            _arm_lanes(rng, ids[0], layout, arm, direction, lanes)
    routes: list[Route] = []
    out_routes = _exit_routes(layout, routes)
    in_routes = _connectors(rng, ids[0], layout, lanes, routes)
    crosswalks: list[SceneCrosswalk] = []
    for arm in layout.arms:
        if rng.random() < 0.85:
            e = [np.stack([r * arm.u - arm.hw * arm.n, r * arm.u + arm.hw * arm.n]) for r in layout.r_cross]
            if rng.random() < 0.5:
                e = [x[::-1] for x in e]
            crosswalks.append(SceneCrosswalk(ids[1].take(), ground.lift(e[0]), ground.lift(e[1])))
    areas = _areas(rng, ids[2], layout, ground)
    _lift_lanes(lanes, ground)
    return RoadNetwork(lanes, crosswalks, areas, layout.arms, layout.r_stop, layout.r_cross, routes, in_routes,
                       out_routes, layout.lane_width)


@dataclass
class _Layout:
    """The junction's shape: its arms, lane width, stop-line and crosswalk radii, the centre line's mark."""

    arms: list[Arm]
    lane_width: float
    r_stop: float
    r_cross: tuple[float, float]
    center_mark: str
    bus_road: int

    @classmethod
    def draw(cls, rng: np.random.Generator) -> _Layout:
        w = float(rng.uniform(3.3, 3.8))
        rot = float(rng.uniform(-math.pi, math.pi))
        four_way = bool(rng.random() < 0.7)
        base = [0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi]
        if not four_way:
            base.pop(int(rng.integers(4)))
        # Bike lanes, parking and bus lanes are per road (both directions), roads are arm pairs 0/2 and 1/3.
        road_bike = [bool(rng.random() < 0.4), bool(rng.random() < 0.4)]
        road_park = [bool(rng.random() < 0.35), bool(rng.random() < 0.35)]
        bus_road = int(rng.integers(2)) if rng.random() < 0.15 else -1
        center_mark = str(
            rng.choice(
                ["DOUBLE_SOLID_YELLOW", "SOLID_YELLOW", "DASHED_YELLOW", "DASH_SOLID_YELLOW"], p=[0.5, 0.2, 0.1, 0.2]
            )
        )
        arms: list[Arm] = []
        for b in base:
            road = int(round(b / (0.5 * math.pi))) % 2
            ang = rot + b + float(rng.uniform(-0.1, 0.1))
            u = np.array([math.cos(ang), math.sin(ang)])
            wb = 1.6 if road_bike[road] else 0.0
            offsets = {"inner": 0.5 * w, "outer": 1.5 * w}
            widths = {"inner": w, "outer": w}
            if wb:
                offsets["bike"], widths["bike"] = 2 * w + 0.5 * wb, wb
            hw = 2 * w + wb + (2.4 if road_park[road] else 0.4)
            arms.append(
                Arm(ang, u, rot90(u), float(rng.uniform(130.0, 160.0)), hw, offsets, widths, road_park[road], road)
            )
        arms.sort(key=lambda a: a.angle)
        stem = -1
        if not four_way:  # the stem is the arm without an opposite
            for i, a in enumerate(arms):
                if all(abs(angle_diff(o.angle, a.angle + math.pi)) > 0.6 for o in arms):
                    stem = i
        for i, a in enumerate(arms):
            a.phase = (1 if i == stem else 0) if not four_way else i % 2
        r_box = max(a.hw for a in arms) + 1.0
        cw_w = float(rng.uniform(3.0, 4.5))
        r_cross = (r_box + 0.5, r_box + 0.5 + cw_w)
        return cls(arms, w, r_cross[1] + 1.5, r_cross, center_mark, bus_road)

    def find_arm(self, angle: float) -> int:
        """The arm pointing within 0.6 rad of `angle`, or -1."""
        arms = self.arms
        best = min(range(len(arms)), key=lambda j: abs(angle_diff(arms[j].angle, angle)))
        return best if abs(angle_diff(arms[best].angle, angle)) < 0.6 else -1


def _lane_marks(layout: _Layout, kind: str, direction: str, between: str, kerb: str) -> tuple[str, str]:
    """(left, right) marks of a straight lane of `kind`."""
    if kind == "inner":
        return (layout.center_mark if direction == "in" else _mirror_mark(layout.center_mark), between)
    if kind == "outer":
        return between, kerb
    return "SOLID_WHITE", "NONE"


def _arm_lanes(rng: np.random.Generator, lane_ids: IdSequence, layout: _Layout, arm: Arm, direction: str,
               lanes: list[SceneLane]) -> None:
    """The straight lane segments of one arm in one direction, linked in a chain per lane and to their
    same-direction neighbours; `arm.in_chain` / `arm.out_chain` record them."""
    (ux, uy), (nx, ny) = arm.u.tolist(), arm.n.tolist()
    cuts = _cuts(rng, layout.r_stop, arm.length)
    sign = 1.0 if direction == "in" else -1.0
    chains: dict[str, list[int]] = {}
    n_seg = len(cuts) - 1
    # Marks of the shared boundaries are drawn once so that both lanes beside a line agree.
    betweens = ["DASHED_WHITE"] * n_seg
    if direction == "in" and rng.random() < 0.5:
        betweens[-1] = "SOLID_WHITE"
    kerbs = ["SOLID_WHITE" if "bike" in arm.offsets or rng.random() < 0.6 else "NONE"] * n_seg
    for kind, off in arm.offsets.items():
        bus = kind == "outer" and arm.road == layout.bus_road
        lane_type = "BIKE" if kind == "bike" else ("BUS" if bus else "VEHICLE")
        chain: list[int] = []
        for k in range(n_seg):
            r_a, r_b = cuts[k], cuts[k + 1]
            if direction == "in":
                r_a, r_b = cuts[n_seg - k], cuts[n_seg - k - 1]
            lat = sign * off
            p0 = (r_a * ux + lat * nx, r_a * uy + lat * ny)
            p1 = (r_b * ux + lat * nx, r_b * uy + lat * ny)
            lanes.append(_make_lane(lane_ids.take(), _straight_geometry(p0, p1, arm.widths[kind], rng),
                                    marks=_lane_marks(layout, kind, direction, betweens[k], kerbs[k]),
                                    lane_type=lane_type, control=direction == "in" and k == n_seg - 1))
            chain.append(len(lanes) - 1)
        for x, y in zip(chain[:-1], chain[1:], strict=True):
            lanes[x].successors.append(lanes[y].lane_id)
            lanes[y].predecessors.append(lanes[x].lane_id)
        # Links that leave the local map, as real AV2 maps have.
        if direction == "in":
            lanes[chain[0]].predecessors.append(lane_ids.take())
        else:
            lanes[chain[-1]].successors.append(lane_ids.take())
        chains[kind] = chain
    # Same-direction neighbours, segment by segment (the cuts are shared).
    order = [k for k in LANE_KINDS if k in chains]
    for left_kind, right_kind in zip(order[:-1], order[1:], strict=True):
        for x, y in zip(chains[left_kind], chains[right_kind], strict=True):
            lanes[x].right_neighbor = lanes[y].lane_id
            lanes[y].left_neighbor = lanes[x].lane_id
    if direction == "in":
        arm.in_chain = chains
    else:
        arm.out_chain = chains


def _exit_routes(layout: _Layout, routes: list[Route]) -> dict[tuple[int, str], int]:
    """A route along every outgoing lane (traffic already leaving the junction); (arm, kind) -> route index."""
    out_routes: dict[tuple[int, str], int] = {}
    for bi, arm in enumerate(layout.arms):
        for kind, off in arm.offsets.items():
            p0 = layout.r_stop * arm.u - off * arm.n
            p1 = arm.length * arm.u - off * arm.n
            routes.append(Route(MotionPath.make(np.stack([p0, p1])), 100 + 10 * bi + LANE_KINDS.index(kind), -1,
                                -math.inf, -math.inf, math.inf, "NONE"))
            out_routes[(bi, kind)] = len(routes) - 1
    return out_routes


def _connectors(rng: np.random.Generator, lane_ids: IdSequence, layout: _Layout, lanes: list[SceneLane],
                routes: list[Route]) -> dict[tuple[int, str], list[int]]:
    """The junction's connector lanes (straight on, left from the inner lane, right from the outer one) and the
    routes through them; (arm, kind) -> the route indices starting on that approach lane."""
    arms, r_stop = layout.arms, layout.r_stop
    in_routes: dict[tuple[int, str], list[int]] = {}
    for ai, arm in enumerate(arms):
        options = [
            ("NONE", layout.find_arm(arm.angle + math.pi)),
            ("LEFT", layout.find_arm(arm.angle - 0.5 * math.pi)),
            ("RIGHT", layout.find_arm(arm.angle + 0.5 * math.pi)),
        ]
        for kind, off in arm.offsets.items():
            in_routes[(ai, kind)] = []
            for turn, bi in options:
                if bi < 0 or (turn == "LEFT" and kind != "inner") or (turn == "RIGHT" and kind != "outer"):
                    continue
                if turn == "NONE" and kind not in arms[bi].offsets:
                    continue
                if kind == "bike" and turn != "NONE":
                    continue
                out = arms[bi]
                p0 = r_stop * arm.u + off * arm.n
                p3 = r_stop * out.u - out.offsets[kind] * out.n
                dense = bezier(p0, -arm.u, p3, out.u, 48)
                lane_type = lanes[arm.in_chain[kind][-1]].lane_type
                conn = _make_lane(
                    lane_ids.take(),
                    _curved_geometry(dense, arm.widths[kind], rng),
                    marks=("NONE", "NONE"),
                    lane_type="BIKE" if kind == "bike" else ("VEHICLE" if lane_type == "BUS" else lane_type),
                    is_intersection=True,
                    turn=turn,
                    control=True,
                )
                last_in, first_out = lanes[arm.in_chain[kind][-1]], lanes[out.out_chain[kind][0]]
                conn.predecessors.append(last_in.lane_id)
                conn.successors.append(first_out.lane_id)
                last_in.successors.append(conn.lane_id)
                first_out.predecessors.append(conn.lane_id)
                lanes.append(conn)
                routes.append(_turn_route(layout, ai, kind, turn, p0, p3, dense, out.offsets[kind], bi))
                in_routes[(ai, kind)].append(len(routes) - 1)
    return in_routes


def _turn_route(layout: _Layout, ai: int, kind: str, turn: str, p0: np.ndarray, p3: np.ndarray, dense: np.ndarray,
                out_offset: float, bi: int) -> Route:
    """Approach lane -> connector `dense` -> exit lane, with its stop line, turn speed and whom it gives way to."""
    arm, out = layout.arms[ai], layout.arms[bi]
    approach = np.stack([arm.length * arm.u + arm.offsets[kind] * arm.n, p0])
    exit_ = np.stack([p3, out.length * out.u - out_offset * out.n])
    path = MotionPath.make(np.concatenate([approach, dense[1:-1], exit_]))
    s_stop = arm.length - layout.r_stop
    conn_len = float(arc_length(dense)[-1])
    radius = float(np.hypot(*(p3 - p0))) / math.sqrt(2.0)
    v_turn = math.inf if turn == "NONE" else float(np.clip(math.sqrt(2.5 * radius), 3.5, 8.0))
    group = 10 * ai + LANE_KINDS.index(kind)
    opposing = layout.find_arm(arm.angle + math.pi) if turn == "LEFT" else -1
    return Route(path, group, ai, s_stop, s_stop + conn_len, v_turn, turn, opposing)


def _areas(rng: np.random.Generator, area_ids: IdSequence, layout: _Layout, ground: Ground) -> list[SceneArea]:
    """The drivable area around every arm, and 0-2 driveways: separate polygons that touch the kerb."""
    arms, r_stop = layout.arms, layout.r_stop
    areas = [SceneArea(area_ids.take(), ground.lift(_outline(arms, r_stop, rng)))]
    for _ in range(int(rng.integers(0, 3))):
        arm = arms[int(rng.integers(len(arms)))]
        side = 1.0 if rng.random() < 0.5 else -1.0
        r0 = float(rng.uniform(r_stop + 15.0, arm.length - 30.0))
        dw, depth = float(rng.uniform(5.0, 8.0)), float(rng.uniform(8.0, 20.0))
        lat = np.array([arm.hw, arm.hw + depth, arm.hw + depth, arm.hw]) * side
        rad = np.array([r0, r0, r0 + dw, r0 + dw])
        quad = rad[:, None] * arm.u + lat[:, None] * arm.n
        if side < 0:
            quad = quad[::-1]
        areas.append(SceneArea(area_ids.take(), ground.lift(quad)))
    return areas
