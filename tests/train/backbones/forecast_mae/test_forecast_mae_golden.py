"""This project's Forecast-MAE (forecasting model and MAE) against the official models' outputs on three AV2 scenes
(../shared/golden/forecast_mae_official.pt, README there): the official-named weights through the import mapping
(forecast_mae/official.py, what `sp-train import-checkpoint --format forecast_mae` uses), the official extractor's
inputs given as a ForecastMAEBatch, the MAE's masking set to the official draw, and every stored output compared
at 1e-5 — encoder tokens, the focal agent's modes and logits, the other agents' trajectories, the loss and its
terms; the MAE's reconstructions and losses — per scene and with the three scenes batched together.

Data parity: the golden scenes are the project's own AV2 sample (seed 11) read by the converter, with holes and
late starts cut into the kept tracks by the generator; the stored padding masks say which steps it kept, so the
test rebuilds each scene and checks that `featurize` with parity=official gives the official inputs, the agent set
and order included (present at the current step, the 5 m agent-to-lane filter, the focal agent first).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from smartpretrain.schema import AgentType, Scenario
from smartpretrain.train.backbones import Prediction, build, registry
from smartpretrain.train.backbones.forecast_mae import ForecastMAE
from smartpretrain.train.backbones.forecast_mae.features import ForecastMAEBatch, ForecastMAESample, near_lanes
from smartpretrain.train.backbones.forecast_mae.official import OFFICIAL_CHECKPOINT, mae_to_project, to_project
from smartpretrain.train.mae.model import MaskedAutoencoder

GOLDEN = Path(__file__).resolve().parents[4] / ".." / "shared" / "golden" / "forecast_mae_official.pt"
TOLERANCE = 1e-5
OFFICIAL_PARAMETERS = 1_923_357
CASES = (0, 1, 2)
# the schema types of the official extractor's ignore_type (OBJECT_TYPE_MAP 5-9)
UNTRAINED = (AgentType.STATIC, AgentType.BACKGROUND, AgentType.CONSTRUCTION, AgentType.RIDERLESS_BICYCLE,
             AgentType.UNKNOWN)


@pytest.fixture(scope="module")
def golden() -> dict:
    if not GOLDEN.is_file():
        pytest.skip(f"official Forecast-MAE golden outputs not found at {GOLDEN.resolve()} (kept outside the "
                    f"repository, in ../shared/golden)")
    return torch.load(GOLDEN, map_location="cpu", weights_only=True)


def forecast_model(weights: dict[str, torch.Tensor]) -> ForecastMAE:
    net = build(OFFICIAL_CHECKPOINT.preset, **OFFICIAL_CHECKPOINT.model_options)
    net.load_state_dict(to_project(weights), strict=True)
    return net.eval()


def mae_model(golden: dict) -> MaskedAutoencoder:
    config = golden["config"]
    mae = MaskedAutoencoder(build("forecast_mae", parity="official"), agent_mask_ratio=config["actor_mask_ratio"],
                            lane_mask_ratio=config["lane_mask_ratio"], loss_weights=config["loss_weight"],
                            decoder_depth=config["decoder_depth"], mlp_ratio=config["mlp_ratio"],
                            drop_path=config["drop_path"])
    mae.load_state_dict(mae_to_project({**golden["state_dict"], **golden["mae_state_dict"]}), strict=True)
    return mae.eval()


@pytest.fixture(scope="module")
def model(golden: dict) -> ForecastMAE:
    config = golden["config"]
    net = forecast_model({f"net.{k}": v for k, v in golden["state_dict"].items()})  # as in a Lightning checkpoint
    assert (net.embed_dim, net.history_steps, net.future_steps, len(net.blocks), net.num_heads, net.radius) == (
        config["embed_dim"], config["history_steps"], config["future_steps"], config["encoder_depth"],
        config["num_heads"], config["radius"])
    return net


@pytest.fixture(scope="module")
def mae(golden: dict) -> MaskedAutoencoder:
    return mae_model(golden)


def sample_of(case: dict) -> ForecastMAESample:
    """The official extractor's fields of one scene as our sample (focal = row 0, valid = not padded, a future
    where any future step is not padded)."""
    inputs = case["inputs"]
    n, history = inputs["x"].shape[:2]
    padding = inputs["x_padding_mask"]
    y_valid = ~padding[:, history:]
    focal = torch.zeros(n, dtype=torch.bool)
    focal[0] = True
    return ForecastMAESample(
        scenario_id="golden", track_id=[str(i) for i in range(n)], x=inputs["x"],
        speed_diff=inputs["x_velocity_diff"], valid=~padding[:, :history], positions=inputs["x_positions"],
        center=inputs["x_centers"], angle=inputs["x_angles"][:, history - 1], agent_type=inputs["x_attr"][:, 2].long(),
        focal=focal, origin=inputs["x_centers"], frame_heading=inputs["theta"].expand(n),
        current_valid=~padding[:, history - 1], y=inputs["y"], y_valid=y_valid, future_ok=y_valid.any(dim=-1),
        lane_points=inputs["lane_positions"], lane_point_valid=~inputs["lane_padding_mask"],
        lane_center=inputs["lane_centers"], lane_angle=inputs["lane_angles"])


def batch_of(golden: dict, cases: tuple[int, ...]) -> ForecastMAEBatch:
    return build("forecast_mae32").collate([sample_of(golden["cases"][c]) for c in cases])


def rows(golden: dict, cases: tuple[int, ...], case: int, group: str) -> slice:
    """Rows of `case` in the batch of `cases` (agents or lanes)."""
    key = "x" if group == "agent" else "lane_positions"
    sizes = [golden["cases"][c]["inputs"][key].shape[0] for c in cases]
    start = sum(sizes[:cases.index(case)])
    return slice(start, start + sizes[cases.index(case)])


def close(ours: torch.Tensor, theirs: torch.Tensor, name: str) -> None:
    assert ours.shape == theirs.shape, name
    torch.testing.assert_close(ours, theirs, rtol=0, atol=TOLERANCE, msg=name)


# --- the switch, the recipe and the mapping ------------------------------------------------------------------

def test_parity_official_keeps_the_official_parameter_count_and_the_recipe_clips_at_5() -> None:
    for parity in ("project", "official"):
        assert sum(p.numel() for p in build("forecast_mae", parity=parity).parameters()) == OFFICIAL_PARAMETERS
    with pytest.raises(ValueError, match="forecast_mae: parity must be one of project, official"):
        build("forecast_mae", parity="paper")
    # the official trainer clips the gradients' norm at 5 in both phases (conf/config.yaml, train.py)
    assert registry.recipe("forecast_mae", "finetune").grad_clip_norm == 5.0
    assert registry.recipe("forecast_mae", "pretrain").grad_clip_norm == 5.0
    # ... and a run takes it from the recipe (both objectives, any preset, both parity modes)
    from smartpretrain.train.tasks.finetune import FinetuneConfig
    from smartpretrain.train.tasks.pretrain import PretrainConfig

    for options in ({}, {"parity": "official"}):
        assert FinetuneConfig(shards=["x"], model="forecast_mae32", model_options=options).with_recipe() \
            .grad_clip_norm == 5.0
        assert PretrainConfig(shards=["x"], model="forecast_mae32", objective="mae", model_options=options) \
            .with_recipe().grad_clip_norm == 5.0
    assert FinetuneConfig(shards=["x"], model="hpnet32").with_recipe().grad_clip_norm is None


def test_the_import_mappings_cover_every_tensor(golden: dict, mae: MaskedAutoencoder) -> None:
    own = build("forecast_mae", parity="official").state_dict()
    for prefix in ("", "net."):
        mapped = to_project({prefix + k: v for k, v in golden["state_dict"].items()})
        assert sorted(mapped) == sorted(own) and all(mapped[k].shape == own[k].shape for k in own)
    # a ModelMAE checkpoint gives the encoder: everything but the forecasting heads
    mae_checkpoint = {f"net.{k}": v for k, v in {**golden["state_dict"], **golden["mae_state_dict"]}.items()
                      if not k.startswith(("decoder.", "dense_predictor."))}
    encoder = to_project(mae_checkpoint)
    assert sorted(encoder) == sorted(k for k in own if not k.startswith(("decoder.", "dense_predictor.")))
    mae_own = mae.state_dict()
    mapped = mae_to_project({**golden["state_dict"], **golden["mae_state_dict"]})
    assert sorted(mapped) == sorted(mae_own) and all(mapped[k].shape == mae_own[k].shape for k in mae_own)
    with pytest.raises(ValueError, match="'net.Backbone.mode_tokens.weight' is not a tensor of the official"):
        to_project({"net.Backbone.mode_tokens.weight": torch.zeros(1)})


# --- the forecasting model --------------------------------------------------------------------------------------

def forecast(model: ForecastMAE, batch: ForecastMAEBatch, with_tokens: bool = True) -> dict:
    with torch.no_grad():
        tokens = model.encode_tokens(model.tokens(batch)) if with_tokens else None
        prediction = model(batch)
    return {"tokens": tokens, "prediction": prediction}


@pytest.mark.parametrize("cases", [(0,), (1,), (2,), CASES], ids=["case0", "case1", "case2", "batched"])
def test_the_forecasting_model_equals_the_official(golden: dict, model: ForecastMAE, cases: tuple[int, ...]) -> None:
    """Each scene alone and the three batched; the encoder's tokens in the batched run (the costly part)."""
    batch = batch_of(golden, cases)
    batched = len(cases) > 1
    out = forecast(model, batch, with_tokens=batched)
    for case in cases:
        expected = golden["cases"][case]
        agents, lanes = rows(golden, cases, case, "agent"), rows(golden, cases, case, "lane")
        if batched:
            close(out["tokens"].values["history"][agents], expected["agent_tokens"], "agent_tokens")
            close(out["tokens"].values["lane"][lanes], expected["lane_tokens"], "lane_tokens")
        trajectories, logits = out["prediction"].trajectories[agents], out["prediction"].logits[agents]
        close(trajectories[0], expected["y_hat"], "y_hat")
        close(logits[0], expected["pi"], "pi")
        close(trajectories[1:, 0], expected["y_hat_others"], "y_hat_others")
        # the loss of this scene alone (the official loss is per batch, the golden's batches one scene each), on
        # this scene's rows of the prediction
        scene = batch_of(golden, (case,))
        prediction = Prediction(trajectories=trajectories, logits=logits)
        terms = model.loss_terms(scene, prediction)
        for name, theirs in (("reg", "reg_loss"), ("cls", "cls_loss"), ("others_reg", "others_reg_loss")):
            close(terms[name], expected[theirs], theirs)
        close(model.loss(scene, prediction), expected["loss"], "loss")


