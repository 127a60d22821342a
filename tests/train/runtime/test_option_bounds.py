"""Option values no run can use are refused where they are read — the command line, a `--config` file, a config
built in code — naming the option and the bound, before any work (a checkpoint every 0 steps used to end in a
ZeroDivisionError after step 1, a batch of 0 scenarios or a negative seed deep inside the loader)."""

from __future__ import annotations

from pathlib import Path

import pytest
from smartpretrain.train.cli import app
from smartpretrain.train.runtime.options import OptionError
from smartpretrain.train.tasks.configs import FinetuneConfig, PretrainConfig
from typer.testing import CliRunner, Result

BAD = [("--checkpoint-every", "0", "checkpoint_every must be >= 1"), ("--log-every", "0", "log_every must be >= 1"),
       ("--batch-size", "0", "batch_size must be >= 1"), ("--workers", "-1", "workers must be >= 0"),
       ("--seed", "-5", "seed must be >= 0"), ("--max-steps", "0", "max_steps must be >= 1"),
       ("--epochs", "0", "epochs must be >= 1"), ("--lr", "-0.1", "lr must be >= 0"),
       ("--on-nonfinite", "ignore", "on_nonfinite must be one of stop, skip")]


def sp_train(*args: str | Path) -> Result:
    return CliRunner(env={"COLUMNS": "400"}).invoke(app, [str(a) for a in args])


@pytest.mark.parametrize("command", ["pretrain", "finetune"])
@pytest.mark.parametrize(("flag", "value", "message"), BAD)
def test_a_bad_value_on_the_command_line_is_a_usage_error_naming_it(command: str, flag: str, value: str,
                                                                     message: str, tmp_path: Path) -> None:
    result = sp_train(command, "--shards", tmp_path, "--out", tmp_path / "run", flag, value, "--no-progress")
    assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    assert f"Error: Invalid value for {flag}: {message}" in result.output
    assert not (tmp_path / "run").exists()  # refused before any work


def test_a_bad_value_in_a_config_file_or_in_code_is_refused(tmp_path: Path) -> None:
    toml = tmp_path / "run.toml"
    toml.write_text(f'[data]\nshards = ["{tmp_path}"]\n[runtime]\ncheckpoint_every = 0\n')
    result = sp_train("pretrain", "--config", toml, "--no-progress")
    assert result.exit_code == 2 and "checkpoint_every must be >= 1, got 0" in result.output, result.output
    with pytest.raises(OptionError, match="log_every must be >= 1, got 0"):
        PretrainConfig(shards=["x"], log_every=0)
    with pytest.raises(OptionError, match="seed must be >= 0, got -5"):
        FinetuneConfig(shards=["x"], seed=-5)
    with pytest.raises(OptionError, match="on_nonfinite must be one of stop, skip"):
        FinetuneConfig(shards=["x"], on_nonfinite="ignore")
    PretrainConfig(shards=["x"], workers=0, seed=0, probe_every=0)  # the bounds themselves are fine
