"""Write simulated scenes in the native Argoverse 2 motion-forecasting layout.

Why: the AV2 reader and the converter pipeline must be exercised on many scenarios that look like the real files,
byte layout included. So the parquet is written by av2's own serializer (not a look-alike), and the map archive
copies what the real `log_map_archive_<id>.json` files do (checked against the samples in shared/data/real):

- top-level keys `drivable_areas`, `lane_segments`, `pedestrian_crossings`, each a dict keyed by `str(id)`;
  `json.dumps(..., sort_keys=True)` with default separators and no trailing newline (the real files are exactly that);
- points are `{"x", "y", "z"}` dicts in world coordinates rounded to 0.01 m;
- lane centerlines carry `z = 0.0` (every real file does; av2 itself ignores the stored centerline and rebuilds it
  from the boundaries), boundaries, crossings and areas carry the real ground height;
- lane links may name lanes that are not in the archive (real archives have such dangling ids too).

Layout: `split_dir/<scenario_id>/scenario_<scenario_id>.parquet` and `.../log_map_archive_<scenario_id>.json`.
The test split keeps AV2's quirk: `timestamps_ns` (hence `num_timestamps`) spans the whole scenario while the
tracks only hold steps <= current_step.
"""

from __future__ import annotations

import contextlib
import json
import uuid
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
from smartpretrain.convert.sample import Scene, scenario_seed, simulate_scene
from smartpretrain.schema.progress import progress_bar

if TYPE_CHECKING:
    from av2.datasets.motion_forecasting.data_schema import ArgoverseScenario

__all__ = [
    "map_archive",
    "to_argoverse_scenario",
    "write_sample",
    "write_sample_set",
    "write_scenario",
]

_EPOCH_NS = 315_960_000_000_000_000
"""Real AV2 start timestamps are ~3.1597e17-3.1599e17 ns; synthetic ones are drawn from that range."""

_NAMESPACE = uuid.UUID("6f1c2a52-3d0e-4d55-9a7e-0b8f3a0f5e11")
"""Fixed namespace so that slice ids are a pure function of the scenario id."""


def _bookkeeping(scene: Scene) -> tuple[int, np.uint64 | None, str | None]:
    """Start time, map_id and slice_id, derived from the scenario id so they are deterministic.

    About half the scenarios get map_id/slice_id (the 18-column parquet of newer AV2 releases), the others None
    (16 columns). map_id is a numpy uint64 because that is the column type in the real 18-column files.
    """
    h = uuid.UUID(scene.scene_id).int
    start_ns = _EPOCH_NS + h % 40_000_000_000_000  # within ~11 hours, like the real samples
    if (h >> 64) & 1:
        return start_ns, np.uint64((h >> 70) % 100_000), str(uuid.uuid5(_NAMESPACE, scene.scene_id))
    return start_ns, None, None


def _require_av2() -> None:
    """av2 is an optional dependency (the `test` extra); say how to get it instead of a bare ImportError."""
    try:
        import av2  # noqa: F401
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("writing AV2 files needs the av2 package: pip install 'av2>=0.3'") from err


def to_argoverse_scenario(scene: Scene, *, split: str = "train") -> ArgoverseScenario:
    """Build av2's `ArgoverseScenario` (world coordinates, av2 enums; history only for the test split)."""
    _require_av2()
    from av2.datasets.motion_forecasting.data_schema import (
        ArgoverseScenario,
        ObjectState,
        ObjectType,
        Track,
        TrackCategory,
    )

    if split not in ("train", "val", "test"):
        raise ValueError(f"unknown AV2 split {split!r}: expected train, val or test")
    start_ns, map_id, slice_id = _bookkeeping(scene)
    step_ns = int(round(scene.dt * 1e9))
    timestamps = start_ns + np.arange(scene.num_steps, dtype=np.int64) * step_ns
    last = scene.current_step if split == "test" else scene.num_steps - 1
    ox, oy = float(scene.origin[0]), float(scene.origin[1])
    tracks: list[Track] = []
    focal = None
    for agent in scene.agents:
        steps = np.flatnonzero(agent.valid[: last + 1])
        if steps.size == 0:  # a track seen only in the hidden future does not exist in a test file
            continue
        px = (agent.position[steps, 0] + ox).tolist()
        py = (agent.position[steps, 1] + oy).tolist()
        hd = agent.heading[steps].tolist()
        vx, vy = agent.velocity[steps, 0].tolist(), agent.velocity[steps, 1].tolist()
        states = [
            ObjectState(
                observed=t <= scene.current_step,
                timestep=t,
                position=(px[k], py[k]),
                heading=hd[k],
                velocity=(vx[k], vy[k]),
            )
            for k, t in enumerate(steps.tolist())
        ]
        tracks.append(Track(agent.track_id, states, ObjectType(agent.object_type), TrackCategory(agent.category)))
        if agent.is_focal:
            focal = agent.track_id
    if focal is None:
        raise ValueError(f"scene {scene.scene_id} has no focal agent")
    return ArgoverseScenario(
        scenario_id=scene.scene_id,
        timestamps_ns=timestamps,
        tracks=tracks,
        focal_track_id=focal,
        city_name=scene.city,
        map_id=map_id,  # type: ignore[arg-type]  # np.uint64, as the real files store it
        slice_id=slice_id,
    )


