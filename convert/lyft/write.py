"""Write simulated scenes in the Lyft Level 5 prediction layout: `scenes/<split>.zarr`, `semantic_map/
semantic_map.pb` and `meta.json`, so the reader, demos, benches and tests run on any amount of data in the real
byte layout (the real sample is one scene with a 40-byte mock map).

- The zarr is written with zarr-python 2 as the release writes it: the four structured arrays with the real dtypes
  and chunk lengths (scenes and frames 10000 rows, agents 20000, faces 10000), blosc lz4 level 5 with byte
  shuffle, `.zattrs` format_version 2 and the 17 perception labels in the release's order.
- 248 frames per scene (25 s; the `test` split: the first 100, as the challenge's test zarr), 100 ms apart with
  sub-millisecond jitter as in the real timestamps; the ego (the simulator's AV) is the frame pose, its yaw as a
  rotation matrix; every other track becomes agent rows with per-scene integer track ids, one-hot label
  probabilities of its type (static objects as PERCEPTION_LABEL_UNKNOWN, which the threshold drops, as most real
  rows are; some tracks split between their label and UNKNOWN around the threshold), and velocities that are
  zero on a track's first row or two, as the real tracker's are before it has an estimate.
- Scenes lie 1 km apart in one world frame, so one city map holds them all without overlap; the world frame sits
  in Palo Alto (meta.json's world_to_ecef, made here from an east-north-up frame there). The map: write_map.py.
- Traffic lights: one per controlled approach lane, a fixed-time cycle by lane direction (the simulator does not
  expose its own light states, so the cycle is independent of the agents' motion).

The same seed always gives the same files. A second split written into the same folder adds its scenes to the
map (its scenes lie in another row of the world).
"""

from __future__ import annotations

import json
import math
import zlib
from pathlib import Path

import numpy as np
from smartpretrain.convert.lyft.geo import enu_axes, geodetic_to_ecef
from smartpretrain.convert.lyft.write_map import MapWriter
from smartpretrain.convert.sample import Scene, SceneAgent, scenario_seed, simulate_scene
from smartpretrain.schema.progress import progress_bar

NUM_FRAMES = 248
CURRENT_FRAME = 99
TEST_SPLITS = ("test",)
SCENE_SPACING_M = 1000.0
LABELS = ["PERCEPTION_LABEL_NOT_SET", "PERCEPTION_LABEL_UNKNOWN", "PERCEPTION_LABEL_DONTCARE",
          "PERCEPTION_LABEL_CAR", "PERCEPTION_LABEL_VAN", "PERCEPTION_LABEL_TRAM", "PERCEPTION_LABEL_BUS",
          "PERCEPTION_LABEL_TRUCK", "PERCEPTION_LABEL_EMERGENCY_VEHICLE", "PERCEPTION_LABEL_OTHER_VEHICLE",
          "PERCEPTION_LABEL_BICYCLE", "PERCEPTION_LABEL_MOTORCYCLE", "PERCEPTION_LABEL_CYCLIST",
          "PERCEPTION_LABEL_MOTORCYCLIST", "PERCEPTION_LABEL_PEDESTRIAN", "PERCEPTION_LABEL_ANIMAL",
          "AVRESEARCH_LABEL_DONTCARE"]
_TYPE_LABEL = {"vehicle": "PERCEPTION_LABEL_CAR", "bus": "PERCEPTION_LABEL_BUS",
               "pedestrian": "PERCEPTION_LABEL_PEDESTRIAN", "cyclist": "PERCEPTION_LABEL_CYCLIST",
               "motorcyclist": "PERCEPTION_LABEL_MOTORCYCLIST", "riderless_bicycle": "PERCEPTION_LABEL_BICYCLE"}
SCENE_DTYPE = np.dtype([("frame_index_interval", np.int64, (2,)), ("host", "<U16"), ("start_time", np.int64),
                        ("end_time", np.int64)])
FRAME_DTYPE = np.dtype([("timestamp", np.int64), ("agent_index_interval", np.int64, (2,)),
                        ("traffic_light_faces_index_interval", np.int64, (2,)), ("ego_translation", np.float64, (3,)),
                        ("ego_rotation", np.float64, (3, 3))])
AGENT_DTYPE = np.dtype([("centroid", np.float64, (2,)), ("extent", np.float32, (3,)), ("yaw", np.float32),
                        ("velocity", np.float32, (2,)), ("track_id", np.uint64),
                        ("label_probabilities", np.float32, (len(LABELS),))])
FACE_DTYPE = np.dtype([("face_id", "<U16"), ("traffic_light_id", "<U16"),
                       ("traffic_light_face_status", np.float32, (3,))])
CHUNKS = {"scenes": 10000, "frames": 10000, "agents": 20000, "traffic_light_faces": 10000}
_EPOCH_NS = 1_571_846_863_000_000_000  # real scene timestamps are ~1.5718e18 ns (Oct 2019)
_CYCLE_STEPS, _GREEN_STEPS, _YELLOW_STEPS = 300, 130, 30