def test_a_wrong_weight_mapping_changes_the_outputs(golden: dict) -> None:
    """The comparison sees the mapping: two same-shape official tensors swapped (the first two encoder blocks'
    attention output projections) move the outputs far beyond the tolerance."""
    weights = dict(golden["state_dict"])
    a, b = "blocks.0.attn.out_proj.weight", "blocks.1.attn.out_proj.weight"
    weights[a], weights[b] = weights[b], weights[a]
    out = forecast(forecast_model(weights), batch_of(golden, (0,)), with_tokens=False)
    assert float((out["prediction"].trajectories[0] - golden["cases"][0]["y_hat"]).abs().max()) > 100 * TOLERANCE


# --- the MAE ----------------------------------------------------------------------------------------------------

def official_visible(golden: dict, cases: tuple[int, ...], batch: ForecastMAEBatch) -> dict[str, torch.Tensor]:
    """The official masking draw of each scene (its keep ids) as our per-group visibility."""
    visible = {"history": torch.zeros_like(batch.focal), "future": torch.zeros_like(batch.focal),
               "lane": torch.zeros(batch.lane_points.shape[0], dtype=torch.bool)}
    for case in cases:
        mae = golden["cases"][case]["mae"]
        agents, lanes = rows(golden, cases, case, "agent"), rows(golden, cases, case, "lane")
        for group, ids, start in (("history", mae["hist_keep_ids"], agents.start),
                                  ("future", mae["fut_keep_ids"], agents.start),
                                  ("lane", mae["lane_keep_ids"], lanes.start)):
            visible[group][ids + start] = True
    return visible


