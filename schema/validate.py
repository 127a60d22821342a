"""Checks that a Scenario obeys schema v1, so a consumer can rely on the invariants without re-checking them; and
that a shard set's skip list accounts for every scenario its manifest says was skipped."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING

import numpy as np
from smartpretrain.schema.enums import (
    AgentType,
    EdgeType,
    FieldSource,
    LaneType,
    MarkType,
    PolylineType,
    RoadEdgeType,
    SignalState,
    TrackCategory,
    TurnDirection,
)
from smartpretrain.schema.limits import MAX_ABS_COORDINATE_M
from smartpretrain.schema.manifest import MANIFEST_NAME, SKIPPED_NAME
from smartpretrain.schema.scenario import ARRAY_FIELDS, PROVENANCE_FIELDS, SCHEMA_VERSION, Scenario
from smartpretrain.schema.versioning import SchemaVersionError, check_compatible

if TYPE_CHECKING:  # only for the annotation: validating a scenario needs no shard reading
    from smartpretrain.schema.shardset import ShardSet

TRACK_FILTERS = ("complete", "all")
# Float32 coordinates of a few km keep ~1e-4 m; the spacing check allows that plus a relative slack.
SPACING_ABS_TOL_M = 2e-3
SPACING_REL_TOL = 1e-3
HEADING_TOL_RAD = 1e-5

_ENUM_FIELDS = {
    "agent_type": AgentType,
    "category": TrackCategory,
    "polyline_type": PolylineType,
    "lane_type": LaneType,
    "mark_type": MarkType,
    "road_edge_type": RoadEdgeType,
    "turn_direction": TurnDirection,
    "edge_type": EdgeType,
    "external_edge_type": EdgeType,
    "signal_state": SignalState,
}


_ENUM_LIMITS = {name: (enum, max(enum)) for name, enum in _ENUM_FIELDS.items()}
assert all(sorted(enum) == list(range(len(enum))) for enum in _ENUM_FIELDS.values()), "enums must be 0..n-1"


class ValidationError(ValueError):
    """The scenario breaks one or more schema invariants; `problems` lists them all."""

    def __init__(self, scenario_id: str, problems: list[str]) -> None:
        self.scenario_id = scenario_id
        self.problems = problems
        super().__init__(f"scenario {scenario_id!r} is invalid: " + "; ".join(problems))


def _sizes(s: Scenario) -> dict[str, int]:
    num_polylines = int(s.polyline_offsets.shape[0]) - 1 if s.polyline_offsets.ndim == 1 else -1
    return {
        "A": len(s.track_id),
        "T": int(s.horizon),
        "M": num_polylines,
        "M+1": num_polylines + 1,
        "P": int(s.map_points.shape[0]) if s.map_points.ndim else -1,
        "E": int(s.edge_index.shape[0]) if s.edge_index.ndim else -1,
        "X": int(s.external_edge_src.shape[0]) if s.external_edge_src.ndim else -1,
        "S": int(s.signal_lane.shape[0]) if s.signal_lane.ndim else -1,
    }


def _check_metadata(s: Scenario, problems: list[str]) -> None:
    try:
        check_compatible(s.schema_version, SCHEMA_VERSION)
    except SchemaVersionError as exc:
        problems.append(str(exc))
    if not s.dataset or not s.split or not s.scenario_id:
        problems.append("dataset, split and scenario_id must be non-empty")
    if not s.dt > 0:
        problems.append(f"dt must be > 0, got {s.dt}")
    if not 0 <= s.current_step < s.num_native_steps <= s.horizon:
        problems.append(
            f"need 0 <= current_step < num_native_steps <= horizon, got {s.current_step}, "
            f"{s.num_native_steps}, {s.horizon}"
        )
    origin = np.asarray(s.origin)
    if origin.shape != (3,) or origin.dtype != np.float64 or not np.isfinite(origin).all():
        problems.append(f"origin must be 3 finite float64, got {origin.dtype} {origin.shape}")
    if not s.map_spacing_m > 0:
        problems.append(f"map_spacing_m must be > 0, got {s.map_spacing_m}")
    if s.track_filter not in TRACK_FILTERS:
        problems.append(f"track_filter must be one of {TRACK_FILTERS}, got {s.track_filter!r}")
    if set(s.field_sources) != set(PROVENANCE_FIELDS):
        problems.append(f"field_sources must name exactly {PROVENANCE_FIELDS}, got {sorted(s.field_sources)}")
    elif not all(v in iter(FieldSource) for v in s.field_sources.values()):
        problems.append(f"field_sources has unknown values {s.field_sources}")


def _check_shapes(s: Scenario, problems: list[str]) -> bool:
    sizes = _sizes(s)
    ok = True
    for name, (dtype, shape) in ARRAY_FIELDS.items():
        value = getattr(s, name)
        want = tuple(sizes[d] if isinstance(d, str) else d for d in shape)
        if not isinstance(value, np.ndarray) or value.dtype != np.dtype(dtype) or value.shape != want:
            got = (value.dtype, value.shape) if isinstance(value, np.ndarray) else type(value).__name__
            problems.append(f"{name}: expected {dtype} {want}, got {got}")
            ok = False
    return ok


def _check_agents(s: Scenario, problems: list[str]) -> None:
    if len(set(s.track_id)) != len(s.track_id):
        problems.append("track_id values are not unique")
    valid = s.valid
    if valid[:, s.num_native_steps:].any():
        problems.append("valid steps beyond num_native_steps")
    pad = ~valid
    for name in ("position", "heading", "velocity", "size"):
        value = getattr(s, name)
        if np.any(value[pad] != 0):
            problems.append(f"{name} is non-zero on invalid (padded) steps")
        if not np.isfinite(value[valid]).all():
            problems.append(f"{name} has non-finite values on valid steps")
    for name, field_name in (("heading_valid", "heading"), ("velocity_valid", "velocity")):
        usable = getattr(s, name)
        if np.any(usable & pad):
            problems.append(f"{name} is true on steps where the agent is not observed")
        if np.any(getattr(s, field_name)[~usable] != 0):
            problems.append(f"{field_name} is non-zero where {name} is false")
        if s.field_sources.get(field_name) == FieldSource.ABSENT and usable.any():
            problems.append(f"{name} is true but field_sources says {field_name} is ABSENT")
    if np.any(np.abs(s.heading) > np.pi + HEADING_TOL_RAD):
        problems.append("heading not wrapped to [-pi, pi]")
    if int(s.is_ego.sum()) > 1:
        problems.append(f"{int(s.is_ego.sum())} agents marked is_ego")
    if s.track_filter == "complete":
        complete = valid[:, : s.num_native_steps].all(axis=1)
        kept_anyway = s.is_ego | s.is_focal | (s.category == TrackCategory.SCORED)
        if not (complete | kept_anyway).all():
            problems.append("track_filter is 'complete' but an incomplete track that is not ego, focal or scored "
                            "is present")


def _check_map(s: Scenario, problems: list[str]) -> None:
    offsets = s.polyline_offsets.astype(np.int64)
    num_points = s.map_points.shape[0]
    if offsets[0] != 0 or offsets[-1] != num_points or np.any(np.diff(offsets) < 1):
        problems.append("polyline_offsets must start at 0, end at len(map_points) and increase strictly")
        return
    if not np.isfinite(s.map_points).all():
        problems.append("map_points has non-finite values")
        return
    gaps = np.linalg.norm(np.diff(s.map_points.astype(np.float64), axis=0), axis=1)
    within = np.ones(num_points - 1, dtype=bool) if num_points > 1 else np.zeros(0, dtype=bool)
    within[offsets[1:-1] - 1] = False  # the step from one polyline's last point to the next one's first
    limit = s.map_spacing_m * (1 + SPACING_REL_TOL) + SPACING_ABS_TOL_M
    too_far = within & (gaps > limit)
    if too_far.any():
        problems.append(
            f"{int(too_far.sum())} consecutive map points farther apart than map_spacing_m={s.map_spacing_m} "
            f"(max {gaps[within].max():.4f} m)"
        )
    num_polylines = len(offsets) - 1
    for name, index in (("edge_index", s.edge_index), ("external_edge_src", s.external_edge_src),
                        ("signal_lane", s.signal_lane)):
        if index.size and (index.min() < 0 or index.max() >= num_polylines):
            problems.append(f"{name} has polyline indices outside [0, {num_polylines})")


def _beyond_bound(name: str, values: np.ndarray, where: list[str], problems: list[str],
                  track_ids: list[str] | None = None) -> None:
    """A problem naming the farthest finite coordinate of `values` ([..., 3]) beyond the bound, and where it is
    (`where`: what each leading index means; an agent also by its track id); non-finite values are reported
    elsewhere."""
    magnitude = np.where(np.isfinite(values), np.abs(values.astype(np.float64)), 0.0)
    if not values.size or magnitude.max() <= MAX_ABS_COORDINATE_M:
        return
    at = np.unravel_index(int(np.argmax(magnitude)), magnitude.shape)
    count = int((magnitude > MAX_ABS_COORDINATE_M).any(axis=-1).sum())
    place = ", ".join(f"{label} {int(i)}" for label, i in zip(where, at[:-1]))
    if track_ids is not None:
        place += f" (track {track_ids[int(at[0])]!r})"
    problems.append(f"{name} {'xyz'[at[-1]]} = {float(values[at]):.6g} m at {place} is beyond the bound of "
                    f"{MAX_ABS_COORDINATE_M:g} m from the origin ({count} such point(s); SCHEMA.md, Bounds)")


def _check_bounds(s: Scenario, problems: list[str]) -> None:
    """Every stored position (on observed steps) and map point within MAX_ABS_COORDINATE_M of the origin: farther
    is a broken source row (limits.py), and one such value turns a pre-training run NaN."""
    _beyond_bound("position", np.where(s.valid[..., None], s.position, 0), ["agent", "step"], problems,
                  list(s.track_id))
    _beyond_bound("map_points", s.map_points, ["point"], problems)
    _beyond_bound("signal_stop_point", s.signal_stop_point, ["signal"], problems)


def _check_enums(s: Scenario, problems: list[str]) -> None:
    for name, (enum, top) in _ENUM_LIMITS.items():  # every enum is 0..top without gaps: a max check suffices
        value = getattr(s, name)
        if value.size and int(value.max()) > top:
            problems.append(f"{name} has values outside {enum.__name__}")


def validate(scenario: Scenario) -> None:
    """Raise ValidationError listing every broken invariant (shapes, dtypes, masks, enums, map geometry, coordinate
    bounds)."""
    problems: list[str] = []
    _check_metadata(scenario, problems)
    if _check_shapes(scenario, problems) and not problems:
        _check_agents(scenario, problems)
        _check_map(scenario, problems)
        _check_bounds(scenario, problems)
        _check_enums(scenario, problems)
    if problems:
        raise ValidationError(scenario.scenario_id, problems)


def skip_list_failures(shard_set: ShardSet) -> list[str]:
    """What is wrong with a set's `skipped.jsonl` against its manifest (SCHEMA.md §1): every skipped scenario must
    be listed with its file and reason, and found = written + skipped. Without the list a set whose manifest counts
    skips has lost which inputs were left out and why, so that is a failure, naming the file."""
    where = shard_set.where(SKIPPED_NAME)
    counts = shard_set.manifest.get("counts", {})
    found, written, skipped = (counts.get(k) for k in ("found", "written", "skipped"))
    failures = []
    if None not in (found, written, skipped) and found != written + skipped:
        failures.append(f"{shard_set.where(MANIFEST_NAME)}: counts do not add up: found {found} != written "
                        f"{written} + skipped {skipped}")
    try:
        raw = shard_set.read_optional(SKIPPED_NAME)
        text = None if raw is None else raw.decode()
    except (OSError, UnicodeDecodeError) as exc:
        return [*failures, f"{where}: unreadable ({exc})"]
    if text is None:
        if skipped:
            failures.append(f"{where}: missing, but the manifest counts {skipped} skipped scenario(s): which inputs "
                            f"were left out, and why, is lost")
        return failures
    lines = [line for line in text.splitlines() if line.strip()]
    for number, line in enumerate(lines, 1):
        try:
            entry = json.loads(line)
        except ValueError:
            failures.append(f"{where}: line {number} is not JSON")
            continue
        if not isinstance(entry, dict) or not entry.get("file") or not entry.get("reason"):
            failures.append(f"{where}: line {number} names no file or no reason")
    if skipped is not None and len(lines) != skipped:
        failures.append(f"{where}: {len(lines)} skipped scenario(s) listed, the manifest counts {skipped}")
    return failures
