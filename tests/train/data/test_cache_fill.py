"""Filling the local cache ahead of a reader (train/data/cache_fill.py): what is fetched ahead, within what budget,
and that a reader with a fill still fetches every shard exactly once, from a real HTTP server's request log."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
from logged_server import logged_server
from smartpretrain.train.data.cache_fill import FILL_AHEAD_ENV, CacheFill, fill_budget
from smartpretrain.train.data.scenarios import ScenarioDataset
from smartpretrain.train.data.stream import ShardStream
from synthetic_shards import write_synthetic_set


def test_the_fill_keeps_the_budget_ahead_of_the_reader_in_first_use_order() -> None:
    fetched: list[int] = []
    lock = threading.Lock()

    def fetch(shard: int) -> None:
        with lock:
            fetched.append(shard)

    order = [5, 3, 8, 0, 1, 2, 4]
    fill = CacheFill(fetch, order, {s: 10 for s in order}, budget=35, threads=2)
    fill.reached(5)  # the reader reads 5 itself: 3, 8, 0 fit in 35 bytes, 1 would not
    fill.reached(5)  # asked again (the next member of the same shard): nothing more
    fill.close(wait=True)
    assert sorted(fetched) == [0, 3, 8]
    fetched.clear()
    fill = CacheFill(fetch, order, {s: 10 for s in order}, budget=35, threads=1)
    fill.reached(5)
    fill.reached(3)  # one shard on: one more
    fill.reached(4)  # the reader went past 1 and 2 (fetched by itself): nothing after the last shard
    fill.close(wait=True)
    assert fetched == [3, 8, 0, 1]  # in first-use order (one thread)
    fill = CacheFill(fetch, order, {s: 10 for s in order}, budget=35)
    fill.reached(99)  # not a cached shard: nothing
    fill.close(wait=True)


def test_the_budget_is_the_setting_at_most_half_the_cache(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(FILL_AHEAD_ENV, raising=False)
    assert fill_budget(None) == 2 * 10**9
    assert fill_budget(10**9) == 5 * 10**8
    monkeypatch.setenv(FILL_AHEAD_ENV, "300MB")
    assert fill_budget(None) == 3 * 10**8 and fill_budget(10**8) == 5 * 10**7
    monkeypatch.setenv(FILL_AHEAD_ENV, "0")
    assert fill_budget(None) == 0


def _tars(log) -> list[str]:
    return [path for path, _, _ in log.shard_requests() if path.endswith(".tar")]


def _wait_for(condition, seconds: float = 10.0) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return condition()


@pytest.mark.parametrize("reader", ["stream", "dataset"])
def test_a_cached_reader_fetches_ahead_within_the_budget_and_each_shard_once(tmp_path: Path, reader: str,
                                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    root = tmp_path / "www"
    ids = write_synthetic_set(root / "s", 48, 6)  # 8 shards
    sizes = [e["bytes"] for e in json.loads((root / "s" / "manifest.json").read_text())["shards"]]
    monkeypatch.setenv(FILL_AHEAD_ENV, str(int(max(sizes) * 3.5)))  # three shards ahead
    with logged_server(root) as (url, log):
        make = (lambda: ShardStream([url + "s/"], cache_dir=tmp_path / "cache")) if reader == "stream" else \
            (lambda: ScenarioDataset(url + "s/", cache_dir=tmp_path / "cache"))
        iterator = iter(make())
        first = next(iterator)  # the reader is in its first shard: the next three are fetched ahead
        assert _wait_for(lambda: len(_tars(log)) >= 4), _tars(log)
        time.sleep(0.3)
        assert len(_tars(log)) == 4, _tars(log)  # and no more than the budget allows
        got = [first.scenario_id, *(s.scenario_id for s in iterator)]
        assert sorted(got) == sorted(ids)
        assert sorted(_tars(log)) == sorted(set(_tars(log))) and len(_tars(log)) == 8  # each shard once
    monkeypatch.setenv(FILL_AHEAD_ENV, "0")  # no fill: the reader and its one-shard read-ahead only
    with logged_server(root) as (url, log):
        iterator = iter(ShardStream([url + "s/"], cache_dir=tmp_path / "cache-2"))
        next(iterator)
        assert _wait_for(lambda: len(_tars(log)) >= 2)
        time.sleep(0.3)
        assert len(_tars(log)) == 2, _tars(log)
