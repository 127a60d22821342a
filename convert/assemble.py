"""Assembling a schema Scenario from what a reader measured, the same way for every dataset.

A reader turns its source into the kept tracks over the native steps (`NativeTracks`, [A, N] / [A, N, k]) and the
map arrays; `assemble_scenario` pads the agent arrays to the horizon with the schema's rules (float32, exactly zero
wherever a value is not valid or not usable, `heading_valid` / `velocity_valid` wherever the reader does not say
otherwise) and fills the metadata every reader sets alike (schema version, horizon, map spacing, track policy,
converter), so the readers differ only in how they read their source.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.schema import ARRAY_FIELDS, SCHEMA_VERSION, Scenario


def wrap_angle(radians: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi), the schema's heading range, computed in float64 whatever the input's dtype."""
    radians = np.asarray(radians, dtype=np.float64)
    return np.mod(radians + np.pi, 2 * np.pi) - np.pi


@dataclass(frozen=True)
class NativeTracks:
    """The kept tracks over the scenario's N native steps, as the reader measured them (values at steps that are
    not valid are ignored). Per-agent fields left None are the schema's "none": not focal, not of interest,
    difficulty 0; a None size is ABSENT (zero); None heading_valid / velocity_valid mean usable wherever valid."""

    track_id: list[str]
    agent_type: np.ndarray  # [A]
    category: np.ndarray  # [A]
    is_ego: np.ndarray  # [A] bool
    valid: np.ndarray  # [A, N] bool
    position: np.ndarray  # [A, N, 3], or [A, N, 2] where the source has no z; relative to the origin
    heading: np.ndarray  # [A, N] radians
    velocity: np.ndarray  # [A, N, 2] m/s
    size: np.ndarray | None = None  # [A, N, 3] length, width, height
    heading_valid: np.ndarray | None = None  # [A, N] bool, a subset of valid
    velocity_valid: np.ndarray | None = None  # [A, N] bool, a subset of valid
    is_focal: np.ndarray | None = None  # [A] bool
    is_interest: np.ndarray | None = None  # [A] bool
    difficulty: np.ndarray | None = None  # [A]

    @property
    def num_native_steps(self) -> int:
        return int(self.valid.shape[1])


def _pad(name: str, values: np.ndarray | None, usable: np.ndarray, horizon: int) -> np.ndarray:
    """[A, N] or [A, N, k] values -> the schema's [A, horizon(, K)] array `name`: zero where not `usable`, on padded
    steps and in columns past k (position z where the source has none)."""
    dtype, shape = ARRAY_FIELDS[name]
    num_agents, num_native = usable.shape
    out = np.zeros((num_agents, horizon, *shape[2:]), dtype=dtype)
    if values is None:
        return out
    if values.ndim == 2:
        out[:, :num_native] = np.where(usable, values, 0.0)
    else:
        out[:, :num_native, :values.shape[2]] = np.where(usable[..., None], values, 0.0)
    return out


def padded_agent_arrays(tracks: NativeTracks, horizon: int) -> dict[str, np.ndarray]:
    """The schema's per-step agent arrays, [A, horizon] / [A, horizon, k] in their schema dtypes: the native steps
    first, zero on padded steps, wherever a track is not valid and wherever heading / velocity is not usable."""
    valid = tracks.valid
    usable = {"heading": valid if tracks.heading_valid is None else tracks.heading_valid,
              "velocity": valid if tracks.velocity_valid is None else tracks.velocity_valid}
    arrays = {
        "position": _pad("position", tracks.position, valid, horizon),
        "heading": _pad("heading", tracks.heading, usable["heading"], horizon),
        "velocity": _pad("velocity", tracks.velocity, usable["velocity"], horizon),
        "size": _pad("size", tracks.size, valid, horizon),
    }
    for name, mask in (("valid", valid), ("heading_valid", usable["heading"]), ("velocity_valid", usable["velocity"])):
        padded = np.zeros((len(valid), horizon), dtype=bool)
        padded[:, :tracks.num_native_steps] = mask & valid
        arrays[name] = padded
    return arrays


def _per_agent(name: str, values: np.ndarray | None, num_agents: int) -> np.ndarray:
    dtype = ARRAY_FIELDS[name][0]
    return np.zeros(num_agents, dtype=dtype) if values is None else np.asarray(values, dtype=dtype)


def assemble_scenario(config: ConvertConfig, tracks: NativeTracks, map_arrays: dict[str, np.ndarray], *,
                      dataset: str, source_version: str, split: str, scenario_id: str, dt: float, current_step: int,
                      origin: np.ndarray, field_sources: dict[str, int], **fields: object) -> Scenario:
    """The Scenario of one source scenario. `fields` are the metadata and arrays only some datasets have (city,
    map_id, start_timestamp_ns, source_attributes, signal_*)."""
    num_agents = len(tracks.track_id)
    per_agent = {name: _per_agent(name, getattr(tracks, name), num_agents)
                 for name in ("agent_type", "category", "is_ego", "is_focal", "is_interest", "difficulty")}
    return Scenario(
        schema_version=SCHEMA_VERSION,
        dataset=dataset,
        source_version=source_version,
        split=split,
        scenario_id=scenario_id,
        dt=dt,
        num_native_steps=tracks.num_native_steps,
        current_step=current_step,
        horizon=config.horizon,
        origin=origin,
        map_spacing_m=config.map_spacing_m,
        track_filter=config.track_filter,
        field_sources=field_sources,
        converter=config.converter_meta(),
        track_id=tracks.track_id,
        **per_agent,
        **padded_agent_arrays(tracks, config.horizon),
        **map_arrays,
        **fields,
    )