def test_the_mae_reconstructions_equal_the_official_batched(golden: dict, mae: MaskedAutoencoder) -> None:
    """The three scenes as one batch (ours masks the padded slots; the official ran each scene alone, where its
    float padding mask has nothing to pad: train/mae/model.py)."""
    batch = batch_of(golden, CASES)
    visible = official_visible(golden, CASES, batch)
    backbone = mae.backbone
    with torch.no_grad():
        tokens = backbone.tokens(batch)
        assert all(bool((visible[g] <= tokens.valid[g]).all()) for g in visible), "keep ids of invalid tokens"
        reconstruction = mae.decode(tokens, backbone.encode_tokens(tokens.only(visible)), visible)
    for case in CASES:
        expected = golden["cases"][case]["mae"]
        agents, lanes = rows(golden, CASES, case, "agent"), rows(golden, CASES, case, "lane")
        close(reconstruction["history"][agents], expected["x_hat"], "x_hat")
        close(reconstruction["lane"][lanes], expected["lane_hat"], "lane_hat")
        has_future = batch.future_ok[agents]
        close(reconstruction["future"][agents][has_future], expected["y_hat"][has_future], "y_hat")


@pytest.mark.parametrize("case", CASES)
def test_the_mae_losses_equal_the_official(golden: dict, mae: MaskedAutoencoder, case: int) -> None:
    """The MAE's forward on one scene with the official masking draw: its losses (which read every hidden token's
    reconstruction)."""
    scene = batch_of(golden, (case,))
    with torch.no_grad():
        losses = mae(scene, visible=official_visible(golden, (case,), scene))
    expected = golden["cases"][case]["mae"]
    for ours, theirs in (("loss", "loss"), ("history_loss", "hist_loss"), ("future_loss", "future_loss"),
                         ("lane_loss", "lane_pred_loss")):
        close(losses[ours], expected[theirs], theirs)


