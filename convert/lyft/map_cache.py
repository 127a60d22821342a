"""The semantic map parsed once per process (every scene of a run reads the same city map), and once in the parent
before a multi-worker run so the forked workers inherit it; where meta.json is found."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from smartpretrain.convert.lyft.geo import MetaError, read_world_to_ecef
from smartpretrain.convert.lyft.semantic_map import LyftMap, MapFormatError, parse_map

if TYPE_CHECKING:
    from smartpretrain.convert.config import ConvertConfig

META_NAME = "meta.json"
# (map path, size, mtime_ns, meta path, size, mtime_ns) -> the parsed map or the error it raised.
_CACHE: dict[tuple, LyftMap | MapFormatError] = {}


def find_meta(map_path: Path, meta: Path | None) -> Path | None:
    """`--meta` when given, else meta.json beside the map or one folder up (the release keeps it in the dataset
    root, the map in semantic_map/)."""
    if meta is not None:
        return Path(meta)
    for folder in (Path(map_path).parent, Path(map_path).parent.parent):
        if (folder / META_NAME).is_file():
            return folder / META_NAME
    return None


def _stat_key(path: Path | None) -> tuple:
    if path is None:
        return (None, None, None)
    stat = path.stat()
    return str(path.resolve()), stat.st_size, stat.st_mtime_ns


def load_map(map_path: Path, meta: Path | None) -> LyftMap:
    """The parsed map (cached per process); raises FileNotFoundError for a missing file, MapFormatError for one
    that cannot be read (cached too, so a broken map is not parsed again for every scene)."""
    map_path = Path(map_path)
    meta_path = find_meta(map_path, meta)
    key = (*_stat_key(map_path), *_stat_key(meta_path))
    cached = _CACHE.get(key)
    if cached is None:
        try:
            world_to_ecef = read_world_to_ecef(meta_path) if meta_path is not None else None
            cached = parse_map(map_path, map_path.read_bytes(), world_to_ecef)
        except (MapFormatError, MetaError) as exc:
            cached = MapFormatError(str(exc))
        _CACHE[key] = cached
    if isinstance(cached, MapFormatError):
        raise cached
    return cached


def preload_for(config: ConvertConfig) -> None:
    """The plug-in's `prepare`: parse the map in the parent before workers fork (errors surface per scene)."""
    map_path = config.option("map_path")
    if not map_path:
        return
    meta = config.option("meta_path")
    try:
        load_map(Path(str(map_path)), Path(str(meta)) if meta else None)
    except (OSError, MapFormatError):
        pass
