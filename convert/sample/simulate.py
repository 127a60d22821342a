"""The simulator's entry point: one seed -> one `Scene`; and the seed of each scenario of a sample."""

from __future__ import annotations

import uuid

import numpy as np
from smartpretrain.convert.sample.ground import Ground
from smartpretrain.convert.sample.observation import observe
from smartpretrain.convert.sample.road_network import build_network
from smartpretrain.convert.sample.scene import CITIES, Scene
from smartpretrain.convert.sample.traffic import simulate_traffic


def scenario_seed(seed: int, index: int) -> int:
    """The simulator seed of scenario `index` in a sample drawn with `seed` (independent streams per index)."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1, dtype=np.uint64)[0])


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
    ground = Ground(
        float(rng.uniform(-0.03, 0.03)),
        float(rng.uniform(-0.03, 0.03)),
        float(rng.uniform(0.0, 0.6)),
        float(rng.uniform(0.005, 0.02)),
        float(rng.uniform(0.005, 0.02)),
        float(rng.uniform(0.0, 6.3)),
    )
    net = build_network(rng, ground)
    motion = simulate_traffic(rng, net, num_steps, current_step, dt)
    agents = observe(rng, motion, ground, num_steps, current_step, dt)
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
