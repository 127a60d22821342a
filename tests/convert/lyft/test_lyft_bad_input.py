"""Bad Lyft input gives a named skip, and the run goes on: a missing map, a truncated or missing zarr chunk, an
unknown perception label, a map that is not a MapFragment; a bad --cut is refused before any work."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.lyft.write import write_sample
from smartpretrain.convert.lyft.zarr_source import discover
from smartpretrain.convert.writer import convert_split


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("lyft-bad")
    write_sample(root, 2, 3, split="train", progress=False)
    return root


@pytest.fixture
def sample(pristine: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "lyft"
    shutil.copytree(pristine, copy)
    return copy


def run(sample: Path, out: Path, **options) -> dict:
    items = discover(sample / "scenes" / "train.zarr")["train"]
    config = ConvertConfig("lyft", horizon=150, track_filter="all",
                           map_path=str(options.pop("map_path", sample / "semantic_map" / "semantic_map.pb")),
                           **options)
    result = convert_split(items, out, "train", config, progress=False)
    assert result.manifest["counts"]["found"] == len(items)  # every scene is written or skipped, none lost
    return {s["file"].rpartition("#")[2]: (s["reason"], s["detail"]) for s in result.skipped}


def test_missing_map_file(sample: Path, tmp_path: Path) -> None:
    missing = sample / "semantic_map" / "nowhere.pb"
    skipped = run(sample, tmp_path / "out", map_path=missing)
    assert {reason for reason, _ in skipped.values()} == {"missing semantic map"} and len(skipped) == 2
    assert all(str(missing) in detail for _, detail in skipped.values())


def test_map_that_is_not_a_map_fragment(sample: Path, tmp_path: Path) -> None:
    (sample / "semantic_map" / "semantic_map.pb").write_bytes(b"\xff\xff\xff\xff not protobuf")
    skipped = run(sample, tmp_path / "out")
    assert {reason for reason, _ in skipped.values()} == {"malformed semantic map"} and len(skipped) == 2


def test_truncated_zarr_chunk(sample: Path, tmp_path: Path) -> None:
    chunk = sample / "scenes" / "train.zarr" / "agents" / "0"
    chunk.write_bytes(chunk.read_bytes()[: chunk.stat().st_size // 3])
    skipped = run(sample, tmp_path / "out")
    assert skipped and {reason for reason, _ in skipped.values()} == {"corrupt zarr chunk"}
    assert all("agents" in detail for _, detail in skipped.values())


def test_missing_zarr_chunk(sample: Path, tmp_path: Path) -> None:
    (sample / "scenes" / "train.zarr" / "frames" / "0").unlink()
    skipped = run(sample, tmp_path / "out")
    assert {reason for reason, _ in skipped.values()} == {"missing zarr chunk"} and len(skipped) == 2
    assert all("frames/0" in detail for _, detail in skipped.values())


def test_unknown_perception_label(sample: Path, tmp_path: Path) -> None:
    attrs_path = sample / "scenes" / "train.zarr" / ".zattrs"
    attrs = json.loads(attrs_path.read_text())
    attrs["labels"][5] = "PERCEPTION_LABEL_HOVERCRAFT"
    attrs_path.write_text(json.dumps(attrs))
    skipped = run(sample, tmp_path / "out")
    assert {reason for reason, _ in skipped.values()} == {"unknown perception label"}
    assert all("PERCEPTION_LABEL_HOVERCRAFT" in detail for _, detail in skipped.values())


def test_no_meta_json_for_a_placed_map(sample: Path, tmp_path: Path) -> None:
    (sample / "meta.json").unlink()
    skipped = run(sample, tmp_path / "out")
    assert {reason for reason, _ in skipped.values()} == {"malformed semantic map"}
    assert all("meta.json" in detail for _, detail in skipped.values())


def test_bad_cut_is_refused(sample: Path) -> None:
    with pytest.raises(ValueError, match="--cut must be one of benchmark, scene"):
        ConvertConfig("lyft", map_path=str(sample / "semantic_map" / "semantic_map.pb"), cut="sliding")
