"""Inputs `eval`, `finetune` and `probe` cannot use end with one `error:` line naming the file and the reason (not a
traceback), and options that would be ignored are refused, naming both values: an empty set, a pre-training run,
a checkpoint of another model, a truncated encoder file, `--model` beside an encoder file of another model."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from smartpretrain.train.backbones import register
from smartpretrain.train.cli import app
from smartpretrain.train.tasks.finetune import FinetuneConfig, finetune
from smartpretrain.train.tasks.pretrain import PretrainConfig, pretrain
from tiny_backbone import TinyBackbone
from typer.testing import CliRunner, Result

# the same "tiny" family as the other test modules (equal registrations are one), and a second family for tiny12
register("tiny", TinyBackbone, {"tiny10": {"history_steps": 10, "embed_dim": 16}})
register("tiny_other", TinyBackbone, {"tiny12": {"history_steps": 12, "embed_dim": 16}})


def sp_train(*args: str | Path) -> Result:
    return CliRunner(env={"COLUMNS": "400"}).invoke(app, [str(a) for a in args])


def error_line(result: Result, code: int = 1) -> str:
    assert result.exit_code == code and "Traceback" not in result.output, result.output
    lines = [line for line in result.stderr.strip().splitlines() if line.startswith("error: ")]
    assert len(lines) == 1, result.stderr
    return lines[0]


@pytest.fixture(scope="module")
def made(run_shards: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("task-errors")
    common = dict(shards=[str(run_shards)], batch_size=2, max_steps=1, workers=0, device="cpu")
    for name, model in (("tiny10", "tiny10"), ("tiny12", "tiny12")):
        finetune(FinetuneConfig(out=str(root / name), model=model, **common), progress=False)  # type: ignore[arg-type]
    pretrain(PretrainConfig(out=str(root / "pre"), model="tiny10", **common), progress=False)  # type: ignore[arg-type]
    result = sp_train("export-encoder", root / "pre", "--out", root / "encoder.pt")
    assert result.exit_code == 0, result.output
    empty = root / "empty"
    empty.mkdir()
    manifest = json.loads((run_shards / "manifest.json").read_text())
    manifest.update(shards=[], counts={"found": 0, "written": 0, "skipped": 0})
    (empty / "manifest.json").write_text(json.dumps(manifest))
    return {**{name: root / name for name in ("tiny10", "tiny12", "pre")}, "encoder": root / "encoder.pt",
            "empty": empty, "root": root}


def test_eval_errors_are_one_line(made: dict[str, Path], run_shards: Path, tmp_path: Path) -> None:
    line = error_line(sp_train("eval", made["tiny10"], "--shards", made["empty"], "--no-progress"))
    assert line == f"error: {made['empty']}: no scenario to score (the set is empty)"
    line = error_line(sp_train("eval", made["pre"], "--shards", run_shards, "--no-progress"))
    assert line.startswith(f"error: {made['pre']}: a 'pretrain' run; evaluate a fine-tuning run")

    swapped = tmp_path / "swapped"
    shutil.copytree(made["tiny10"], swapped)
    for name in ("last.pt", "step-000001.pt"):
        shutil.copyfile(made["tiny12"] / "checkpoints" / name, swapped / "checkpoints" / name)
    line = error_line(sp_train("eval", swapped, "--shards", run_shards, "--no-progress"))
    assert line == (f"error: {swapped}: its checkpoint (step 1) holds a tiny12 model, its config.json names tiny10: "
                    f"the checkpoint comes from another run")
    state = torch.load(swapped / "checkpoints" / "last.pt", weights_only=True)
    del state["model_name"]  # a checkpoint that does not say which model it holds: its tensors do not fit
    torch.save(state, swapped / "checkpoints" / "last.pt")
    line = error_line(sp_train("eval", swapped, "--shards", run_shards, "--no-progress"))
    assert line.startswith(f"error: {swapped}: its checkpoint (step 1) does not fit the tiny10 model its config.json "
                           f"names: Error(s) in loading state_dict")


def test_finetune_init_errors_and_the_model_it_builds(made: dict[str, Path], run_shards: Path,
                                                      tmp_path: Path) -> None:
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(made["encoder"].read_bytes()[:300])
    args = ["--shards", run_shards, "--max-steps", "1", "--batch-size", "2", "--workers", "0", "--device", "cpu",
            "--no-progress", "--no-tensorboard"]
    line = error_line(sp_train("finetune", "--init", truncated, "--out", tmp_path / "a", *args))
    assert line.startswith(f"error: {truncated}: not a readable encoder file (truncated or damaged?)")

    # another --model than the encoder's: refused, naming both (it used to build the encoder's silently)
    result = sp_train("finetune", "--init", made["encoder"], "--model", "tiny12", "--out", tmp_path / "b", *args)
    assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    assert f"Invalid value for --model: tiny12, but --init {made['encoder']} holds a tiny10 encoder" in result.output
    with pytest.raises(ValueError, match="holds a tiny10 encoder and --model is tiny12"):  # and from code
        finetune(FinetuneConfig(shards=[str(run_shards)], out=str(tmp_path / "c"), model="tiny12",
                                init=str(made["encoder"]), max_steps=1, workers=0, device="cpu"), progress=False)
    assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()
    # no --model: the encoder's, said so
    result = sp_train("finetune", "--init", made["encoder"], "--out", tmp_path / "d", *args)
    assert result.exit_code == 0, result.output
    assert f"init from {made['encoder']} (a tiny10 encoder, H=10): " in result.stdout
    assert json.loads((tmp_path / "d" / "config.json").read_text())["model"] == "tiny10"


def test_probe_model_must_be_the_runs_own(made: dict[str, Path], run_shards: Path) -> None:
    line = error_line(sp_train("probe", made["encoder"], "--shards", run_shards, "--model", "tiny12",
                               "--scenarios", "4"))
    assert line == (f"error: --model tiny12, but {made['encoder']} holds a tiny10 encoder: --model only names the "
                    f"backbone of the random baseline (no RUN); leave it out, or give --model tiny10")
    line = error_line(sp_train("probe", made["pre"], "--shards", run_shards, "--model-option", "hidden=64",
                               "--scenarios", "4"))
    assert line.startswith("error: --model-option hidden=64: ") and "only describe the random baseline" in line
    same = sp_train("probe", made["encoder"], "--shards", run_shards, "--model", "tiny10", "--scenarios", "4",
                    "--batch-size", "2")
    assert same.exit_code == 0, same.output
