"""Every agent's motion over the whole scene: lane followers, pedestrians, parked vehicles and static objects."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from smartpretrain.convert.sample.car_following import run_idm
from smartpretrain.convert.sample.curves import MotionPath
from smartpretrain.convert.sample.movers import mover_states, spawn_movers
from smartpretrain.convert.sample.road_network import RoadNetwork
from smartpretrain.convert.sample.signals import light_states
from smartpretrain.convert.sample.sizes import draw_size


@dataclass
class RawMotion:
    """An agent's motion over all steps before it is cut into observed tracks."""

    object_type: str
    xy: np.ndarray
    heading: np.ndarray
    size: np.ndarray
    exists: np.ndarray
    role: str = ""
    static: bool = False


def walker_states(
    rng: np.random.Generator, pts: np.ndarray, num_steps: int, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """A pedestrian that may wait, then walks along `pts` at a slowly varying pace and stops at the end."""
    path = MotionPath.make(pts, 0.5)
    t = np.arange(num_steps) * dt
    wait = float(rng.uniform(0.0, num_steps * dt)) if rng.random() < 0.4 else 0.0
    pace = float(rng.uniform(1.0, 1.7)) * (1.0 + 0.1 * np.sin(2 * math.pi * t / rng.uniform(3, 8) + rng.uniform(0, 6)))
    speed = np.where(t >= wait, pace, 0.0)
    s0 = float(rng.uniform(0.0, 0.5 * path.length)) if wait == 0.0 else 0.0
    s = np.minimum(s0 + np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dt)]), path.length)
    xy, ang = path.at(s)
    return xy, ang


def simulate_traffic(
    rng: np.random.Generator, net: RoadNetwork, num_steps: int, current_step: int, dt: float
) -> list[RawMotion]:
    """Simulate every agent over all steps (observation.py then cuts the motion into tracks)."""
    arms = net.arms
    lights = light_states(rng, np.arange(num_steps) * dt, arms)
    movers = spawn_movers(rng, net, lights, num_steps, current_step, dt)
    s_hist, active, switch = run_idm(movers, net, lights, num_steps, dt)
    raws: list[RawMotion] = []
    for i, m in enumerate(movers):
        if not active[:, i].any():
            continue
        xy, heading = mover_states(m, net, s_hist[:, i], float(switch[i]), rng)
        raws.append(RawMotion(m.object_type, xy, heading, m.size, active[:, i].copy(), m.role))

    # Pedestrians: across the crosswalks (then along the sidewalk), and along sidewalks.
    for _ in range(int(rng.poisson(1.2 * len(net.crosswalks)))):
        arm = arms[int(rng.integers(len(arms)))]
        r = float(rng.uniform(net.r_cross[0] + 0.4, net.r_cross[1] - 0.4))
        side = 1.0 if rng.random() < 0.5 else -1.0
        a = r * arm.u - side * (arm.hw + 1.5) * arm.n
        b = r * arm.u + side * (arm.hw + 1.5) * arm.n
        c = b + float(rng.uniform(15.0, 40.0)) * arm.u
        xy, heading = walker_states(rng, np.stack([a, b, c]), num_steps, dt)
        raws.append(RawMotion("pedestrian", xy, heading, draw_size(rng, "pedestrian"), np.ones(num_steps, bool)))
    for _ in range(int(rng.poisson(2.5))):
        arm = arms[int(rng.integers(len(arms)))]
        lat = (arm.hw + float(rng.uniform(1.0, 3.0))) * (1.0 if rng.random() < 0.5 else -1.0)
        r0 = float(rng.uniform(net.r_stop, 0.8 * arm.length))
        r1 = r0 + float(rng.uniform(20.0, 60.0)) * (1.0 if rng.random() < 0.5 else -1.0)
        pts = np.stack([r0 * arm.u + lat * arm.n, max(r1, net.r_cross[1]) * arm.u + lat * arm.n])
        xy, heading = walker_states(rng, pts, num_steps, dt)
        raws.append(RawMotion("pedestrian", xy, heading, draw_size(rng, "pedestrian"), np.ones(num_steps, bool)))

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
                    RawMotion(
                        "vehicle",
                        xy,
                        np.full(num_steps, ang),
                        draw_size(rng, "vehicle"),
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
            RawMotion(
                otype,
                xy,
                np.full(num_steps, float(rng.uniform(-math.pi, math.pi))),
                draw_size(rng, otype),
                np.ones(num_steps, bool),
                static=True,
            )
        )
    return raws
