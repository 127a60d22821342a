"""Find tracklog scenarios: SRC is a split folder of drives or a folder of split folders.

An item is one scenario, `<drive>.csv#<scenario_id>`: a drive holds several scenarios, and the writer sorts the
items, so the file order and then the scenario ids (zero-padded in the sample) fix the shard contents.
"""

from __future__ import annotations

import csv
from pathlib import Path

from smartpretrain.convert.inputs import InputRef

from sp_tracklog.format import MAP_SUFFIX, TRACKS_SUFFIX


def scenario_ids(path: Path) -> list[str]:
    """The distinct scenario ids of one drive CSV, in first-seen order (a file without the column has none)."""
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        if "scenario_id" not in (reader.fieldnames or ()):
            return []
        return list(dict.fromkeys(row["scenario_id"] for row in reader))


def split_item(item: str) -> tuple[Path, str]:
    path, _, scenario = str(item).rpartition("#")
    return Path(path), scenario


def item_inputs(item: str) -> list[InputRef]:
    """A scenario reads its drive's CSV and the drive's map."""
    csv_path, _ = split_item(item)
    map_path = csv_path.with_suffix(MAP_SUFFIX)
    return [InputRef(csv_path.name, str(csv_path)), InputRef(map_path.name, str(map_path))]


def _items(folder: Path) -> list[str]:
    drives = sorted(p for p in folder.glob(f"*{TRACKS_SUFFIX}") if p.is_file())
    return [f"{drive}#{sid}" for drive in drives for sid in scenario_ids(drive)]


def discover(src: Path, split: str | None = None) -> dict[str, list[str]]:
    """Split name -> items. A split folder's name is its split unless `split` is given."""
    src = Path(src)
    direct = _items(src)
    if direct:
        return {split or src.name: direct}
    splits = {c.name: items for c in sorted(src.iterdir()) if c.is_dir() and (items := _items(c))}
    if not splits:
        raise FileNotFoundError(f"no tracklog drives under {src}: expected <drive>.csv files with a scenario_id "
                                f"column, directly or one level down (one folder per split)")
    if split is not None:
        raise ValueError(f"--split {split!r} applies to a single split folder, but {src} holds splits "
                         f"{', '.join(splits)}")
    return splits
