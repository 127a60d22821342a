"""A shard set named twice (a root and one of its sets, a local copy and its URL) is refused by manifest identity,
naming both sources, instead of streaming every scenario twice (issue 28, point 4)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from logged_server import logged_server
from smartpretrain.schema.distinct_sets import DuplicateSetError
from smartpretrain.train.data.scenarios import ScenarioDataset
from smartpretrain.train.data.stream import ShardStream
from synthetic_shards import write_synthetic_set


@pytest.fixture
def two(tmp_path: Path) -> Path:
    root = tmp_path / "two"
    write_synthetic_set(root / "argoverse2" / "train", 12, 4, dataset="argoverse2")
    write_synthetic_set(root / "waymo" / "train", 8, 4, dataset="waymo", first=100)
    return root


@pytest.mark.parametrize("reader", [ShardStream, ScenarioDataset])
def test_a_root_and_one_of_its_sets_are_refused_naming_both(two: Path, reader: type) -> None:
    with pytest.raises(DuplicateSetError, match=r"'.*two' and '.*two/argoverse2/train' name the same shard set "
                                                r"\(argoverse2/train"):
        reader([str(two), str(two / "argoverse2" / "train")])


@pytest.mark.parametrize("reader", [ShardStream, ScenarioDataset])
def test_a_local_copy_and_its_url_are_refused(two: Path, tmp_path: Path, reader: type) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(two / "waymo" / "train", copy)
    with logged_server(two) as (url, _):
        with pytest.raises(DuplicateSetError, match=r"name the same shard set \(waymo/train: .*copy.* and http"):
            reader([str(copy), url + "waymo/train/"])


def test_distinct_sets_still_mix_and_each_scenario_comes_once(two: Path) -> None:
    stream = ShardStream([str(two / "argoverse2" / "train"), str(two / "waymo" / "train")])
    ids = [s.scenario_id for s in stream]
    assert len(ids) == len(set(ids)) == 20
    assert len([s.scenario_id for s in ScenarioDataset(str(two))]) == 20


def test_a_set_sharing_shards_with_another_is_refused(two: Path, tmp_path: Path) -> None:
    """A second manifest over some of the same shard files (a hand-made subset): those scenarios would come twice."""
    import json

    subset = tmp_path / "subset"
    shutil.copytree(two / "argoverse2" / "train", subset)
    manifest = json.loads((subset / "manifest.json").read_text())
    manifest["shards"] = manifest["shards"][1:2]
    (subset / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DuplicateSetError, match="shard sets sharing shard shard-000001.tar"):
        ShardStream([str(two / "argoverse2" / "train"), str(subset)])
