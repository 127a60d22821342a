"""The coordinate bound every converted scenario keeps (schema/limits.py): a scenario with a stored position, map
point or signal stop point farther from its origin is a broken source row, skipped and named, never written.

Map points are checked before they are resampled (a 1e30 m polyline would ask the resampler for 1e30 points), the
rest once the scenario is assembled, for every dataset alike (writer.py). The skip names the item (every dataset's
item is one scenario: AV2 its folder, AV1 its CSV, WOMD file and record) and, where assembled, the scenario id."""

from __future__ import annotations

import numpy as np
from smartpretrain.convert.errors import SkipScenario
from smartpretrain.schema import Scenario
from smartpretrain.schema.limits import MAX_ABS_COORDINATE_M

COORDINATE_REASON = "coordinates out of range"


def _first_beyond(values: np.ndarray) -> tuple[int, ...] | None:
    """Index of the first value with |v| > the bound (NaN compares False: validation names those)."""
    beyond = np.abs(values) > MAX_ABS_COORDINATE_M
    return tuple(int(i) for i in np.argwhere(beyond)[0]) if beyond.any() else None


def _skip(what: str, value: float) -> SkipScenario:
    return SkipScenario(COORDINATE_REASON, f"{what} is {value:.6g} m from the origin, beyond the "
                        f"{MAX_ABS_COORDINATE_M:g} m bound (a broken source value)")


def check_map_points(points: np.ndarray, offsets: np.ndarray, source_ids: np.ndarray, origin: np.ndarray) -> None:
    """Raise SkipScenario for the first map point (world frame [P,3]) beyond the bound from `origin`."""
    if not len(points):
        return
    relative = points - origin
    index = _first_beyond(relative)
    if index is not None:
        polyline = int(np.searchsorted(offsets, index[0], side="right")) - 1
        raise _skip(f"map polyline {polyline} (source id {int(source_ids[polyline])}) point",
                    float(relative[index]))


def check_positions(relative: np.ndarray, valid: np.ndarray, track_ids: list[str], where: str) -> None:
    """Raise SkipScenario for the first valid position ([A, N, k], relative to the origin) beyond the bound: for
    a reader that uses the positions before assembling (AV1 crops its map around them)."""
    index = _first_beyond(np.where(valid[..., None], relative, 0.0))
    if index is not None:
        raise _skip(f"{where}: track {track_ids[index[0]]} step {index[1]} position", float(relative[index]))


def check_coordinates(scenario: Scenario, where: str) -> None:
    """Raise SkipScenario naming `where`, the scenario and the first stored value beyond the bound."""
    for name in ("position", "map_points", "signal_stop_point"):
        values = np.asarray(getattr(scenario, name))
        index = _first_beyond(values) if values.size else None
        if index is None:
            continue
        if name == "position":
            what = f"track {scenario.track_id[index[0]]} step {index[1]} position"
        elif name == "map_points":
            what = f"map point {index[0]}"
        else:
            what = f"signal {index[0]} stop point"
        raise _skip(f"{where}: scenario {scenario.scenario_id}: {what}", float(values[index]))
