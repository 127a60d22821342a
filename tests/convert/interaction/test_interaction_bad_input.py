"""Bad INTERACTION input gives a named skip (a reason, and the file, line or lanelet in the detail) while the other
cases convert; a folder with nothing of the dataset is one error line."""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory, sp_convert) -> Path:
    """Two locations: 8 + 2 recorded cases, and 4 train cases."""
    root = tmp_path_factory.mktemp("interaction-pristine")
    for split, count in (("recorded", 10), ("train", 4)):
        result = sp_convert("sample", "interaction", "--out", root, "--scenarios", count, "--seed", 11, "--split",
                            split, "-q")
        assert result.exit_code == 0, result.output
    return root


@pytest.fixture
def native(pristine: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "native"
    shutil.copytree(pristine, copy)
    return copy


def scenes(native: Path) -> list[Path]:
    return sorted((native / "recorded_trackfiles").iterdir())


def convert(native: Path, out: Path, sp_convert, split: str = "recorded") -> tuple[dict, list[dict]]:
    result = sp_convert("interaction", native, "--out", out, "--split", split, "-q")
    assert result.exit_code == 0, result.output
    assert "Traceback" not in result.output
    folder = out / "interaction" / split
    skipped = [json.loads(line) for line in (folder / "skipped.jsonl").read_text().splitlines()]
    return json.loads((folder / "manifest.json").read_text()), skipped


def edit(path: Path, change: Callable[[str], str]) -> None:
    text = path.read_text()
    changed = change(text)
    assert changed != text, f"the edit changed nothing in {path}"
    path.write_text(changed)


def _only_first_scene_skipped(manifest: dict, skipped: list[dict], native: Path, reason: str) -> list[dict]:
    first = scenes(native)[0]
    cases_of_first = sum(1 for s in skipped if f"/{first.name}/" in s["file"])
    assert manifest["counts"]["found"] == 10
    assert {s["reason"] for s in skipped} == {reason}, skipped[:2]
    assert cases_of_first == len(skipped) and manifest["counts"]["written"] == 10 - len(skipped) > 0
    return skipped


def test_a_missing_map_skips_its_scene_s_cases(native: Path, tmp_path: Path, sp_convert) -> None:
    first = scenes(native)[0]
    (native / "maps" / f"{first.name}.osm").unlink()
    manifest, skipped = convert(native, tmp_path / "out", sp_convert)
    _only_first_scene_skipped(manifest, skipped, native, "missing map")
    assert f"maps/{first.name}.osm" in skipped[0]["detail"]


@pytest.mark.parametrize("reason,change,named", [
    ("unknown lanelet subtype", lambda t: t.replace('k="subtype" v="road"', 'k="subtype" v="hovercraft_lane"', 1),
     "subtype='hovercraft_lane'"),
    ("unknown line type", lambda t: t.replace('k="type" v="line_thin"', 'k="type" v="laser_fence"', 1),
     "type='laser_fence'"),
    ("unknown line subtype", lambda t: t.replace('k="subtype" v="dashed"', 'k="subtype" v="wiggly"', 1),
     "subtype='wiggly'"),
    ("malformed map", lambda t: t[: len(t) // 2], ".osm"),
])
def test_a_map_outside_lanelet2_s_tagging_is_a_named_skip(native: Path, tmp_path: Path, sp_convert, reason: str,
                                                          change: Callable[[str], str], named: str) -> None:
    first = scenes(native)[0]
    edit(native / "maps" / f"{first.name}.osm", change)
    manifest, skipped = convert(native, tmp_path / "out", sp_convert)
    _only_first_scene_skipped(manifest, skipped, native, reason)
    assert named in skipped[0]["detail"] and first.name in skipped[0]["detail"]


def _replace_cell(path: Path, line: int, column: str, value: str) -> None:
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[line - 1].split(",")
    cells[header.index(column)] = value
    lines[line - 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("column,value,reason,detail", [
    ("x", "abc", "bad csv value", "line 7, column x: 'abc'"),
    ("vy", "inf", "bad csv value", "line 7, column vy: non-finite value inf"),
    ("y", "", "bad csv value", "line 7, column y: an empty cell"),
    ("psi_rad", "", "csv missing values", "line 7: empty psi_rad"),
    ("timestamp_ms", "123456", "timestamps off the frame grid", "line 7: frame"),
])
def test_a_bad_csv_value_is_named_by_file_line_and_column(native: Path, tmp_path: Path, sp_convert, column: str,
                                                          value: str, reason: str, detail: str) -> None:
    vehicles = scenes(native)[0] / "vehicle_tracks_000.csv"
    _replace_cell(vehicles, 7, column, value)
    manifest, skipped = convert(native, tmp_path / "out", sp_convert)
    _only_first_scene_skipped(manifest, skipped, native, reason)
    assert f"{vehicles}: {detail}" in skipped[0]["detail"], skipped[0]["detail"]


def test_missing_columns_and_unknown_agent_types_are_named(native: Path, tmp_path: Path, sp_convert) -> None:
    first, second = scenes(native)
    edit(first / "vehicle_tracks_000.csv", lambda t: t.replace("vx,vy,", "vx,vz,", 1))
    edit(second / "vehicle_tracks_000.csv", lambda t: re.sub(r"^(1,\d+,\d+,)car,", r"\1hovercraft,", t, count=1,
                                                             flags=re.M))
    manifest, skipped = convert(native, tmp_path / "out", sp_convert)
    reasons = {s["reason"] for s in skipped}
    assert reasons == {"csv missing columns", "unknown agent_type"}
    assert manifest["counts"]["written"] == 10 - len(skipped)
    assert any("vy" in s["detail"] for s in skipped if s["reason"] == "csv missing columns")
    assert any("'hovercraft'" in s["detail"] for s in skipped if s["reason"] == "unknown agent_type")


def test_a_duplicated_row_skips_only_the_cases_holding_it(native: Path, tmp_path: Path, sp_convert) -> None:
    vehicles = scenes(native)[0] / "vehicle_tracks_000.csv"
    lines = vehicles.read_text().splitlines()
    vehicles.write_text("\n".join([*lines[:6], lines[5], *lines[6:]]) + "\n")  # frame 5 of track 1 twice
    manifest, skipped = convert(native, tmp_path / "out", sp_convert)
    assert {s["reason"] for s in skipped} == {"duplicate states"}
    assert len(skipped) == 1 and skipped[0]["file"].endswith("_f0000001")  # the first case only holds frame 5
    assert manifest["counts"]["written"] == 9


def test_an_unscannable_case_file_is_one_named_skip(native: Path, tmp_path: Path, sp_convert) -> None:
    (path,) = list((native / "train").glob("*.csv"))[:1] or [None]
    edit(path, lambda t: t.replace("\n1.0,", "\n1.5,", 1))
    manifest, skipped = convert(native, tmp_path / "out", sp_convert, split="train")
    assert [s["reason"] for s in skipped] == ["bad csv value"], skipped
    assert path.name in skipped[0]["file"] and skipped[0]["file"].endswith("_unreadable")
    assert f"{path}: line 2, column case_id: 1.5" in skipped[0]["detail"]
    assert manifest["counts"] == {"found": 1, "written": 0, "skipped": 1}  # the file's 4 cases: one named skip


def test_a_folder_without_interaction_data_is_one_error_line(tmp_path: Path, sp_convert) -> None:
    (tmp_path / "empty").mkdir()
    result = sp_convert("interaction", tmp_path / "empty", "--out", tmp_path / "out")
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "no INTERACTION tracks under" in result.output and "recorded_trackfiles" in result.output


def test_a_split_that_is_not_there_is_refused_naming_the_splits(native: Path, tmp_path: Path, sp_convert) -> None:
    result = sp_convert("interaction", native, "--out", tmp_path / "out", "--split", "test_multi-agent")
    assert result.exit_code == 2 and "holds splits recorded, train" in result.output
    result = sp_convert("interaction", native, "--out", tmp_path / "out", "--stride-steps", 0)
    assert result.exit_code == 2 and "--stride-steps" in result.output and "Traceback" not in result.output
