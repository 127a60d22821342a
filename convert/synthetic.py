"""A small, dataset-agnostic traffic simulator that produces scenes for the native-format writers.

Why it exists: the converters must be tested (and benchmarked) on many scenarios in each dataset's native layout,
and the real samples are few and cannot be redistributed. A simulated scene has the properties that matter
downstream: a lane graph around a signalised 4-way or T-junction (2 lanes per direction, turn connectors, lane-change
neighbours, bike/bus lanes, crosswalks, drivable-area outlines), vehicles that follow lanes with car-following
(IDM), traffic lights, turns chosen at random (multimodal futures) and lane changes, pedestrians on crosswalks and
sidewalks, cyclists, parked and static objects, tracks that enter and leave the sensor range mid-scene (AV2-style
fragments), one ego ("AV") and one focal agent that is valid on every step.

All coordinates in a `Scene` are local (metres, relative to `Scene.origin`); writers add the origin so files carry
large world coordinates like the real data. Everything is drawn from one `numpy.random.Generator` seeded by `seed`,
so a seed fixes the scene. Horizons and dt come only from the arguments of `simulate_scene`.

Measured on the 2-core dev box (shared with other jobs), best of 3 per scene over 60 scenes of 110 steps and
~45 agents: median 19 ms, p90 24 ms per scene on one core.

Known simplifications: agents only follow agents of their own approach lane (plus left turns that give way to
oncoming traffic, and merges that wait for a gap), so vehicles from different approaches can rarely overlap
inside the junction or where two flows join one exit lane; pedestrians do not interact with vehicles.
"""

from __future__ import annotations

import math
import uuid
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "CITIES",
    "STATIC_OBJECT_TYPES",
    "Scene",
    "SceneAgent",
    "SceneArea",
    "SceneCrosswalk",
    "SceneLane",
    "simulate_scene",
]

CITIES: tuple[str, ...] = ("austin", "boston", "dearborn", "miami", "pittsburgh", "washington-dc")
"""City names as they appear in AV2's `city` column."""

STATIC_OBJECT_TYPES: frozenset[str] = frozenset(
    {"static", "background", "construction", "riderless_bicycle", "unknown"}
)
"""AV2 object types that never move here; AV2 labels them as fragments (category 0) even when complete."""

_DYNAMIC_SIZES: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    # type: ((mean length, width, height), (std ...)) in metres
    "vehicle": ((4.6, 1.9, 1.6), (0.45, 0.12, 0.18)),
    "bus": ((12.0, 2.55, 3.2), (0.6, 0.05, 0.1)),
    "motorcyclist": ((2.2, 0.8, 1.5), (0.15, 0.05, 0.08)),
    "cyclist": ((1.8, 0.6, 1.7), (0.1, 0.05, 0.08)),
    "pedestrian": ((0.6, 0.6, 1.7), (0.08, 0.08, 0.1)),
    "static": ((1.0, 0.8, 1.0), (0.5, 0.3, 0.4)),
    "background": ((0.8, 0.8, 1.2), (0.4, 0.3, 0.5)),
    "construction": ((0.5, 0.5, 1.0), (0.1, 0.1, 0.2)),
    "riderless_bicycle": ((1.8, 0.6, 1.1), (0.1, 0.05, 0.1)),
    "unknown": ((1.0, 1.0, 1.0), (0.4, 0.4, 0.4)),
}

_GREEN, _YELLOW, _RED = 0, 1, 2
_LANE_STEP, _LANE_JITTER = 1.95, 0.012  # real AV2 centrelines: ~1.95 m median spacing, never above ~2.0 m


# ----------------------------------------------------------------------------------------------------------------
# Public data model
# ----------------------------------------------------------------------------------------------------------------


@dataclass
class SceneLane:
    """One lane segment. Links may name lanes outside the local map (as in AV2's per-scenario maps)."""

    lane_id: int
    centerline: np.ndarray  # [n,3] float64 metres, spacing <= 2 m (irregular)
    left_boundary: np.ndarray  # [n,3]
    right_boundary: np.ndarray  # [n,3]
    left_mark: str  # av2 LaneMarkType value
    right_mark: str
    lane_type: str  # "VEHICLE" | "BIKE" | "BUS"
    is_intersection: bool
    turn_direction: str  # "NONE" | "LEFT" | "RIGHT"
    has_traffic_control: bool
    predecessors: list[int]
    successors: list[int]
    left_neighbor: int | None
    right_neighbor: int | None


@dataclass
class SceneCrosswalk:
    """A pedestrian crossing as two parallel edges pointing the same way (AV2's representation)."""

    crosswalk_id: int
    edge1: np.ndarray  # [2,3]
    edge2: np.ndarray  # [2,3]


@dataclass
class SceneArea:
    """A drivable-area polygon; not closed (the first point is not repeated), like AV2's `area_boundary`."""

    area_id: int
    outline: np.ndarray  # [n,3]


@dataclass
class SceneAgent:
    """One track. Arrays cover all scene steps; steps where `valid` is False are zero-filled."""

    track_id: str
    object_type: str  # av2 ObjectType value
    category: int  # av2 TrackCategory value 0..3
    is_ego: bool
    is_focal: bool
    position: np.ndarray  # [T,3] float64 local metres
    heading: np.ndarray  # [T] radians, map frame
    velocity: np.ndarray  # [T,2] m/s, the time derivative of position
    valid: np.ndarray  # [T] bool
    size: np.ndarray  # [3] length, width, height (AV2 files do not carry it; WOMD-style writers may)


@dataclass
class Scene:
    """A simulated scenario: map + tracks in local coordinates, plus the world offset `origin`."""

    scene_id: str
    city: str
    dt: float
    num_steps: int
    current_step: int
    origin: np.ndarray  # [3] float64
    lanes: list[SceneLane] = field(default_factory=list)
    crosswalks: list[SceneCrosswalk] = field(default_factory=list)
    areas: list[SceneArea] = field(default_factory=list)
    agents: list[SceneAgent] = field(default_factory=list)


