"""Input a converter used to take without a word (issue 28): coordinates no scene has (a 1e30 m position made every
weight of a pre-training run NaN), a file name that is not UTF-8 (it aborted the whole run), a map spacing of inf
(written into the manifest as `Infinity`, which is not JSON), and a horizon shorter than every scenario (exit 0
with nothing written). Each is refused or skipped by name now, and the rest of the run goes on."""

from __future__ import annotations

import csv
import json
import os
import shutil
from pathlib import Path

import pytest
from conftest import av2_files
from smartpretrain.schema.limits import MAX_ABS_COORDINATE_M


def strict_json(path: Path) -> dict:
    """json.loads that refuses NaN / Infinity, as other languages' parsers do."""
    def refuse(constant: str) -> None:
        raise ValueError(f"{path} holds {constant}, which is not JSON")

    return json.loads(path.read_text(), parse_constant=refuse)


def skips(split_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (split_dir / "skipped.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def av2_native(tmp_path_factory, sp_convert) -> Path:
    root = tmp_path_factory.mktemp("absurd-av2")
    result = sp_convert("sample", "argoverse2", "--out", root, "--scenarios", "3", "--seed", "5", "-q")
    assert result.exit_code == 0, result.output
    return root / "train"


@pytest.fixture
def av2_copy(av2_native, tmp_path) -> Path:
    return Path(shutil.copytree(av2_native, tmp_path / "native" / "train"))


@pytest.fixture(scope="module")
def av1_native(tmp_path_factory, sp_convert) -> Path:
    root = tmp_path_factory.mktemp("absurd-av1")
    result = sp_convert("sample", "argoverse1", "--out", root, "--scenarios", "2", "--seed", "5", "-q")
    assert result.exit_code == 0, result.output
    return root


def test_a_position_far_beyond_any_scene_is_skipped_by_name(av1_native, tmp_path, sp_convert):
    """One future row of one track at x = 1e30 m (a finite float64, finite in float32 too): the sequence is
    skipped naming the file, the scenario and the track; the other sequence is written."""
    source = Path(shutil.copytree(av1_native, tmp_path / "native"))
    path = sorted((source / "train" / "data").glob("*.csv"))[0]
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    others = [r for r in rows if r["OBJECT_TYPE"] == "OTHERS"]
    last = max(float(r["TIMESTAMP"]) for r in rows)
    victim = next(r for r in others if float(r["TIMESTAMP"]) == last)  # the future: the map crop never sees it
    victim["X"] = "1e30"
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    out = tmp_path / "out"
    result = sp_convert("argoverse1", source / "train", "--map-dir", source / "maps", "--out", out,
                        "--tracks", "all", "-q")
    assert result.exit_code == 0, result.output
    split = out / "argoverse1" / "train"
    assert strict_json(split / "manifest.json")["counts"] == {"found": 2, "written": 1, "skipped": 1}
    (skip,) = skips(split)
    assert skip["reason"] == "coordinates out of range" and skip["file"] == str(path)
    assert f"scenario {path.stem}" in skip["detail"] and f"track {victim['TRACK_ID']}" in skip["detail"]
    assert f"{MAX_ABS_COORDINATE_M:g} m" in skip["detail"]


def test_a_map_point_far_beyond_any_scene_is_skipped_by_name(av2_copy, tmp_path, sp_convert):
    folder = sorted(av2_copy.iterdir())[1]
    map_json = av2_files(folder)[1]
    data = json.loads(map_json.read_text())
    lane = next(iter(data["lane_segments"].values()))
    lane["centerline"][0]["x"] = -1e30
    map_json.write_text(json.dumps(data))
    result = sp_convert("argoverse2", av2_copy, "--out", tmp_path / "out", "-q")
    assert result.exit_code == 0, result.output
    split = tmp_path / "out" / "argoverse2" / "train"
    assert strict_json(split / "manifest.json")["counts"] == {"found": 3, "written": 2, "skipped": 1}
    (skip,) = skips(split)
    assert skip["reason"] == "coordinates out of range" and skip["file"] == str(folder)
    assert f"source id {lane['id']}" in skip["detail"] and "-1e+30 m from the origin" in skip["detail"]


def test_a_non_utf8_file_name_is_skipped_by_its_escaped_name(av2_copy, tmp_path, sp_convert):
    old = sorted(av2_copy.iterdir())[0]
    new_name = b"bad\xff" + os.fsencode(old.name)[3:]
    new = Path(os.fsdecode(os.fsencode(av2_copy) + b"/" + new_name))
    os.rename(old, new)
    for file in av2_files(old):
        os.rename(new / file.name, new / file.name.replace(old.name, new.name))
    result = sp_convert("argoverse2", av2_copy, "--out", tmp_path / "out", "-q")
    assert result.exit_code == 0, result.output
    split = tmp_path / "out" / "argoverse2" / "train"
    manifest = strict_json(split / "manifest.json")
    assert manifest["counts"] == {"found": 3, "written": 2, "skipped": 1}
    (skip,) = skips(split)
    assert skip["reason"] == "non-UTF-8 file name"
    assert skip["file"].endswith("bad\\xff" + old.name[3:]) and skip["file"].encode("utf-8")
    rerun = sp_convert("argoverse2", av2_copy, "--out", tmp_path / "out", "-q")  # resumes: nothing to redo
    assert rerun.exit_code == 0 and "0 new, 1 reused" in rerun.output, rerun.output


@pytest.mark.parametrize(("args", "flag"), [(["--map-spacing", "inf"], "--map-spacing"),
                                            (["--map-spacing", "nan"], "--map-spacing")])
def test_a_non_finite_option_is_refused_before_any_work(av2_native, tmp_path, sp_convert, args, flag):
    result = sp_convert("argoverse2", av2_native, "--out", tmp_path / "out", *args, "-q")
    assert result.exit_code == 2, result.output
    assert f"{flag} must be a finite number" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "out").exists()


def test_an_infinite_map_radius_is_refused(av1_native, tmp_path, sp_convert):
    result = sp_convert("argoverse1", av1_native / "train", "--map-dir", av1_native / "maps", "--map-radius", "inf",
                        "--out", tmp_path / "out", "-q")
    assert result.exit_code == 2, result.output
    assert "--map-radius must be a finite float" in result.output and not (tmp_path / "out").exists()


def test_a_horizon_shorter_than_every_scenario_fails_naming_the_native_length(av2_native, tmp_path, sp_convert):
    result = sp_convert("argoverse2", av2_native, "--out", tmp_path / "out", "--horizon", "10", "-q")
    assert result.exit_code == 1, result.output
    error = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert error == ["error: --horizon 10 is shorter than 3 of the 3 scenarios of argoverse2/train (their native "
                     "length: up to 110 steps), which were skipped; use --horizon 110 or more"], result.stderr


def test_a_horizon_shorter_than_some_scenarios_warns_and_converts_the_rest(tmp_path, sp_convert):
    """AV2's test split holds 50 steps, its train split 110: --horizon 60 converts test and fails on train."""
    native = tmp_path / "native"
    for seed, split in ((6, "train"), (7, "test")):
        made = sp_convert("sample", "argoverse2", "--out", native, "--scenarios", "1", "--seed", seed, "--split",
                          split, "-q")
        assert made.exit_code == 0, made.output
    result = sp_convert("argoverse2", native, "--out", tmp_path / "out", "--horizon", "60", "-q")
    assert result.exit_code == 1
    assert strict_json(tmp_path / "out" / "argoverse2" / "test" / "manifest.json")["counts"]["written"] == 1
    assert "error: --horizon 60 is shorter than 1 of the 1 scenarios of argoverse2/train" in result.stderr
    assert "argoverse2/test" not in result.stderr
    mixed = tmp_path / "mixed" / "val"  # one split holding both lengths: written where it fits, a warning
    for split in ("train", "test"):
        scenario = next((native / split).iterdir())
        shutil.copytree(scenario, mixed / scenario.name)
    result = sp_convert("argoverse2", mixed, "--out", tmp_path / "out-mixed", "--horizon", "60", "-q")
    assert result.exit_code == 0, result.output
    assert "warning: --horizon 60 is shorter than 1 of the 2 scenarios of argoverse2/val (their native length: up " \
           "to 110 steps)" in result.stderr


def test_a_source_folder_whose_name_is_not_utf8_is_one_error_line(av2_native, tmp_path, sp_convert):
    src = Path(os.fsdecode(os.fsencode(tmp_path) + b"/drive\xfe"))
    shutil.copytree(av2_native, src)
    result = sp_convert("argoverse2", src, "--out", tmp_path / "out", "-q")
    assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    assert "error: SRC " in result.stderr and "drive\\xfe is not a UTF-8 name" in result.stderr, result.stderr
