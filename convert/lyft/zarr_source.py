"""Lyft scene zarrs: finding the scenes, what each reads, and reading one scene's rows (zarr-python 2).

Layout (the release's `scenes/*.zarr`, zarr format 2, blosc-lz4 chunks; `.zattrs` lists the perception labels):
`scenes` (frame_index_interval, host, start_time, end_time), `frames` (timestamp, agent_index_interval,
traffic_light_faces_index_interval, ego_translation, ego_rotation), `agents` (centroid, extent, yaw, velocity,
track_id, label_probabilities) and `traffic_light_faces` (face_id, traffic_light_id, traffic_light_face_status):
structured arrays whose rows are indexed by the intervals of the level above. Their fields have sub-array shapes
(`centroid` f8[2]), which zarr-python 3 cannot read yet: this needs zarr-python 2.

An item is one scene, `<zarr folder>#<scene index:06d>` (zero-padded so the writer's sort keeps the file's order).
A scene reads its rows of the four arrays: `inputs` names the chunk files those rows lie in (and the metadata), so
a shard is stale when any of them changes. zarr fills a missing chunk with the fill value without a word, so the
reader checks that every chunk it needs exists before reading it.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from smartpretrain.convert.errors import SkipScenario
from smartpretrain.convert.inputs import InputRef

ARRAYS = ("scenes", "frames", "agents", "traffic_light_faces")
METADATA = (".zgroup", ".zattrs", *(f"{name}/.zarray" for name in ARRAYS))
ZARR_SUFFIX = ".zarr"


def is_scene_zarr(path: Path) -> bool:
    return path.is_dir() and (path / ".zgroup").is_file() and (path / "scenes" / ".zarray").is_file()


def scene_item(zarr_path: Path | str, index: int) -> str:
    return f"{zarr_path}#{index:06d}"


def parse_item(item: str) -> tuple[Path, int]:
    path, sep, index = str(item).rpartition("#")
    if not sep or not index.isdigit():
        raise SkipScenario("not a Lyft scene item", f"expected <zarr>#<scene index>, got {item!r}")
    return Path(path), int(index)


@functools.lru_cache(maxsize=16)
def open_zarr(path: str):
    """The zarr group (read-only), opened once per process and folder."""
    import zarr

    return zarr.open_group(path, mode="r")


def _scene_count(zarr_path: Path) -> int:
    try:
        meta = json.loads((zarr_path / "scenes" / ".zarray").read_text())
        return int(meta["shape"][0])
    except (OSError, ValueError, KeyError, IndexError, TypeError) as exc:
        raise ValueError(f"{zarr_path}: unreadable scenes/.zarray ({exc})") from exc


def _zarrs_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.name.endswith(ZARR_SUFFIX) and is_scene_zarr(p))


def discover(src: Path | str, split: str | None = None) -> dict[str, list[str]]:
    """Split name -> scene items. SRC is a scene zarr (its split: its name without .zarr, unless --split), a
    folder of them (the release's scenes/: one split per zarr), or a dataset root holding scenes/."""
    src = Path(src)
    if not src.exists():
        raise FileNotFoundError(f"{src} does not exist")
    if is_scene_zarr(src):
        return {split or src.name.removesuffix(ZARR_SUFFIX): _items(src)}
    if not src.is_dir():
        raise FileNotFoundError(f"{src} is not a Lyft scene zarr (a folder with .zgroup and scenes/)")
    zarrs = _zarrs_in(src) or (_zarrs_in(src / "scenes") if (src / "scenes").is_dir() else [])
    if not zarrs:
        raise FileNotFoundError(f"no Lyft scene zarr (<split>.zarr with scenes/, frames/, agents/) in {src} or "
                                f"{src / 'scenes'}")
    if split is not None:
        raise ValueError(f"--split {split!r} applies to one zarr, but {src} holds "
                         f"{', '.join(z.name for z in zarrs)}")
    return {z.name.removesuffix(ZARR_SUFFIX): _items(z) for z in zarrs}


def _items(zarr_path: Path) -> list[str]:
    return [scene_item(zarr_path, i) for i in range(_scene_count(zarr_path))]


def _chunk_rows(zarr_path: Path, name: str) -> int:
    return int(json.loads((zarr_path / name / ".zarray").read_text())["chunks"][0])


def _chunk_names(zarr_path: Path, name: str, start: int, stop: int) -> list[str]:
    """The chunk files (relative to the zarr) holding rows [start, stop) of array `name`."""
    if stop <= start:
        return []
    rows = _chunk_rows(zarr_path, name)
    return [f"{name}/{c}" for c in range(start // rows, (stop - 1) // rows + 1)]


@dataclass(frozen=True)
class SceneRows:
    """One scene's rows of the four arrays (numpy structured arrays) and the zarr's perception labels."""

    scene: np.void
    frames: np.ndarray
    agents: np.ndarray
    faces: np.ndarray
    agent_start: int  # index of the first agent row in the zarr (the frames' intervals count from the array start)
    face_start: int
    labels: list[str]


def _intervals(frames: np.ndarray) -> dict[str, tuple[int, int]]:
    agents, faces = frames["agent_index_interval"], frames["traffic_light_faces_index_interval"]
    return {"agents": (int(agents[0, 0]), int(agents[-1, 1])),
            "traffic_light_faces": (int(faces[0, 0]), int(faces[-1, 1]))}


def _read(zarr_path: Path, group, name: str, start: int, stop: int) -> np.ndarray:
    """Rows [start, stop) of an array, every chunk checked to exist, a damaged one named."""
    for chunk in _chunk_names(zarr_path, name, start, stop):
        if not (zarr_path / chunk).is_file():
            raise SkipScenario("missing zarr chunk", f"{zarr_path / chunk} (rows {start}..{stop} of {name})")
    try:
        return group[name][start:stop]
    except Exception as exc:  # numcodecs raises RuntimeError / ValueError for a truncated or damaged chunk
        raise SkipScenario("corrupt zarr chunk", f"{zarr_path}/{name} rows {start}..{stop} (chunks "
                           f"{', '.join(_chunk_names(zarr_path, name, start, stop))}): {type(exc).__name__}: "
                           f"{exc}") from exc


def read_scene(zarr_path: Path, index: int) -> SceneRows:
    """Every row of scene `index`, after checking the intervals that tie the arrays together."""
    try:
        group = open_zarr(str(zarr_path))
        labels = list(group.attrs.get("labels", []))
    except Exception as exc:  # zarr raises its own errors for a missing or malformed group
        raise SkipScenario("unreadable zarr", f"{zarr_path}: {type(exc).__name__}: {exc}") from exc
    num_scenes = _scene_count(zarr_path)
    if not 0 <= index < num_scenes:
        raise SkipScenario("scene index out of range", f"{zarr_path}: scene {index} of {num_scenes}")
    scene = _read(zarr_path, group, "scenes", index, index + 1)[0]
    f0, f1 = (int(v) for v in scene["frame_index_interval"])
    num_frames = int(group["frames"].shape[0])
    if not 0 <= f0 < f1 <= num_frames:
        raise SkipScenario("bad frame interval", f"{zarr_path} scene {index}: frames {f0}..{f1} of {num_frames}")
    frames = _read(zarr_path, group, "frames", f0, f1)
    rows = {}
    for name, (start, stop) in _intervals(frames).items():
        total = int(group[name].shape[0])
        bounds = frames["agent_index_interval" if name == "agents" else "traffic_light_faces_index_interval"]
        if not (0 <= start <= stop <= total) or (bounds[:, 1] < bounds[:, 0]).any() or \
                (bounds[1:, 0] != bounds[:-1, 1]).any():
            raise SkipScenario("bad index intervals", f"{zarr_path} scene {index}: the frames' {name} intervals "
                               f"are not contiguous within 0..{total}")
        rows[name] = (start, _read(zarr_path, group, name, start, stop))
    return SceneRows(scene, frames, rows["agents"][1], rows["traffic_light_faces"][1], rows["agents"][0],
                     rows["traffic_light_faces"][0], labels)


def item_inputs(item: str) -> list[InputRef]:
    """The files one scene reads: the zarr's metadata and the chunks of its rows (every chunk of the four arrays
    where the scene's intervals cannot be read: such a scene is skipped, and any change must still be seen)."""
    zarr_path, index = parse_item(item)
    names = [name for name in METADATA if (zarr_path / name).is_file()]
    try:
        group = open_zarr(str(zarr_path))
        scene = group["scenes"][index]
        f0, f1 = (int(v) for v in scene["frame_index_interval"])
        frames = group["frames"][f0:f1]
        names += _chunk_names(zarr_path, "scenes", index, index + 1) + _chunk_names(zarr_path, "frames", f0, f1)
        for name, (start, stop) in _intervals(frames).items():
            names += _chunk_names(zarr_path, name, start, stop)
    except Exception:  # a damaged zarr: depend on all of it
        names += sorted(f"{name}/{p.name}" for name in ARRAYS if (zarr_path / name).is_dir()
                        for p in (zarr_path / name).iterdir() if not p.name.startswith("."))
    return [InputRef(f"{zarr_path.name}/{name}", str(zarr_path / name)) for name in names]
