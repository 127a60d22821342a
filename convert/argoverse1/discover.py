"""Find AV1 sequence CSVs under SRC: a split folder, a split folder with `data/`, or a folder of split folders.

The real layout is `<split>/data/<seq>.csv` (e.g. `train/data/1.csv`): the split is the folder above `data/`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from smartpretrain.convert.argoverse1.city_map import MAP_GLOB
from smartpretrain.convert.inputs import InputRef

if TYPE_CHECKING:
    from smartpretrain.convert.config import ConvertConfig


def _csvs(folder: Path) -> list[str]:
    """The `<seq>.csv` files of one split folder (directly or in its `data/`), as sorted path strings."""
    data = folder / "data"
    where = data if data.is_dir() else folder
    return sorted(str(p) for p in where.glob("*.csv") if p.is_file())


def item_inputs(item: str | Path) -> list[InputRef]:
    """A sequence is read from its CSV (the city maps are the run's shared inputs, below)."""
    return [InputRef(Path(item).name, str(item))]


def shared_inputs(config: ConvertConfig) -> list[InputRef]:
    """The city maps every sequence may be cropped from: a map edited in place makes every shard stale."""
    map_dir = config.option("map_dir")
    if not map_dir:
        return []
    return [InputRef(p.name, str(p)) for p in sorted(Path(str(map_dir)).glob(MAP_GLOB)) if p.is_file()]


def _split_name(folder: Path) -> str:
    return folder.parent.name if folder.name == "data" else folder.name


def discover(src: Path, split: str | None = None) -> dict[str, list[str]]:
    """Split name -> sorted CSV paths (strings, so lexicographic order is the stable processing order)."""
    src = Path(src)
    if not src.is_dir():
        raise FileNotFoundError(f"{src} is not a folder")
    direct = _csvs(src)
    if direct:
        return {split or _split_name(src): direct}
    children = sorted(p for p in src.iterdir() if p.is_dir() and p.name != "maps")
    splits = {c.name: items for c in children if (items := _csvs(c))}
    if not splits:
        raise FileNotFoundError(
            f"no Argoverse 1 sequences under {src}: expected <seq>.csv files in it, in its data/ folder, or one "
            f"level down (one folder per split, e.g. train/data/*.csv)")
    if split is not None:
        raise ValueError(f"--split {split!r} applies to a single split folder, but {src} holds splits "
                         f"{', '.join(splits)}")
    return splits
