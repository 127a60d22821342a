"""Transport faults against a real HTTP server that misbehaves on purpose (faulty_http.py): a body cut short, a
reset connection, a 503, a server that stalls after its headers, a dead port. Every one is retried with backoff
inside the retry budget (SP_RETRY_BUDGET_S), each retry said in one line; what still fails is one line that
ShardSet turns into a ShardError, so `skip_corrupt` skips it, `validate` and `mirror` name it and go on, and a
DataLoader worker hands the main process that one line, not a traceback."""

from __future__ import annotations

import re
import shutil
import threading
import time
from pathlib import Path

import pytest
from faulty_http import dead_url, faulty_server
from smartpretrain.schema.shardfile import ShardError
from smartpretrain.schema.shardset import ShardSet
from smartpretrain.schema.storage import HttpStorage, RemoteError
from smartpretrain.schema.storage.retry import (
    DEFAULT_READ_TIMEOUT_S,
    DEFAULT_RETRY_BUDGET_S,
    READ_TIMEOUT_ENV,
    RETRY_BUDGET_ENV,
    RetryPolicy,
)
from synthetic_shards import manifest_ids, write_synthetic_set

SERVING_MD = Path(__file__).resolve().parents[3] / "schema" / "SERVING.md"


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    """Two sets of 6 scenarios in shards of 2: a/ (synthetic/train) and b/ (other/val)."""
    root = tmp_path_factory.mktemp("faulty-root")
    write_synthetic_set(root / "a", 6, 2)
    write_synthetic_set(root / "b", 6, 2, dataset="other", split="val", first=100)
    return root


@pytest.fixture
def budget(monkeypatch):
    """Short budgets for the tests (the defaults are a minute of retrying, half a minute of silence)."""
    def set_budget(retry_s: float, read_timeout_s: float | None = None) -> None:
        monkeypatch.setenv(RETRY_BUDGET_ENV, str(retry_s))
        if read_timeout_s is not None:
            monkeypatch.setenv(READ_TIMEOUT_ENV, str(read_timeout_s))
    return set_budget


def test_every_kind_of_passing_fault_is_retried_and_said(root, budget, capfd):
    budget(20)
    faults = {"a/shard-000000.tar": ["truncate"], "a/shard-000001.tar": ["reset", "503"],
              "a/shard-000002.json": ["truncate"], "a/manifest.json": ["reset"]}
    with faulty_server(root, faults) as (url, plan):
        (shard_set,) = ShardSet.resolve(url + "a/")
        for shard in range(3):
            assert bytes(shard_set.read_shard(shard)) == (root / "a" / f"shard-{shard:06d}.tar").read_bytes()
        assert shard_set.record(2) is not None  # the cut record was fetched again and checked
    assert sorted(plan.done) == sorted((path, fault) for path, faults in faults.items() for fault in faults)
    err = capfd.readouterr().err
    assert re.search(r"warning: \S+/a/shard-000000\.tar: the body was cut after \d+ bytes, \d+ more expected; try 2 "
                     r"in 0\.5 s \(\d+ s of the 20 s retry budget left\)", err), err
    assert "a/shard-000001.tar: the connection was reset; try 2" in err
    assert "a/shard-000001.tar: HTTP 503 Service Unavailable; try 3 in 1.0 s" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 5  # one line per retry


def test_a_body_that_stays_cut_is_one_shard_error_after_the_budget(root, budget):
    budget(1.5)
    with faulty_server(root, {"a/shard-000001.tar": ["truncate*"]}) as (url, plan):
        (shard_set,) = ShardSet.resolve(url + "a/")
        started = time.monotonic()
        with pytest.raises(ShardError) as caught:
            shard_set.read_shard(1)
        elapsed = time.monotonic() - started
    message = str(caught.value)
    assert "\n" not in message and message.startswith(url + "a/shard-000001.tar: the body was cut after")
    assert re.search(r"gave up after \d tries in 1\.\d s \(retry budget 1\.5 s, SP_RETRY_BUDGET_S\)$", message)
    assert 1.5 <= elapsed < 6 and len(plan.done) >= 3, (elapsed, plan.done)


