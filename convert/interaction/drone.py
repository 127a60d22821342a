"""A simulated INTERACTION recording: the project's traffic simulator (convert/sample/) seen from a drone.

INTERACTION is filmed from above, so unlike the simulator's own observation (a tracker on an ego car, with a
sensor range and occlusion gaps) every road user is tracked for as long as it is in the scene, and there is no
ego. Static clutter (cones, bins) is not tracked; parked cars are. The junction, its lanes and the traffic are the
simulator's (`road_network`, `traffic`), so a seed fixes the recording.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from smartpretrain.convert.sample.ground import Ground
from smartpretrain.convert.sample.road_network import RoadNetwork, build_network
from smartpretrain.convert.sample.traffic import simulate_traffic

# Simulator object types -> INTERACTION's agent_type, and whether the track goes to the pedestrian file.
AGENT_TYPES = {"vehicle": ("car", False), "motorcyclist": ("car", False), "bus": ("truck", False),
               "cyclist": ("pedestrian/bicycle", True), "pedestrian": ("pedestrian/bicycle", True)}


@dataclass(frozen=True)
class DroneTrack:
    agent_type: str
    pedestrian_file: bool
    first: int  # first step
    xy: np.ndarray  # [n, 2] local metres, steps first .. first + n - 1
    velocity: np.ndarray  # [n, 2] m/s
    heading: np.ndarray  # [n] radians
    size: np.ndarray  # [3] length, width, height


@dataclass(frozen=True)
class Recording:
    net: RoadNetwork
    tracks: list[DroneTrack]  # in order of first appearance
    num_steps: int
    dt: float


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def simulate_recording(seed: int, num_steps: int, dt: float = 0.1) -> Recording:
    """One junction and `num_steps` steps of its traffic, every road user tracked while it exists."""
    if num_steps < 2:
        raise ValueError(f"a recording needs at least 2 steps, got {num_steps}")
    rng = np.random.default_rng(seed)
    ground = Ground(0.0, 0.0, 0.0, 0.01, 0.01, 0.0)  # INTERACTION's maps and tracks are flat (no elevation)
    net = build_network(rng, ground)
    raws = simulate_traffic(rng, net, num_steps, min(num_steps - 1, num_steps // 2), dt)
    tracks: list[DroneTrack] = []
    for raw in raws:
        kind = AGENT_TYPES.get(raw.object_type)
        if kind is None or (raw.static and kind[1]):
            continue
        velocity = np.zeros_like(raw.xy) if raw.static else np.gradient(raw.xy, dt, axis=0)
        for a, b in _runs(raw.exists):
            if b - a < 2:
                continue
            heading = np.angle(np.exp(1j * raw.heading[a:b]))
            tracks.append(DroneTrack(kind[0], kind[1], a, raw.xy[a:b].copy(), velocity[a:b].copy(), heading,
                                     raw.size.astype(np.float64)))
    tracks.sort(key=lambda track: track.first)
    return Recording(net, tracks, num_steps, dt)
