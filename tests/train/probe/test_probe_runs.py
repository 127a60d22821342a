"""Probes during pre-training (`--probe-every`) and `sp-train probe` on what a run leaves (folder, checkpoint,
exported encoder, random baseline): the same encoder gives the same numbers by every path."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from smartpretrain.convert.argoverse2.discover import discover
from smartpretrain.convert.argoverse2.write import write_sample
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.writer import convert_split
from smartpretrain.train.backbones import register
from smartpretrain.train.cli import app
from smartpretrain.train.tasks.pretrain import PretrainConfig, pretrain
from tiny_backbone import TinyBackbone
from typer.testing import CliRunner

register("probe-tiny", TinyBackbone, {"probe-tiny10": {"history_steps": 10, "embed_dim": 16, "future_steps": 30}})


@pytest.fixture(scope="module")
def sets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("probe-runs")
    out = {}
    for split, n, seed in (("train", 8, 5), ("val", 8, 905)):
        write_sample(root / "raw" / split, n, seed=seed, split=split, progress=False)
        items = discover(root / "raw" / split)[split]
        convert_split(items, root / split, split, ConvertConfig("argoverse2", shard_size=4, track_filter="all"),
                      progress=False)
        out[split] = str(root / split)
    return out


@pytest.fixture(scope="module")
def probed_run(sets: dict[str, str], tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("probed") / "run"
    pretrain(PretrainConfig(shards=[sets["train"]], out=str(run), model="probe-tiny10", epochs=3, batch_size=4,
                            lr=3e-3, workers=0, device="cpu", log_every=1, checkpoint_every=100, probe_every=2,
                            probe_shards=[sets["val"]], probe_scenarios=8, probe_batch_size=4),
             progress=False, tensorboard=True)
    return run


def rows(run: Path) -> list[dict[str, str]]:
    with (run / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def test_probes_are_logged_at_step_zero_every_n_and_at_the_end(probed_run: Path) -> None:
    table = rows(probed_run)
    probed = [r for r in table if r["probe/retrieval_top1"]]
    assert [int(r["step"]) for r in probed] == [0, 2, 4, 6]  # 8 scenarios, batch 4, 3 epochs: 6 steps
    trained = [r for r in table if r["loss"]]
    assert [int(r["step"]) for r in trained] == [1, 2, 3, 4, 5, 6]  # training rows unharmed by the probe rows
    for r in probed:
        assert 0 <= float(r["probe/retrieval_top1"]) <= 1 and float(r["probe/retrieval_chance_top1"]) > 0
        assert float(r["probe/cv_ade"]) > 0 and float(r["probe/effective_rank"]) > 0
    # the encoder trains: its probe at the end differs from the one at step 0
    assert probed[0]["probe/probe_ade"] != probed[-1]["probe/probe_ade"]
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(probed_run / "tensorboard"))
    events.Reload()
    steps = [e.step for e in events.Scalars("probe/retrieval_top1")]
    assert steps == [0, 2, 4, 6]


def test_cli_probe_of_the_run_matches_its_last_logged_probe(probed_run: Path, sets: dict[str, str],
                                                            tmp_path: Path) -> None:
    last = [r for r in rows(probed_run) if r["probe/retrieval_top1"]][-1]
    runner = CliRunner()
    result = runner.invoke(app, ["probe", str(probed_run), "--shards", sets["val"], "--branch", "online",
                                 "--scenarios", "8", "--batch-size", "4", "--out", str(tmp_path / "p.json")])
    assert result.exit_code == 0, result.output
    assert "top-1" in result.output and "constant velocity" in result.output and "effective rank" in result.output
    values = json.loads((tmp_path / "p.json").read_text())
    for name in ("retrieval_top1", "retrieval_top5", "probe_ade", "cv_ade", "effective_rank", "mean_pairwise_cos"):
        assert values[name] == pytest.approx(float(last[f"probe/{name}"]), abs=2e-6), name
    # the same encoder through an exported file
    encoder = tmp_path / "encoder.pt"
    assert runner.invoke(app, ["export-encoder", str(probed_run), "--out", str(encoder), "--branch",
                               "online"]).exit_code == 0
    again = runner.invoke(app, ["probe", str(encoder), "--shards", sets["val"], "--scenarios", "8",
                                "--batch-size", "4", "--out", str(tmp_path / "e.json")])
    assert again.exit_code == 0, again.output
    assert json.loads((tmp_path / "e.json").read_text())["probe_ade"] == pytest.approx(values["probe_ade"])
    # the random baseline is step 0 of the run: same preset, same seed as the run's weights
    base = runner.invoke(app, ["probe", "--model", "probe-tiny10", "--seed", "0", "--shards", sets["val"],
                               "--scenarios", "8", "--batch-size", "4", "--out", str(tmp_path / "b.json")])
    assert base.exit_code == 0, base.output
    assert "random initialisation" in base.output


def test_cli_probe_errors_are_clear(sets: dict[str, str], tmp_path: Path) -> None:
    runner = CliRunner(env={"COLUMNS": "400"})
    missing = runner.invoke(app, ["probe", str(tmp_path / "nope"), "--shards", sets["val"]])
    assert missing.exit_code == 1 and "nope: no such run folder" in missing.output
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    bad = runner.invoke(app, ["probe", str(junk), "--shards", sets["val"]])
    assert bad.exit_code == 1 and "junk.pt: neither a SmartPretrain encoder file nor" in bad.output
    nothing = runner.invoke(app, ["probe", "--shards", sets["val"]])
    assert nothing.exit_code == 2 and "--model" in nothing.output
    no_val = runner.invoke(app, ["pretrain", "--shards", sets["train"], "--out", str(tmp_path / "r"), "--model",
                                 "probe-tiny10", "--probe-every", "2", "--no-progress"])
    assert no_val.exit_code == 2 and "--probe-shards" in no_val.output
