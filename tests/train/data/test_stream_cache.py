"""ShardStream and ScenarioDataset over HTTP with a local cache: the first epoch fetches every shard once for all
DataLoader workers together, the second epoch and a second run sharing the cache fetch no shard byte (the server's
request log says so), and what they yield equals the local set's."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from logged_server import logged_server
from smartpretrain.train.data.scenarios import ScenarioDataset
from smartpretrain.train.data.stream import ShardStream
from synthetic_shards import write_synthetic_set
from torch.utils.data import DataLoader

SECOND_RUN = """
import json, sys
from smartpretrain.train.data.stream import ShardStream
from smartpretrain.train.data.scenarios import ScenarioDataset
from torch.utils.data import DataLoader
url, cache = sys.argv[1], sys.argv[2]
stream = ShardStream([url], seed=7, batch_size=4, cache_dir=cache, cache_limit="1GB")
ids = [s.scenario_id for b in DataLoader(stream, batch_size=4, num_workers=2, collate_fn=list) for s in b]
plain = [s.scenario_id for s in ScenarioDataset(url, cache_dir=cache)]
print(json.dumps([ids, plain]))
"""


def _ids(loader) -> list[str]:
    return [s.scenario_id for batch in loader for s in batch]


def test_second_epoch_and_second_run_read_no_shard_byte_from_the_server(tmp_path: Path) -> None:
    root = tmp_path / "www"
    all_ids = write_synthetic_set(root / "synthetic" / "train", 60, 8)
    manifest = json.loads((root / "synthetic" / "train" / "manifest.json").read_text())
    shards = sorted(f"/synthetic/train/{e['path']}" for e in manifest["shards"])
    local = ShardStream([str(root / "synthetic" / "train")], seed=7, batch_size=4)
    cache = tmp_path / "cache"
    with logged_server(root) as (url, log):
        stream = ShardStream([url + "synthetic/train/"], seed=7, batch_size=4, cache_dir=cache, cache_limit="1GB")
        loader = DataLoader(stream, batch_size=4, num_workers=2, collate_fn=list)
        for epoch in (0, 1):
            log.clear()
            stream.set_epoch(epoch)
            local.set_epoch(epoch)
            assert _ids(loader) == _ids(DataLoader(local, batch_size=4, num_workers=0, collate_fn=list))
            tars = sorted(path for path, _, _ in log.shard_requests() if path.endswith(".tar"))
            if epoch == 0:
                assert tars == shards, "two workers fetched a shard twice (or not whole)"
            else:
                assert log.shard_requests() == [], "the second epoch read from the server"
        log.clear()
        out = subprocess.run([sys.executable, "-c", SECOND_RUN, url + "synthetic/train/", str(cache)],
                             capture_output=True, text=True, check=True)
        ids, plain = json.loads(out.stdout)
        assert sorted(ids) == sorted(all_ids) and plain == all_ids
        assert log.shard_requests() == [], "a second run sharing the cache read from the server"
        assert log.requests, "the second run read its manifest from the server"  # the manifest is never cached


def test_scenario_dataset_cold_run_fetches_each_shard_once_whole(tmp_path: Path) -> None:
    root = tmp_path / "www"
    all_ids = write_synthetic_set(root / "synthetic" / "train", 30, 10)
    with logged_server(root) as (url, log):
        dataset = ScenarioDataset(url + "synthetic/train/", cache_dir=tmp_path / "cache")
        got = _ids(DataLoader(dataset, batch_size=5, num_workers=2, collate_fn=list))
        assert sorted(got) == sorted(all_ids)
        tars = [(path, byte_range) for path, byte_range, _ in log.shard_requests() if path.endswith(".tar")]
        assert len(tars) == 3 and all(byte_range is None for _, byte_range in tars)  # whole, once each
