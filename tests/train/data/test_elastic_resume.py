"""Elastic resume: a ShardStream state saved by N ranks (W DataLoader workers) goes on with M ranks (other workers)
in the same global order, in real torch.distributed (gloo) processes; and the training loop's checkpoint resumed
on another world size (2 ranks -> 1 -> 3)."""

from __future__ import annotations

import json
import os
import socket
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch.multiprocessing as mp
from smartpretrain.train.data.plan import consumed_intervals, epoch_order, rank_positions
from smartpretrain.train.data.stream import ShardStream
from synthetic_shards import write_synthetic_set

SCENARIOS, SHARD_SIZE, SEED, BATCH = 47, 5, 3, 2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ids(batch: list) -> list[str]:
    return [scenario.scenario_id for scenario in batch]


def _stream_rank(rank: int, world: int, port: int, shards: str, folder: str, segment: int, workers: int,
                 batches: int | None) -> None:
    """One rank of one segment: restore every saved rank's state (if any), consume `batches` batches (None: to the
    epoch's end) through a DataLoader with `workers` workers, save this rank's state and what it consumed."""
    import torch.distributed as dist
    from torch.utils.data import DataLoader

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    stream = ShardStream([shards], seed=SEED, batch_size=BATCH)  # rank and world size from torch.distributed
    saved = Path(folder) / f"states-{segment - 1}.json"
    if saved.exists():
        stream.load_state_dict(json.loads(saved.read_text()))
    stream.set_epoch(0)
    loader = DataLoader(stream, batch_size=BATCH, num_workers=workers, collate_fn=_ids)
    got: list[str] = []
    for index, batch in enumerate(loader):
        if batches is not None and index == batches:
            break
        got.extend(batch)
    states: list = [None] * world
    dist.all_gather_object(states, stream.state_dict(taken=len(got)))
    if rank == 0:
        (Path(folder) / f"states-{segment}.json").write_text(json.dumps(states))
    Path(folder, f"seen-{segment}-{rank}.json").write_text(json.dumps(got))
    dist.barrier()
    dist.destroy_process_group()


def _run_ranks(target, world: int, args: tuple, deadline_s: int = 420) -> None:
    context = mp.start_processes(target, args=(world, _free_port(), *args), nprocs=world, join=False,
                                 start_method="spawn")
    for _ in range(deadline_s):
        if context.join(timeout=1):
            return
    for process in context.processes:
        process.kill()
    pytest.fail(f"{world} ranks did not finish within {deadline_s} s")


def test_two_ranks_then_one_then_three_consume_every_scenario_exactly_once(tmp_path: Path) -> None:
    """47 scenarios. 2 ranks (2 workers each) take 3 batches of 2 each (12), 1 rank (no worker) takes 4 batches
    (8), 3 ranks (1 worker each) take the rest: 27 left, 9 each. Every scenario once, none left out (27 divides);
    the order each layout reads is the rest of the one global order (plan.py), checked against the plan."""
    shards = tmp_path / "shards"
    all_ids = write_synthetic_set(shards, SCENARIOS, SHARD_SIZE, codec="none")
    segments = [(2, 2, 3), (1, 0, 4), (3, 1, None)]  # (ranks, workers, batches per rank)
    for segment, (world, workers, batches) in enumerate(segments):
        _run_ranks(_stream_rank, world, (str(shards), str(tmp_path), segment, workers, batches))
    seen = {(segment, rank): json.loads((tmp_path / f"seen-{segment}-{rank}.json").read_text())
            for segment, (world, _, _) in enumerate(segments) for rank in range(world)}
    consumed = [i for ids in seen.values() for i in ids]
    assert Counter(consumed) == Counter(all_ids), "a scenario repeated or left out"
    assert [len(seen[0, r]) for r in range(2)] == [6, 6] and len(seen[1, 0]) == 8
    assert [len(seen[2, r]) for r in range(3)] == [9, 9, 9]  # DDP: equal counts per rank
    # Independently of the stream: the global order, and what each layout must take of what is left of it.
    reference = ShardStream([str(shards)], seed=SEED)
    shard_ids, members = epoch_order(reference.groups, seed=SEED, epoch=0, shuffle_buffer=reference.shuffle_buffer)
    order = [all_ids[SHARD_SIZE * s + m] for s, m in zip(shard_ids.tolist(), members.tolist())]
    done: list[list[int]] = []
    for segment, (world, _, _) in enumerate(segments):
        for rank in range(world):
            expected = [order[p] for p in rank_positions(len(order), rank, world, done)]
            assert seen[segment, rank] == expected[:len(seen[segment, rank])], (segment, rank)
        done = consumed_intervals(len(order), done, [len(seen[segment, r]) for r in range(world)])
    assert done == [[0, SCENARIOS]]
    final = json.loads((tmp_path / "states-2.json").read_text())
    assert all(s["world_size"] == 3 and s["consumed"] == 9 for s in final)


