"""`pip install smartpretrain` is the reader only: its modules import none of the heavy packages, a fresh venv with
just the core dependencies reads a set served over HTTP with every check, and the console scripts of the extras
say which extra to install."""

from __future__ import annotations

import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from synthetic_shards import manifest_ids, write_synthetic_set

REPO = Path(__file__).resolve().parents[2]
# What the light install must not pull in: the converters' and training's packages, the tools' CLI stack.
HEAVY = ("torch", "av2", "polars", "pandas", "matplotlib", "google.protobuf", "pyarrow", "typer", "tqdm", "fsspec")
READER_MODULES = ("smartpretrain.schema", "smartpretrain.schema.shardset", "smartpretrain.schema.shards",
                  "smartpretrain.schema.manifest", "smartpretrain.schema.storage", "smartpretrain.schema.serve",
                  "smartpretrain.schema.validate", "smartpretrain.schema.card", "smartpretrain.schema.mixing",
                  "smartpretrain.schema.storage.cache", "smartpretrain.schema.distinct_sets",
                  "smartpretrain.schema.parent_watch")

READ_OVER_HTTP = textwrap.dedent("""
    import json, subprocess, sys
    from smartpretrain.schema import decode
    from smartpretrain.schema.shardset import ShardSet
    from smartpretrain.schema.shards import iter_scenarios

    url = sys.argv[1]
    (shard_set,) = ShardSet.resolve(url)
    ids = [sample.scenario.scenario_id for sample in iter_scenarios(url)]  # size, sha256, count checked per shard
    members, digests = shard_set.record_members(0)
    one = decode(shard_set.read_member(0, members[-1], digests[-1]))  # one Range read, checked against its sha256
    heavy = [name for name in sys.argv[2].split(",") if name in sys.modules]
    print(json.dumps({"ids": ids, "one": one.scenario_id, "heavy": heavy, "codec": shard_set.manifest["codec"]}))
""")


