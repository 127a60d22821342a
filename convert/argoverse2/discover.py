"""Find AV2 scenario folders under SRC: one split folder, or a folder of split folders.

A scenario folder is `<id>/` holding `scenario_<id>.parquet` and `log_map_archive_<id>.json`. A folder that holds
parquet or json files under other names is a scenario folder too (its files misnamed, e.g. renamed by hand or
extracted into the wrong folder): it is listed, so the reader skips it with a reason and the run counts it, rather
than leaving it out of "found" without a word.
"""

from __future__ import annotations

from pathlib import Path

from smartpretrain.convert.inputs import InputRef

NATIVE_SUFFIXES = (".parquet", ".json")


def scenario_files(scenario_dir: Path) -> tuple[Path, Path]:
    """The two native files of one scenario folder `<id>/` (named after the folder's id)."""
    sid = scenario_dir.name
    return scenario_dir / f"scenario_{sid}.parquet", scenario_dir / f"log_map_archive_{sid}.json"


def is_scenario_dir(path: Path) -> bool:
    """A `<id>/` folder holding at least one of the two native files named after it."""
    return path.is_dir() and any(f.exists() for f in scenario_files(path))


def looks_like_scenario_dir(path: Path) -> bool:
    """A scenario folder, or a (not hidden) folder with parquet or json files named otherwise."""
    if path.name.startswith(".") or not path.is_dir():
        return False
    return is_scenario_dir(path) or any(f.suffix in NATIVE_SUFFIXES and f.is_file() for f in path.iterdir())


def item_inputs(item: str | Path) -> list[InputRef]:
    """The two files one scenario is read from (named `<id>/<file>`, so a moved source still resumes)."""
    folder = Path(item)
    return [InputRef(f"{folder.name}/{f.name}", str(f)) for f in scenario_files(folder)]


def discover(src: Path, split: str | None = None) -> dict[str, list[Path]]:
    """Split name -> sorted scenario folders. A split folder's name is its split unless `split` is given."""
    src = Path(src)
    if not src.is_dir():
        raise FileNotFoundError(f"{src} is not a folder")
    children = sorted(p for p in src.iterdir() if p.is_dir())
    direct = [p for p in children if looks_like_scenario_dir(p)]
    if direct:
        return {split or src.name: direct}
    splits = {c.name: sorted(p for p in c.iterdir() if looks_like_scenario_dir(p)) for c in children}
    splits = {name: items for name, items in splits.items() if items}
    if not splits:
        raise FileNotFoundError(
            f"no Argoverse 2 scenarios under {src}: expected <id>/scenario_<id>.parquet folders, "
            f"directly or one level down (one folder per split)")
    if split is not None:
        raise ValueError(f"--split {split!r} applies to a single split folder, but {src} holds splits "
                         f"{', '.join(splits)}")
    return splits