def test_an_unreachable_record_spends_the_budget_once_not_per_fallback(root, budget):
    """A shard whose record the network will not deliver is unreadable as a whole: one budget, then a ShardError
    (not "no record" followed by a second and a third budget for the whole shard)."""
    budget(1)
    with faulty_server(root, {"a/shard-000000.json": ["reset*"], "a/shard-000000.tar": ["reset*"]}) as (url, _):
        (shard_set,) = ShardSet.resolve(url + "a/")
        started = time.monotonic()
        with pytest.raises(ShardError, match=r"a/shard-000000\.json: the connection was reset; gave up after"):
            shard_set.load_span(0, 0, 1)
        assert time.monotonic() - started < 2.5  # one budget (1 s) and its last try, not three budgets


def run_with_deadline(work, seconds: float):
    """(result or exception, seconds taken) of `work()` in a thread, or a failure when it takes longer than
    `seconds` (a read that would hang for minutes must not hang the test suite)."""
    box: list = []
    started = time.monotonic()
    thread = threading.Thread(target=lambda: box.append(_outcome(work)), daemon=True)
    thread.start()
    thread.join(seconds)
    assert box, f"still running after {seconds} s"
    return box[0], time.monotonic() - started


def _outcome(work):
    try:
        return work()
    except Exception as exc:  # handed to the test to check
        return exc


def test_a_server_that_stalls_after_its_headers_costs_the_read_timeout_per_try(root, budget, capfd):
    budget(1, read_timeout_s=0.5)
    with faulty_server(root, {"a/shard-000002.tar": ["stall*"]}) as (url, plan):
        (shard_set,) = ShardSet.resolve(url + "a/")
        outcome, elapsed = run_with_deadline(lambda: shard_set.read_shard(2), 20)
    assert isinstance(outcome, ShardError), outcome
    assert "shard-000002.tar: no data for 0.5 s (read timeout, SP_READ_TIMEOUT_S); gave up after" in str(outcome)
    assert elapsed < 6, elapsed
    err = capfd.readouterr().err
    assert "shard-000002.tar: no data for 0.5 s (read timeout, SP_READ_TIMEOUT_S); try 2" in err  # said while it waits


@pytest.mark.parametrize("fault", ["stall", "stall-half"])
def test_a_download_into_the_cache_that_goes_silent_costs_the_read_timeout_per_try(root, budget, capfd, tmp_path,
                                                                                   fault):
    """The cache's downloads read the socket directly, in large pieces (http_body.py): silence before or in the
    middle of a body must still end each try after the read timeout, be said, and be retried from the first byte."""
    from smartpretrain.schema.storage.cache import ShardCache, cached

    budget(10, read_timeout_s=0.5)
    with faulty_server(root, {"a/shard-000002.tar": [fault, fault]}) as (url, plan):
        (shard_set,) = ShardSet.resolve(url + "a/")
        through_cache = cached(shard_set, ShardCache(tmp_path / "cache"))
        outcome, elapsed = run_with_deadline(lambda: bytes(through_cache.read_shard(2)), 20)
    assert outcome == (root / "a" / "shard-000002.tar").read_bytes(), outcome
    assert plan.done == [("a/shard-000002.tar", fault)] * 2
    assert 1.0 <= elapsed < 8, elapsed  # two silences of 0.5 s, then the whole file
    err = capfd.readouterr().err
    assert "shard-000002.tar: no data for 0.5 s (read timeout, SP_READ_TIMEOUT_S); try 2" in err