# ----------------------------------------------------------------------------------------------------------------
# Geometry helpers
# ----------------------------------------------------------------------------------------------------------------


def _rot90(v: np.ndarray) -> np.ndarray:
    """Rotate 2-vectors by +90 degrees (the left normal of a direction)."""
    return np.stack([-v[..., 1], v[..., 0]], axis=-1)


def _arclen(p: np.ndarray) -> np.ndarray:
    """Cumulative arc length of a 2-D polyline."""
    d = np.diff(p[:, :2], axis=0)
    return np.concatenate([[0.0], np.cumsum(np.hypot(d[:, 0], d[:, 1]))])


def _interp_xy(t: np.ndarray, s: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Points at arc lengths `t` along polyline `p` with cumulative lengths `s`."""
    return np.column_stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])])


def _even(p: np.ndarray, step: float, rng: np.random.Generator, jitter: float = 0.012) -> np.ndarray:
    """Resample a polyline at ~`step` metres with a little along-track jitter (real maps are not regular); a
    segment stays below step * (1 + 2 * jitter)."""
    s = _arclen(p)
    n = max(2, math.ceil(s[-1] / step - 1e-9) + 1)
    t = np.linspace(0.0, s[-1], n)
    if n > 2:
        t[1:-1] += rng.uniform(-jitter, jitter, n - 2) * (s[-1] / (n - 1))
    return _interp_xy(t, s, p)


def _densify(p: np.ndarray, step: float) -> np.ndarray:
    """Insert points so that no segment is longer than `step` (keeps every input vertex)."""
    d = np.diff(p, axis=0)
    k = np.maximum(1, np.ceil(np.hypot(d[:, 0], d[:, 1]) / step).astype(np.int64))
    seg = np.repeat(np.arange(len(d)), k)
    j = np.arange(int(k.sum())) - np.repeat(np.cumsum(k) - k, k) + 1
    return np.concatenate([p[:1], p[seg] + (j / k[seg])[:, None] * d[seg]])


def _derivative(x: np.ndarray, dt: float) -> np.ndarray:
    """Time derivative along axis 0: central differences inside, one-sided at the ends (as np.gradient)."""
    out = np.empty_like(x)
    out[1:-1] = (x[2:] - x[:-2]) / (2.0 * dt)
    out[0] = (x[1] - x[0]) / dt
    out[-1] = (x[-1] - x[-2]) / dt
    return out


def _tangent(p: np.ndarray) -> np.ndarray:
    """Unit tangents at the vertices of a polyline (central differences)."""
    g = np.gradient(p, axis=0) if len(p) > 2 else np.repeat(p[1:2] - p[:1], len(p), axis=0)
    return g / np.maximum(np.hypot(g[:, 0], g[:, 1]), 1e-9)[:, None]


def _bezier(p0: np.ndarray, d0: np.ndarray, p3: np.ndarray, d3: np.ndarray, n: int) -> np.ndarray:
    """Cubic Bezier from p0 (heading d0) to p3 (heading d3) whose handles approximate a circular arc."""
    chord = float(np.hypot(*(p3 - p0)))
    phi = abs(math.atan2(d0[0] * d3[1] - d0[1] * d3[0], float(d0 @ d3)))
    ratio = 1.0 / 3.0 if phi < 1e-3 else (4.0 / 3.0) * math.tan(phi / 4.0) / (2.0 * math.sin(phi / 2.0))
    h = chord * ratio
    c1, c2 = p0 + h * d0, p3 - h * d3
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c1 + 3 * (1 - t) * t**2 * c2 + t**3 * p3


def _angle_diff(a: float, b: float) -> float:
    """Signed smallest difference a - b in (-pi, pi]."""
    return (a - b + math.pi) % (2 * math.pi) - math.pi


@dataclass
class _Ground:
    """A smooth road surface: a gentle grade plus a long-wave undulation (real maps carry z)."""

    gx: float
    gy: float
    amp: float
    kx: float
    ky: float
    phase: float

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        x, y = xy[..., 0], xy[..., 1]
        return self.gx * x + self.gy * y + self.amp * np.sin(self.kx * x + self.phase) * np.cos(self.ky * y)

    def lift(self, xy: np.ndarray) -> np.ndarray:
        """Append z from the ground to 2-D points."""
        return np.concatenate([xy, self(xy)[..., None]], axis=-1)


class _Ids:
    """Increasing ids with random gaps, like AV2 map element ids."""

    def __init__(self, rng: np.random.Generator, lo: int, hi: int) -> None:
        self._rng = rng
        self._next = int(rng.integers(lo, hi))

    def take(self) -> int:
        value = self._next
        self._next += int(self._rng.integers(1, 40))
        return value


# ----------------------------------------------------------------------------------------------------------------
# Road network
# ----------------------------------------------------------------------------------------------------------------

_IN_KINDS = ("inner", "outer", "bike")


@dataclass
class _Arm:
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
class _Path:
    """A dense polyline with arc length and smooth tangent angles, for moving agents along it."""

    xy: np.ndarray
    s: np.ndarray
    ang: np.ndarray

    @classmethod
    def make(cls, pts: np.ndarray, step: float = 1.0) -> _Path:
        xy = _densify(pts, step)
        d = np.diff(xy, axis=0)
        raw = np.arctan2(d[:, 1], d[:, 0])
        turn = np.diff(raw)
        seg = raw[0] + np.concatenate([[0.0], np.cumsum((turn + math.pi) % (2 * math.pi) - math.pi)])  # unwrapped
        ang = np.concatenate([[seg[0]], 0.5 * (seg[:-1] + seg[1:]), [seg[-1]]])
        return cls(xy=xy, s=_arclen(xy), ang=ang)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points and tangent angles at arc lengths `s`."""
        return _interp_xy(s, self.s, self.xy), np.interp(s, self.s, self.ang)


@dataclass
class _Route:
    """A drivable route: approach lane -> connector -> exit lane (or an exit lane alone)."""

    path: _Path
    group: int  # agents in one group share the s coordinate (same approach lane) and follow each other
    arm: int  # arm whose light governs the stop line, -1 for none
    s_stop: float
    s_exit: float
    v_turn: float
    turn: str
    yield_arm: int = -1  # left turns give way to traffic from this (opposing) arm


@dataclass
class _Network:
    lanes: list[SceneLane]
    crosswalks: list[SceneCrosswalk]
    areas: list[SceneArea]
    arms: list[_Arm]
    r_stop: float
    r_cross: tuple[float, float]
    routes: list[_Route]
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
    center = _even(dense, _LANE_STEP, rng, _LANE_JITTER)
    side = 0.5 * width * _rot90(_tangent(center))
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


def _lift_lanes(lanes: list[SceneLane], ground: _Ground) -> None:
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


def _outline(arms: list[_Arm], r_in: float, rng: np.random.Generator) -> np.ndarray:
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


def _build_network(rng: np.random.Generator, ground: _Ground) -> _Network:
    """Lay out a signalised 4-way or T-junction with lanes, connectors, crosswalks and drivable areas."""
    lane_ids = _Ids(rng, 100_000_000, 480_000_000)
    cw_ids = _Ids(rng, 10_000_000, 40_000_000)
    area_ids = _Ids(rng, 10_000_000, 40_000_000)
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
    arms: list[_Arm] = []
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
            _Arm(ang, u, _rot90(u), float(rng.uniform(130.0, 160.0)), hw, offsets, widths, road_park[road], road)
        )
    arms.sort(key=lambda a: a.angle)
    stem = -1
    if not four_way:  # the stem is the arm without an opposite
        for i, a in enumerate(arms):
            if all(abs(_angle_diff(o.angle, a.angle + math.pi)) > 0.6 for o in arms):
                stem = i
    for i, a in enumerate(arms):
        a.phase = (1 if i == stem else 0) if not four_way else i % 2
    r_box = max(a.hw for a in arms) + 1.0
    cw_w = float(rng.uniform(3.0, 4.5))
    r_cross = (r_box + 0.5, r_box + 0.5 + cw_w)
    r_stop = r_cross[1] + 1.5

    lanes: list[SceneLane] = []
    for arm in arms:
        (ux, uy), (nx, ny) = arm.u.tolist(), arm.n.tolist()
        for direction in ("in", "out"):
            cuts = _cuts(rng, r_stop, arm.length)
            sign = 1.0 if direction == "in" else -1.0
            chains: dict[str, list[int]] = {}
            n_seg = len(cuts) - 1
            # Marks of the shared boundaries are drawn once so that both lanes beside a line agree.
            betweens = ["DASHED_WHITE"] * n_seg
            if direction == "in" and rng.random() < 0.5:
                betweens[-1] = "SOLID_WHITE"
            kerbs = ["SOLID_WHITE" if "bike" in arm.offsets or rng.random() < 0.6 else "NONE"] * n_seg
            for kind, off in arm.offsets.items():
                bus = kind == "outer" and arm.road == bus_road
                lane_type = "BIKE" if kind == "bike" else ("BUS" if bus else "VEHICLE")
                chain: list[int] = []
                for k in range(n_seg):
                    r_a, r_b = cuts[k], cuts[k + 1]
                    if direction == "in":
                        r_a, r_b = cuts[n_seg - k], cuts[n_seg - k - 1]
                    lat = sign * off
                    p0 = (r_a * ux + lat * nx, r_a * uy + lat * ny)
                    p1 = (r_b * ux + lat * nx, r_b * uy + lat * ny)
                    last_in = direction == "in" and k == n_seg - 1
                    if kind == "inner":
                        cm = center_mark if direction == "in" else _mirror_mark(center_mark)
                        marks = (cm, betweens[k])
                    elif kind == "outer":
                        marks = (betweens[k], kerbs[k])
                    else:
                        marks = ("SOLID_WHITE", "NONE")
                    lanes.append(
                        _make_lane(
                            lane_ids.take(),
                            _straight_geometry(p0, p1, arm.widths[kind], rng),
                            marks=marks,
                            lane_type=lane_type,
                            control=last_in,
                        )
                    )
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
            order = [k for k in _IN_KINDS if k in chains]
            for left_kind, right_kind in zip(order[:-1], order[1:], strict=True):
                for x, y in zip(chains[left_kind], chains[right_kind], strict=True):
                    lanes[x].right_neighbor = lanes[y].lane_id
                    lanes[y].left_neighbor = lanes[x].lane_id
            if direction == "in":
                arm.in_chain = chains
            else:
                arm.out_chain = chains

    routes: list[_Route] = []
    in_routes: dict[tuple[int, str], list[int]] = {}
    out_routes: dict[tuple[int, str], int] = {}
    for bi, arm in enumerate(arms):
        for kind, off in arm.offsets.items():
            p0 = r_stop * arm.u - off * arm.n
            p1 = arm.length * arm.u - off * arm.n
            routes.append(
                _Route(
                    _Path.make(np.stack([p0, p1])),
                    100 + 10 * bi + _IN_KINDS.index(kind),
                    -1,
                    -math.inf,
                    -math.inf,
                    math.inf,
                    "NONE",
                )
            )
            out_routes[(bi, kind)] = len(routes) - 1

    def find_arm(angle: float) -> int:
        best = min(range(len(arms)), key=lambda j: abs(_angle_diff(arms[j].angle, angle)))
        return best if abs(_angle_diff(arms[best].angle, angle)) < 0.6 else -1

    for ai, arm in enumerate(arms):
        options = [
            ("NONE", find_arm(arm.angle + math.pi)),
            ("LEFT", find_arm(arm.angle - 0.5 * math.pi)),
            ("RIGHT", find_arm(arm.angle + 0.5 * math.pi)),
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
                d0 = -arm.u
                p3 = r_stop * out.u - out.offsets[kind] * out.n
                d3 = out.u
                dense = _bezier(p0, d0, p3, d3, 48)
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
                approach = np.stack([arm.length * arm.u + off * arm.n, p0])
                exit_ = np.stack([p3, out.length * out.u - out.offsets[kind] * out.n])
                path = _Path.make(np.concatenate([approach, dense[1:-1], exit_]))
                s_stop = arm.length - r_stop
                conn_len = float(_arclen(dense)[-1])
                radius = float(np.hypot(*(p3 - p0))) / math.sqrt(2.0)
                v_turn = math.inf if turn == "NONE" else float(np.clip(math.sqrt(2.5 * radius), 3.5, 8.0))
                group = 10 * ai + _IN_KINDS.index(kind)
                opposing = find_arm(arm.angle + math.pi) if turn == "LEFT" else -1
                routes.append(_Route(path, group, ai, s_stop, s_stop + conn_len, v_turn, turn, opposing))
                in_routes[(ai, kind)].append(len(routes) - 1)

    crosswalks: list[SceneCrosswalk] = []
    for arm in arms:
        if rng.random() < 0.85:
            e = [np.stack([r * arm.u - arm.hw * arm.n, r * arm.u + arm.hw * arm.n]) for r in r_cross]
            if rng.random() < 0.5:
                e = [x[::-1] for x in e]
            crosswalks.append(SceneCrosswalk(cw_ids.take(), ground.lift(e[0]), ground.lift(e[1])))

    areas = [SceneArea(area_ids.take(), ground.lift(_outline(arms, r_stop, rng)))]
    for _ in range(int(rng.integers(0, 3))):  # driveways: separate polygons that touch the kerb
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

    _lift_lanes(lanes, ground)
    return _Network(lanes, crosswalks, areas, arms, r_stop, r_cross, routes, in_routes, out_routes, w)


# ----------------------------------------------------------------------------------------------------------------
# Agents
# ----------------------------------------------------------------------------------------------------------------


@dataclass
class _Mover:
    """A lane-following agent (vehicle, bus, motorcyclist, cyclist) before validity is applied."""

    route: int
    group: int
    s: float
    v: float
    spawn: int
    object_type: str
    size: np.ndarray
    v0: float
    a_max: float
    b: float
    headway: float
    lateral: float = 0.0  # constant offset along the route's left normal (cyclists ride at the kerb)
    role: str = ""  # "ego" | "focal" | ""
    # A lane change onto the route's lane: starts in `group` offset by `lane_change` metres, joins `lc_group`
    # once s passes `lc_from` and the gap there is acceptable (forced at `lc_to`), over `lc_ramp` metres.
    lane_change: float = 0.0
    lc_group: int = -1
    lc_from: float = math.inf
    lc_to: float = math.inf
    lc_ramp: float = 25.0


def _size(rng: np.random.Generator, object_type: str) -> np.ndarray:
    mean, std = _DYNAMIC_SIZES[object_type]
    return np.maximum(rng.normal(mean, std), 0.2)


def _light_states(rng: np.random.Generator, t: np.ndarray, arms: list[_Arm]) -> np.ndarray:
    """Signal state [T, arms] of a two-phase fixed-time controller with a random start offset."""
    g0, g1 = float(rng.uniform(12.0, 30.0)), float(rng.uniform(10.0, 25.0))
    yellow, all_red = 3.0, 1.5
    cycle = g0 + g1 + 2 * (yellow + all_red)
    tc = (t + float(rng.uniform(0.0, cycle))) % cycle
    start1 = g0 + yellow + all_red
    st = np.full((len(t), 2), _RED, dtype=np.int8)
    st[tc < g0, 0] = _GREEN
    st[(tc >= g0) & (tc < g0 + yellow), 0] = _YELLOW
    st[(tc >= start1) & (tc < start1 + g1), 1] = _GREEN
    st[(tc >= start1 + g1) & (tc < start1 + g1 + yellow), 1] = _YELLOW
    return st[:, [a.phase for a in arms]]


def _run_idm(
    movers: list[_Mover], net: _Network, lights: np.ndarray, num_steps: int, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrate all lane followers with the Intelligent Driver Model (signals, turn speeds, left turns that
    give way to oncoming traffic, lane changes with gap acceptance).

    Returns s [T,N], active [T,N] and the arc length where each lane changer merged (inf: not in the scene).
    Followers never overtake inside a group, so each agent's leader only changes when someone enters, leaves or
    merges; it is recomputed then, not every step (this loop is the simulator's hot spot). Arrays carry one extra
    "nobody" slot at index N (far ahead) that agents without a leader point to.
    """
    n = len(movers)
    routes = [net.routes[m.route] for m in movers]

    def col(values: list[float], pad: float) -> np.ndarray:
        return np.array([*values, pad], dtype=np.float64)

    s = col([m.s for m in movers], 1.0e9)
    v = col([m.v for m in movers], 0.0)
    half_len = col([0.5 * m.size[0] for m in movers], 0.0)
    v0 = col([m.v0 for m in movers], 1.0)
    a_max = col([m.a_max for m in movers], 1.0)
    th = col([m.headway for m in movers], 1.0)
    sqrt_ab = 2.0 * np.sqrt(a_max * col([m.b for m in movers], 1.0))
    s_stop = col([r.s_stop for r in routes], -np.inf)
    s_exit = col([r.s_exit for r in routes], -np.inf)
    s_conflict = 0.5 * (s_stop + s_exit)  # oncoming traffic has passed a left turner's path about mid-junction
    vt2 = col([r.v_turn for r in routes], np.inf) ** 2
    s_cap = col([r.path.length - 0.5 if m.role else np.inf for m, r in zip(movers, routes, strict=True)], np.inf)
    s_end = col([r.path.length - 0.5 for r in routes], np.inf)
    spawn = np.array([m.spawn for m in movers] + [0])
    group = np.array([m.group for m in movers] + [-1])
    forced = np.array([m.role != "" for m in movers] + [False])
    arm = np.array([r.arm for r in routes] + [-1])
    n_arms = lights.shape[1]
    through = (arm >= 0) & np.array([r.turn != "LEFT" for r in routes] + [False])
    yield_arm = np.array([r.yield_arm if r.yield_arm >= 0 else n_arms for r in routes] + [n_arms])
    gives_way = yield_arm < n_arms
    lc_group = np.array([m.lc_group for m in movers] + [-1])
    lc_from = col([m.lc_from if m.lc_group >= 0 else np.inf for m in movers], np.inf)
    lc_to = np.array([m.lc_to for m in movers] + [np.inf])
    switch = np.full(n, np.inf)
    # Per-step signal facts for each agent: must it consider stopping, and with which braking budget (v^2/div).
    state = lights[:, np.maximum(arm, 0)]
    must_stop = (arm >= 0)[None, :] & (state != _GREEN)
    brake_div = np.where(state == _YELLOW, 6.0, 12.0)  # yellow: stop if 3 m/s^2 suffices; red: up to 6 m/s^2

    stop_front = s_stop - half_len  # s at which the front bumper reaches the stop line
    onc_lo = s_stop - 3.0  # oncoming traffic counts from 3 m + 2 s before its stop line ...
    s_end_free = np.where(forced, np.inf, s_end)  # ... agents leave at the end of their route, ego/focal never
    any_left = bool(gives_way.any())
    active = spawn == 0
    active[n] = False
    waiting = sorted((int(spawn[i]), i) for i in range(n) if spawn[i] > 0)  # pending arrivals, by time
    lc_left = int((lc_group >= 0).sum())
    out_s = np.empty((num_steps, n + 1))
    out_a = np.empty((num_steps, n + 1), dtype=bool)
    lead = np.full(n + 1, n)
    hl_pair = half_len[lead] + half_len
    act_through = active & through
    changed = True
    for t in range(num_steps):
        if waiting and waiting[0][0] <= t:  # enter at the far end only when the lane there is clear
            still: list[tuple[int, int]] = []
            for k, (due, i) in enumerate(waiting):
                if due > t:
                    still += waiting[k:]
                    break
                same = active & (group == group[i])
                if not same.any() or s[same].min() > 2.0 * half_len[i] + 8.0:
                    active[i], s[i], changed = True, 0.0, True
                else:
                    still.append((due, i))
            waiting = still
        out_s[t], out_a[t] = s, active
        if t == num_steps - 1:
            break
        if lc_left:
            for i in np.flatnonzero(s >= lc_from):  # lane changes: merge into an acceptable gap
                others = active & (group == lc_group[i])
                ahead, behind = s[others] - s[i], s[i] - s[others]
                room_ahead = ahead[ahead >= 0].min(initial=np.inf) - 2.0 * half_len[i]
                room_behind = behind[behind > 0].min(initial=np.inf) - 2.0 * half_len[i]
                if (room_ahead > 4.0 + 0.5 * v[i] and room_behind > 6.0 + v[i]) or s[i] >= lc_to[i]:
                    group[i], lc_from[i], switch[i], changed = lc_group[i], np.inf, s[i], True
                    lc_left -= 1
        if changed:
            idx = np.flatnonzero(active)
            order = idx[np.lexsort((s[idx], group[idx]))]
            lead.fill(n)
            same = group[order[:-1]] == group[order[1:]]
            lead[order[:-1][same]] = order[1:][same]
            hl_pair = half_len[lead] + half_len
            act_through = active & through
            changed = False
        gap = s[lead] - s - hl_pair
        v_lead = v[lead]
        d_stop = stop_front - s
        halt = must_stop[t]
        if any_left:  # unprotected left turns wait while oncoming traffic is close to or in the junction
            oncoming = act_through & (((s > onc_lo - 2.0 * v) & (v > 0.5)) | (s > s_stop)) & (s < s_conflict)
            busy = np.bincount(arm[oncoming], minlength=n_arms + 1) > 0
            busy[n_arms] = False
            halt = halt | (gives_way & busy[yield_arm])
        stop = halt & (d_stop > -0.5) & (d_stop < gap) & (d_stop * brake_div[t] > v * v)
        gap = np.where(stop, d_stop, gap)
        v_lead = np.where(stop, 0.0, v_lead)
        v_des = np.where(s < s_exit, np.minimum(v0, np.sqrt(vt2 + 3.0 * np.maximum(s_stop - s, 0.0))), v0)
        s_star = 2.0 + np.maximum(0.0, v * th + v * (v - v_lead) / sqrt_ab)
        acc = a_max * (1.0 - (v / v_des) ** 4 - (s_star / np.maximum(gap, 0.1)) ** 2)
        vn = np.maximum(v + np.clip(acc, -7.0, a_max) * dt, 0.0)
        s = np.where(active, np.minimum(s + 0.5 * (v + vn) * dt, s_cap), s)
        v = np.where(active, vn, v)
        gone = active & (s >= s_end_free)
        if gone.any():
            active &= ~gone
            changed = True
    out_s, out_a = out_s[:, :n], out_a[:, :n]
    return out_s, out_a, switch


def _smoothstep(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smoothstep on [0,1] and its derivative."""
    c = np.clip(x, 0.0, 1.0)
    inside = (x > 0.0) & (x < 1.0)
    return c * c * (3.0 - 2.0 * c), np.where(inside, 6.0 * c * (1.0 - c), 0.0)


def _mover_states(
    m: _Mover, net: _Network, s: np.ndarray, switch: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Positions [T,2] and headings [T] of a lane follower from its arc length over time.

    Lateral offsets (kerb offset, a driver's slow wobble, a lane change centred where the IDM let it merge) are
    functions of s, so the heading, the tangent plus atan(d offset / ds), stays consistent with the motion and is
    held while the agent stands still.
    """
    route = net.routes[m.route]
    base, ang = route.path.at(s)
    amp, lam, ph = float(rng.uniform(0.0, 0.2)), float(rng.uniform(30.0, 80.0)), float(rng.uniform(0, 6.3))
    off = m.lateral + amp * np.sin(2 * math.pi * s / lam + ph)
    doff = amp * 2 * math.pi / lam * np.cos(2 * math.pi * s / lam + ph)
    if m.lane_change:
        start = min(switch, m.lc_to) - 0.5 * m.lc_ramp  # never merged in the scene: it merges after it
        h, dh = _smoothstep((s - start) / m.lc_ramp)
        off = off + m.lane_change * (1.0 - h)
        doff = doff - m.lane_change * dh / m.lc_ramp
    normal = np.column_stack([-np.sin(ang), np.cos(ang)])
    return base + off[:, None] * normal, ang + np.arctan(doff)


def _spawn_movers(
    rng: np.random.Generator, net: _Network, lights: np.ndarray, num_steps: int, current_step: int, dt: float
) -> list[_Mover]:
    """Ego, focal, queued and moving traffic on every lane, and arrivals at the far ends during the scene."""
    arms = net.arms
    density = float(rng.uniform(0.3, 0.85))
    movers: list[_Mover] = []

    def vehicle_type() -> str:
        x = rng.random()
        return "bus" if x < 0.04 else ("motorcyclist" if x < 0.07 else "vehicle")

    def new(route: int, group: int, s: float, v: float, spawn: int, otype: str, role: str = "") -> _Mover:
        if otype == "cyclist":
            v0 = float(rng.uniform(3.5, 6.5))
        elif otype == "bus":
            v0 = float(rng.uniform(7.0, 11.0))
        else:
            v0 = float(rng.uniform(8.5, 13.5))
        return _Mover(
            route,
            group,
            s,
            min(v, v0),
            spawn,
            otype,
            _size(rng, otype),
            v0,
            float(rng.uniform(1.0, 2.0)),
            float(rng.uniform(1.8, 3.0)),
            float(rng.uniform(0.9, 1.8)),
            role=role,
        )

    vehicle_keys = [k for k, o in net.in_routes.items() if k[1] != "bike" and o]
    ego_key = vehicle_keys[int(rng.integers(len(vehicle_keys)))]
    multi = [k for k in vehicle_keys if k != ego_key and len(net.in_routes[k]) >= 2]
    pool = multi or [k for k in vehicle_keys if k != ego_key]
    green = [k for k in pool if lights[current_step, k[0]] == _GREEN]
    if green and rng.random() < 0.8:  # mostly a focal that goes through the junction in its future
        pool = green
    focal_key = pool[int(rng.integers(len(pool)))]
    for key, role in ((ego_key, "ego"), (focal_key, "focal")):
        r = net.in_routes[key][int(rng.integers(len(net.in_routes[key])))]
        route = net.routes[r]
        v_init = float(rng.uniform(5.0, 11.0)) if role == "ego" else float(rng.uniform(4.0, 10.0))
        if role == "ego":
            s0 = route.s_stop - float(rng.uniform(25.0, 70.0))
        else:  # near the stop line at the current step, so its future branches at the junction
            s0 = route.s_stop - float(rng.uniform(5.0, 30.0)) - v_init * current_step * dt
        m = new(r, route.group, max(s0, 1.0), v_init, 0, "vehicle" if role == "ego" else vehicle_type(), role)
        m.v0 = min(m.v0, 12.5)
        movers.append(m)
    taken = [(m.group, m.s, 14.0) for m in movers]

    def free(group: int, s: float) -> bool:
        return all(g != group or abs(s - ts) > clear for g, ts, clear in taken)

    for (ai, kind), options in net.in_routes.items():
        if kind == "bike" or not options:
            continue
        group = net.routes[options[0]].group
        s_stop = net.routes[options[0]].s_stop
        red = lights[0, ai] != _GREEN
        other = "outer" if kind == "inner" else "inner"
        s = s_stop - float(rng.uniform(1.0, 15.0))
        platoon: list[float] = []
        while s > 5.0:  # queue / platoon on the approach, placed from the stop line backwards
            if free(group, s):
                platoon.append(s)
            s -= 6.0 + float(rng.uniform(3.0, 45.0)) / density
        arrivals: list[int] = []
        rate = density * float(rng.uniform(0.06, 0.16))  # arrivals per second at the far end
        t = float(rng.exponential(1.0 / rate))
        while t < num_steps * dt:
            arrivals.append(int(t / dt) + 1)
            t += float(rng.exponential(1.0 / rate)) + 1.0
        for s0, spawn in [(x, 0) for x in platoon] + [(0.0, k) for k in arrivals]:
            ramp = float(rng.uniform(20.0, 35.0))
            lc_to = s_stop - 5.0 - 0.5 * ramp
            change = other in arms[ai].offsets and s0 + 0.5 * ramp < lc_to and rng.random() < 0.18
            target = net.in_routes[(ai, other) if change else (ai, kind)]
            r = target[int(rng.integers(len(target)))]
            v = 0.0 if spawn == 0 and red and s_stop - s0 < 40.0 else float(rng.uniform(6.0, 12.0))
            m = new(r, group, s0, v, spawn, vehicle_type())
            if change:
                m.lane_change = arms[ai].offsets[other] - arms[ai].offsets[kind]
                m.lc_group, m.lc_ramp, m.lc_to = net.routes[r].group, ramp, lc_to
                m.lc_from = float(rng.uniform(s0 + 0.5 * ramp, lc_to))
            movers.append(m)
        taken += [(group, x, 8.0) for x in platoon]
    for (_bi, kind), r in net.out_routes.items():
        if kind == "bike":
            continue
        length = net.routes[r].path.length
        s = float(rng.uniform(0.0, 25.0))
        while s < length - 10.0:
            movers.append(new(r, net.routes[r].group, s, float(rng.uniform(7.0, 12.0)), 0, vehicle_type()))
            s += 6.0 + float(rng.uniform(10.0, 60.0)) / density
    # Cyclists: on bike lanes where there are some, otherwise at the kerb of the outer lane, in the car queue.
    for _ in range(int(rng.integers(0, 4))):
        keys = [k for k, o in net.in_routes.items() if k[1] == "bike" and o]
        keys = keys or [k for k, o in net.in_routes.items() if k[1] == "outer" and o]
        key = keys[int(rng.integers(len(keys)))]
        options = net.in_routes[key]
        r = options[int(rng.integers(len(options)))]
        route = net.routes[r]
        s0 = float(rng.uniform(0.0, route.s_stop))
        if not free(route.group, s0):
            continue
        m = new(r, route.group, s0, float(rng.uniform(3.0, 6.0)), 0, "cyclist")
        if key[1] == "outer":
            m.lateral = -(0.5 * net.lane_width - 0.8)
        movers.append(m)
        taken.append((route.group, s0, 8.0))
    return movers


def _walker_states(
    rng: np.random.Generator, pts: np.ndarray, num_steps: int, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """A pedestrian that may wait, then walks along `pts` at a slowly varying pace and stops at the end."""
    path = _Path.make(pts, 0.5)
    t = np.arange(num_steps) * dt
    wait = float(rng.uniform(0.0, num_steps * dt)) if rng.random() < 0.4 else 0.0
    pace = float(rng.uniform(1.0, 1.7)) * (1.0 + 0.1 * np.sin(2 * math.pi * t / rng.uniform(3, 8) + rng.uniform(0, 6)))
    speed = np.where(t >= wait, pace, 0.0)
    s0 = float(rng.uniform(0.0, 0.5 * path.length)) if wait == 0.0 else 0.0
    s = np.minimum(s0 + np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dt)]), path.length)
    xy, ang = path.at(s)
    return xy, ang


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous True runs as (start, stop) half-open intervals."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


@dataclass
class _Raw:
    """An agent's motion over all steps before it is cut into observed tracks."""

    object_type: str
    xy: np.ndarray
    heading: np.ndarray
    size: np.ndarray
    exists: np.ndarray
    role: str = ""
    static: bool = False


def _simulate_agents(
    rng: np.random.Generator, net: _Network, ground: _Ground, num_steps: int, current_step: int, dt: float
) -> list[SceneAgent]:
    """Simulate every agent, then observe them from the ego like a tracker would (fragments, id switches)."""
    arms = net.arms
    lights = _light_states(rng, np.arange(num_steps) * dt, arms)
    movers = _spawn_movers(rng, net, lights, num_steps, current_step, dt)
    s_hist, active, switch = _run_idm(movers, net, lights, num_steps, dt)
    raws: list[_Raw] = []
    for i, m in enumerate(movers):
        if not active[:, i].any():
            continue
        xy, heading = _mover_states(m, net, s_hist[:, i], float(switch[i]), rng)
        raws.append(_Raw(m.object_type, xy, heading, m.size, active[:, i].copy(), m.role))

    # Pedestrians: across the crosswalks (then along the sidewalk), and along sidewalks.
    for _ in range(int(rng.poisson(1.2 * len(net.crosswalks)))):
        arm = arms[int(rng.integers(len(arms)))]
        r = float(rng.uniform(net.r_cross[0] + 0.4, net.r_cross[1] - 0.4))
        side = 1.0 if rng.random() < 0.5 else -1.0
        a = r * arm.u - side * (arm.hw + 1.5) * arm.n
        b = r * arm.u + side * (arm.hw + 1.5) * arm.n
        c = b + float(rng.uniform(15.0, 40.0)) * arm.u
        xy, heading = _walker_states(rng, np.stack([a, b, c]), num_steps, dt)
        raws.append(_Raw("pedestrian", xy, heading, _size(rng, "pedestrian"), np.ones(num_steps, bool)))
    for _ in range(int(rng.poisson(2.5))):
        arm = arms[int(rng.integers(len(arms)))]
        lat = (arm.hw + float(rng.uniform(1.0, 3.0))) * (1.0 if rng.random() < 0.5 else -1.0)
        r0 = float(rng.uniform(net.r_stop, 0.8 * arm.length))
        r1 = r0 + float(rng.uniform(20.0, 60.0)) * (1.0 if rng.random() < 0.5 else -1.0)
        pts = np.stack([r0 * arm.u + lat * arm.n, max(r1, net.r_cross[1]) * arm.u + lat * arm.n])
        xy, heading = _walker_states(rng, pts, num_steps, dt)
        raws.append(_Raw("pedestrian", xy, heading, _size(rng, "pedestrian"), np.ones(num_steps, bool)))

    # Parked vehicles in parking lanes, and static objects on the sidewalks.
    for arm in arms:
        if not arm.parking:
            continue
        for side in (1.0, -1.0):
            lat = side * (arm.offsets["outer"] + 0.5 * net.lane_width + 1.1)
            r = net.r_stop + float(rng.uniform(5.0, 60.0))
            for _ in range(int(rng.integers(0, 3))):
                if r > arm.length - 8.0:
                    break
                xy = np.repeat((r * arm.u + lat * arm.n)[None], num_steps, axis=0)
                ang = arm.angle + (math.pi if side > 0 else 0.0)
                raws.append(
                    _Raw(
                        "vehicle",
                        xy,
                        np.full(num_steps, ang),
                        _size(rng, "vehicle"),
                        np.ones(num_steps, bool),
                        static=True,
                    )
                )
                r += float(rng.uniform(7.0, 40.0))
    kinds = ["static", "background", "riderless_bicycle", "construction", "unknown"]
    for _ in range(int(rng.poisson(5.0))):
        arm = arms[int(rng.integers(len(arms)))]
        otype = str(rng.choice(kinds, p=[0.45, 0.2, 0.15, 0.1, 0.1]))
        lat = (arm.hw + float(rng.uniform(0.3, 5.0))) * (1.0 if rng.random() < 0.5 else -1.0)
        r = float(rng.uniform(net.r_stop, arm.length - 5.0))
        xy = np.repeat((r * arm.u + lat * arm.n)[None], num_steps, axis=0)
        raws.append(
            _Raw(
                otype,
                xy,
                np.full(num_steps, float(rng.uniform(-math.pi, math.pi))),
                _size(rng, otype),
                np.ones(num_steps, bool),
                static=True,
            )
        )
    return _observe(rng, raws, ground, num_steps, current_step, dt)


def _observe(
    rng: np.random.Generator, raws: list[_Raw], ground: _Ground, num_steps: int, current_step: int, dt: float
) -> list[SceneAgent]:
    """Turn raw motion into AV2-like tracks: sensor range, occlusion gaps, new ids after gaps, categories."""
    ego = next(r for r in raws if r.role == "ego")
    range_dyn, range_ped = float(rng.uniform(75.0, 110.0)), float(rng.uniform(35.0, 60.0))
    min_len = min(10, num_steps)
    pieces: list[tuple[_Raw, int, int]] = []
    for raw in raws:
        if raw.role:
            pieces.append((raw, 0, num_steps))
            continue
        dist = np.hypot(*(raw.xy - ego.xy).T)
        reach = range_ped if raw.object_type == "pedestrian" or raw.static else range_dyn
        seen = raw.exists & (dist <= reach)
        for a, b in _runs(seen):
            spans = [(a, b)]
            if b - a > 3 * min_len and rng.random() < 0.3:  # an occlusion: the tracker starts a new id after it
                cut = int(rng.integers(a + min_len, b - min_len))
                spans = [(a, cut), (min(cut + int(rng.integers(3, 15)), b), b)]
            pieces += [(raw, x, y) for x, y in spans if y - x >= min_len]
    non_role = [p for p in pieces if not p[0].role]
    if len(pieces) > 60:  # keep scenes AV2-sized: drop the shortest fragments
        non_role.sort(key=lambda p: p[2] - p[1], reverse=True)
        non_role = non_role[: 60 - (len(pieces) - len(non_role))]
    pieces = [p for p in pieces if p[0].role] + non_role
    pieces.sort(key=lambda p: (p[1], p[0].role == "ego"))

    next_id = int(rng.integers(100_000, 990_000))
    agents: list[SceneAgent] = []
    motion: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for raw, a, b in pieces:
        valid = np.zeros(num_steps, dtype=bool)
        valid[a:b] = True
        if id(raw) not in motion:  # one raw agent can give several tracks
            vel = np.zeros_like(raw.xy) if raw.static else _derivative(raw.xy, dt)
            motion[id(raw)] = (ground.lift(raw.xy), vel, np.angle(np.exp(1j * raw.heading)))
        pos, vel, heading = motion[id(raw)]
        complete = bool(valid.all())
        if raw.role == "ego":
            track_id, category = "AV", 1
        else:
            track_id = str(next_id)
            next_id += int(rng.integers(1, 12))
            if raw.role == "focal":
                category = 3
            elif raw.object_type in STATIC_OBJECT_TYPES or not complete:
                category = 0
            else:
                near = float(np.hypot(*(raw.xy[current_step] - ego.xy[current_step]))) < 30.0
                category = 2 if near and rng.random() < 0.6 else 1
        mask = valid[:, None]
        agents.append(
            SceneAgent(
                track_id=track_id,
                object_type=raw.object_type,
                category=category,
                is_ego=raw.role == "ego",
                is_focal=raw.role == "focal",
                position=np.where(mask, pos, 0.0),
                heading=np.where(valid, heading, 0.0),
                velocity=np.where(mask, vel, 0.0),
                valid=valid,
                size=raw.size.astype(np.float64),
            )
        )
    agents.sort(key=lambda ag: ag.track_id)
    return agents


# ----------------------------------------------------------------------------------------------------------------
# Entry point
# ----------------------------------------------------------------------------------------------------------------


def simulate_scene(seed: int, *, num_steps: int = 110, current_step: int = 49, dt: float = 0.1) -> Scene:
    """Simulate one scene; the same seed (and arguments) always gives the same scene."""
    if num_steps < 2 or not 0 <= current_step < num_steps:
        raise ValueError(f"need 0 <= current_step < num_steps and num_steps >= 2, got {current_step}, {num_steps}")
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    rng = np.random.default_rng(seed)
    scene_id = str(uuid.UUID(bytes=rng.bytes(16), version=4))
    city = CITIES[int(rng.integers(len(CITIES)))]
    origin = np.array([rng.uniform(-6000.0, 6000.0), rng.uniform(-6000.0, 6000.0), rng.uniform(-20.0, 40.0)])
    ground = _Ground(
        float(rng.uniform(-0.03, 0.03)),
        float(rng.uniform(-0.03, 0.03)),
        float(rng.uniform(0.0, 0.6)),
        float(rng.uniform(0.005, 0.02)),
        float(rng.uniform(0.005, 0.02)),
        float(rng.uniform(0.0, 6.3)),
    )
    net = _build_network(rng, ground)
    agents = _simulate_agents(rng, net, ground, num_steps, current_step, dt)
    return Scene(
        scene_id=scene_id,
        city=city,
        dt=float(dt),
        num_steps=int(num_steps),
        current_step=int(current_step),
        origin=origin,
        lanes=net.lanes,
        crosswalks=net.crosswalks,
        areas=net.areas,
        agents=agents,
    )
