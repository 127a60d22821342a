"""Bad AV2 input: every broken scenario is skipped with its reason, warned about once, and the run goes on."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import av2_files
from smartpretrain.schema.shards import iter_scenarios


def _rewrite(parquet: Path, column: str, values: np.ndarray) -> None:
    table = pq.read_table(parquet)
    index = table.schema.get_field_index(column)
    table = table.set_column(index, table.schema.field(index), pa.array(values, type=table.schema.field(index).type))
    pq.write_table(table, parquet)


def corrupt_parquet(folder: Path) -> None:
    parquet, _ = av2_files(folder)
    parquet.write_bytes(bytes(range(256)) * 64)


def truncate_parquet(folder: Path) -> None:
    parquet, _ = av2_files(folder)
    data = parquet.read_bytes()
    parquet.write_bytes(data[: len(data) // 2])


def remove_map(folder: Path) -> None:
    av2_files(folder)[1].unlink()


def invalid_map_json(folder: Path) -> None:
    av2_files(folder)[1].write_text('{"lane_segments": {"1": {"id": 1, ')


def map_without_lanes(folder: Path) -> None:
    _, map_json = av2_files(folder)
    data = json.loads(map_json.read_text())
    del data["lane_segments"]
    map_json.write_text(json.dumps(data))


def nan_position(folder: Path) -> None:
    parquet, _ = av2_files(folder)
    x = pq.read_table(parquet, columns=["position_x"]).column("position_x").to_numpy().copy()
    x[5] = np.nan
    _rewrite(parquet, "position_x", x)


def timestamps_5hz(folder: Path) -> None:
    parquet, _ = av2_files(folder)
    table = pq.read_table(parquet, columns=["start_timestamp", "num_timestamps"])
    start, num = table.column("start_timestamp")[0].as_py(), table.column("num_timestamps")[0].as_py()
    end = start + 0.2 * (num - 1) * 1e9  # dt = 0.2 s
    _rewrite(parquet, "end_timestamp", np.full(table.num_rows, end))


def empty_scenario(folder: Path) -> None:
    parquet, _ = av2_files(folder)
    table = pq.read_table(parquet)
    pq.write_table(table.slice(0, 0), parquet)


# breakage -> (reason, which native file the detail must name)
BREAKAGES = {
    "corrupt": (corrupt_parquet, "corrupt parquet", 0),
    "truncated": (truncate_parquet, "corrupt parquet", 0),
    "no_map": (remove_map, "missing map json", 1),
    "invalid_json": (invalid_map_json, "malformed map json", 1),
    "no_lane_segments": (map_without_lanes, "malformed map json", 1),
    "nan_position": (nan_position, "non-finite values", 0),
    "dt_0.2": (timestamps_5hz, "timestamps not 10 Hz", 0),
    "empty": (empty_scenario, "empty scenario", 0),
}
NUM_GOOD = 4


@pytest.fixture(scope="module")
def bad_run(tmp_path_factory, av2_copies, sp_convert):
    """One split holding every breakage plus some good scenarios, converted once (shards of 5)."""
    root = tmp_path_factory.mktemp("bad-input")
    src = av2_copies(root / "src" / "train", len(BREAKAGES) + NUM_GOOD)
    folders = sorted(p for p in src.iterdir())
    # Spread the broken ones over the sorted list (and so over several shards), good ones in between.
    order = np.random.default_rng(0).permutation(len(folders))
    broken = {}
    for name, folder_index in zip(BREAKAGES, order[: len(BREAKAGES)]):
        folder = folders[folder_index]
        BREAKAGES[name][0](folder)
        broken[name] = folder
    good = sorted(folders[i].name for i in order[len(BREAKAGES):])
    out = root / "out"
    result = sp_convert("argoverse2", src, "--out", out, "--shard-size", "5", "-q")
    return result, out / "argoverse2" / "train", broken, good


def test_run_completes_with_exact_counts(bad_run):
    result, set_dir, _, _ = bad_run
    assert result.exit_code == 0, result.output
    manifest = json.loads((set_dir / "manifest.json").read_text())
    assert manifest["complete"] is True
    assert manifest["counts"] == {"found": 12, "written": NUM_GOOD, "skipped": len(BREAKAGES)}
    assert manifest["skip_reasons"] == {"corrupt parquet": 2, "empty scenario": 1, "malformed map json": 2,
                                        "missing map json": 1, "non-finite values": 1, "timestamps not 10 Hz": 1}
    assert manifest["shards_planned"] == 3 and len(manifest["shards"]) == 3
    assert sum(s["count"] for s in manifest["shards"]) == NUM_GOOD
    assert "12 found = 4 written + 8 skipped" in result.stdout


def test_good_scenarios_are_written(bad_run):
    _, set_dir, _, good = bad_run
    ids = sorted(sample.scenario.scenario_id for sample in iter_scenarios(set_dir))
    assert ids == good


def test_skipped_jsonl_names_each_file_and_reason(bad_run):
    _, set_dir, broken, _ = bad_run
    lines = (set_dir / "skipped.jsonl").read_text().splitlines()
    entries = [json.loads(line) for line in lines]
    assert len(entries) == len(BREAKAGES)
    by_file = {e["file"]: e for e in entries}
    assert len(by_file) == len(BREAKAGES)
    records = {p.name.replace(".json", ".tar"): json.loads(p.read_text()) for p in set_dir.glob("shard-*.json")}
    for name, folder in broken.items():
        _, reason, which = BREAKAGES[name]
        entry = by_file.get(str(folder))
        assert entry is not None, f"{name}: {folder} not in skipped.jsonl"
        assert entry["reason"] == reason, (name, entry)
        assert str(av2_files(folder)[which]) in entry["detail"], (name, entry)
        # The per-shard record of the shard named in skipped.jsonl holds the same entry.
        assert {k: entry[k] for k in ("file", "reason", "detail")} in records[entry["shard"]]["skipped"]
    detail = {e["file"]: e["detail"] for e in entries}
    assert "lane_segments" in detail[str(broken["no_lane_segments"])]
    assert "dt=0.2" in detail[str(broken["dt_0.2"])]


def test_one_warning_line_per_skipped_scenario(bad_run):
    result, _, broken, _ = bad_run
    lines = result.output.splitlines()
    warnings = [line for line in lines if line.startswith("skipped /")]
    assert len(warnings) == len(BREAKAGES), result.output
    for name, folder in broken.items():
        reason = BREAKAGES[name][1]
        mine = [line for line in warnings if line.startswith(f"skipped {folder}: {reason}")]
        assert len(mine) == 1, (name, result.output)
    # Nothing else but the summary: a multi-line detail would leave stray lines here.
    others = [line for line in lines if not line.startswith("skipped /")]
    assert others and others[0].startswith("argoverse2/train -> ")
    assert all(line.startswith("  ") for line in others[1:]), result.output