def test_resume_on_another_world_size_leaves_at_most_m_minus_1_out(tmp_path: Path) -> None:
    """In process (no DDP): 2 ranks take 7 each of 47, then 3 ranks take all they are given: 33 left, 11 each, none
    left out; with 1 rank taking 5 in between, 28 left: 9 each and one (the tail of what was left) left out."""
    shards = tmp_path / "shards"
    all_ids = write_synthetic_set(shards, SCENARIOS, SHARD_SIZE, codec="none")

    def segment(world: int, states: list | None, counts: list[int] | None) -> tuple[list[str], list[dict]]:
        got, saved = [], []
        for rank in range(world):
            stream = ShardStream([str(shards)], seed=SEED, rank=rank, world_size=world, batch_size=BATCH)
            if states is not None:
                stream.load_state_dict(json.loads(json.dumps(states)))
            running = iter(stream)
            got += [next(running).scenario_id for _ in range(counts[rank])] if counts else _ids(running)
            saved.append(stream.state_dict())
        return got, saved

    first, states = segment(2, None, [7, 7])
    rest, final = segment(3, states, None)
    assert Counter(first + rest) == Counter(all_ids)
    first, states = segment(2, None, [7, 7])
    middle, states = segment(1, states, [5])
    rest, final = segment(3, states, None)
    consumed = first + middle + rest
    assert len(consumed) == len(set(consumed)) == SCENARIOS - 1 and len(rest) == 27
    left_out = set(all_ids) - set(consumed)
    order_stream = ShardStream([str(shards)], seed=SEED)
    order = _ids(order_stream)  # one rank, one worker: the global order itself
    assert left_out == {[i for i in order if i not in set(first + middle)][-1]}  # the tail of what was left
    # the same world size again: exactly the uninterrupted run's rest, rank by rank
    straight = [_ids(ShardStream([str(shards)], seed=SEED, rank=r, world_size=3)) for r in range(3)]
    _, states = segment(3, None, [4, 4, 4])
    for rank in range(3):
        resumed = ShardStream([str(shards)], seed=SEED, rank=rank, world_size=3)
        resumed.load_state_dict(states)
        assert _ids(resumed) == straight[rank][4:]


def test_persistent_workers_follow_an_elastic_restore(tmp_path: Path) -> None:
    """`share_position` before the workers start, then an elastic `load_state_dict`: the workers' copies must
    read the rest of the order, not the epoch from its start."""
    from torch.utils.data import DataLoader

    shards = tmp_path / "shards"
    write_synthetic_set(shards, 20, SHARD_SIZE, codec="none")
    saved = []
    for rank in range(2):
        stream = ShardStream([str(shards)], seed=SEED, rank=rank, world_size=2, batch_size=BATCH)
        running = iter(stream)
        [next(running) for _ in range(4)]
        saved.append(stream.state_dict())
    stream = ShardStream([str(shards)], seed=SEED, batch_size=BATCH)
    stream.share_position()
    loader = DataLoader(stream, batch_size=BATCH, num_workers=2, collate_fn=_ids, persistent_workers=True)
    whole = [i for batch in loader for i in batch]
    assert len(whole) == 20
    stream.load_state_dict(saved)
    rest = [i for batch in loader for i in batch]
    expected = ShardStream([str(shards)], seed=SEED)
    expected.load_state_dict(saved)
    assert rest == _ids(expected) and len(rest) == 12


