"""`sp-shards show`: draw one scenario (map by type, agent histories and futures, focal/ego, current step).

A picture is the fastest check that a conversion is right (frames, units, roles, map alignment); the member-offset
index lets us fetch one scenario out of a large set without reading every shard.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
from smartpretrain.schema.codec import decode
from smartpretrain.schema.enums import AgentType, PolylineType
from smartpretrain.schema.scenario import Scenario
from smartpretrain.schema.setio import sample_key
from smartpretrain.schema.shards import iter_scenarios
from smartpretrain.schema.shardset import ShardSet

MAP_STYLE: dict[int, tuple[str, float, str]] = {  # PolylineType -> (colour, line width, line style)
    PolylineType.LANE_CENTERLINE: ("#9e9e9e", 0.8, "--"),
    PolylineType.LANE_BOUNDARY: ("#5f6b7a", 0.9, "-"),
    PolylineType.ROAD_LINE: ("#c9a227", 0.9, "-"),
    PolylineType.ROAD_EDGE: ("#222222", 1.3, "-"),
    PolylineType.CROSSWALK: ("#e07b39", 1.0, "-"),
    PolylineType.STOP_SIGN: ("#d62728", 1.0, "-"),
    PolylineType.SPEED_BUMP: ("#8c564b", 1.0, "-"),
    PolylineType.DRIVEWAY: ("#7f7f7f", 0.8, ":"),
    PolylineType.DRIVABLE_AREA: ("#bcd4e6", 0.8, "-"),
}
POINT_MARKER, POINT_SIZE = "8", 25  # how a map feature of a single point is drawn (and shown in the legend)
AGENT_COLOURS = ["#7f7f7f", "#1f77b4", "#2ca02c", "#9467bd", "#17becf", "#8c564b", "#bcbd22", "#c7c7c7",
                 "#e377c2", "#ff7f0e", "#aaaaaa"]


class ScenarioNotFound(LookupError):
    """No scenario with that id in the given shard sets."""


def _by_index(shard_set: ShardSet, scenario_id: str) -> Scenario | None:
    """Read one scenario through the per-shard member index: one range read (an HTTP Range request for a URL), no
    full shard read. None when a shard has no usable record or the id is not found under its key."""
    wanted = sample_key(shard_set.manifest["dataset"], shard_set.manifest["split"], scenario_id)
    for shard in range(len(shard_set.entries)):
        index = shard_set.record_members(shard)
        if index is None:
            return None  # no usable record: the caller scans instead
        members, digests = index
        for position, member in enumerate(members):
            if member[0] == wanted:
                scenario = decode(shard_set.read_member(shard, member, None if digests is None else digests[position]))
                if scenario.scenario_id == scenario_id:
                    return scenario
    return None


def find_scenario(path: str | Path, scenario_id: str) -> Scenario:
    """The scenario `scenario_id` under `path` (a manifest, set folder, folder above sets, or URL)."""
    for location in ShardSet.locate(path):
        found = _by_index(ShardSet.open(location), scenario_id)
        if found is not None:
            return found
    for sample in iter_scenarios(path):  # ids whose sanitized key collides, or sets without records
        if sample.scenario.scenario_id == scenario_id:
            return sample.scenario
    raise ScenarioNotFound(f"no scenario {scenario_id!r} under {path}")


DEFAULT_RADIUS_M = 60.0  # around the focal agent: a WOMD map can reach 300 m out, where a car is a few pixels


def view_centre(sc: Scenario) -> np.ndarray:
    """Where the picture is centred: the focal agent at the current step (else at its last valid step before it,
    else its first), else the ego, else the middle of every valid agent position, else of the map."""
    current = int(sc.current_step)
    for flags in (sc.is_focal, sc.is_ego):
        rows = np.flatnonzero(flags)
        for row in rows:
            valid = np.flatnonzero(sc.valid[row])
            if len(valid):
                past = valid[valid <= current]
                return sc.position[row, past[-1] if len(past) else valid[0], :2].astype(np.float64)
    points = sc.position[sc.valid][:, :2]
    if len(points) == 0:
        points = sc.map_points[:, :2] if len(sc.map_points) else np.zeros((1, 2), np.float32)
    return (points.min(axis=0).astype(np.float64) + points.max(axis=0)) / 2


def view_box(sc: Scenario, radius: float = DEFAULT_RADIUS_M, margin: float = 15.0,
             min_span: float = 60.0) -> tuple[float, float, float, float]:
    """(x0, x1, y0, y1): `radius` metres around `view_centre`; radius 0 frames every agent (not the whole map,
    which may reach far out) with a margin."""
    if radius > 0:
        x, y = view_centre(sc)
        return x - radius, x + radius, y - radius, y + radius
    points = sc.position[sc.valid][:, :2]
    if len(points) == 0:
        points = sc.map_points[:, :2] if len(sc.map_points) else np.zeros((1, 2), np.float32)
    lo, hi = points.min(axis=0) - margin, points.max(axis=0) + margin
    centre, span = (lo + hi) / 2, max(float((hi - lo).max()), min_span)
    return centre[0] - span / 2, centre[0] + span / 2, centre[1] - span / 2, centre[1] + span / 2


def draw(sc: Scenario, size: tuple[int, int] = (1000, 1000), dpi: int = 100, radius: float = DEFAULT_RADIUS_M):
    """The matplotlib figure of `sc`: history solid, future dashed, a dot at the current step; star focal, square
    ego; `radius` metres around the focal agent (0: every agent). Map features of one point (a stop sign, a
    signal's stop point) are markers, and so is their legend entry."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D

    fig, ax = plt.subplots(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
    handles = []
    for ptype in sorted(set(sc.polyline_type.tolist())):
        colour, width, style = MAP_STYLE.get(ptype, ("#cccccc", 0.8, "-"))
        lines = [sc.polyline(k)[:, :2] for k in np.flatnonzero(sc.polyline_type == ptype)]
        single = [p for p in lines if len(p) == 1]
        longer = [p for p in lines if len(p) > 1]
        ax.add_collection(LineCollection(longer, colors=colour, linewidths=width, linestyles=style, zorder=1))
        if single:
            pts = np.concatenate(single)
            ax.scatter(pts[:, 0], pts[:, 1], s=POINT_SIZE, marker=POINT_MARKER, color=colour, zorder=2)
        handles.append(Line2D([], [], color=colour, lw=width if longer else 0, ls=style if longer else "",
                              marker=POINT_MARKER if single else None, markersize=6, label=_name(PolylineType, ptype)))
    current = int(sc.current_step)
    steps = np.arange(sc.valid.shape[1])
    for row in range(sc.num_agents):
        colour = AGENT_COLOURS[int(sc.agent_type[row]) % len(AGENT_COLOURS)]
        valid = sc.valid[row]
        history, future = valid & (steps <= current), valid & (steps > current)
        xy = sc.position[row, :, :2]
        ax.plot(xy[history, 0], xy[history, 1], color=colour, lw=1.6, zorder=3)
        ax.plot(xy[future, 0], xy[future, 1], color=colour, lw=1.2, ls="--", alpha=0.7, zorder=3)
        if valid[current]:
            ax.scatter(*xy[current], s=14, color=colour, zorder=4)
        marker = "*" if sc.is_focal[row] else "s" if sc.is_ego[row] else None
        if marker and valid.any():
            at = xy[current] if valid[current] else xy[np.flatnonzero(valid)[-1]]
            ax.scatter(*at, s=260 if marker == "*" else 120, marker=marker, facecolor=colour, edgecolor="black",
                       linewidth=1.2, zorder=5)
    for agent_type in sorted(set(sc.agent_type.tolist())):
        handles.append(Line2D([], [], color=AGENT_COLOURS[agent_type % len(AGENT_COLOURS)], lw=2,
                              label=_name(AgentType, agent_type)))
    handles += [Line2D([], [], color="black", lw=1.6, label="history (to current step)"),
                Line2D([], [], color="black", lw=1.2, ls="--", label="future"),
                Line2D([], [], marker="*", ls="", markersize=12, markerfacecolor="white", color="black",
                       label="focal"),
                Line2D([], [], marker="s", ls="", markersize=8, markerfacecolor="white", color="black", label="ego")]
    x0, x1, y0, y1 = view_box(sc, radius)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.85)
    ax.set_xlabel("x (m, minus origin)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{sc.dataset}/{sc.split} {sc.scenario_id}\n{sc.city or 'no city'} · {sc.num_agents} agents · "
                 f"{sc.num_polylines} polylines · current step {current} (t = {current * sc.dt:.1f} s)", fontsize=9)
    return fig


def render(sc: Scenario, out: Path, size: tuple[int, int] = (1000, 1000), dpi: int = 100,
           radius: float = DEFAULT_RADIUS_M) -> Path:
    """Write the PNG of `draw(sc)` to `out`."""
    import matplotlib.pyplot as plt

    fig = draw(sc, size, dpi, radius)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def _name(enum: type, value: int) -> str:
    try:
        return enum(value).name.lower()
    except ValueError:
        return str(value)


def gallery(path: str | Path, out_dir: Path, limit: int, size: tuple[int, int] = (1000, 1000),
            radius: float = DEFAULT_RADIUS_M) -> Iterator[Path]:
    """A PNG for each of the first `limit` scenarios (0: all), named `<dataset>-<split>-<id>.png`."""
    for count, sample in enumerate(iter_scenarios(path), 1):
        sc = sample.scenario
        name = sample_key(sc.dataset, sc.split, sc.scenario_id).replace("/", "-") + ".png"
        yield render(sc, Path(out_dir) / name, size, radius=radius)
        if limit and count >= limit:
            return
