"""Lane followers (vehicles, buses, motorcyclists, cyclists): who drives where, and their positions along a route."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from smartpretrain.convert.sample.road_network import RoadNetwork
from smartpretrain.convert.sample.signals import GREEN
from smartpretrain.convert.sample.sizes import draw_size


@dataclass
class Mover:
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


def _smoothstep(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smoothstep on [0,1] and its derivative."""
    c = np.clip(x, 0.0, 1.0)
    inside = (x > 0.0) & (x < 1.0)
    return c * c * (3.0 - 2.0 * c), np.where(inside, 6.0 * c * (1.0 - c), 0.0)


def mover_states(
    m: Mover, net: RoadNetwork, s: np.ndarray, switch: float, rng: np.random.Generator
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


def spawn_movers(
    rng: np.random.Generator, net: RoadNetwork, lights: np.ndarray, num_steps: int, current_step: int, dt: float
) -> list[Mover]:
    """Ego, focal, queued and moving traffic on every lane, and arrivals at the far ends during the scene."""
    spawner = _Spawner(rng, net, lights, float(rng.uniform(0.3, 0.85)))
    spawner.ego_and_focal(current_step, dt)
    for (ai, kind), options in net.in_routes.items():
        if kind != "bike" and options:
            spawner.approach(ai, kind, options, num_steps, dt)
    for (_bi, kind), r in net.out_routes.items():
        if kind != "bike":
            spawner.leaving(r)
    spawner.cyclists()
    return spawner.movers


class _Spawner:
    """Places the movers of one scene; every draw from `rng` in a fixed order, so a seed fixes the scene."""

    def __init__(self, rng: np.random.Generator, net: RoadNetwork, lights: np.ndarray, density: float) -> None:
        self.rng, self.net, self.lights, self.density = rng, net, lights, density
        self.movers: list[Mover] = []
        self.taken: list[tuple[int, float, float]] = []  # (group, s, clearance) of placed agents

    def vehicle_type(self) -> str:
        x = self.rng.random()
        return "bus" if x < 0.04 else ("motorcyclist" if x < 0.07 else "vehicle")

    def new(self, route: int, group: int, s: float, v: float, spawn: int, otype: str, role: str = "") -> Mover:
        rng = self.rng
        if otype == "cyclist":
            v0 = float(rng.uniform(3.5, 6.5))
        elif otype == "bus":
            v0 = float(rng.uniform(7.0, 11.0))
        else:
            v0 = float(rng.uniform(8.5, 13.5))
        return Mover(route, group, s, min(v, v0), spawn, otype, draw_size(rng, otype), v0,
                     float(rng.uniform(1.0, 2.0)), float(rng.uniform(1.8, 3.0)), float(rng.uniform(0.9, 1.8)),
                     role=role)

    def free(self, group: int, s: float) -> bool:
        return all(g != group or abs(s - ts) > clear for g, ts, clear in self.taken)

    def ego_and_focal(self, current_step: int, dt: float) -> None:
        rng, net = self.rng, self.net
        vehicle_keys = [k for k, o in net.in_routes.items() if k[1] != "bike" and o]
        ego_key = vehicle_keys[int(rng.integers(len(vehicle_keys)))]
        multi = [k for k in vehicle_keys if k != ego_key and len(net.in_routes[k]) >= 2]
        pool = multi or [k for k in vehicle_keys if k != ego_key]
        green = [k for k in pool if self.lights[current_step, k[0]] == GREEN]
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
            m = self.new(r, route.group, max(s0, 1.0), v_init, 0, "vehicle" if role == "ego" else self.vehicle_type(),
                         role)
            m.v0 = min(m.v0, 12.5)
            self.movers.append(m)
        self.taken = [(m.group, m.s, 14.0) for m in self.movers]

    def approach(self, ai: int, kind: str, options: list[int], num_steps: int, dt: float) -> None:
        """A queue or platoon on one approach lane, then arrivals at its far end, some changing lanes."""
        rng, net = self.rng, self.net
        group = net.routes[options[0]].group
        s_stop = net.routes[options[0]].s_stop
        red = self.lights[0, ai] != GREEN
        other = "outer" if kind == "inner" else "inner"
        s = s_stop - float(rng.uniform(1.0, 15.0))
        platoon: list[float] = []
        while s > 5.0:  # placed from the stop line backwards
            if self.free(group, s):
                platoon.append(s)
            s -= 6.0 + float(rng.uniform(3.0, 45.0)) / self.density
        arrivals: list[int] = []
        rate = self.density * float(rng.uniform(0.06, 0.16))  # arrivals per second at the far end
        t = float(rng.exponential(1.0 / rate))
        while t < num_steps * dt:
            arrivals.append(int(t / dt) + 1)
            t += float(rng.exponential(1.0 / rate)) + 1.0
        offsets = net.arms[ai].offsets
        for s0, spawn in [(x, 0) for x in platoon] + [(0.0, k) for k in arrivals]:
            ramp = float(rng.uniform(20.0, 35.0))
            lc_to = s_stop - 5.0 - 0.5 * ramp
            change = other in offsets and s0 + 0.5 * ramp < lc_to and rng.random() < 0.18
            target = net.in_routes[(ai, other) if change else (ai, kind)]
            r = target[int(rng.integers(len(target)))]
            v = 0.0 if spawn == 0 and red and s_stop - s0 < 40.0 else float(rng.uniform(6.0, 12.0))
            m = self.new(r, group, s0, v, spawn, self.vehicle_type())
            if change:
                m.lane_change = offsets[other] - offsets[kind]
                m.lc_group, m.lc_ramp, m.lc_to = net.routes[r].group, ramp, lc_to
                m.lc_from = float(rng.uniform(s0 + 0.5 * ramp, lc_to))
            self.movers.append(m)
        self.taken += [(group, x, 8.0) for x in platoon]

    def leaving(self, r: int) -> None:
        """Traffic already on an exit lane."""
        rng, route = self.rng, self.net.routes[r]
        s = float(rng.uniform(0.0, 25.0))
        while s < route.path.length - 10.0:
            self.movers.append(self.new(r, route.group, s, float(rng.uniform(7.0, 12.0)), 0, self.vehicle_type()))
            s += 6.0 + float(rng.uniform(10.0, 60.0)) / self.density

    def cyclists(self) -> None:
        """On bike lanes where there are some, otherwise at the kerb of the outer lane, in the car queue."""
        rng, net = self.rng, self.net
        for _ in range(int(rng.integers(0, 4))):
            keys = [k for k, o in net.in_routes.items() if k[1] == "bike" and o]
            keys = keys or [k for k, o in net.in_routes.items() if k[1] == "outer" and o]
            key = keys[int(rng.integers(len(keys)))]
            options = net.in_routes[key]
            r = options[int(rng.integers(len(options)))]
            route = net.routes[r]
            s0 = float(rng.uniform(0.0, route.s_stop))
            if not self.free(route.group, s0):
                continue
            m = self.new(r, route.group, s0, float(rng.uniform(3.0, 6.0)), 0, "cyclist")
            if key[1] == "outer":
                m.lateral = -(0.5 * net.lane_width - 0.8)
            self.movers.append(m)
            self.taken.append((route.group, s0, 8.0))