def test_reader_modules_import_no_heavy_package():
    code = (f"import sys\nfor m in {READER_MODULES!r}: __import__(m)\n"
            f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"the reader imports {out.stdout.strip()}"


def test_core_dependencies_are_the_reader_only():
    tomllib = pytest.importorskip("tomllib")
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    core = {dep.split(">")[0].split("=")[0].split("[")[0].strip() for dep in project["dependencies"]}
    assert core == {"numpy", "msgpack", "blosc2", "zstandard"}
    extras = project["optional-dependencies"]
    assert {"convert", "train", "all", "test", "cli", "plots", "s3"} <= set(extras)
    assert "smartpretrain[convert,train,plots,s3]" in extras["all"]


def _copy_sources(dest: Path) -> Path:
    """The files a wheel is built from, copied (a build in the worktree would leave build/ and egg-info there)."""
    dest.mkdir()
    for name in ("pyproject.toml", "setup.py", "README.md"):
        shutil.copy(REPO / name, dest / name)
    for package in ("schema", "convert", "train"):
        shutil.copytree(REPO / package, dest / package, ignore=shutil.ignore_patterns("__pycache__"))
    return dest


def _pip(*args: str, timeout: int = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pip", "--disable-pip-version-check", *args], capture_output=True,
                          text=True, timeout=timeout)


def _check(step: str, result: subprocess.CompletedProcess) -> None:
    if result.returncode != 0:
        pytest.fail(f"{step} failed:\n{(result.stdout + result.stderr)[-3000:]}")


def core_requirements(wheel: Path) -> list[str]:
    """The wheel's Requires-Dist without an extra: what `pip install smartpretrain` installs."""
    with zipfile.ZipFile(wheel) as archive:
        (name,) = [n for n in archive.namelist() if n.endswith(".dist-info/METADATA")]
        metadata = archive.read(name).decode()
    return [line.split(":", 1)[1].strip() for line in metadata.splitlines()
            if line.startswith("Requires-Dist:") and "extra ==" not in line]


def dependency_closure(requirements: list[str]) -> dict[str, importlib.metadata.Distribution]:
    """Every installed distribution `requirements` need, transitively (markers and requested extras honoured),
    as pip would resolve them against the versions installed here."""
    found: dict[str, importlib.metadata.Distribution] = {}
    todo = [(Requirement(r), frozenset()) for r in requirements]
    visited: set[tuple[str, frozenset]] = set()
    while todo:
        requirement, _ = todo.pop()
        name = canonicalize_name(requirement.name)
        if (name, frozenset(requirement.extras)) in visited:
            continue
        visited.add((name, frozenset(requirement.extras)))
        distribution = found.setdefault(name, importlib.metadata.distribution(requirement.name))
        for text in distribution.requires or ():
            dependency = Requirement(text)
            if dependency.marker is None or any(dependency.marker.evaluate({"extra": e})
                                                for e in (requirement.extras or {""})):
                todo.append((dependency, frozenset()))
    return found


def install_copies(distributions: dict[str, importlib.metadata.Distribution], site: Path) -> None:
    """Put installed distributions into another venv's site-packages, file by file from their RECORD (no index, no
    download): the light venv gets exactly the core dependency closure, nothing else of this environment."""
    for distribution in distributions.values():
        for relative in distribution.files or ():
            if str(relative).startswith(".."):  # console scripts in bin/: not needed to import
                continue
            source, target = Path(distribution.locate_file(relative)), site / relative
            if source.is_file():
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(source, target)


@pytest.fixture(scope="module")
def light_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv with the package's wheel and its core dependencies only, as `pip install smartpretrain` makes
    (offline: the dependencies are this environment's installed copies of exactly the closure the wheel declares)."""
    root = tmp_path_factory.mktemp("light")
    venv = root / "venv"
    made = subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f"cannot create a venv here: {made.stderr.strip()}")
    src = _copy_sources(root / "src")
    _check("building the wheel", _pip("wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(root / "wheels"),
                                      str(src)))
    (wheel,) = (root / "wheels").glob("smartpretrain-*.whl")
    site = Path(subprocess.run([str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_path("
                                "'purelib'))"], capture_output=True, text=True, check=True).stdout.strip())
    closure = dependency_closure(core_requirements(wheel))
    install_copies(closure, site)
    (root / "closure.json").write_text(json.dumps(sorted(closure)))
    _check("installing the wheel", _pip("--python", str(venv / "bin" / "python"), "install", "-q", "--no-deps",
                                        "--no-index", str(wheel)))
    return venv


def test_light_venv_reads_a_set_served_over_http(light_venv, tmp_path):
    python = light_venv / "bin" / "python"
    # cwd: not the worktree, whose smartpretrain.egg-info `python -c` would see as a second distribution
    listed = subprocess.run([str(python), "-c", "import importlib.metadata as m; "
                             "print(','.join(sorted(d.metadata['Name'].lower() for d in m.distributions())))"],
                            capture_output=True, text=True, check=True, cwd=tmp_path).stdout.strip().split(",")
    closure = json.loads((light_venv.parent / "closure.json").read_text())
    assert sorted(canonicalize_name(n) for n in listed) == sorted(closure + ["smartpretrain"])
    assert {"numpy", "msgpack", "blosc2", "zstandard"} <= set(closure)
    assert not {"torch", "av2", "polars", "pandas", "matplotlib", "protobuf", "pyarrow", "typer"} & set(listed)

    ids = write_synthetic_set(tmp_path / "sets" / "synthetic" / "train", 7, 3, codec="zstd")
    assert manifest_ids(tmp_path / "sets" / "synthetic" / "train") == ids
    server = subprocess.Popen(
        [str(python), "-c", "import sys; from smartpretrain.schema.serve import make_server; "
                            "s = make_server(sys.argv[1]); print(s.server_address[1], flush=True); s.serve_forever()",
         str(tmp_path / "sets")], stdout=subprocess.PIPE, text=True)
    try:
        port = int(server.stdout.readline())
        url = f"http://127.0.0.1:{port}/synthetic/train/"
        out = subprocess.run([str(python), "-c", READ_OVER_HTTP, url, ",".join(HEAVY)], capture_output=True,
                             text=True, timeout=120, cwd=tmp_path, env={**os.environ, "PYTHONPATH": ""})
        assert out.returncode == 0, out.stderr
        report = json.loads(out.stdout)
    finally:
        server.terminate()
        server.wait(timeout=10)
    assert report == {"ids": ids, "one": ids[2], "heavy": [], "codec": "zstd"}


@pytest.mark.parametrize("script,extra", [("sp-shards", "cli"), ("sp-convert", "convert"), ("sp-train", "train")])
def test_console_scripts_name_the_missing_extra(light_venv, script, extra):
    run = subprocess.run([str(light_venv / "bin" / script), "--help"], capture_output=True, text=True, timeout=60)
    assert run.returncode == 1
    assert f"needs the [{extra}] extra" in run.stderr and f"pip install 'smartpretrain[{extra}]'" in run.stderr
    assert "Traceback" not in run.stderr


def test_a_missing_optional_package_names_its_extra_and_a_bug_stays_an_error():
    from smartpretrain.schema.extras import MissingExtra, missing_extra, require

    problem = missing_extra(ModuleNotFoundError("no", name="matplotlib.pyplot"), "plots", "sp-shards show")
    assert str(problem) == ("sp-shards show needs the [plots] extra (matplotlib is not installed): "
                            "pip install 'smartpretrain[plots]'")
    assert missing_extra(ModuleNotFoundError("no", name="smartpretrain.schema.nothing"), "plots", "x") is None

    def absent():
        import torch_is_not_a_module_here  # noqa: F401

    with pytest.raises(ModuleNotFoundError):  # not one of the extra's packages: a bug, raised as it is
        require("train", "sp-train", absent)
    with pytest.raises(MissingExtra, match=r"\[s3\]"):
        require("s3", "s3:// URLs", lambda: (_ for _ in ()).throw(ModuleNotFoundError("no", name="s3fs")))


def test_sp_shards_show_without_matplotlib_names_the_plots_extra(sp_shards, tmp_path, monkeypatch):
    write_synthetic_set(tmp_path / "synthetic" / "train", 2, 2)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # `import matplotlib` now raises ModuleNotFoundError
    result = sp_shards("show", tmp_path, "--scenario", "scenario-0001", "--out", tmp_path / "x.png")
    assert result.exit_code == 1
    assert "sp-shards show needs the [plots] extra" in result.output


def test_an_s3_url_in_the_light_venv_names_the_s3_extra(light_venv):
    run = subprocess.run([str(light_venv / "bin" / "python"), "-c",
                          "from smartpretrain.schema.shardset import ShardSet\n"
                          "try:\n    ShardSet.resolve('s3://bucket/shards/')\nexcept OSError as exc:\n    print(exc)"],
                         capture_output=True, text=True, timeout=60, cwd=light_venv)
    assert run.returncode == 0, run.stderr
    expected = "s3://bucket/shards/: reading s3:// URLs needs fsspec and s3fs (pip install 'smartpretrain[s3]')"
    assert expected in run.stdout
