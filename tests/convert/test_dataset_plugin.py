"""A dataset plug-in from outside the repository (examples/dataset-plugin/, installed with pip into a temporary
folder, found through its entry point) becomes an `sp-convert` command, converts its committed sample to shards
that `sp-shards validate` accepts and `ShardStream` reads, with positions equal to the CSV rows; a broken plug-in
package is one error line, not a traceback."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "dataset-plugin"
BIN = Path(sys.executable).parent


def run(tool: str, *args: object, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / tool), *map(str, args)], capture_output=True, text=True, env=env, timeout=300)


@pytest.fixture(scope="module")
def plugin_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """The example installed by pip into its own folder (built from a copy: the build writes into its source)."""
    root = tmp_path_factory.mktemp("plugin")
    source = shutil.copytree(EXAMPLE, root / "source", ignore=shutil.ignore_patterns("sample", "build", "*.egg-info"))
    target = root / "site"
    done = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                           "--no-index", "--target", str(target), str(source)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(target), os.environ.get("PYTHONPATH", "")])}


@pytest.fixture(scope="module")
def converted(plugin_env: dict[str, str], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("shards")
    done = run("sp-convert", "tracklog", EXAMPLE / "sample", "--out", out, "--tracks", "all", "-q", env=plugin_env)
    assert done.returncode == 0, done.stderr
    return out / "tracklog" / "train"


def csv_states(sample: Path) -> dict[str, dict[str, dict[int, tuple[float, float]]]]:
    """scenario id -> track id -> step -> (x, y), read with the csv module; a step is the row's timestamp minus the
    scenario's first, over its 0.1 s rate (the sample's, written by its writer)."""
    rows = [row for path in sorted(sample.glob("train/*.csv")) for row in csv.DictReader(open(path, newline=""))]
    first: dict[str, float] = {}
    for row in rows:
        first[row["scenario_id"]] = min(first.get(row["scenario_id"], np.inf), float(row["timestamp"]))
    states: dict = defaultdict(lambda: defaultdict(dict))
    for row in rows:
        step = round((float(row["timestamp"]) - first[row["scenario_id"]]) / 0.1)
        states[row["scenario_id"]][row["track_id"]][step] = (float(row["x"]), float(row["y"]))
    return states


_HELPS = """
import json
from importlib.metadata import entry_points
from typer.testing import CliRunner
from smartpretrain.convert.cli import app
runner = CliRunner(env={"COLUMNS": "200"})
print(json.dumps({"entry_points": sorted(e.name for e in entry_points(group="smartpretrain.datasets")),
                  "help": runner.invoke(app, ["--help"]).output,
                  "tracklog": runner.invoke(app, ["tracklog", "--help"]).output,
                  "sample": runner.invoke(app, ["sample", "--help"]).output}))
"""


def test_the_plugin_is_a_command_listed_with_its_help(plugin_env: dict[str, str]) -> None:
    done = subprocess.run([sys.executable, "-c", _HELPS], capture_output=True, text=True, env=plugin_env)
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout)
    assert {"tracklog", "argoverse1", "argoverse2", "waymo"} <= set(seen["entry_points"])
    assert "tracklog" in seen["help"] and "argoverse2" in seen["help"]
    assert "<drive>.csv + <drive>.geojson" in seen["tracklog"] and "--horizon" in seen["tracklog"]
    assert "tracklog train" in seen["sample"] and "tracklog test" in seen["sample"]  # its sample splits


@pytest.fixture(scope="module")
def streamed(converted: Path) -> dict:
    from smartpretrain.train.data.stream import ShardStream

    return {s.scenario_id: s for s in ShardStream([str(converted)], shuffle_buffer=1)}


def test_the_sample_converts_to_valid_shards_that_stream(converted: Path, streamed: dict,
                                                         plugin_env: dict[str, str]) -> None:
    validate = run("sp-shards", "validate", converted, env=plugin_env)
    assert validate.returncode == 0, validate.stdout + validate.stderr
    manifest = json.loads((converted / "manifest.json").read_text())
    assert manifest["counts"] == {"found": 3, "written": 3, "skipped": 0}
    assert manifest["converter"]["plugin_version"] == "1.0.0" and "map_radius_m" not in manifest["converter"]
    assert manifest["card"]["source"]["name"] == "Tracklog example drives"
    assert sorted(streamed) == ["drive00000-00", "drive00000-01", "drive00001-00"]
    for scenario in streamed.values():
        assert scenario.dataset == "tracklog" and scenario.converter["name"] == "sp_tracklog"
        assert scenario.num_native_steps == 40 and scenario.current_step == 9 and scenario.dt == pytest.approx(0.1)
        assert len(scenario.polyline_offsets) > 10 and len(scenario.edge_index) > 0  # lanes and their links


def test_positions_equal_the_csv_rows_after_the_origin(streamed: dict) -> None:
    states = csv_states(EXAMPLE / "sample")
    checked = 0
    for scenario in streamed.values():
        tracks = states[scenario.scenario_id]
        assert sorted(scenario.track_id) == sorted(tracks)  # --tracks all: every track of the CSV
        for a, track_id in enumerate(scenario.track_id):
            steps = sorted(tracks[track_id])
            assert np.flatnonzero(scenario.valid[a]).tolist() == steps
            want = np.array([tracks[track_id][k] for k in steps])
            got = scenario.position[a, steps, :2].astype(np.float64) + scenario.origin[:2]
            np.testing.assert_allclose(got, want, atol=2e-3)
            checked += len(steps)
    assert checked > 1000


def test_the_sample_writer_writes_the_committed_sample(plugin_env: dict[str, str], tmp_path: Path) -> None:
    done = run("sp-convert", "sample", "tracklog", "--out", tmp_path, "--scenarios", 3, "--seed", 0, "-q",
               env=plugin_env)
    assert done.returncode == 0, done.stderr
    committed = sorted(p.name for p in (EXAMPLE / "sample" / "train").iterdir())
    assert sorted(p.name for p in (tmp_path / "train").iterdir()) == committed
    for name in committed:
        assert (tmp_path / "train" / name).read_bytes() == (EXAMPLE / "sample" / "train" / name).read_bytes(), name


def test_a_plugin_that_fails_to_load_is_one_error_line(tmp_path: Path) -> None:
    info = tmp_path / "broken_plugin-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plugin\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text("[smartpretrain.datasets]\nbroken = no_such_module_here:DATASET\n")
    done = run("sp-convert", "--help", env={**os.environ, "PYTHONPATH": str(tmp_path)})
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert done.stderr.startswith("error: dataset plug-in entry point smartpretrain.datasets:broken") \
        and "no_such_module_here" in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
