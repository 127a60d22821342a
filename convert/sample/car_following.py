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
    routes = [net.routes[m.route] for m in movers]

    def col(values: list[float], pad: float) -> np.ndarray:
        return np.array([*values, pad], dtype=np.float64)

    s = col([m.s for m in movers], 1.0e9)
    v = col([m.v for m in movers], 0.0)
    half_len = col([0.5 * m.size[0] for m in movers], 0.0)
    v0 = col([m.v0 for m in movers], 1.0)
    a_max = col([m.a_max for m in movers], 1.0)
    th = col([m.headway for m in movers], 1.0)
    sqrt_ab = 2.0 * np.sqrt(a_max * col([m.b for m in movers], 1.0))
    s_stop = col([r.s_stop for r in routes], -np.inf)
    s_exit = col([r.s_exit for r in routes], -np.inf)
    s_conflict = 0.5 * (s_stop + s_exit)  # oncoming traffic has passed a left turner's path about mid-junction
    vt2 = col([r.v_turn for r in routes], np.inf) ** 2
    s_cap = col([r.path.length - 0.5 if m.role else np.inf for m, r in zip(movers, routes, strict=True)], np.inf)
    s_end = col([r.path.length - 0.5 for r in routes], np.inf)
    spawn = np.array([m.spawn for m in movers] + [0])
    group = np.array([m.group for m in movers] + [-1])
    forced = np.array([m.role != "" for m in movers] + [False])
    arm = np.array([r.arm for r in routes] + [-1])
    n_arms = lights.shape[1]
    through = (arm >= 0) & np.array([r.turn != "LEFT" for r in routes] + [False])
    yield_arm = np.array([r.yield_arm if r.yield_arm >= 0 else n_arms for r in routes] + [n_arms])
    gives_way = yield_arm < n_arms
    lc_group = np.array([m.lc_group for m in movers] + [-1])
    lc_from = col([m.lc_from if m.lc_group >= 0 else np.inf for m in movers], np.inf)
    lc_to = np.array([m.lc_to for m in movers] + [np.inf])
    switch = np.full(n, np.inf)
    # Per-step signal facts for each agent: must it consider stopping, and with which braking budget (v^2/div).
    state = lights[:, np.maximum(arm, 0)]
    must_stop = (arm >= 0)[None, :] & (state != GREEN)
    brake_div = np.where(state == YELLOW, 6.0, 12.0)  # yellow: stop if 3 m/s^2 suffices; red: up to 6 m/s^2

    stop_front = s_stop - half_len  # s at which the front bumper reaches the stop line
    onc_lo = s_stop - 3.0  # oncoming traffic counts from 3 m + 2 s before its stop line ...
    s_end_free = np.where(forced, np.inf, s_end)  # ... agents leave at the end of their route, ego/focal never
    any_left = bool(gives_way.any())
    active = spawn == 0
    active[n] = False
    waiting = sorted((int(spawn[i]), i) for i in range(n) if spawn[i] > 0)  # pending arrivals, by time
    lc_left = int((lc_group >= 0).sum())
    out_s = np.empty((num_steps, n + 1))
    out_a = np.empty((num_steps, n + 1), dtype=bool)
    lead = np.full(n + 1, n)
    hl_pair = half_len[lead] + half_len
    act_through = active & through
    changed = True
    for t in range(num_steps):
        if waiting and waiting[0][0] <= t:  # enter at the far end only when the lane there is clear
            still: list[tuple[int, int]] = []
            for k, (due, i) in enumerate(waiting):
                if due > t:
                    still += waiting[k:]
                    break
                same = active & (group == group[i])
                if not same.any() or s[same].min() > 2.0 * half_len[i] + 8.0:
                    active[i], s[i], changed = True, 0.0, True
                else:
                    still.append((due, i))
            waiting = still
        out_s[t], out_a[t] = s, active
        if t == num_steps - 1:
            break
        if lc_left:
            for i in np.flatnonzero(s >= lc_from):  # lane changes: merge into an acceptable gap
                others = active & (group == lc_group[i])
                ahead, behind = s[others] - s[i], s[i] - s[others]
                room_ahead = ahead[ahead >= 0].min(initial=np.inf) - 2.0 * half_len[i]
                room_behind = behind[behind > 0].min(initial=np.inf) - 2.0 * half_len[i]
                if (room_ahead > 4.0 + 0.5 * v[i] and room_behind > 6.0 + v[i]) or s[i] >= lc_to[i]:
                    group[i], lc_from[i], switch[i], changed = lc_group[i], np.inf, s[i], True
                    lc_left -= 1
        if changed:
            idx = np.flatnonzero(active)
            order = idx[np.lexsort((s[idx], group[idx]))]
            lead.fill(n)
            same = group[order[:-1]] == group[order[1:]]
            lead[order[:-1][same]] = order[1:][same]
            hl_pair = half_len[lead] + half_len
            act_through = active & through
            changed = False
        gap = s[lead] - s - hl_pair
        v_lead = v[lead]
        d_stop = stop_front - s
        halt = must_stop[t]
        if any_left:  # unprotected left turns wait while oncoming traffic is close to or in the junction
            oncoming = act_through & (((s > onc_lo - 2.0 * v) & (v > 0.5)) | (s > s_stop)) & (s < s_conflict)
            busy = np.bincount(arm[oncoming], minlength=n_arms + 1) > 0
            busy[n_arms] = False
            halt = halt | (gives_way & busy[yield_arm])
        stop = halt & (d_stop > -0.5) & (d_stop < gap) & (d_stop * brake_div[t] > v * v)
        gap = np.where(stop, d_stop, gap)
        v_lead = np.where(stop, 0.0, v_lead)
        v_des = np.where(s < s_exit, np.minimum(v0, np.sqrt(vt2 + 3.0 * np.maximum(s_stop - s, 0.0))), v0)
        s_star = 2.0 + np.maximum(0.0, v * th + v * (v - v_lead) / sqrt_ab)
        acc = a_max * (1.0 - (v / v_des) ** 4 - (s_star / np.maximum(gap, 0.1)) ** 2)
        vn = np.maximum(v + np.clip(acc, -7.0, a_max) * dt, 0.0)
        s = np.where(active, np.minimum(s + 0.5 * (v + vn) * dt, s_cap), s)
        v = np.where(active, vn, v)
        gone = active & (s >= s_end_free)
        if gone.any():
            active &= ~gone
            changed = True
    out_s, out_a = out_s[:, :n], out_a[:, :n]
    return out_s, out_a, switch
