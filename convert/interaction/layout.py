"""Where INTERACTION's files are, in both layouts users have, and what one item (one case) names.

Continuous recordings (the dataset's release): `ROOT/maps/<scene>.osm` and
`ROOT/recorded_trackfiles/<scene>/vehicle_tracks_<NNN>.csv` (+ `pedestrian_tracks_<NNN>.csv` where the scene has
pedestrians and bicycles). They are cut into cases (`slicing.py`); one item per case, split `recorded`.

The prediction benchmark (INTERPRET challenge, v1.2): `ROOT/maps/<scene>.osm` and one folder per split, `train/`
(`<scene>_train.csv`), `val/` (`<scene>_val.csv`), and the test folders `test_single-agent/`,
`test_conditional-single-agent/`, `test_multi-agent/`, `test_conditional-multi-agent/` (`<scene>_obs.csv`); each
file holds many cases (`case_id`). One item per case, the split is the folder's name.

Items are `<csv>#<scenario id>`: a recording's case `<scene>_<NNN>_f<first frame:07d>`, a benchmark case
`<scene>_c<case_id:09d>` (zero-padded so the writer's lexicographic sort follows the file order), and a file that
could not even be scanned `<csv>#<stem>_unreadable` (the reader reports why, so it is counted in skipped.jsonl).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from smartpretrain.convert.inputs import InputRef
from smartpretrain.convert.interaction.slicing import case_starts, check_slicing

MAPS = "maps"
RECORDINGS = "recorded_trackfiles"
RECORDED_SPLIT = "recorded"
BENCHMARK_SPLITS = ("train", "val", "test_single-agent", "test_conditional-single-agent", "test_multi-agent",
                    "test_conditional-multi-agent")
_CASE_SUFFIXES = ("_train", "_val", "_obs")
_TRACK_FILE = re.compile(r"^(vehicle|pedestrian)_tracks_(\d+)\.csv\Z")
_RECORDED_ITEM = re.compile(r"^(?P<scene>.+)_(?P<recording>\d+)_f(?P<start>\d+)\Z")
_CASE_ITEM = re.compile(r"^(?P<scene>.+)_c(?P<case>\d+)\Z")
UNREADABLE = "_unreadable"


@dataclass(frozen=True)
class Item:
    """One case: the file(s) it is read from, its map, and which case of them."""

    scenario_id: str
    scene: str
    files: tuple[Path, ...]  # a recording's vehicle then pedestrian file; a benchmark file alone
    map_path: Path
    start_frame: int | None = None  # recordings
    case_id: int | None = None  # benchmark files
    unreadable: bool = False

    @property
    def recorded(self) -> bool:
        return self.case_id is None


def scene_of_case_file(path: Path) -> str:
    """`DR_CHN_Merging_ZS0_train.csv` -> `DR_CHN_Merging_ZS0` (the map's name)."""
    stem = path.stem
    for suffix in _CASE_SUFFIXES:
        if stem.endswith(suffix):
            return stem[: -len(suffix)]
    return stem


def recording_files(path: Path) -> tuple[Path, ...]:
    """A recording's track files (vehicles first) from either of them."""
    match = _TRACK_FILE.match(path.name)
    if match is None:
        return (path,)
    number = match.group(2)
    both = (path.with_name(f"vehicle_tracks_{number}.csv"), path.with_name(f"pedestrian_tracks_{number}.csv"))
    return tuple(p for p in both if p.is_file() or p == path)


def parse_item(item: str | Path) -> Item:
    text = str(item)
    csv_path, _, fragment = text.rpartition("#")
    if not csv_path:
        raise ValueError(f"not an INTERACTION item (expected <csv>#<scenario id>): {text!r}")
    path = Path(csv_path)
    recorded = _TRACK_FILE.match(path.name) is not None
    files = recording_files(path) if recorded else (path,)
    scene = path.parent.name if recorded else scene_of_case_file(path)
    # <root>/recorded_trackfiles/<scene>/<file> or <root>/<split>/<file>: maps/ is beside either.
    root = path.parent.parent.parent if recorded else path.parent.parent
    map_path = root / MAPS / f"{scene}.osm"
    if fragment.endswith(UNREADABLE):
        return Item(fragment, scene, files, map_path, unreadable=True)
    match = (_RECORDED_ITEM if recorded else _CASE_ITEM).match(fragment)
    if match is None:
        raise ValueError(f"not an INTERACTION item: {text!r}")
    if recorded:
        return Item(fragment, scene, files, map_path, start_frame=int(match.group("start")))
    return Item(fragment, scene, files, map_path, case_id=int(match.group("case")))


def item_inputs(item: str) -> list[InputRef]:
    """A case reads its track file(s) and its scene's map (whole files: one file holds many cases)."""
    parsed = parse_item(item)
    refs = [InputRef(f"{p.parent.name}/{p.name}", str(p)) for p in parsed.files]
    return refs + [InputRef(f"{MAPS}/{parsed.map_path.name}", str(parsed.map_path))]


def _column(path: Path, name: str) -> np.ndarray | None:
    """One column of a CSV (pyarrow, that column only), or None when the file cannot be scanned for it."""
    import pyarrow as pa
    import pyarrow.csv as pv

    try:
        table = pv.read_csv(path, convert_options=pv.ConvertOptions(include_columns=[name],
                                                                    column_types={name: pa.float64()}))
        values = table.column(name).to_numpy(zero_copy_only=False)
    except (pa.ArrowInvalid, OSError, KeyError):
        return None
    return values if np.isfinite(values).all() else None


def recording_items(scene_dir: Path, history_steps: int, future_steps: int, stride_steps: int) -> list[str]:
    """The cases of every recording in one scene folder (module doc)."""
    numbers = sorted({m.group(2) for p in scene_dir.iterdir() if (m := _TRACK_FILE.match(p.name)) and p.is_file()})
    items: list[str] = []
    for number in numbers:
        vehicle = scene_dir / f"vehicle_tracks_{number}.csv"
        primary = vehicle if vehicle.is_file() else scene_dir / f"pedestrian_tracks_{number}.csv"
        frames = [_column(p, "frame_id") for p in recording_files(primary)]
        if any(f is None or not len(f) for f in frames):
            items.append(f"{primary}#{primary.stem}{UNREADABLE}")
            continue
        first = int(min(f.min() for f in frames))  # type: ignore[union-attr]
        last = int(max(f.max() for f in frames))  # type: ignore[union-attr]
        items += [f"{primary}#{scene_dir.name}_{number}_f{start:07d}"
                  for start in case_starts(first, last, history_steps + future_steps, stride_steps)]
    return items


def case_items(split_dir: Path) -> list[str]:
    """The cases of every benchmark file of one split folder, in file order then case order."""
    items: list[str] = []
    for path in sorted(p for p in split_dir.glob("*.csv") if p.is_file()):
        cases = _column(path, "case_id")
        if cases is None or not len(cases) or (cases != np.round(cases)).any():
            items.append(f"{path}#{path.stem}{UNREADABLE}")
            continue
        scene = scene_of_case_file(path)
        items += [f"{path}#{scene}_c{int(c):09d}" for c in np.unique(cases.astype(np.int64))]
    return items


def _is_case_folder(folder: Path) -> bool:
    if folder.name in BENCHMARK_SPLITS:
        return True
    for path in sorted(folder.glob("*.csv"))[:1]:
        with path.open(encoding="utf-8", errors="replace") as f:
            return f.readline().startswith("case_id")
    return False


def _scene_dirs(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_dir() and any(_TRACK_FILE.match(c.name) for c in p.iterdir()))


def _recorded(src: Path, history: int, future: int, stride: int) -> list[str] | None:
    """The recorded cases under SRC (a dataset root, its recorded_trackfiles/, or one scene folder), or None."""
    if any(_TRACK_FILE.match(p.name) for p in src.iterdir()):
        return recording_items(src, history, future, stride)
    folder = src / RECORDINGS if (src / RECORDINGS).is_dir() else src if src.name == RECORDINGS else None
    if folder is None:
        return None
    return [item for scene in _scene_dirs(folder) for item in recording_items(scene, history, future, stride)]


def discover(src: Path | str, split: str | None = None, *, history_steps: int = 10, future_steps: int = 30,
             stride_steps: int = 20) -> dict[str, list[str]]:
    """Split name -> items: `recorded` for the continuous recordings, the folder names for the benchmark's case
    files (a root may hold both). `split` renames a single split, or picks one of several."""
    check_slicing(history_steps, future_steps, stride_steps)
    src = Path(src)
    if not src.is_dir():
        raise FileNotFoundError(f"{src} is not a folder")
    found: dict[str, list[str]] = {}
    recorded = _recorded(src, history_steps, future_steps, stride_steps)
    if recorded is not None:
        found[RECORDED_SPLIT] = recorded
    if _is_case_folder(src):
        found[src.name] = case_items(src)
    else:
        for child in sorted(p for p in src.iterdir() if p.is_dir() and p.name in BENCHMARK_SPLITS):
            found[child.name] = case_items(child)
    found = {name: items for name, items in found.items() if items}
    if not found:
        raise FileNotFoundError(
            f"no INTERACTION tracks under {src}: expected {RECORDINGS}/<scene>/vehicle_tracks_<NNN>.csv (the "
            f"recordings) or benchmark folders ({', '.join(BENCHMARK_SPLITS)}) of <scene>_<split>.csv case files, "
            f"with the maps in {MAPS}/<scene>.osm")
    if split is None:
        return found
    if len(found) == 1:
        return {split: next(iter(found.values()))}
    if split in found:
        return {split: found[split]}
    raise ValueError(f"--split {split!r}: {src} holds splits {', '.join(found)}; name one of them")
