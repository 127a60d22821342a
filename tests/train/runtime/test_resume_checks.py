"""A resume continues the run in the folder given (a copied run leaves its original alone, a moved one resumes where
it is), on the same shard contents (re-converted shards are refused, moved ones are fine) and with the options it
was started with (one given again with another value is refused, naming it and both values, unless it may change
on a resume)."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest
from smartpretrain.convert.argoverse2.discover import discover
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.writer import convert_split
from smartpretrain.train.backbones import register
from smartpretrain.train.cli import app
from smartpretrain.train.runtime.run_folder import read_checkpoint
from smartpretrain.train.tasks.pretrain import PretrainConfig, pretrain
from tiny_backbone import TinyBackbone
from typer.testing import CliRunner, Result

register("tiny", TinyBackbone, {"tiny10": {"history_steps": 10, "embed_dim": 16}})


def sp_train(*args: str | Path) -> Result:
    return CliRunner(env={"COLUMNS": "400"}).invoke(app, [str(a) for a in args])


def start(shards: Path, out: Path, steps_now: int = 2) -> None:
    """A 5-step tiny run stopped after `steps_now` steps (checkpoint and row every step)."""
    result = sp_train("pretrain", "--shards", shards, "--out", out, "--model", "tiny10", "--batch-size", "2",
                      "--max-steps", "5", "--workers", "0", "--device", "cpu", "--seed", "5", "--log-every", "1",
                      "--checkpoint-every", "1", "--no-progress", "--no-tensorboard", "--stop-after-steps",
                      str(steps_now))
    assert result.exit_code == 0, result.output


def rows(run: Path) -> list[int]:
    with (run / "metrics.csv").open() as f:
        return [int(r["step"]) for r in csv.DictReader(f)]


def one_line(result: Result, code: int = 1) -> str:
    assert result.exit_code == code and "Traceback" not in result.output, result.output
    (line,) = [line for line in result.output.strip().splitlines() if "rror" in line]
    return line


def test_a_copied_run_resumes_into_the_copy_and_a_moved_one_where_it_is(run_shards: Path, tmp_path: Path) -> None:
    original = tmp_path / "a"
    start(run_shards, original)
    copy = tmp_path / "b"
    shutil.copytree(original, copy)
    resumed = sp_train("pretrain", "--resume", copy, "--no-progress", "--no-tensorboard")
    assert resumed.exit_code == 0, resumed.output
    assert f"note: {copy} was started as {original}; resuming it here" in resumed.stderr
    assert read_checkpoint(copy / "checkpoints" / "last.pt")["step"] == 5 and rows(copy) == [1, 2, 3, 4, 5]
    # the original is untouched: its last checkpoint and its rows are those it stopped with
    assert read_checkpoint(original / "checkpoints" / "last.pt")["step"] == 2 and rows(original) == [1, 2]
    assert not (original / "checkpoints" / "step-000003.pt").exists()
    assert json.loads((copy / "config.json").read_text())["out"] == str(copy)
    assert json.loads((original / "config.json").read_text())["out"] == str(original)

    moved = tmp_path / "c"
    original.rename(moved)  # `mv a c`: its config.json still says a
    resumed = sp_train("pretrain", "--resume", moved / "checkpoints" / "last.pt", "--no-progress", "--no-tensorboard")
    assert resumed.exit_code == 0, resumed.output
    assert read_checkpoint(moved / "checkpoints" / "last.pt")["step"] == 5 and not original.exists()

    elsewhere = sp_train("pretrain", "--resume", copy, "--out", tmp_path / "d", "--no-progress")
    assert elsewhere.exit_code == 2 and "a resumed run is continued in its own folder" in elsewhere.output


def test_the_library_resumes_into_the_folder_of_resume_too(run_shards: Path, tmp_path: Path) -> None:
    original = tmp_path / "a"
    start(run_shards, original)
    copy = tmp_path / "b"
    shutil.copytree(original, copy)
    config = PretrainConfig.from_run(copy)  # its out names the original
    assert config.out == str(original)
    summary = pretrain(config, resume=copy, progress=False)
    assert summary["steps"] == 5 and read_checkpoint(copy / "checkpoints" / "last.pt")["step"] == 5
    assert read_checkpoint(original / "checkpoints" / "last.pt")["step"] == 2 and rows(original) == [1, 2]


def convert(items: list, dest: Path, shard_size: int) -> Path:
    convert_split(items, dest, "train", ConvertConfig("argoverse2", shard_size=shard_size), progress=False)
    return dest


def test_resume_refuses_shards_reconverted_in_place_and_takes_moved_ones(run_shards: Path, tmp_path: Path) -> None:
    items = discover(run_shards.parent / "raw" / "train")["train"]
    shards = convert(items, tmp_path / "shards", 3)
    run = tmp_path / "run"
    start(shards, run)
    manifest = shards / "manifest.json"

    shutil.rmtree(shards)
    convert(items, shards, 4)  # the same scenarios, another shard size: another epoch order
    line = one_line(sp_train("pretrain", "--resume", run, "--no-progress"))
    assert f"shard set {manifest} (argoverse2/train): 10 scenarios in 4 shards (digest " in line
    assert "at the checkpoint, 10 scenarios in 3 shards (digest " in line and "the shards changed since step 2" in line

    shutil.rmtree(shards)
    convert(items[:8], shards, 4)  # fewer scenarios
    line = one_line(sp_train("pretrain", "--resume", run, "--no-progress"))
    assert "10 scenarios in 4 shards" in line and "8 scenarios in 2 shards" in line
    assert read_checkpoint(run / "checkpoints" / "last.pt")["step"] == 2  # nothing trained

    shutil.rmtree(shards)
    convert(items, tmp_path / "moved", 3)  # the original contents, elsewhere: given on the command line
    resumed = sp_train("pretrain", "--resume", run, "--shards", tmp_path / "moved", "--no-progress",
                       "--no-tensorboard")
    assert resumed.exit_code == 0, resumed.output
    assert read_checkpoint(run / "checkpoints" / "last.pt")["step"] == 5
    assert json.loads((run / "config.json").read_text())["shards"] == [str(tmp_path / "moved")]


@pytest.mark.parametrize(("flag", "value"), [("--batch-size", 4), ("--max-steps", 9), ("--lr", 0.5), ("--seed", 6),
                                           ("--tau", 0.5)])
def test_an_option_given_again_with_another_value_is_refused(run_shards: Path, tmp_path: Path, flag: str,
                                                             value: float) -> None:
    run = tmp_path / "run"
    start(run_shards, run)
    stored = json.loads((run / "config.json").read_text())[flag[2:].replace("-", "_")]
    assert stored != value
    line = one_line(sp_train("pretrain", "--resume", run, flag, value, "--no-progress"))
    assert f"--resume {run}: {flag} {value!r} (the run has {stored!r}): a resumed run keeps the options it was " \
           f"started with" in line
    assert read_checkpoint(run / "checkpoints" / "last.pt")["step"] == 2 and rows(run) == [1, 2]


def test_the_same_value_or_a_resumable_option_is_taken(run_shards: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    start(run_shards, run)
    resumed = sp_train("pretrain", "--resume", run, "--batch-size", "2", "--max-steps", "5", "--workers", "1",
                       "--log-every", "2", "--no-progress", "--no-tensorboard")
    assert resumed.exit_code == 0, resumed.output
    config = json.loads((run / "config.json").read_text())
    assert (config["workers"], config["log_every"], config["batch_size"]) == (1, 2, 2)
    assert rows(run) == [1, 2, 4, 5]  # rows every 2 steps from the resume on (and the last step)
