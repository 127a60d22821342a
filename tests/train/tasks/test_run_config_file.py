"""One config for a run: `--config run.toml` (options grouped by concern) or a run folder's config.json takes every
option, flags override it, a run's config.json given back repeats the run; the old flat config.json of earlier
runs still resumes; mistakes in a file are one message naming the file, the option and where it belongs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from smartpretrain.train.backbones import register
from smartpretrain.train.cli import app
from smartpretrain.train.runtime.precision import Precision
from smartpretrain.train.tasks.configs import PretrainConfig
from tiny_backbone import TinyBackbone
from typer.testing import CliRunner

register("tiny", TinyBackbone, {"tiny10": {"history_steps": 10, "embed_dim": 16}})
RUNNER = CliRunner(env={"COLUMNS": "400"})
QUICK = ["--max-steps", "2", "--batch-size", "2", "--workers", "0", "--device", "cpu", "--no-progress",
         "--no-tensorboard", "--log-every", "1"]


def invoke(*args: str | Path) -> str:
    result = RUNNER.invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result.output


def stored(run: Path) -> dict:
    return json.loads((run / "config.json").read_text())


def without_out(config: dict) -> dict:
    return {k: v for k, v in config.items() if k != "out"}


def test_a_run_config_json_given_back_repeats_the_run(run_shards: Path, tmp_path: Path) -> None:
    first, again = tmp_path / "first", tmp_path / "again"
    invoke("pretrain", "--shards", run_shards, "--out", first, "--model", "tiny10", "--no-tcl", "--tau", "0.2",
           "--unordered", "--model-option", "hidden=24", "--warmup-steps", "1", "--seed", "4", *QUICK)
    invoke("pretrain", "--config", first / "config.json", "--out", again)
    assert without_out(stored(again)) == without_out(stored(first))
    assert stored(again)["out"] == str(again) and stored(first)["tcl"] is False and stored(first)["ordered"] is False
    # and a fine-tuning run, from that encoder
    invoke("export-encoder", first, "--out", tmp_path / "encoder.pt")
    tuned, retuned = tmp_path / "tuned", tmp_path / "retuned"
    invoke("finetune", "--shards", run_shards, "--out", tuned, "--init", tmp_path / "encoder.pt", "--lr", "3e-4",
           *QUICK)
    invoke("finetune", "--config", tuned / "config.json", "--out", retuned)
    assert without_out(stored(retuned)) == without_out(stored(tuned))
    assert stored(tuned)["model_options"] == {"hidden": 24}  # the encoder file's options


RUN_TOML = """
[data]
shards = ["{shards}"]
workers = 0
[model]
model = "tiny10"
model_options = {{ hidden = 24 }}
[objective]
objective = "smartpretrain"
tau = 0.2
tcl = false
[optimiser]
max_steps = 2
batch_size = 2
warmup_steps = 1
[runtime]
out = "{out}"
device = "cpu"
log_every = 1
seed = 4
"""


def test_a_grouped_toml_is_the_same_run_as_its_flags_and_flags_override_it(run_shards: Path,
                                                                          tmp_path: Path) -> None:
    toml = tmp_path / "run.toml"
    toml.write_text(RUN_TOML.format(shards=run_shards, out=tmp_path / "from-file"))
    by_flags = tmp_path / "by-flags"
    invoke("pretrain", "--shards", run_shards, "--out", by_flags, "--model", "tiny10", "--no-tcl", "--tau", "0.2",
           "--model-option", "hidden=24", "--warmup-steps", "1", "--seed", "4", *QUICK)
    invoke("pretrain", "--config", toml, "--no-progress", "--no-tensorboard")
    assert without_out(stored(tmp_path / "from-file")) == without_out(stored(by_flags))
    overridden = tmp_path / "overridden"
    invoke("pretrain", "--config", toml, "--out", overridden, "--tau", "0.3", "--tcl", "--batch-size", "3",
           "--no-progress", "--no-tensorboard")
    config = stored(overridden)
    assert (config["tau"], config["tcl"], config["batch_size"], config["lam"]) == (0.3, True, 3, 1.0)
    assert config["max_steps"] == 2 and config["model_options"] == {"hidden": 24}  # the rest from the file


@pytest.mark.parametrize("text,message", [
    ('[data]\nlr = 0.1\n', "lr is in [data]; it belongs in [optimiser]"),
    ('[optimiser]\nlrr = 0.1\n', "unknown option lrr for sp-train pretrain"),
    ('[optimiser]\nbatch_size = "big"\n', "batch_size = 'big': expected an integer"),
    ('[objective]\nssl_variant = "mine"\n', "ssl_variant must be one of paper, released, got 'mine'"),
    ('[objective]\nobjective = "nope"\n', "one of mae, smartpretrain, got 'nope'"),
    ('[data\n', "not valid TOML"),
])
def test_mistakes_in_a_config_file_name_it(text: str, message: str, run_shards: Path, tmp_path: Path) -> None:
    toml = tmp_path / "bad.toml"
    toml.write_text(f'shards = ["{run_shards}"]\nmodel = "tiny10"\n' + text)
    bounded = ["--max-steps", "1", "--workers", "0", "--device", "cpu", "--no-progress"]  # should a mistake pass
    result = RUNNER.invoke(app, ["pretrain", "--config", str(toml), "--out", str(tmp_path / "run"), *bounded])
    assert result.exit_code == 2 and message in result.output, result.output
    assert "Traceback" not in result.output and not (tmp_path / "run").exists()


def test_another_objectives_options_are_refused_as_flags_and_ignored_with_a_warning_in_files(
        run_shards: Path, tmp_path: Path) -> None:
    flag = RUNNER.invoke(app, ["pretrain", "--shards", str(run_shards), "--out", str(tmp_path / "a"), "--objective",
                               "mae", "--model", "forecast_mae32", "--tau", "0.1", *QUICK])
    assert flag.exit_code == 2 and "--tau" in flag.output and "objective smartpretrain" in flag.output
    toml = tmp_path / "mixed.toml"
    toml.write_text(f'shards = ["{run_shards}"]\nmodel = "tiny10"\n[objective]\nmae_lane_mask_ratio = 0.7\n')
    run = tmp_path / "b"
    result = RUNNER.invoke(app, ["pretrain", "--config", str(toml), "--out", str(run), *QUICK])
    assert result.exit_code == 0, result.output
    assert "mae_lane_mask_ratio is an option of another objective, not of smartpretrain: ignored" in result.output
    assert "mae_lane_mask_ratio" not in stored(run)


def test_an_old_flat_config_json_with_both_objectives_options_still_resumes(run_shards: Path,
                                                                           tmp_path: Path) -> None:
    """Runs before objectives were plug-ins stored every field of both objectives; a resume must read them."""
    run = tmp_path / "old"
    invoke("pretrain", "--shards", run_shards, "--out", run, "--model", "tiny10", "--stop-after-steps", "1",
           "--lam", "0.5", "--max-steps", "3", "--batch-size", "2", "--workers", "0", "--device", "cpu",
           "--no-progress", "--no-tensorboard")
    config = stored(run)
    old = {**config, "mae_agent_mask_ratio": 0.5, "mae_lane_mask_ratio": 0.5, "mae_loss_weights": [1.0, 1.0, 0.35]}
    del old["grad_clip_norm"]  # a key added later, absent from older runs
    (run / "config.json").write_text(json.dumps(old, indent=2))
    assert PretrainConfig.from_run(run).objective_options["lam"] == 0.5
    out = invoke("pretrain", "--resume", run)
    assert json.loads(out[out.index("{"):])["steps"] == 3


def test_grad_clip_norm_reaches_the_step(run_shards: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    norms: list[float] = []
    clip = Precision.clip_grad_norm

    def spy(self: Precision, optimizer: object, max_norm: float) -> object:
        norms.append(max_norm)
        return clip(self, optimizer, max_norm)

    monkeypatch.setattr(Precision, "clip_grad_norm", spy)
    run = tmp_path / "clipped"
    invoke("pretrain", "--shards", run_shards, "--out", run, "--model", "tiny10", "--grad-clip-norm", "0.5", *QUICK)
    assert stored(run)["grad_clip_norm"] == 0.5 and norms == [0.5, 0.5]
    norms.clear()
    invoke("pretrain", "--shards", run_shards, "--out", tmp_path / "unclipped", "--model", "tiny10", *QUICK)
    assert norms == [] and stored(tmp_path / "unclipped")["grad_clip_norm"] is None  # tiny's recipe: none


def test_help_groups_the_options_by_concern() -> None:
    text = RUNNER.invoke(app, ["pretrain", "--help"]).output
    sections = [line for line in text.splitlines() if line and not line.startswith(" ") and line.endswith(":")]
    assert sections[-8:] == ["Data:", "Model:", "Objective:", "Objective mae:", "Objective smartpretrain:",
                             "Optimiser:", "Runtime:", "Probes:"]
    assert text.index("--grad-clip-norm") > text.index("Optimiser:") > text.index("--tau")
    flat = " ".join(text.split())
    assert "[default: 32]" in flat and "[default: 0.07]" in flat
