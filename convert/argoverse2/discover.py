"""Find AV2 scenario folders under SRC: one split folder, or a folder of split folders."""

from __future__ import annotations

from pathlib import Path


def is_scenario_dir(path: Path) -> bool:
    """A `<id>/` folder holding at least one of the two native files named after it."""
    sid = path.name
    return path.is_dir() and ((path / f"scenario_{sid}.parquet").exists()
                              or (path / f"log_map_archive_{sid}.json").exists())


def discover(src: Path, split: str | None = None) -> dict[str, list[Path]]:
    """Split name -> sorted scenario folders. A split folder's name is its split unless `split` is given."""
    src = Path(src)
    if not src.is_dir():
        raise FileNotFoundError(f"{src} is not a folder")
    children = sorted(p for p in src.iterdir() if p.is_dir())
    direct = [p for p in children if is_scenario_dir(p)]
    if direct:
        return {split or src.name: direct}
    splits = {c.name: sorted(p for p in c.iterdir() if is_scenario_dir(p)) for c in children}
    splits = {name: items for name, items in splits.items() if items}
    if not splits:
        raise FileNotFoundError(
            f"no Argoverse 2 scenarios under {src}: expected <id>/scenario_<id>.parquet folders, "
            f"directly or one level down (one folder per split)")
    if split is not None:
        raise ValueError(f"--split {split!r} applies to a single split folder, but {src} holds splits "
                         f"{', '.join(splits)}")
    return splits
