"""Where a run's scalars go: every place at once, through one call, `sink.scalars(step, {name: value})`.

The loop (and anything else that measures something per step: losses, learning rate, momentum, throughput, data
wait, evaluation metrics) writes through a sink and never to a file itself, so a new destination is one class here
and a new scalar shows up in every destination. Two destinations: metrics.csv in the run folder (always; one row
per call) and TensorBoard event files in RUN/tensorboard/ (`tensorboard --logdir RUN`), written through
torch.utils.tensorboard when the `tensorboard` package is installed.

A resumed run logs the steps after its checkpoint again; metrics.csv drops its rows after that step
(RunFolder.truncate_metrics) and the TensorBoard writer opens with `purge_step` at the step after it (step 1 for
a run started again in place), so TensorBoard drops the earlier files' events from there on: both show each step
once, with the values of the run that went on.
"""

from __future__ import annotations

import importlib.util
import json
import math
import re
from collections.abc import Mapping
from pathlib import Path

from smartpretrain.train.runtime.run_folder import RunFolder

TENSORBOARD_DIR = "tensorboard"
EVAL_DIR = "eval"  # RUN/tensorboard/eval: evaluations of the run, a TensorBoard run of their own


class MetricsSink:
    """Receives scalars per step. Subclasses write them somewhere; the base class drops them (non-main ranks)."""

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        """Record `values` (name -> number) at optimizer step `step`."""

    def close(self) -> None:
        """Flush and release whatever the sink holds open."""


class CsvSink(MetricsSink):
    """One metrics.csv row per call: `step`, then the values in the order given."""

    def __init__(self, run: RunFolder) -> None:
        self.run = run

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        self.run.log({"step": step, **values})


class TensorBoardSink(MetricsSink):
    """Event files under `folder`, one scalar tag per name (the metrics.csv column names)."""

    def __init__(self, folder: Path, purge_step: int | None = None) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(folder), purge_step=purge_step)

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        for name, value in values.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                self.writer.add_scalar(name, float(value), global_step=step)
        self.writer.flush()  # a crash or a kill loses nothing already logged

    def close(self) -> None:
        self.writer.close()


class FanOut(MetricsSink):
    """Several sinks behind one."""

    def __init__(self, sinks: list[MetricsSink]) -> None:
        self.sinks = sinks

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        for sink in self.sinks:
            sink.scalars(step, values)

    def close(self) -> None:
        for sink in self.sinks:
            sink.close()


class TensorBoardMissing(RuntimeError):
    """`--tensorboard` asked for event files but the package is not installed."""


def tensorboard_available() -> bool:
    return importlib.util.find_spec("tensorboard") is not None


def wants_tensorboard(requested: bool | None) -> bool:
    """`--tensorboard` (True), `--no-tensorboard` (False), or neither (None: on when the package is installed)."""
    if requested is None:
        return tensorboard_available()
    if requested and not tensorboard_available():
        raise TensorBoardMissing("--tensorboard needs the tensorboard package (pip install tensorboard), or give "
                                 "--no-tensorboard")
    return requested


def run_sink(run: RunFolder, *, tensorboard: bool | None = None, resumed_at: int = 0,
             main: bool = True) -> MetricsSink:
    """The sink of a run folder: metrics.csv, plus TensorBoard per `wants_tensorboard`. `resumed_at`: the step the
    run goes on from (its checkpoint's; 0 for a new run). Only the main process writes (`main`); other ranks get a
    sink that drops everything."""
    if not main:
        return MetricsSink()
    sinks: list[MetricsSink] = [CsvSink(run)]
    if wants_tensorboard(tensorboard):
        sinks.append(TensorBoardSink(run.path / TENSORBOARD_DIR, purge_step=resumed_at + 1))
    return FanOut(sinks)



def eval_tag(source: str, metric: str) -> str:
    """`eval/<shard set as given>/<metric>`, the set's path or URL made a readable tag."""
    label = re.sub(r"[^A-Za-z0-9_.@/-]+", "_", source.split("://", 1)[-1].strip("/"))
    return f"eval/{label}/{metric}"


def log_evaluation(run: Path, results: Mapping[str, Mapping[str, float | str]]) -> Path:
    """Write `sp-train eval`'s results for one run ({shard set: {metric: value}}) as TensorBoard scalars beside
    its training curves, at the run's last step; returns the folder of the event file."""
    summary = Path(run) / "summary.json"
    step = int(json.loads(summary.read_text()).get("steps", 0)) if summary.is_file() else 0
    folder = Path(run) / TENSORBOARD_DIR / EVAL_DIR
    sink = TensorBoardSink(folder)
    sink.scalars(step, {eval_tag(source, name): value for source, metrics in results.items()
                        for name, value in metrics.items() if isinstance(value, (int, float))})
    sink.close()
    return folder
