"""Window pairs for SmartPretrain's temporal sampling (paper §3.2.1): two non-overlapping windows of one scenario.

A backbone is built for downstream samples with `history` observed steps ending at a "current" step. Pre-training
feeds it windows cut from anywhere in a scenario instead, so each window is re-based into a `Scenario` that looks
exactly like a downstream sample's history: steps 0..H-1, `current_step = H-1`, nothing after it.

Decision — a window has history only: `num_native_steps = horizon = H`. A downstream sample also carries its future
(the prediction label), but a backbone's encoder reads only steps <= current_step; in pre-training the label of the
anchor window is the reconstruction target, built here from the other window and handed over separately. Padding a
window to the scenario's horizon would only add all-invalid steps that a careless reader could mistake for data.

Leak rule: a window keeps exactly the agents observed at least once inside it. An agent that appears only later
(or only earlier) would reveal, through its mere row, track id and category, that it exists outside the window.
Downstream samples are compared under the same rule (an agent is present iff observed in the history).

Pairing is by track id, never by row: the two windows keep different agent sets, and a backbone may drop more.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from smartpretrain.schema import Scenario
from smartpretrain.train.frames import to_agent_frame

# Per-agent, per-step arrays ([A, T, ...]); cut in time and filtered by row.
_AGENT_STEP_FIELDS = ("position", "heading", "velocity", "size", "valid", "heading_valid", "velocity_valid")
# Per-agent arrays ([A]); filtered by row.
_AGENT_FIELDS = ("agent_type", "category", "is_ego", "is_focal", "is_interest", "difficulty")
# `a.any(axis=1)` / `a.all(axis=1)` without the Python wrapper (a pair is a few microseconds of numpy calls).
_any = np.logical_or.reduce
_all = np.logical_and.reduce


def num_pairs(num_steps: int, history: int, *, ordered: bool = True) -> int:
    """How many (t, t') pairs `draw_window_starts` chooses from: K(K+1)/2 ordered ones with K = N - 2H + 1."""
    k = num_steps - 2 * history + 1
    if history < 1 or k < 1:
        return 0
    return k * (k + 1) // 2 * (1 if ordered else 2)


PAIR_SAMPLINGS = ("uniform", "anchor-first")


def draw_window_starts(
    num_steps: int, history: int, rng: np.random.Generator, *, ordered: bool = True, sampling: str = "uniform"
) -> tuple[int, int] | None:
    """Draw window starts (t, t'), windows [t, t+H) and [t', t'+H) inside [0, N) and disjoint.

    `sampling="anchor-first"` is the released code's scheme: t uniform over [0, K-1], then t' uniform over
    [t+H, N-H]. It favours long gaps and spreads t evenly (AV1, H = 20: P(t = 0) = 1/11 ≈ 0.091 against 1/6 for
    "uniform", P(gap = 20) ≈ 0.275 against 1/6). The default, "uniform":

    Distribution: uniform over all valid pairs. With K = N - 2H + 1, the ordered pairs are t ∈ [0, K-1],
    t' ∈ [t+H, N-H], K(K+1)/2 of them, each drawn with probability 2 / (K(K+1)). They biject with 2-subsets {x < y}
    of {0..K} by t = x, t' = y - 1 + H, so two distinct uniform integers give an exact draw in O(1).
    Consequence: the gap g = t' - t ∈ [H, N-H] is not uniform; P(g) ∝ N - H - g + 1 (short gaps are more frequent,
    as there are more positions for them), and t is likewise skewed towards 0.

    `ordered=True` (default) always returns t < t': window t' lies later, so reconstructing it from window t is
    predictive, as in the paper (its ablation: predictive targets beat historical ones). `ordered=False` swaps the
    pair with probability 1/2, i.e. uniform over all K(K+1) pairs of both orders.

    Returns None when the two windows do not fit (2H > N).
    """
    if history < 1:
        raise ValueError(f"history must be >= 1, got {history}")
    if sampling not in PAIR_SAMPLINGS:
        raise ValueError(f"sampling must be one of {PAIR_SAMPLINGS}, got {sampling!r}")
    k = num_steps - 2 * history + 1
    if k < 1:
        return None
    if sampling == "anchor-first":
        t = int(rng.integers(k))
        t_prime = t + history + int(rng.integers(num_steps - history - (t + history) + 1))
        if not ordered and rng.random() < 0.5:
            t, t_prime = t_prime, t
        return t, t_prime
    x = int(rng.integers(k + 1))
    y = int(rng.integers(k))
    if y >= x:
        y += 1  # (x, y) uniform over ordered pairs of distinct values in {0..k}
    if x > y:
        x, y = y, x
    t, t_prime = x, y - 1 + history
    if not ordered and rng.random() < 0.5:
        t, t_prime = t_prime, t
    return t, t_prime


def _window_rows(scenario: Scenario, start: int, history: int) -> np.ndarray:
    """Rows (source indices) of the agents observed at least once in [start, start+H)."""
    return _any(scenario.valid[:, start:start + history], 1).nonzero()[0]


def window(scenario: Scenario, start: int, history: int) -> Scenario:
    """Cut steps [start, start+H) of `scenario` into a new Scenario that looks like a downstream sample's history.

    Steps become 0..H-1, `current_step = H-1`, `num_native_steps = horizon = H`; only agents observed in the
    window are kept (module docstring), in source row order. Coordinates stay in the scenario's frame (same
    `origin`), so window positions equal the scenario's positions at start..start+H-1. The map is shared, not
    copied (read-only by convention: backbones must not mutate their input). `start_timestamp_ns` moves to the
    window's first step (when the source had one); `source_attributes` records `window_start`/`window_history`.
    """
    if history < 1 or start < 0 or start + history > scenario.num_native_steps:
        raise ValueError(f"window [{start}, {start + history}) is not inside the scenario's "
                         f"{scenario.num_native_steps} native steps")
    return _cut(scenario, start, history, _window_rows(scenario, start, history))


def _cut(scenario: Scenario, start: int, history: int, rows: np.ndarray) -> Scenario:
    """The window of `rows` (sorted, distinct rows of `valid`) over [start, start+H); agent arrays are fresh copies.

    Cost matters (two cuts per pair, once per scenario per epoch), so it avoids numpy calls: a shallow copy of the
    fields, not `dataclasses.replace` (re-running __init__ over ~50 fields was a quarter of a pair's cost), one
    mixed index per array instead of a slice then a gather, and, when the window keeps every agent (common with
    complete tracks), a plain slice copy, which gives the same C-contiguous array as the gather of rows 0..A-1.
    """
    stop = start + history
    timestamp = scenario.start_timestamp_ns
    if timestamp:
        timestamp += int(round(start * scenario.dt * 1e9))
    out = object.__new__(Scenario)
    fields = out.__dict__
    fields.update(scenario.__dict__)  # __post_init__ has nothing to do here (signal_state is given)
    # Sorted distinct rows of `valid`, as many as it has rows, are 0..A-1; an array of another length (an
    # invalid scenario) still goes through the gather, so it fails or not exactly as before.
    every = rows.size if rows.size == len(scenario.valid) else -1
    for name in _AGENT_STEP_FIELDS:
        value = fields[name]
        fields[name] = value[:, start:stop].copy() if len(value) == every else value[rows, start:stop]
    for name in _AGENT_FIELDS:
        value = fields[name]
        fields[name] = value.copy() if len(value) == every else value[rows]
    ids = scenario.track_id
    fields["track_id"] = list(ids) if len(ids) == every else [ids[i] for i in rows.tolist()]
    fields["signal_state"] = scenario.signal_state[start:stop]
    fields["num_native_steps"] = history
    fields["current_step"] = history - 1
    fields["horizon"] = history
    fields["start_timestamp_ns"] = timestamp
    fields["field_sources"] = dict(scenario.field_sources)
    fields["converter"] = dict(scenario.converter)
    fields["source_attributes"] = {**scenario.source_attributes, "window_start": str(start),
                                   "window_history": str(history)}
    return out


@dataclass(eq=False)
class WindowPair:
    """Two disjoint windows of one scenario and what the SSL losses need from them.

    `anchor` (window t) is the online branch's input and the reconstruction input; `target` (window t') gives the
    momentum branch's positive and the reconstruction target. `train_track_ids[i]` is a training agent (valid on
    all H steps of both windows); its rows are `anchor_index[i]` in `anchor` and `target_index[i]` in `target`.
    All other agents stay in their windows as context. `target_xy[i]` [H, 2] is agent i's xy over window t' in
    the scene frame; the reconstruction target is that trajectory in the agent's frame at the anchor's last step,
    and which frame that is belongs to the backbone (its `agent_index(anchor)` pose, the frame its predictions are
    in: pair_batch.py builds the target from it). `recon_target` gives it in the schema's own frame (origin
    = the position at the anchor's last step, x along the schema heading there), for backbone-free consumers.
    `gap = t' - t` steps (negative when unordered and t' < t) is a decoder input: without it the target is
    ambiguous whenever the gap varies.
    """

    anchor: Scenario
    target: Scenario
    start: int
    target_start: int
    history: int
    train_track_ids: list[str]
    anchor_index: np.ndarray  # int64 [N]
    target_index: np.ndarray  # int64 [N]
    target_xy: np.ndarray  # float32 [N, H, 2] window t' of each training agent, scene frame
    anchor_origin: np.ndarray  # float32 [N, 2] position at the anchor's last step, scene frame
    anchor_heading: np.ndarray  # float32 [N] schema heading at the anchor's last step

    @property
    def recon_target(self) -> np.ndarray:
        """float32 [N, H, 2]: window t' in each training agent's schema frame at the anchor's last step."""
        return to_agent_frame(self.target_xy, self.anchor_origin, self.anchor_heading)

    @property
    def gap(self) -> int:
        return self.target_start - self.start

    @property
    def num_train_agents(self) -> int:
        return len(self.train_track_ids)


def sample_pair(
    scenario: Scenario, history: int, rng: np.random.Generator, *, ordered: bool = True, sampling: str = "uniform"
) -> WindowPair | None:
    """Draw (t, t') with `draw_window_starts` over the scenario's native steps and build the `WindowPair`.

    Returns None — for the caller to skip and count — when the scenario cannot hold two windows of H steps
    (e.g. an AV2 test scenario, N = 50, with H = 50) or when no agent is valid on all steps of both windows (no
    positive pair, nothing to reconstruct). One draw only: redrawing until some agent fits would bias (t, t').
    """
    starts = draw_window_starts(scenario.num_native_steps, history, rng, ordered=ordered, sampling=sampling)
    if starts is None:
        return None
    return pair_at(scenario, starts[0], starts[1], history)


def pair_at(scenario: Scenario, start: int, target_start: int, history: int) -> WindowPair | None:
    """The `WindowPair` for given window starts (deterministic; `sample_pair` draws the starts)."""
    if abs(target_start - start) < history:
        raise ValueError(f"windows at {start} and {target_start} of {history} steps overlap")
    stop, target_stop = start + history, target_start + history
    valid = scenario.valid
    in_anchor = valid[:, start:stop]
    in_target = valid[:, target_start:target_stop]
    train_rows = _all(in_anchor & in_target, 1).nonzero()[0]
    if train_rows.size == 0:
        return None
    anchor_rows = _any(in_anchor, 1).nonzero()[0]
    target_rows = _any(in_target, 1).nonzero()[0]
    anchor = _cut(scenario, start, history, anchor_rows)
    target = _cut(scenario, target_start, history, target_rows)
    ids = scenario.track_id
    train_ids = [ids[i] for i in train_rows.tolist()]
    if len(set(ids)) == len(ids):
        # Pairing is by track id; with distinct ids, a training agent's row in a window is its rank among the
        # window's (sorted) rows. When a window keeps only training agents, its arrays are the ones to read.
        anchor_index = anchor_rows.searchsorted(train_rows).astype(np.int64, copy=False)
        target_index = target_rows.searchsorted(train_rows).astype(np.int64, copy=False)
        if anchor_rows.size == train_rows.size:
            origin, heading = anchor.position[:, -1], anchor.heading[:, -1]
        else:
            origin, heading = scenario.position[train_rows, stop - 1], scenario.heading[train_rows, stop - 1]
        if target_rows.size == train_rows.size:
            target_xy = target.position
        else:
            target_xy = scenario.position[train_rows, target_start:target_stop]
    else:  # repeated ids (an invalid scenario): keep the dict lookup, whose last row per id wins
        anchor_row = {tid: i for i, tid in enumerate(anchor.track_id)}
        target_row = {tid: i for i, tid in enumerate(target.track_id)}
        anchor_index = np.fromiter((anchor_row[tid] for tid in train_ids), dtype=np.int64, count=len(train_ids))
        target_index = np.fromiter((target_row[tid] for tid in train_ids), dtype=np.int64, count=len(train_ids))
        origin, heading = anchor.position[anchor_index, -1], anchor.heading[anchor_index, -1]
        target_xy = target.position[target_index]
    return WindowPair(
        anchor=anchor,
        target=target,
        start=start,
        target_start=target_start,
        history=history,
        train_track_ids=train_ids,
        anchor_index=anchor_index,
        target_index=target_index,
        target_xy=target_xy[..., :2],
        anchor_origin=origin[:, :2],
        anchor_heading=heading,
    )
