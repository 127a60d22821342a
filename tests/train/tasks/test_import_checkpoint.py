"""`sp-train import-checkpoint`: the golden files' official-named weights saved as the official repositories save
them (a Lightning checkpoint, a bare state dict, the released SmartPretrain pre-training layout), imported, and the
run folder read back by eval's own loader: its weights are the official ones mapped, and the network gives the
official outputs (QCNet's polygon embeddings in float64 against the golden file). HiVT's import then goes through
`sp-train eval`, `predict` and `finetune --init RUN`. Bad checkpoints and --out folders fail with one line, and
leave nothing behind."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from qcnet_golden import load_golden, official_weights, sample_of
from smartpretrain.train.backbones.hivt.official import OFFICIAL_CHECKPOINT as HIVT_OFFICIAL
from smartpretrain.train.backbones.qcnet.features import collate
from smartpretrain.train.backbones.qcnet.official import OFFICIAL_CHECKPOINT as QCNET_OFFICIAL
from smartpretrain.train.cli import app
from smartpretrain.train.runtime.run_folder import RunFolder
from smartpretrain.train.tasks.export import read_encoder
from smartpretrain.train.tasks.finetune import backbone_from_run
from smartpretrain.train.tasks.import_checkpoint import formats
from typer.testing import CliRunner

HIVT_GOLDEN = Path(__file__).resolve().parents[3] / ".." / "shared" / "golden" / "hivt64_official.pt"
runner = CliRunner(env={"COLUMNS": "400"})


def lightning(state: dict[str, torch.Tensor]) -> dict:
    """A checkpoint laid out as pytorch-lightning writes one (plain data beside the weights)."""
    return {"epoch": 63, "global_step": 1000, "pytorch-lightning_version": "2.0.0", "state_dict": state,
            "hyper_parameters": {"hidden_dim": 128, "dataset": "argoverse_v2"},
            "optimizer_states": [{"state": {0: {"step": torch.tensor(3.0)}}, "param_groups": [{"lr": 5e-4}]}]}


def invoke(*args: str):
    return runner.invoke(app, ["import-checkpoint", *args])


@pytest.fixture(scope="module")
def qcnet_golden() -> dict:
    return load_golden()


@pytest.fixture(scope="module")
def qcnet_run(qcnet_golden: dict, tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("import-qcnet")
    torch.save(lightning(official_weights(qcnet_golden)), folder / "QCNet_AV2.ckpt")
    result = invoke(str(folder / "QCNet_AV2.ckpt"), "--format", "qcnet", "--out", str(folder / "run"))
    assert result.exit_code == 0, result.output
    assert "qcnet with 949 tensors" in result.output
    return folder / "run"


def test_the_formats_are_the_families_with_an_official_module() -> None:
    assert {"qcnet", "hivt"} <= set(formats())
    assert "layers" not in formats()
    help_text = runner.invoke(app, ["import-checkpoint", "--help"]).output
    assert all(name in help_text for name in formats())


def test_a_qcnet_lightning_checkpoint_gives_the_official_network(qcnet_golden: dict, qcnet_run: Path) -> None:
    config = RunFolder(qcnet_run).read_config()
    assert config["command"] == "finetune" and config["model"] == "qcnet"
    assert config["model_options"] == {"parity": "official"}
    assert (config["history_steps"], config["future_steps"]) == (50, 60)
    assert config["imported"]["format"] == "qcnet" and config["imported"]["fresh"] == []
    backbone = backbone_from_run(qcnet_run)  # what `sp-train eval` / `predict` load
    expected = QCNET_OFFICIAL.to_project(official_weights(qcnet_golden))
    own = backbone.state_dict()
    assert sorted(own) == sorted(expected)
    assert all(torch.equal(own[k], v) for k, v in expected.items())
    case = qcnet_golden["cases"][0]
    with torch.no_grad():
        x_pl = backbone.double().map_encoder(collate([sample_of(case["inputs"], "golden")]))
    torch.testing.assert_close(x_pl.float(), case["outputs"]["x_pl"], rtol=1e-6, atol=1e-6)
    encoder = read_encoder(qcnet_run)  # `finetune --init RUN`
    assert encoder["model"] == "qcnet" and encoder["model_options"] == {"parity": "official"}
    assert encoder["history_steps"] == 50
    assert sorted(encoder["state_dict"]) == sorted(k for k in expected if k.startswith(("map_", "agent_")))
    assert not list(qcnet_run.parent.glob(".run.import-*"))


def test_a_bare_state_dict_imports_the_same(qcnet_golden: dict, qcnet_run: Path, tmp_path: Path) -> None:
    torch.save(official_weights(qcnet_golden), tmp_path / "state.pt")
    result = invoke(str(tmp_path / "state.pt"), "--format", "qcnet", "--out", str(tmp_path / "run"))
    assert result.exit_code == 0, result.output
    ours = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=True)["model"]
    theirs = torch.load(qcnet_run / "checkpoints" / "last.pt", weights_only=True)["model"]
    assert sorted(ours) == sorted(theirs) and all(torch.equal(ours[k], theirs[k]) for k in theirs)


def test_a_released_smartpretrain_pretraining_checkpoint(qcnet_golden: dict, tmp_path: Path) -> None:
    """predictors/qcnet_ssl.py's layout: online and momentum branches (encoder + SSL decoder + projector), larger
    type tables (the pre-training vocabulary), the SSL heads. The momentum encoder comes over, its tables cut to the
    official rows; the decoder stays at its initialisation and the report says so."""
    official = official_weights(qcnet_golden)
    released = {}
    for name, value in official.items():
        if name.startswith("encoder."):
            extra = 3 if name.endswith(("type_pt_emb.weight", "type_a_emb.weight", "type_pl_emb.weight",
                                        "side_pt_emb.weight")) else 0
            longer = torch.cat([value, torch.randn(extra, *value.shape[1:])]) if extra else value
            released[f"momentum_branch.{name}"] = longer
            released[f"branch.{name}"] = longer + 1.0  # the online branch: not the one taken
    released.update({"momentum_branch.decoder.mode_emb.weight": torch.randn(1, 128),
                     "branch.proj.0.weight": torch.randn(128, 128), "temp_emb": torch.randn(3, 128),
                     "contra_predictor.0.weight": torch.randn(128, 128)})
    torch.save({"state_dict": released, "epoch": 31}, tmp_path / "QCNet-p_1.ckpt")
    result = invoke(str(tmp_path / "QCNet-p_1.ckpt"), "--format", "qcnet", "--out", str(tmp_path / "run"))
    assert result.exit_code == 0, result.output
    assert "decoder tensors not in it" in result.output
    model = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=True)["model"]
    expected = QCNET_OFFICIAL.to_project(official)
    encoder = {k: v for k, v in expected.items() if k.startswith(("map_encoder.", "agent_encoder."))}
    assert all(torch.equal(model[k], v) for k, v in encoder.items())
    fresh = RunFolder(tmp_path / "run").read_config()["imported"]["fresh"]
    assert fresh and all(k.startswith("decoder.") for k in fresh)
    assert sorted(fresh) == sorted(k for k in expected if k.startswith("decoder."))


@pytest.mark.parametrize("damage", ["unexpected", "missing-encoder", "shape"])
def test_a_checkpoint_that_does_not_fit_is_named_in_one_line(qcnet_golden: dict, tmp_path: Path,
                                                             damage: str) -> None:
    state = official_weights(qcnet_golden)
    if damage == "unexpected":
        state["encoder.map_encoder.extra.weight"] = torch.zeros(1)
    elif damage == "missing-encoder":
        del state["encoder.agent_encoder.type_a_emb.weight"]
    else:
        state["encoder.agent_encoder.type_a_emb.weight"] = torch.zeros(11, 128)  # the project's vocabulary
    torch.save(lightning(state), tmp_path / "bad.ckpt")
    result = invoke(str(tmp_path / "bad.ckpt"), "--format", "qcnet", "--out", str(tmp_path / "run"))
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "bad.ckpt" in lines[0]
    assert {"unexpected": "map_encoder.extra.weight", "missing-encoder": "agent_encoder.type_a_emb.weight",
            "shape": "(11, 128) vs (10, 128)"}[damage] in lines[0]
    assert not (tmp_path / "run").exists() and not list(tmp_path.glob(".run.import-*"))


class NotPlainData:
    """Pickled into a checkpoint: a weights-only load refuses it."""


def test_python_objects_and_used_folders_are_refused(tmp_path: Path) -> None:
    torch.save({"state_dict": {"encoder.x": torch.zeros(1)}, "callbacks": NotPlainData()}, tmp_path / "obj.ckpt")
    result = invoke(str(tmp_path / "obj.ckpt"), "--format", "qcnet", "--out", str(tmp_path / "run"))
    assert result.exit_code == 1 and "weights-only load refuses" in result.output
    assert len(result.output.strip().splitlines()) == 1
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "notes.txt").write_text("mine")
    torch.save({"encoder.x": torch.zeros(1)}, tmp_path / "state.pt")
    result = invoke(str(tmp_path / "state.pt"), "--format", "qcnet", "--out", str(tmp_path / "used"))
    assert result.exit_code == 1 and "not an empty folder" in result.output
    assert (tmp_path / "used" / "notes.txt").read_text() == "mine"
    result = invoke(str(tmp_path / "state.pt"), "--format", "hpnet-nope", "--out", str(tmp_path / "run"))
    assert result.exit_code == 1 and "no such format" in result.output


def test_an_imported_hivt_runs_through_eval_predict_and_finetune(run_shards: Path, tmp_path: Path) -> None:
    if not HIVT_GOLDEN.is_file():
        pytest.skip(f"official HiVT golden file not found at {HIVT_GOLDEN.resolve()} (../shared/golden)")
    golden = torch.load(HIVT_GOLDEN, map_location="cpu", weights_only=True)
    torch.save(lightning(golden["state_dict"]), tmp_path / "HiVT-64.ckpt")
    run = tmp_path / "empty-run"
    run.mkdir()  # an empty folder is taken
    result = invoke(str(tmp_path / "HiVT-64.ckpt"), "--format", "hivt", "--out", str(run))
    assert result.exit_code == 0, result.output
    expected = HIVT_OFFICIAL.to_project(golden["state_dict"])
    own = backbone_from_run(run).state_dict()
    assert sorted(own) == sorted(expected) and all(torch.equal(own[k], v) for k, v in expected.items())
    shards = str(run_shards)
    # the official HiVT predicts AV1's 3 s; AV2's benchmark scores 6 s: refused, naming both (it used to be scored
    # on its first 3 s and called "benchmark")
    result = runner.invoke(app, ["eval", str(run), "--shards", shards, "--out", str(tmp_path / "eval.json"),
                                 "--no-progress"])
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    (line,) = result.stderr.strip().splitlines()
    assert "the argoverse2 benchmark scores 6 s (60 steps)" in line and "this model predicts 3 s (30 steps)" in line
    assert not (tmp_path / "eval.json").exists()
    result = runner.invoke(app, ["predict", str(run), "--shards", shards, "--out", str(tmp_path / "p.parquet"),
                                 "--png-limit", "0"])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["finetune", "--init", str(run), "--shards", shards, "--out", str(tmp_path / "ft"),
                                 "--max-steps", "1", "--batch-size", "2", "--workers", "0", "--device", "cpu",
                                 "--no-progress"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output[result.output.index("{"):])
    assert summary["steps"] == 1 and summary["init"]["loaded"] == len(read_encoder(run)["state_dict"])
    assert RunFolder(tmp_path / "ft").read_config()["model_options"] == {"parity": "official"}