def world_to_ecef_matrix(lat_deg: float = 37.4293, lng_deg: float = -122.1544, height_m: float = -30.0,
                         yaw_deg: float = 32.0) -> np.ndarray:
    """A world frame like the release's: metres, z up, its x axis `yaw_deg` from east, at a point in Palo Alto."""
    lat, lng = math.radians(lat_deg), math.radians(lng_deg)
    axes = enu_axes(lat, lng)
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    matrix = np.eye(4)
    matrix[:3, :3] = axes @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    matrix[:3, 3] = geodetic_to_ecef(lat, lng, height_m)
    return matrix


def _rotation(yaw: np.ndarray) -> np.ndarray:
    out = np.zeros((len(yaw), 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    out[:, 2, 2] = 1.0
    return out


def _label_row(agent: SceneAgent, rng: np.random.Generator) -> np.ndarray:
    probabilities = np.zeros(len(LABELS), dtype=np.float32)
    label = _TYPE_LABEL.get(agent.object_type, "PERCEPTION_LABEL_UNKNOWN")
    if label != "PERCEPTION_LABEL_UNKNOWN" and rng.random() < 0.1:  # unsure tracks, on both sides of 0.5
        share = float(rng.choice([0.35, 0.45, 0.55, 0.7]))
        probabilities[LABELS.index(label)] = share
        probabilities[LABELS.index("PERCEPTION_LABEL_UNKNOWN")] = 1.0 - share
    else:
        probabilities[LABELS.index(label)] = 1.0
    return probabilities


def _agent_rows(scene: Scene, num_frames: int, offset: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
    """Agent rows per frame (track ids 1.. in the scene's track order)."""
    per_frame: list[list[np.void]] = [[] for _ in range(num_frames)]
    others = [a for a in scene.agents if not a.is_ego]
    for track_id, agent in enumerate(others, start=1):
        steps = np.flatnonzero(agent.valid[:num_frames])
        if not len(steps):
            continue
        warmup = 1 + int(rng.random() < 0.5)
        labels = _label_row(agent, rng)
        for k, step in enumerate(steps.tolist()):
            row = np.zeros((), dtype=AGENT_DTYPE)
            row["centroid"] = agent.position[step, :2] + offset[:2]
            row["extent"] = agent.size
            row["yaw"] = agent.heading[step]
            row["velocity"] = (0.0, 0.0) if k < warmup else agent.velocity[step]
            row["track_id"] = track_id
            row["label_probabilities"] = labels
            per_frame[step].append(row)
    return [np.array(rows, dtype=AGENT_DTYPE).reshape(-1) for rows in per_frame]


def _light_rows(lights: dict[int, list[bytes]], phase_of: dict[int, int], num_frames: int, shift: int
                ) -> list[np.ndarray]:
    """Face rows per frame: every light's three faces, the one lit ACTIVE, the others INACTIVE."""
    rows = []
    for step in range(num_frames):
        frame = []
        for lane_id, (light, *faces) in lights.items():
            u = (step + shift + phase_of[lane_id] * _CYCLE_STEPS // 2) % _CYCLE_STEPS
            lit = 2 if u < _GREEN_STEPS else 1 if u < _GREEN_STEPS + _YELLOW_STEPS else 0  # green, yellow, red
            for color, face in enumerate(faces):
                status = (1.0, 0.0, 0.0) if color == lit else (0.0, 1.0, 0.0)
                frame.append((face.decode(), light.decode(), status))
        rows.append(np.array(frame, dtype=FACE_DTYPE).reshape(-1))
    return rows


def _direction_phase(centerline: np.ndarray) -> int:
    d = centerline[-1, :2] - centerline[0, :2]
    angle = math.atan2(d[1], d[0]) % math.pi
    return int(math.pi / 4 <= angle < 3 * math.pi / 4)


class ZarrBuilder:
    """Rows of every scene, concatenated with the intervals that index them."""

    def __init__(self) -> None:
        self.scenes: list[np.ndarray] = []
        self.frames: list[np.ndarray] = []
        self.agents: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.counts = {"frames": 0, "agents": 0, "faces": 0}

    def add(self, scene: Scene, index: int, num_frames: int, offset: np.ndarray, lights: dict[int, list[bytes]]
            ) -> None:
        rng = np.random.default_rng(int(scene.scene_id.replace("-", "")[:15], 16))
        ego = next(a for a in scene.agents if a.is_ego)
        agent_rows = _agent_rows(scene, num_frames, offset, rng)
        phases = {lane.lane_id: _direction_phase(lane.centerline) for lane in scene.lanes if lane.lane_id in lights}
        face_rows = _light_rows(lights, phases, num_frames, int(rng.integers(_CYCLE_STEPS)))
        frames = np.zeros(num_frames, dtype=FRAME_DTYPE)
        start_ns = _EPOCH_NS + index * 30_000_000_000
        jitter = rng.integers(-600_000, 600_000, num_frames)
        frames["timestamp"] = start_ns + np.arange(num_frames) * 100_000_000 + jitter
        agent_counts = np.array([len(r) for r in agent_rows])
        face_counts = np.array([len(r) for r in face_rows])
        for name, counts, key in (("agent_index_interval", agent_counts, "agents"),
                                  ("traffic_light_faces_index_interval", face_counts, "faces")):
            ends = self.counts[key] + np.cumsum(counts)
            frames[name] = np.stack([ends - counts, ends], axis=1)
            self.counts[key] = int(ends[-1]) if len(ends) else self.counts[key]
        frames["ego_translation"] = ego.position[:num_frames] + offset
        frames["ego_rotation"] = _rotation(ego.heading[:num_frames])
        scene_row = np.zeros(1, dtype=SCENE_DTYPE)
        scene_row["frame_index_interval"] = (self.counts["frames"], self.counts["frames"] + num_frames)
        scene_row["host"] = f"host-a{100 + index % 900:03d}"
        scene_row["start_time"], scene_row["end_time"] = frames["timestamp"][0], frames["timestamp"][-1]
        self.counts["frames"] += num_frames
        self.scenes.append(scene_row)
        self.frames.append(frames)
        self.agents.extend(agent_rows)
        self.faces.extend(face_rows)

    def write(self, path: Path) -> None:
        import numcodecs
        import zarr

        group = zarr.open_group(str(path), mode="w")
        group.attrs.update({"format_version": 2, "labels": LABELS})
        compressor = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.SHUFFLE)
        for name, parts, dtype in (("scenes", self.scenes, SCENE_DTYPE), ("frames", self.frames, FRAME_DTYPE),
                                   ("agents", self.agents, AGENT_DTYPE),
                                   ("traffic_light_faces", self.faces, FACE_DTYPE)):
            data = np.concatenate(parts) if parts else np.zeros(0, dtype=dtype)
            array = group.create_dataset(name, shape=data.shape, chunks=(CHUNKS[name],), dtype=dtype,
                                         compressor=compressor)
            if len(data):
                array[:] = data


def scene_offset(split: str, index: int) -> np.ndarray:
    """Where scene `index` of `split` lies in the world (1 km apart; one row of scenes per split)."""
    row = zlib.crc32(split.encode()) % 89
    return np.array([SCENE_SPACING_M * (index % 40) - 20_000.0, SCENE_SPACING_M * (row * 4 + index // 40) - 150_000.0,
                     0.0])


def write_sample(out: Path, num_scenarios: int, seed: int, *, split: str = "train", progress: bool = True
                 ) -> tuple[Path, Path, Path]:
    """Simulate and write `num_scenarios` scenes; returns (zarr, map, meta.json)."""
    out = Path(out)
    zarr_path = out / "scenes" / f"{split}.zarr"
    map_path = out / "semantic_map" / "semantic_map.pb"
    meta_path = out / "meta.json"
    world_to_ecef = world_to_ecef_matrix()
    map_path.parent.mkdir(parents=True, exist_ok=True)
    zarr_path.parent.mkdir(parents=True, exist_ok=True)
    writer = MapWriter(world_to_ecef, first_id=(zlib.crc32(split.encode()) % 4096) << 20)
    if map_path.is_file():  # another split written before: keep its elements
        writer.fragment.MergeFromString(map_path.read_bytes())
    builder = ZarrBuilder()
    num_frames = CURRENT_FRAME + 1 if split in TEST_SPLITS else NUM_FRAMES
    for i in progress_bar(range(num_scenarios), desc=f"lyft {split}", unit="scene", disable=not progress):
        scene = simulate_scene(scenario_seed(seed, i), num_steps=NUM_FRAMES, current_step=CURRENT_FRAME, dt=0.1)
        offset = scene_offset(split, i) + np.array([0.0, 0.0, float(scene.origin[2])])
        lights = writer.add_scene(scene, offset)
        builder.add(scene, i, num_frames, offset, lights)
    builder.write(zarr_path)
    map_path.write_bytes(writer.fragment.SerializeToString())
    meta_path.write_text(json.dumps({"world_to_ecef": world_to_ecef.tolist()}, indent=1))
    return zarr_path, map_path, meta_path


def write_sample_set(out: Path, num_scenarios: int, seed: int, split: str, progress: bool) -> str:
    """`sp-convert sample lyft`: the zarr, map and meta.json under `out`; returns what was written."""
    zarr_path, map_path, _ = write_sample(out, num_scenarios, seed, split=split, progress=progress)
    return f"wrote {num_scenarios} Lyft scenes to {zarr_path} and their map to {map_path}"


__all__ = ["AGENT_DTYPE", "FRAME_DTYPE", "LABELS", "write_sample", "write_sample_set", "world_to_ecef_matrix"]
