"""ScenarioDataset: split by sample across DataLoader workers and ranks, every scenario exactly once (checked
against the shard records' member names, not the reader), digests checked per member, writable arrays, and the
padding collate against the scenarios it batched."""

from __future__ import annotations

import json
import threading
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from run_shards import copy_with_corrupt_member
from smartpretrain.schema import ARRAY_FIELDS, decode, encode
from smartpretrain.schema.codec import CODECS
from smartpretrain.schema.serve import make_server
from smartpretrain.schema.shardfile import ShardError
from smartpretrain.train.data.pad_collate import collate_scenarios
from smartpretrain.train.data.sample_split import block, consumer_positions
from smartpretrain.train.data.scenarios import ScenarioDataset
from synthetic_shards import manifest_ids, synthetic_scenario, write_synthetic_set
from torch.utils.data import DataLoader


@pytest.fixture(scope="module")
def sets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("scenario-dataset")
    one, four = root / "one" / "synthetic" / "train", root / "four" / "synthetic" / "train"
    write_synthetic_set(one, 5, 8)  # one shard, five scenarios
    write_synthetic_set(four, 13, 4, first=100)  # shards of 4, 4, 4, 1
    return {"one": one, "four": four, "root": root}


def loader_ids(dataset: ScenarioDataset, workers: int, batch_size: int = 2) -> list[str]:
    loader = DataLoader(dataset, batch_size=batch_size, num_workers=workers, collate_fn=collate_scenarios)
    return [sid for batch in loader for sid in batch["scenario_id"]]


def test_blocks_partition_like_array_split():
    for total in (0, 1, 5, 13, 44):
        for consumers in (1, 2, 3, 4, 7, 50):
            blocks = [block(total, c, consumers) for c in range(consumers)]
            reference = np.array_split(np.arange(total), consumers)
            assert [list(range(*b)) for b in blocks] == [r.tolist() for r in reference]


def test_one_shard_two_workers_gives_every_scenario_once(sets):
    dataset = ScenarioDataset(str(sets["one"]))
    ids = loader_ids(dataset, workers=2)
    assert sorted(ids) == sorted(manifest_ids(sets["one"]))
    assert len(ids) == len(set(ids)) == 5


def test_four_shards_three_workers_exactly_once_and_balanced(sets):
    dataset = ScenarioDataset(str(sets["four"]))
    ids = loader_ids(dataset, workers=3, batch_size=1)
    assert Counter(ids) == Counter(manifest_ids(sets["four"]))
    shares = [len(dataset.positions(w, 3)[0]) for w in range(3)]
    assert shares == [5, 4, 4]  # 13 over 3 workers, not 3 vs 41 as by shard


def test_two_ranks_two_workers_partition_the_sets(sets, monkeypatch):
    sources = [str(sets["one"]), str(sets["four"])]
    per_rank = []
    for rank in range(2):
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("WORLD_SIZE", "2")
        dataset = ScenarioDataset(sources)  # rank and world size from the launcher's env vars
        assert (dataset.rank, dataset.world_size) == (rank, 2)
        ids = loader_ids(dataset, workers=2)
        assert len(ids) == len(dataset)
        per_rank.append(ids)
    expected = manifest_ids(sets["one"]) + manifest_ids(sets["four"])
    assert Counter(per_rank[0] + per_rank[1]) == Counter(expected)
    assert not set(per_rank[0]) & set(per_rank[1])
    assert sorted(len(ids) for ids in per_rank) == [9, 9]


def test_shuffle_is_a_seeded_permutation_per_epoch(sets):
    dataset = ScenarioDataset(str(sets["four"]), shuffle=True, seed=3, shuffle_buffer=6)
    first = loader_ids(dataset, workers=2, batch_size=1)
    again = loader_ids(ScenarioDataset(str(sets["four"]), shuffle=True, seed=3, shuffle_buffer=6), 2, 1)
    dataset.set_epoch(1)
    other = loader_ids(dataset, workers=2, batch_size=1)
    assert first == again
    assert Counter(first) == Counter(other) == Counter(manifest_ids(sets["four"]))
    assert first != other and first != sorted(first)


def test_more_consumers_than_samples_leaves_some_without_work(sets):
    positions = [consumer_positions([2], rank, 5)[0].tolist() for rank in range(5)]
    assert positions == [[0], [0], [], [], []]
    ids = [sid for rank in range(3) for sid in loader_ids(ScenarioDataset(str(sets["one"]), rank=rank,
                                                                           world_size=3), workers=2)]
    assert sorted(ids) == sorted(manifest_ids(sets["one"]))


def test_a_corrupt_member_is_named_or_skipped(sets, tmp_path):
    copy, shard, key = copy_with_corrupt_member(sets["four"], tmp_path / "bad", shard=1, member=2)
    with pytest.raises(ShardError, match=rf"{shard}: sample {key}: sha256 .* does not match the shard record"):
        list(ScenarioDataset(str(copy)))
    dataset = ScenarioDataset(str(copy), skip_corrupt=True)
    ids = [sc.scenario_id for sc in dataset]
    assert dataset.skipped == 1
    assert sorted(ids) == sorted(i for i in manifest_ids(sets["four"]) if i != key.rsplit("/", 1)[1])