def test_states_of_different_runs_or_epochs_are_refused(tmp_path: Path) -> None:
    shards = tmp_path / "shards"
    write_synthetic_set(shards, 20, SHARD_SIZE, codec="none")
    states = []
    for rank in range(2):
        stream = ShardStream([str(shards)], seed=SEED, rank=rank, world_size=2)
        stream.set_epoch(rank)
        states.append(stream.state_dict())
    with pytest.raises(ValueError, match="epoch 1, rank 0's at 0"):
        ShardStream([str(shards)], seed=SEED).load_state_dict(states)
    with pytest.raises(ValueError, match="pass every rank's state"):
        ShardStream([str(shards)], seed=SEED).load_state_dict(states[0])
    with pytest.raises(ValueError, match="seed"):
        ShardStream([str(shards)], seed=SEED + 1, world_size=2, rank=0).load_state_dict(states[0])
    with pytest.raises(ValueError, match="consumed 30 samples of its 10"):
        ShardStream([str(shards)], seed=SEED).load_state_dict([{**states[0], "epoch": 0, "consumed": 30},
                                                                {**states[1], "epoch": 0}])


def _loop_rank(rank: int, world: int, port: int, shards: str, root: str, stop: int | None) -> None:
    """One rank of a tiny pre-training run (resumed when its folder has a checkpoint); records (epoch, scenario id)
    of every scenario its stream hands out."""
    import torch
    from smartpretrain.train.backbones import register
    from smartpretrain.train.tasks.pretrain import PretrainConfig, pretrain
    from tiny_backbone import TinyBackbone

    torch.set_num_threads(1)
    register("tiny", TinyBackbone, {"tiny10": {"history_steps": 10, "embed_dim": 16}})
    seen: list[tuple[int, str]] = []
    plain_iter = ShardStream.__iter__

    def recording(self: ShardStream):
        for item in plain_iter(self):
            seen.append((self.epoch, item.scenario_id))
            yield item

    ShardStream.__iter__ = recording  # type: ignore[method-assign]
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    out = Path(root) / "run"
    config = PretrainConfig(shards=[shards], out=str(out), model="tiny10", epochs=2, batch_size=1, lr=1e-3,
                            workers=0, checkpoint_every=100, log_every=1, device="cpu", seed=5)
    resume = out if (out / "checkpoints").is_dir() else None
    summary = pretrain(config, resume=resume, stop_after_steps=stop, progress=False)
    Path(root, f"loop-{world}-{rank}.json").write_text(json.dumps({"seen": seen, "summary": summary}))
    os._exit(0)


def test_training_loop_resumes_on_another_world_size(run_shards: Path, tmp_path: Path) -> None:
    """10 scenarios, batch 1, 2 epochs: 2 ranks plan 5 steps an epoch, 10 in all. 2 ranks stop after 2 steps (4
    scenarios), 1 rank after 3 more (3), 3 ranks finish the run: epoch 0's last 3 (one each), then epoch 1. Epoch 0
    gives every scenario exactly once; the run keeps its 10 steps; the 3-rank part continues from step 5."""
    from smartpretrain.schema.shards import iter_scenarios

    all_ids = sorted(s.scenario.scenario_id for s in iter_scenarios(run_shards))
    for world, stop in ((2, 2), (1, 3), (3, None)):
        _run_ranks(_loop_rank, world, (str(run_shards), str(tmp_path), stop))
    parts = {(world, rank): json.loads((tmp_path / f"loop-{world}-{rank}.json").read_text())
             for world in (2, 1, 3) for rank in range(world)}
    epoch0 = [i for part in parts.values() for e, i in part["seen"] if e == 0]
    assert sorted(epoch0) == all_ids, "epoch 0 repeated or left out a scenario across 2 -> 1 -> 3 ranks"
    assert [len(parts[2, r]["seen"]) for r in range(2)] == [2, 2] and len(parts[1, 0]["seen"]) == 3
    last = parts[3, 0]["summary"]
    assert last["finished"] and last["steps"] == last["total_steps"] == 10
    for rank in range(3):  # 5 steps on 3 ranks: epoch 0's rest (one each), then 4 of epoch 1's 3 per rank...
        epochs = [e for e, _ in parts[3, rank]["seen"]]
        assert epochs[0] == 0 and epochs[1:4] == [1, 1, 1], epochs
    epoch1 = [i for r in range(3) for e, i in parts[3, r]["seen"] if e == 1]
    assert len(epoch1) == len(set(epoch1)) == 9  # a fresh epoch on 3 ranks: 3 each, one left out
    assert np.all([parts[3, r]["summary"]["world_size"] == 3 for r in range(3)])
