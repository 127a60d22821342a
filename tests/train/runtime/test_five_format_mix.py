"""A pre-training run mixing generated AV2, Lyft and INTERACTION shards in one stream: sets of three lengths (AV2's
110 steps, Lyft's 150-step benchmark cut converted with `--horizon 150`, INTERACTION's 40-step cases) with a
20-step window, so INTERACTION's cases hold exactly one window pair (t = 0, t' = 20). Every source's TCL, TRL and
loss is logged in metrics.csv with finite values, and INTERACTION's agent count over the epoch equals a count made
from the shards themselves (its one pair is known: the agents valid on all 40 steps)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.interaction.layout import discover as discover_interaction
from smartpretrain.convert.interaction.write import write_recordings
from smartpretrain.convert.lyft.write import write_sample as write_lyft
from smartpretrain.convert.lyft.zarr_source import discover as discover_lyft
from smartpretrain.convert.writer import convert_split
from smartpretrain.train.backbones import register
from smartpretrain.train.data.stream import ShardStream
from smartpretrain.train.tasks.pretrain import PretrainConfig, pretrain
from tiny_backbone import TinyBackbone

register("tiny", TinyBackbone, {"tiny10": {"history_steps": 10, "embed_dim": 16}})
HISTORY = 20
SOURCES = ("argoverse2", "lyft", "interaction")


@pytest.fixture(scope="module")
def lyft_and_interaction(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """3 generated Lyft scenes (benchmark cut, `--horizon 150`) and 8 generated INTERACTION cases, in shards of 4."""
    root = tmp_path_factory.mktemp("lyft-interaction")
    zarr_path, map_path, _ = write_lyft(root / "lyft", 3, 21, progress=False)
    lyft = ConvertConfig("lyft", horizon=150, map_path=str(map_path), shard_size=4)
    convert_split(discover_lyft(zarr_path)["train"], root / "shards" / "lyft", "train", lyft, progress=False)
    write_recordings(root / "interaction", 8, 22, progress=False)
    convert_split(discover_interaction(root / "interaction")["recorded"], root / "shards" / "interaction",
                  "recorded", ConvertConfig("interaction", shard_size=4), progress=False)
    return {"lyft": root / "shards" / "lyft", "interaction": root / "shards" / "interaction"}


def test_a_run_over_av2_lyft_and_interaction_logs_each_source_s_losses(
        run_shards: Path, lyft_and_interaction: dict[str, Path], tmp_path: Path) -> None:
    lengths = {name: {s.num_native_steps for s in ShardStream([str(path)], shuffle_buffer=1)}
               for name, path in {"argoverse2": run_shards, **lyft_and_interaction}.items()}
    assert lengths == {"argoverse2": {110}, "lyft": {150}, "interaction": {40}}  # three horizons in one stream
    interaction_agents = sum(int(s.valid[:, :s.num_native_steps].all(axis=1).sum())
                             for s in ShardStream([str(lyft_and_interaction["interaction"])], shuffle_buffer=1))
    run = tmp_path / "run"
    config = PretrainConfig(shards=[str(run_shards), *(str(p) for p in lyft_and_interaction.values())],
                            out=str(run), model="tiny10", history_steps=HISTORY, epochs=1, batch_size=4, lr=1e-3,
                            workers=0, checkpoint_every=100, log_every=1, device="cpu", seed=3, shuffle_buffer=8)
    summary = pretrain(config, progress=False, tensorboard=False)
    assert summary["skipped"] == {}  # every INTERACTION case (2H = 40 steps) gave its pair
    with (run / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == summary["steps"] >= 5
    for dataset in SOURCES:
        present = [r for r in rows if r[f"count/{dataset}"] != ""]
        assert present, f"no step trained on {dataset}"
        for r in present:
            for term in ("tcl", "trl", "loss"):
                assert math.isfinite(float(r[f"{term}/{dataset}"])), (dataset, term, r["step"])
            assert float(r[f"trl/{dataset}"]) > 0.0
    assert sum(float(r["count/interaction"]) for r in rows if r["count/interaction"] != "") == interaction_agents