# --- data parity ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def scenes(golden: dict, tmp_path_factory: pytest.TempPathFactory) -> list[Scenario]:
    """Each golden scene rebuilt: the regenerated sample scene, the kept tracks' steps as the generator left them
    (the stored padding masks), every other track as written. Exception: the future of the types the official does
    not train (static, background, construction, riderless bicycle, unknown) is as written, because the official
    extractor itself removed it from the stored mask — featurize must remove it again."""
    pytest.importorskip("av2", reason="the AV2 sample writer (the convert extra) rebuilds the golden scenes")
    from smartpretrain.convert.argoverse2.read import read_scenario
    from smartpretrain.convert.argoverse2.write import write_sample
    from smartpretrain.convert.config import ConvertConfig

    paths = write_sample(tmp_path_factory.mktemp("fmae_golden") / "train", len(golden["cases"]), 11, progress=False)
    out = []
    for path, case in zip(paths, golden["cases"]):
        scenario = read_scenario(path, "train", ConvertConfig("argoverse2", track_filter="all"))[0]
        kept = case["scenario_rows"].numpy()
        padding = case["inputs"]["x_padding_mask"].numpy()
        assert np.isclose(scenario.heading[kept[0], 49], float(case["inputs"]["theta"])), \
            "the sample writer no longer makes the golden scenes"
        valid = scenario.valid.copy()
        untrained = np.isin(scenario.agent_type[kept], UNTRAINED)
        assert padding[untrained, 50:].all()
        valid[kept[~untrained], :padding.shape[1]] = ~padding[~untrained]
        valid[kept[~untrained], padding.shape[1]:] = False
        valid[kept[untrained], :50] = ~padding[untrained, :50]
        out.append(scenario.replace(valid=valid))
    return out


@pytest.fixture(scope="module")
def featurizer() -> ForecastMAE:
    """`forecast_mae`'s featurize with parity=official (the data rules do not depend on the network's size)."""
    net = build("forecast_mae32", radius=150.0, parity="official")
    assert (net.history_steps, net.future_steps, net.lane_points) == (50, 60, 20)
    return net


