"""SCHEMA.md promises a reader needs no smartpretrain: run its snippet and compare with our decoder."""

from __future__ import annotations

import contextlib
import io
import os
import re
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest
from run_shards import copy_with_corrupt_member
from smartpretrain.convert.argoverse2.discover import discover
from smartpretrain.convert.argoverse2.write import write_sample
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.writer import convert_split
from smartpretrain.schema import ARRAY_FIELDS, EdgeType, PolylineType
from smartpretrain.schema.enums import AgentType, MarkType
from smartpretrain.schema.serve import ShardRequestHandler, make_server
from smartpretrain.schema.shards import iter_scenarios

SCHEMA_MD = Path(__file__).resolve().parents[2] / "schema" / "SCHEMA.md"


def doc_snippet(number: int = 0) -> str:
    """Code block `number` of section 7 (0: the plain reader, 1: with webdataset, 2: the HTTP streaming dataset)."""
    text = SCHEMA_MD.read_text()
    section = text[text.index("## 7. Reading our shards without smartpretrain"):text.index("## 8. Per-dataset")]
    return re.findall(r"```python\n(.*?)```", section, re.S)[number]


def run_snippet(code: str, namespace: dict) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, str(SCHEMA_MD), "exec"), namespace)
    return out.getvalue()


@pytest.fixture(scope="module")
def generated_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Generated AV2 scenarios converted with `--codec zstd` into shards of 4: `<root>/shards/argoverse2/train`."""
    root = tmp_path_factory.mktemp("schema-doc")
    write_sample(root / "raw" / "train", 7, seed=5, progress=False)
    (items,) = discover(root / "raw" / "train").values()
    convert_split(items, root / "shards" / "argoverse2" / "train", "train",
                  ConvertConfig("argoverse2", codec="zstd", shard_size=4), progress=False)
    return root


def test_snippet_reads_a_zstd_set(generated_set, monkeypatch):
    monkeypatch.chdir(generated_set)
    namespace: dict = {}
    printed = run_snippet(doc_snippet(), namespace)
    assert namespace["manifest"]["codec"] == "zstd"
    ours = {s.scenario.scenario_id: s.scenario for s in iter_scenarios(generated_set / "shards")}
    assert sorted(line.split()[0] for line in printed.splitlines()) == sorted(ours)
    sample = namespace["sample"]
    for name in ARRAY_FIELDS:
        np.testing.assert_array_equal(sample[name], getattr(ours[sample["scenario_id"]], name), err_msg=name)


class _LoggedHandler(ShardRequestHandler):
    requests: list[tuple[str, str | None]] = []

    def do_GET(self) -> None:
        self.requests.append((self.path, self.headers.get("Range")))
        super().do_GET()


def _served(root: Path):
    server = make_server(root)
    server.RequestHandlerClass = type("Logged", (_LoggedHandler,), {"root": server.RequestHandlerClass.root,
                                                                    "requests": []})
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


def test_http_snippet_streams_every_sample_once_with_more_workers_than_shards(generated_set, monkeypatch):
    monkeypatch.chdir(generated_set)
    server = _served(generated_set / "shards")
    try:
        base = f"http://127.0.0.1:{server.server_address[1]}/argoverse2/train/"
        namespace: dict = {}
        run_snippet(doc_snippet(0), namespace)
        code = doc_snippet(2)
        assert 'BASE = "http://127.0.0.1:8000/argoverse2/train/"' in code
        run_snippet(code.replace("http://127.0.0.1:8000/argoverse2/train/", base), namespace)
    finally:
        server.shutdown()
        server.server_close()
    manifest = namespace["manifest"]
    assert len(manifest["shards"]) < namespace["loader"].num_workers  # 2 shards (4, 3), 3 workers
    ours = sorted(s.scenario.scenario_id for s in iter_scenarios(generated_set / "shards"))
    assert sorted(namespace["streamed"]) == ours and len(namespace["streamed"]) == len(ours)
    tars = [(path, rng) for path, rng in server.RequestHandlerClass.requests if path.endswith(".tar")]
    assert tars and all(rng is not None for _, rng in tars)  # only Range requests: no shard downloaded whole
    spans: dict[str, list[tuple[int, int]]] = {}
    for path, rng in tars:
        start, end = (int(v) for v in rng.removeprefix("bytes=").split("-"))
        spans.setdefault(path, []).append((start, end))
    for ranges in spans.values():  # no byte of a shard fetched twice
        ranges.sort()
        assert all(a[1] < b[0] for a, b in zip(ranges, ranges[1:])), ranges


def test_http_snippet_stops_on_a_damaged_sample(generated_set, tmp_path, monkeypatch):
    copy, _, key = copy_with_corrupt_member(generated_set / "shards" / "argoverse2" / "train",
                                            tmp_path / "shards" / "argoverse2" / "train", shard=1, member=1)
    monkeypatch.chdir(tmp_path)
    server = _served(tmp_path / "shards")
    try:
        base = f"http://127.0.0.1:{server.server_address[1]}/argoverse2/train/"
        namespace: dict = {}
        run_snippet(doc_snippet(0).split("SET = ")[0], namespace)  # read_sample only: the local loop would fail
        code = doc_snippet(2).replace("http://127.0.0.1:8000/argoverse2/train/", base).replace("num_workers=3",
                                                                                             "num_workers=0")
        with pytest.raises(AssertionError, match=f"damaged sample {key}"):
            run_snippet(code, namespace)
    finally:
        server.shutdown()
        server.server_close()


def test_snippet_reads_the_same_scenarios_as_our_decoder(real_data_dir, tmp_path, monkeypatch):
    source = real_data_dir / "argoverse2" / "train"
    if not source.is_dir():
        pytest.skip(f"no AV2 train samples at {source}")
    shutil.copytree(source, tmp_path / "src" / "train")
    (items,) = discover(tmp_path / "src" / "train").values()
    convert_split(items, tmp_path / "shards" / "argoverse2" / "train", "train", ConvertConfig("argoverse2"),
                  progress=False)
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    out = io.StringIO()
    out.write(run_snippet(doc_snippet(), namespace))
    ours = {s.scenario.scenario_id: s.scenario for s in iter_scenarios(tmp_path / "shards")}
    printed = [line.split()[0] for line in out.getvalue().splitlines()]
    assert sorted(printed) == sorted(ours)
    sample = namespace["sample"]  # the snippet's last decoded sample
    reference = ours[sample["scenario_id"]]
    for name in ARRAY_FIELDS:
        np.testing.assert_array_equal(sample[name], getattr(reference, name), err_msg=name)
    assert sample["track_id"] == reference.track_id
    assert os.path.basename(namespace["shard"]["path"]).endswith(".tar")


def test_enum_table_in_schema_doc_matches_the_code():
    text = SCHEMA_MD.read_text()
    for enum in (AgentType, EdgeType, PolylineType, MarkType):
        row = re.search(rf"^\| `{enum.__name__}` \| (.*) \|$", text, re.M)
        assert row, f"{enum.__name__} missing from SCHEMA.md"
        documented = [tuple(item.strip().split(" ", 1)) for item in row.group(1).split(",")]
        assert documented == [(str(int(m)), m.name) for m in enum], enum.__name__


def test_the_bounds_paragraph_states_the_bound_the_code_checks():
    """SCHEMA.md's Bounds paragraph gives the number in limits.py and names every array validate() bounds; and
    validate() draws the line exactly there (independent of the prose: the number is read from the doc)."""
    from smartpretrain.schema import ValidationError, validate
    from smartpretrain.schema.limits import MAX_ABS_COORDINATE_M
    from synthetic_shards import synthetic_scenario

    paragraph = re.search(r"^\*\*Bounds\.\*\* (.*?)\n\n", SCHEMA_MD.read_text(), re.S | re.M)
    assert paragraph, "SCHEMA.md has no Bounds paragraph"
    text = " ".join(paragraph.group(1).split())
    documented = float(re.search(r"`MAX_ABS_COORDINATE_M` = (\d+) m", text).group(1))
    assert documented == MAX_ABS_COORDINATE_M
    for array in ("`position`", "`map_points`", "`signal_stop_point`"):
        assert array in text, array
    for value, passes in ((documented, True), (np.nextafter(np.float32(documented), np.float32(np.inf)), False),
                          (-documented * 1.01, False)):
        scenario = synthetic_scenario(2)
        scenario.position[0, 0, 1] = value
        if passes:
            validate(scenario)
        else:
            with pytest.raises(ValidationError, match=r"position y = .* m at agent 0, step 0"):
                validate(scenario)
