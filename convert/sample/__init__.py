"""Generated samples: a small, dataset-agnostic traffic simulator whose scenes the native writers write.

Why it exists: the converters must be tested (and benchmarked) on many scenarios in each dataset's native layout,
and the real samples are few and cannot be redistributed. A simulated scene has the properties that matter
downstream: a lane graph around a signalised 4-way or T-junction (2 lanes per direction, turn connectors, lane-change
neighbours, bike/bus lanes, crosswalks, drivable-area outlines), vehicles that follow lanes with car-following
(IDM), traffic lights, turns chosen at random (multimodal futures) and lane changes, pedestrians on crosswalks and
sidewalks, cyclists, parked and static objects, tracks that enter and leave the sensor range mid-scene (AV2-style
fragments), one ego ("AV") and one focal agent that is valid on every step.

The data flow, one module each: `road_network` lays out the junction on a `ground`; `traffic` moves every agent
over the whole scene (lane followers from `movers`, integrated by `car_following` under the `signals`); and
`observation` cuts that motion into the tracks a tracker on the ego would record. `simulate.simulate_scene` runs
the chain and returns a `scene.Scene`; each format's `write.py` (argoverse2/, argoverse1/, waymo/) writes scenes in
that format's native layout, next to the reader it feeds.

All coordinates in a `Scene` are local (metres, relative to `Scene.origin`); writers add the origin so files carry
large world coordinates like the real data. Everything is drawn from one `numpy.random.Generator` seeded by `seed`,
so a seed fixes the scene. Horizons and dt come only from the arguments of `simulate_scene`. Speed: bench/README.md
("Generated samples").

Known simplifications: agents only follow agents of their own approach lane (plus left turns that give way to
oncoming traffic, and merges that wait for a gap), so vehicles from different approaches can rarely overlap
inside the junction or where two flows join one exit lane; pedestrians do not interact with vehicles.
"""

from __future__ import annotations

from smartpretrain.convert.sample.scene import (
    CITIES,
    STATIC_OBJECT_TYPES,
    Scene,
    SceneAgent,
    SceneArea,
    SceneCrosswalk,
    SceneLane,
)
from smartpretrain.convert.sample.simulate import scenario_seed, simulate_scene

__all__ = [
    "CITIES",
    "STATIC_OBJECT_TYPES",
    "Scene",
    "SceneAgent",
    "SceneArea",
    "SceneCrosswalk",
    "SceneLane",
    "scenario_seed",
    "simulate_scene",
]