@pytest.mark.parametrize("case", CASES)
def test_featurize_with_parity_official_gives_the_official_inputs(golden: dict, scenes: list, featurizer: ForecastMAE,
                                                                  case: int) -> None:
    """Every input the official model reads. Not compared: `lane_attr` and `is_intersections` (the official
    extractor's lane type / width / intersection flags, which ModelForecast and ModelMAE do not read and our
    sample does not hold) and `x_velocity` after the current step (read by nothing)."""
    scenario, expected = scenes[case], golden["cases"][case]
    inputs = expected["inputs"]
    sample = featurizer.featurize(scenario)
    kept = expected["scenario_rows"].numpy()
    assert sample.track_id == [scenario.track_id[i] for i in kept]  # agent set and order
    assert bool(sample.focal[0]) and int(sample.focal.sum()) == 1
    history = sample.valid.shape[1]
    padding = inputs["x_padding_mask"]
    assert torch.equal(sample.valid, ~padding[:, :history])
    assert torch.equal(sample.y_valid, ~padding[:, history:])
    assert torch.equal(sample.agent_type, inputs["x_attr"][:, 2].long())
    torch.testing.assert_close(sample.frame_heading[0], inputs["theta"][0], rtol=0, atol=0)
    # float64 here, float32 there: coordinates up to 150 m agree to 2e-5 m (float32 rounding)
    for name, ours, theirs in (
        ("x", sample.x, inputs["x"]), ("x_positions", sample.positions, inputs["x_positions"]),
        ("x_centers", sample.center, inputs["x_centers"]),
        ("x_angles", sample.angle, inputs["x_angles"][:, history - 1]),
        ("x_velocity_diff", sample.speed_diff, inputs["x_velocity_diff"]), ("y", sample.y, inputs["y"]),
        ("lane_positions", sample.lane_points, inputs["lane_positions"]),
        ("lane_centers", sample.lane_center, inputs["lane_centers"]),
        ("lane_angles", sample.lane_angle, inputs["lane_angles"]),
    ):
        assert ours.shape == theirs.shape, name
        torch.testing.assert_close(ours, theirs, rtol=0, atol=5e-5, msg=name)
    assert torch.equal(sample.lane_point_valid, ~inputs["lane_padding_mask"])


def test_the_lane_filter_counts_padded_lane_points_at_the_origin_as_the_official() -> None:
    """The official extractor measures the 5 m to every lane point, the zeros of padded ones included: an agent
    next to the focal agent stays whenever some lane reaches beyond the crop."""
    agents = np.array([[3.0, 0.0], [20.0, 0.0], [4.0, 98.0]])
    lane = np.stack([np.linspace(-50.0, 50.0, 20), np.full(20, 100.0)], axis=-1)[None]
    assert near_lanes(agents, lane).tolist() == [False, False, True]
    padded = lane.copy()
    padded[0, 0] = 0.0  # a point outside the crop, zeroed as the official does
    assert near_lanes(agents, padded).tolist() == [True, False, True]
    assert near_lanes(agents, np.zeros((0, 20, 2))).tolist() == [True, True, True]  # no map: nobody is dropped


def test_parity_project_featurize_differs_where_documented(golden: dict, scenes: list) -> None:
    """What the switch changes on these scenes: the project keeps agents seen only before the current step and
    those far from every lane, and cuts its lanes from the stored centrelines."""
    more_agents, dropped_by_lanes = 0, 0
    project_net, official_net = (build("forecast_mae32", radius=150.0, parity=p) for p in ("project", "official"))
    for scenario in scenes:
        project, official = project_net.featurize(scenario), official_net.featurize(scenario)
        assert set(official.track_id) <= set(project.track_id)
        more_agents += len(project.track_id) - len(official.track_id)
        now = scenario.valid[:, scenario.current_step]
        present = {scenario.track_id[i] for i in np.flatnonzero(now)}
        dropped_by_lanes += len((set(project.track_id) & present) - set(official.track_id))
        assert project.lane_points.shape != official.lane_points.shape or \
            not torch.equal(project.lane_points, official.lane_points)
    assert more_agents > 0 and dropped_by_lanes > 0