def test_the_budget_against_a_dead_server_is_the_configured_one(budget):
    budget(4.5)
    url = dead_url() + "x/manifest.json"
    outcome, elapsed = run_with_deadline(lambda: HttpStorage().read(url), 30)
    assert isinstance(outcome, RemoteError) and not isinstance(outcome, FileNotFoundError), outcome
    assert str(outcome).startswith(f"{url}: connection refused; gave up after") and "retry budget 4.5 s" in str(outcome)
    assert 4.5 <= elapsed < 8, elapsed


def test_defaults_and_a_malformed_setting(monkeypatch):
    monkeypatch.delenv(RETRY_BUDGET_ENV, raising=False)
    monkeypatch.delenv(READ_TIMEOUT_ENV, raising=False)
    assert RetryPolicy.from_env().budget_s == DEFAULT_RETRY_BUDGET_S == 60
    assert HttpStorage().timeout == DEFAULT_READ_TIMEOUT_S == 30
    assert HttpStorage(budget_s=0).policy.budget_s == 0  # no retries at all
    text = SERVING_MD.read_text()  # the documented defaults are the code's
    assert f"`{RETRY_BUDGET_ENV}` (default {DEFAULT_RETRY_BUDGET_S:g})" in text
    assert f"`{READ_TIMEOUT_ENV}` (default {DEFAULT_READ_TIMEOUT_S:g})" in text
    for value in ("soon", "-1", "inf"):
        monkeypatch.setenv(RETRY_BUDGET_ENV, value)
        with pytest.raises(RemoteError, match=rf"^SP_RETRY_BUDGET_S='{value}': give a number of seconds \(>= 0\)$"):
            HttpStorage()
    monkeypatch.setenv(RETRY_BUDGET_ENV, "1")
    monkeypatch.setenv(READ_TIMEOUT_ENV, "0")
    with pytest.raises(RemoteError, match=r"SP_READ_TIMEOUT_S='0': give a number of seconds \(> 0\)"):
        HttpStorage()


def test_validate_names_a_shard_that_stays_unreadable_and_checks_the_rest(root, budget, sp_shards):
    budget(1)
    with faulty_server(root, {"a/shard-000001.tar": ["truncate*"]}) as (url, _):
        result = sp_shards("validate", url + "a/")
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    (fail,) = [line for line in result.stderr.splitlines() if line.startswith("FAIL")]
    assert fail.startswith(f"FAIL {url}a/shard-000001.tar: the body was cut after") and "retry budget 1 s" in fail
    assert "4 scenarios in 1 shard set(s) checked, 1 failure(s)" in result.stdout


def test_mirror_reports_a_failing_set_and_mirrors_the_others(root, budget, sp_shards, tmp_path):
    budget(1)
    dest = tmp_path / "copy"
    faults = {"a/shard-000001.tar": ["truncate*"], "b/manifest.json": ["503*"]}
    with faulty_server(root, faults) as (url, _):
        result = sp_shards("mirror", url + "a/", dest / "a", "-q")
        other = sp_shards("mirror", url + "b/", dest / "b", "-q")
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    assert re.search(r"FAIL \S+a/shard-000001\.tar: the body was cut after .*retry budget 1 s", result.stderr)
    assert "synthetic/train: 2 shard(s) fetched, 0 kept" in result.stdout and "INCOMPLETE (1 shard(s) failed" in \
        result.stdout
    assert other.exit_code == 1 and "b/manifest.json" in other.stderr and "HTTP 503" in other.stderr, other.output