def test_arrays_are_writable_and_torch_takes_them_without_warning(sets):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "The given NumPy array is not writable" would fail here
        for scenario in ScenarioDataset(str(sets["one"])):
            for name in ARRAY_FIELDS:
                assert getattr(scenario, name).flags.writeable, name
                torch.from_numpy(getattr(scenario, name))
        for batch in DataLoader(ScenarioDataset(str(sets["four"])), batch_size=4, num_workers=2,
                                collate_fn=collate_scenarios):
            assert batch["position"].shape[0] <= 4
        # Through DataLoader workers (which decode read-only views: the hand-over copies them), and to a transform
        # in the worker, which may write in place.
        for batch in DataLoader(ScenarioDataset(str(sets["four"]), transform=_shift_in_place), batch_size=4,
                                num_workers=2, collate_fn=list):
            for scenario in batch:
                assert all(getattr(scenario, name).flags.writeable for name in ARRAY_FIELDS)
                torch.from_numpy(scenario.position)


def _shift_in_place(scenario):
    scenario.position[...] += 0.0  # raises on a read-only array
    return scenario


def test_collate_pads_every_array_and_masks_what_is_real(sets):
    scenarios = list(ScenarioDataset(str(sets["four"])))[:4]
    batch = collate_scenarios(scenarios)
    agents = [sc.num_agents for sc in scenarios]
    assert batch["position"].shape == (4, max(agents), scenarios[0].horizon, 3)
    assert batch["mask_A"].sum(1).tolist() == agents
    assert batch["mask_P"].sum(1).tolist() == [len(sc.map_points) for sc in scenarios]
    for b, sc in enumerate(scenarios):
        a, m = sc.num_agents, sc.num_polylines
        np.testing.assert_array_equal(batch["position"][b, :a].numpy(), sc.position)
        assert not batch["position"][b, a:].any() and not batch["valid"][b, a:].any()
        np.testing.assert_array_equal(batch["polyline_offsets"][b, : m + 1].numpy(), sc.polyline_offsets)
        assert (batch["polyline_offsets"][b, m + 1:] == sc.polyline_offsets[-1]).all()  # padded: empty polylines
        np.testing.assert_array_equal(batch["edge_index"][b, : len(sc.edge_index)].numpy(), sc.edge_index)
        np.testing.assert_array_equal(batch["origin"][b].numpy(), sc.origin)
        assert batch["track_id"][b] == sc.track_id and batch["scenario_id"][b] == sc.scenario_id
    assert batch["current_step"].tolist() == [sc.current_step for sc in scenarios]


def test_over_http_with_more_workers_than_shards(sets):
    server = make_server(sets["root"])
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/four/synthetic/train/"
        ids = loader_ids(ScenarioDataset(url), workers=5, batch_size=1)
    finally:
        server.shutdown()
        server.server_close()
    assert Counter(ids) == Counter(manifest_ids(sets["four"]))


def test_a_set_without_member_digests_is_checked_whole(sets, tmp_path):
    copy, shard, _ = copy_with_corrupt_member(sets["four"], tmp_path / "old", shard=2, member=0)
    manifest = json.loads((copy / "manifest.json").read_text())
    for entry in manifest["shards"]:
        del entry["index_sha256"]  # as before schema 1.1: the record is not vouched for, so neither are its digests
    (copy / "manifest.json").write_text(json.dumps(manifest))
    dataset = ScenarioDataset(str(copy), rank=1, world_size=2)  # rank 1 owns part of shard 2 only
    with pytest.raises(ShardError, match=rf"{shard}: sha256 .* does not match the manifest's"):
        list(dataset)
    assert len(list(ScenarioDataset(str(copy), rank=0, world_size=2))) == 7  # rank 0 never reads shard 2


@pytest.mark.parametrize("codec", CODECS)
def test_writable_decode_gives_the_same_arrays_for_every_codec(codec):
    blob = encode(synthetic_scenario(3), codec)
    plain, writable = decode(blob), decode(blob, writable=True)
    for name in ARRAY_FIELDS:
        np.testing.assert_array_equal(getattr(writable, name), getattr(plain, name), err_msg=name)
        assert getattr(writable, name).flags.writeable, (codec, name)


@pytest.mark.parametrize("writable", [False, True])
def test_an_array_whose_shape_does_not_match_its_bytes_is_a_decode_error(writable):
    """A writable decode puts blosc2 arrays straight into new numpy arrays: a record whose shape promises more
    bytes than its chunk holds must still be refused, not filled with whatever memory held."""
    import msgpack
    from smartpretrain.schema.codec import DecodeError

    envelope = msgpack.unpackb(encode(synthetic_scenario(3), "blosc2-zstd"), raw=False)
    name, entry = next((name, entry) for name, entry in envelope["arrays"].items()
                       if entry.get("codec", envelope["codec"]) == "blosc2-zstd")
    entry["shape"] = [entry["shape"][0] + 5, *entry["shape"][1:]]
    with pytest.raises(DecodeError, match=f"array '{name}' is corrupt"):
        decode(msgpack.packb(envelope, use_bin_type=True), writable=writable)