def _points(xyz: np.ndarray, origin: np.ndarray, *, flat: bool = False) -> list[dict[str, float]]:
    """World-coordinate point dicts rounded to 1 cm (`+ 0.0` turns -0.0 into 0.0 as in the real files)."""
    w = np.round(xyz[:, :3] + origin, 2) + 0.0
    if flat:
        w[:, 2] = 0.0
    return [{"x": x, "y": y, "z": z} for x, y, z in w.tolist()]


def map_archive(scene: Scene) -> dict[str, Any]:
    """The scene's map as the dict that AV2 stores in `log_map_archive_<id>.json`."""
    o = np.asarray(scene.origin, dtype=np.float64)
    lanes = {
        str(lane.lane_id): {
            "centerline": _points(lane.centerline, o, flat=True),
            "id": int(lane.lane_id),
            "is_intersection": bool(lane.is_intersection),
            "lane_type": lane.lane_type,
            "left_lane_boundary": _points(lane.left_boundary, o),
            "left_lane_mark_type": lane.left_mark,
            "left_neighbor_id": None if lane.left_neighbor is None else int(lane.left_neighbor),
            "predecessors": [int(x) for x in lane.predecessors],
            "right_lane_boundary": _points(lane.right_boundary, o),
            "right_lane_mark_type": lane.right_mark,
            "right_neighbor_id": None if lane.right_neighbor is None else int(lane.right_neighbor),
            "successors": [int(x) for x in lane.successors],
        }
        for lane in scene.lanes
    }
    crossings = {
        str(c.crosswalk_id): {"edge1": _points(c.edge1, o), "edge2": _points(c.edge2, o), "id": int(c.crosswalk_id)}
        for c in scene.crosswalks
    }
    areas = {str(a.area_id): {"area_boundary": _points(a.outline, o), "id": int(a.area_id)} for a in scene.areas}
    return {"drivable_areas": areas, "lane_segments": lanes, "pedestrian_crossings": crossings}


def _serialize(path: Path, scenario: ArgoverseScenario) -> None:
    """Run av2's serializer with pandas' legacy string inference where pandas still offers it.

    pandas >= 3 infers its Arrow-backed `str` dtype, which av2's serializer then writes as parquet
    `large_string`; the real AV2 files have `string`. Turning inference off restores the real column types (and
    is faster). pandas 4 drops the option; then the file keeps `large_string`, which readers must accept.
    """
    from av2.datasets.motion_forecasting.scenario_serialization import serialize_argoverse_scenario_parquet

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infer_string.*")
        with contextlib.ExitStack() as stack:
            try:
                stack.enter_context(pd.option_context("future.infer_string", False))
            except pd.errors.OptionError:
                pass
            serialize_argoverse_scenario_parquet(path, scenario)


def write_scenario(scene: Scene, split_dir: Path, *, split: str = "train") -> Path:
    """Write one scenario folder (parquet via av2's serializer + map archive) and return the folder."""
    folder = Path(split_dir) / scene.scene_id
    folder.mkdir(parents=True, exist_ok=True)
    _serialize(folder / f"scenario_{scene.scene_id}.parquet", to_argoverse_scenario(scene, split=split))
    text = json.dumps(map_archive(scene), sort_keys=True)
    (folder / f"log_map_archive_{scene.scene_id}.json").write_text(text, encoding="utf-8")
    return folder


def write_sample(
    out_dir: Path, num_scenarios: int, seed: int, *, split: str = "train", progress: bool = True
) -> list[Path]:
    """Simulate and write `num_scenarios` scenario folders directly under `out_dir` (a split folder, e.g.
    `.../argoverse2/train`); `split` decides the content (`test`: history only). Returns the folders in order."""
    return [
        write_scenario(simulate_scene(scenario_seed(seed, i)), Path(out_dir), split=split)
        for i in progress_bar(range(num_scenarios), desc=f"av2 {split}", unit="scenario", disable=not progress)
    ]


def write_sample_set(out: Path, num_scenarios: int, seed: int, split: str, progress: bool) -> str:
    """`sp-convert sample argoverse2`: the scenario folders go to `out/<split>/`; returns what was written."""
    paths = write_sample(out / split, num_scenarios, seed, split=split, progress=progress)
    return f"wrote {len(paths)} Argoverse 2 scenarios to {out / split}"