def test_mirror_of_a_root_goes_on_past_a_set_that_fails(root, budget, sp_shards, tmp_path):
    """Sets in index order: other/val (its manifest stays unreachable), synthetic/train (one shard stays cut, one
    is cut once), zeta/test (sound): the first is not mirrored, the second is incomplete, the third complete."""
    budget(1)
    served = Path(shutil.copytree(root, tmp_path / "served"))
    write_synthetic_set(served / "c", 4, 2, dataset="zeta", split="test", first=200)
    assert sp_shards("index", served).exit_code == 0
    faults = {"b/manifest.json": ["503*"], "a/shard-000000.tar": ["truncate*"], "a/shard-000002.tar": ["truncate"]}
    with faulty_server(served, faults) as (url, plan):
        result = sp_shards("mirror", url, tmp_path / "copy", "-q", "--jobs", "1")
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    lines = result.stdout.splitlines()
    assert [line.split(":")[0] for line in lines] == ["other/val", "synthetic/train", "zeta/test"], lines
    assert "[NOT MIRRORED" in lines[0] and re.search(r"FAIL \S+b/manifest\.json.*HTTP 503", result.stderr)
    assert "2 shard(s) fetched, 0 kept" in lines[1] and "INCOMPLETE (1 shard(s) failed; rerun)" in lines[1]
    assert "2 shard(s) fetched, 0 kept" in lines[2] and "[complete]" in lines[2]
    assert (tmp_path / "copy" / "c" / "manifest.json").read_bytes() == (served / "c" / "manifest.json").read_bytes()
    assert not (tmp_path / "copy" / "a" / "manifest.json").exists()
    assert ("a/shard-000002.tar", "truncate") in plan.done


@pytest.fixture
def torch_loader():
    torch = pytest.importorskip("torch", reason="the DataLoader checks need torch (the [train] extra)")
    from smartpretrain.train.data.scenarios import ScenarioDataset

    def load(source: str, **options) -> list[str]:
        dataset = ScenarioDataset(source, **options)
        loader = torch.utils.data.DataLoader(dataset, batch_size=None, num_workers=2,
                                             collate_fn=lambda scenario: scenario.scenario_id)
        return list(loader)

    return load


def test_dataloader_workers_retry_and_skip_what_stays_unreadable(root, budget, torch_loader):
    budget(1)
    ids = manifest_ids(root / "a")
    passing = {f"a/shard-{i:06d}.tar": ["truncate"] for i in range(3)}
    with faulty_server(root, passing) as (url, plan):
        assert sorted(torch_loader(url + "a/")) == sorted(ids)  # each cut range fetched again, nothing lost
    assert len(plan.done) == 3
    with faulty_server(root, {"a/shard-000001.tar": ["truncate*"], "a/shard-000001.json": ["reset*"]}) as (url, _):
        with pytest.raises(ShardError) as caught:  # the main process gets the worker's one line
            torch_loader(url + "a/")
        kept = torch_loader(url + "a/", skip_corrupt=True)
    assert "shard-000001" in str(caught.value) and "retry budget 1 s" in str(caught.value)
    assert sorted(kept) == sorted(ids[:2] + ids[4:])  # the unreadable shard skipped as corrupt, the rest read


def test_a_body_cut_on_its_way_into_the_cache_is_fetched_again_from_its_first_byte(root, budget, tmp_path):
    """The cache hashes and writes a download piece by piece (Storage.read_into): a try cut half way must leave
    nothing of itself in the entry, and a body shorter than its Content-Length must count as cut (retried), not as
    a whole file that fails its sha256."""
    from smartpretrain.schema.storage.cache import ShardCache, cached

    budget(20)
    with faulty_server(root, {"a/shard-000000.tar": ["truncate"]}) as (url, plan):
        (shard_set,) = ShardSet.resolve(url + "a/")
        cache = ShardCache(tmp_path / "cache")
        through_cache = cached(shard_set, cache)
        assert bytes(through_cache.read_shard(0)) == (root / "a" / "shard-000000.tar").read_bytes()
    assert plan.done == [("a/shard-000000.tar", "truncate")]
    cache.wait()  # the entry renamed into place
    stored = cache.path(shard_set.entries[0]["sha256"])
    assert stored.read_bytes() == (root / "a" / "shard-000000.tar").read_bytes()
    assert [p.name for p in stored.parent.iterdir()] == [stored.name]  # no temp file left beside it
