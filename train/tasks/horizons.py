"""How many steps a run's backbone reads and predicts, when the options leave them to the data or the encoder file:
the future length from the first scenario of the shards (AV1 30, AV2 60, WOMD 80), the history length from the
pre-trained encoder (its temporal layers were built for it), else the model preset's."""

from __future__ import annotations

from smartpretrain.schema import Scenario
from smartpretrain.train.data.downstream import future_steps_of
from smartpretrain.train.data.stream import ShardStream
from smartpretrain.train.tasks.configs import FinetuneConfig
from smartpretrain.train.tasks.encoder_file import read_encoder


def first_scenario(shards: list[str], skip_corrupt: bool = False) -> Scenario:
    stream = ShardStream(shards, shuffle_buffer=1, skip_corrupt=skip_corrupt)
    for scenario in stream:
        return scenario
    raise ValueError(f"{shards} hold no scenario")


def data_future_steps(shards: list[str], skip_corrupt: bool, fix: str) -> int:
    """The steps after the current step in the shards' first scenario; none is an error that says `fix`."""
    future = future_steps_of(first_scenario(shards, skip_corrupt))
    if future < 1:
        raise ValueError(f"{shards} have no future steps after the current step (a test split?): {fix}")
    return future


def resolve_horizons(config: FinetuneConfig) -> tuple[int | None, int]:
    """(history_steps or None for the preset's, future_steps) of a fine-tuning run."""
    history = config.history_steps
    if history is None and config.init is not None:
        history = int(read_encoder(config.init)["history_steps"])
    future = config.future_steps
    if future is None:
        future = data_future_steps(config.shards, config.skip_corrupt,
                                   "give --future-steps or fine-tune on a split with labels")
    return history, future
