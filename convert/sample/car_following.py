"""Car following: the Intelligent Driver Model over all lane followers at once, with signals and give-way rules."""

from __future__ import annotations

import numpy as np
from smartpretrain.convert.sample.movers import Mover
from smartpretrain.convert.sample.road_network import RoadNetwork
from smartpretrain.convert.sample.signals import GREEN, YELLOW


def run_idm(
    movers: list[Mover], net: RoadNetwork, lights: np.ndarray, num_steps: int, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrate all lane followers with the Intelligent Driver Model (signals, turn speeds, left turns that
    give way to oncoming traffic, lane changes with gap acceptance).

    Returns s [T,N], active [T,N] and the arc length where each lane changer merged (inf: not in the scene).
    Followers never overtake inside a group, so each agent's leader only changes when someone enters, leaves or
    merges; it is recomputed then, not every step (this loop is the simulator's hot spot). Arrays carry one extra
    "nobody" slot at index N (far ahead) that agents without a leader point to.
    """
    n = len(movers)
    followers = _Followers(movers, net, lights)
    out_s = np.empty((num_steps, n + 1))
    out_a = np.empty((num_steps, n + 1), dtype=bool)
    for t in range(num_steps):
        followers.arrive(t)
        out_s[t], out_a[t] = followers.s, followers.active
        if t == num_steps - 1:
            break
        followers.change_lanes()
        followers.step(t, dt)
    return out_s[:, :n], out_a[:, :n], followers.switch


def _col(values: list[float], pad: float) -> np.ndarray:
    return np.array([*values, pad], dtype=np.float64)


class _Followers:
    """The state of every lane follower (one column each, plus the "nobody" slot) and one IDM step of them."""

    def __init__(self, movers: list[Mover], net: RoadNetwork, lights: np.ndarray) -> None:
        n = self.n = len(movers)
        routes = [net.routes[m.route] for m in movers]
        self.s = _col([m.s for m in movers], 1.0e9)
        self.v = _col([m.v for m in movers], 0.0)
        self.half_len = _col([0.5 * m.size[0] for m in movers], 0.0)
        self.v0 = _col([m.v0 for m in movers], 1.0)
        self.a_max = _col([m.a_max for m in movers], 1.0)
        self.th = _col([m.headway for m in movers], 1.0)
        self.sqrt_ab = 2.0 * np.sqrt(self.a_max * _col([m.b for m in movers], 1.0))
        self.s_stop = _col([r.s_stop for r in routes], -np.inf)
        self.s_exit = _col([r.s_exit for r in routes], -np.inf)
        self.s_conflict = 0.5 * (self.s_stop + self.s_exit)  # oncoming traffic has passed a left turner's path
        self.vt2 = _col([r.v_turn for r in routes], np.inf) ** 2
        self.s_cap = _col([r.path.length - 0.5 if m.role else np.inf for m, r in zip(movers, routes, strict=True)],
                          np.inf)
        s_end = _col([r.path.length - 0.5 for r in routes], np.inf)
        spawn = np.array([m.spawn for m in movers] + [0])
        self.group = np.array([m.group for m in movers] + [-1])
        forced = np.array([m.role != "" for m in movers] + [False])
        self.arm = np.array([r.arm for r in routes] + [-1])
        self.n_arms = n_arms = lights.shape[1]
        self.through = (self.arm >= 0) & np.array([r.turn != "LEFT" for r in routes] + [False])
        self.yield_arm = np.array([r.yield_arm if r.yield_arm >= 0 else n_arms for r in routes] + [n_arms])
        self.gives_way = self.yield_arm < n_arms
        self.lc_group = np.array([m.lc_group for m in movers] + [-1])
        self.lc_from = _col([m.lc_from if m.lc_group >= 0 else np.inf for m in movers], np.inf)
        self.lc_to = np.array([m.lc_to for m in movers] + [np.inf])
        self.switch = np.full(n, np.inf)
        # Per-step signal facts for each agent: must it consider stopping, with which braking budget (v^2/div).
        state = lights[:, np.maximum(self.arm, 0)]
        self.must_stop = (self.arm >= 0)[None, :] & (state != GREEN)
        self.brake_div = np.where(state == YELLOW, 6.0, 12.0)  # yellow: stop if 3 m/s^2 suffices; red: 6 m/s^2
        self.stop_front = self.s_stop - self.half_len  # s at which the front bumper reaches the stop line
        self.onc_lo = self.s_stop - 3.0  # oncoming traffic counts from 3 m + 2 s before its stop line ...
        self.s_end_free = np.where(forced, np.inf, s_end)  # ... agents leave at their route's end, ego/focal never
        self.any_left = bool(self.gives_way.any())
        self.active = spawn == 0
        self.active[n] = False
        self.waiting = sorted((int(spawn[i]), i) for i in range(n) if spawn[i] > 0)  # pending arrivals, by time
        self.lc_left = int((self.lc_group >= 0).sum())
        self.lead = np.full(n + 1, n)
        self.hl_pair = self.half_len[self.lead] + self.half_len
        self.act_through = self.active & self.through
        self.changed = True

    def arrive(self, t: int) -> None:
        """Agents due by step t enter at the far end, but only when the lane there is clear."""
        if not (self.waiting and self.waiting[0][0] <= t):
            return
        still: list[tuple[int, int]] = []
        for k, (due, i) in enumerate(self.waiting):
            if due > t:
                still += self.waiting[k:]
                break
            same = self.active & (self.group == self.group[i])
            if not same.any() or self.s[same].min() > 2.0 * self.half_len[i] + 8.0:
                self.active[i], self.s[i], self.changed = True, 0.0, True
            else:
                still.append((due, i))
        self.waiting = still

    def change_lanes(self) -> None:
        """Lane changers past their start merge into an acceptable gap (or where they must)."""
        if not self.lc_left:
            return
        s, v, half_len = self.s, self.v, self.half_len
        for i in np.flatnonzero(s >= self.lc_from):
            others = self.active & (self.group == self.lc_group[i])
            ahead, behind = s[others] - s[i], s[i] - s[others]
            room_ahead = ahead[ahead >= 0].min(initial=np.inf) - 2.0 * half_len[i]
            room_behind = behind[behind > 0].min(initial=np.inf) - 2.0 * half_len[i]
            if (room_ahead > 4.0 + 0.5 * v[i] and room_behind > 6.0 + v[i]) or s[i] >= self.lc_to[i]:
                self.group[i], self.lc_from[i], self.switch[i], self.changed = self.lc_group[i], np.inf, s[i], True
                self.lc_left -= 1

    def _find_leaders(self) -> None:
        idx = np.flatnonzero(self.active)
        order = idx[np.lexsort((self.s[idx], self.group[idx]))]
        self.lead.fill(self.n)
        same = self.group[order[:-1]] == self.group[order[1:]]
        self.lead[order[:-1][same]] = order[1:][same]
        self.hl_pair = self.half_len[self.lead] + self.half_len
        self.act_through = self.active & self.through
        self.changed = False

    def _halt(self, t: int) -> np.ndarray:
        """Who must consider stopping at step t: a light that is not green, or (unprotected left turns) oncoming
        traffic close to or in the junction."""
        halt = self.must_stop[t]
        if self.any_left:
            s, v = self.s, self.v
            oncoming = self.act_through & (((s > self.onc_lo - 2.0 * v) & (v > 0.5)) | (s > self.s_stop)) \
                & (s < self.s_conflict)
            busy = np.bincount(self.arm[oncoming], minlength=self.n_arms + 1) > 0
            busy[self.n_arms] = False
            halt = halt | (self.gives_way & busy[self.yield_arm])
        return halt

    def step(self, t: int, dt: float) -> None:
        if self.changed:
            self._find_leaders()
        s, v = self.s, self.v
        gap = s[self.lead] - s - self.hl_pair
        v_lead = v[self.lead]
        d_stop = self.stop_front - s
        stop = self._halt(t) & (d_stop > -0.5) & (d_stop < gap) & (d_stop * self.brake_div[t] > v * v)
        gap = np.where(stop, d_stop, gap)
        v_lead = np.where(stop, 0.0, v_lead)
        v_des = np.where(s < self.s_exit, np.minimum(self.v0, np.sqrt(self.vt2 + 3.0 * np.maximum(self.s_stop - s,
                                                                                                0.0))), self.v0)
        s_star = 2.0 + np.maximum(0.0, v * self.th + v * (v - v_lead) / self.sqrt_ab)
        acc = self.a_max * (1.0 - (v / v_des) ** 4 - (s_star / np.maximum(gap, 0.1)) ** 2)
        vn = np.maximum(v + np.clip(acc, -7.0, self.a_max) * dt, 0.0)
        self.s = np.where(self.active, np.minimum(s + 0.5 * (v + vn) * dt, self.s_cap), s)
        self.v = np.where(self.active, vn, v)
        gone = self.active & (self.s >= self.s_end_free)
        if gone.any():
            self.active &= ~gone
            self.changed = True
