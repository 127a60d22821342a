"""Absurd coordinates are refused by `validate()` and `sp-shards validate` (SCHEMA.md, Bounds): a stored position
or map point beyond MAX_ABS_COORDINATE_M from the origin, named with its shard, sample key, array and value. A
1e30 m position once passed both and made a pre-training run NaN."""

from __future__ import annotations

import json

import numpy as np
import pytest
from smartpretrain.schema import ValidationError, encode, validate
from smartpretrain.schema.limits import MAX_ABS_COORDINATE_M
from smartpretrain.schema.setio import SetWriter, sample_key
from synthetic_shards import synthetic_scenario, write_synthetic_set


@pytest.mark.parametrize(("array", "where", "message"), [
    ("position", (1, 3, 0), r"position x = 1e\+30 m at agent 1, step 3 \(track 't1'\) is beyond the bound of "
                            r"100000 m from the origin \(1 such point\(s\); SCHEMA.md, Bounds\)"),
    ("map_points", (4, 2), r"map_points z = 1e\+30 m at point 4 is beyond the bound"),
    ("signal_stop_point", None, r"signal_stop_point y = 1e\+30 m at signal 0 is beyond the bound"),
])
def test_one_far_coordinate_is_named(array, where, message):
    scenario = synthetic_scenario(5)
    if where is None:
        scenario.signal_lane = np.zeros(1, dtype=np.int32)
        scenario.signal_stop_point = np.array([[1.0, 1e30, 0.0]], dtype=np.float32)
        scenario.signal_state = np.zeros((scenario.horizon, 1), dtype=np.uint8)
    else:
        getattr(scenario, array)[where] = 1e30
    with pytest.raises(ValidationError, match=message):
        validate(scenario)


def test_the_line_is_drawn_exactly_at_the_bound():
    scenario = synthetic_scenario(6)
    scenario.position[0, 2] = [MAX_ABS_COORDINATE_M, -MAX_ABS_COORDINATE_M, MAX_ABS_COORDINATE_M]
    first = slice(0, int(scenario.polyline_offsets[1]))  # polyline 0 moved whole: its spacing stays as it was
    scenario.map_points[first, 0] += -MAX_ABS_COORDINATE_M - scenario.map_points[first, 0].min()
    validate(scenario)  # exactly at the bound: fine
    scenario.position[0, 2, 0] = np.float32(MAX_ABS_COORDINATE_M * 1.0001)
    with pytest.raises(ValidationError, match="position x = 100010 m at agent 0, step 2"):
        validate(scenario)


def test_sp_shards_validate_names_shard_key_and_value(tmp_path, sp_shards):
    folder = tmp_path / "set"
    write_synthetic_set(folder, 4, 2)
    bad = tmp_path / "bad"
    writer = SetWriter(bad, 2)
    keys = []
    for index in range(4):
        scenario = synthetic_scenario(index)
        if index == 3:
            scenario.position[0, 1, 1] = -1e30
        keys.append(sample_key("synthetic", "train", scenario.scenario_id))
        writer.add(keys[-1], encode(scenario))
    manifest = json.loads((folder / "manifest.json").read_text())
    writer.finish({k: v for k, v in manifest.items() if k not in ("shards", "counts", "complete")})
    assert sp_shards("validate", folder).exit_code == 0
    result = sp_shards("validate", bad)
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    (line,) = [line for line in result.stderr.splitlines() if line.startswith("FAIL")]
    assert line.startswith(f"FAIL {bad / 'shard-000001.tar'}: {keys[3]}: scenario 'scenario-0003' is invalid: "
                           f"position y = -1e+30 m at agent 0, step 1 (track 't0') is beyond the bound of 100000 m")
    assert "4 scenarios in 1 shard set(s) checked, 1 failure(s)" in result.stdout
