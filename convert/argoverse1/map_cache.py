"""Each city map parsed once per process (every worker converts many sequences of the same two cities), and
before a multi-worker run once in the parent, the cities in parallel, so the forked workers inherit them."""

from __future__ import annotations

import io
import multiprocessing
import sys
from dataclasses import fields
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from smartpretrain.convert.argoverse1.city_map import MAP_GLOB, CityMap, MapFormatError, city_map_path
from smartpretrain.convert.argoverse1.map_xml import parse_city_map
from smartpretrain.convert.lane_grid import LaneGrid

if TYPE_CHECKING:
    from smartpretrain.convert.config import ConvertConfig

# (resolved path, size, mtime_ns) -> parsed map or the error it raised; one entry per city file per process.
_CACHE: dict[tuple[str, int, int], CityMap | MapFormatError] = {}


def load_city_map(map_dir: Path, city: str) -> CityMap | None:
    """The parsed map of `city` in `map_dir` (cached per process), None when the folder has no file for it.

    A file rewritten in place (other size or mtime) is parsed again; a malformed one raises MapFormatError every
    time it is asked for, without being re-parsed.
    """
    path = city_map_path(map_dir, city)
    if path is None:
        return None
    key = _cache_key(path)
    cached = _CACHE.get(key)
    if cached is None:
        try:
            cached = parse_city_map(path, city)
        except MapFormatError as exc:
            cached = exc
        _CACHE[key] = cached
    if isinstance(cached, MapFormatError):
        raise cached
    return cached


def _cache_key(path: Path) -> tuple[str, int, int]:
    stat = path.stat()
    return str(path.resolve()), stat.st_size, stat.st_mtime_ns


def _map_to_bytes(city_map: CityMap) -> bytes:
    """A parsed map as .npz bytes (arrays and scalars only, never pickle), to hand it from one process to another."""
    grid = city_map.grid
    arrays = {f.name: getattr(city_map, f.name) for f in fields(CityMap) if f.name not in ("city", "path", "grid")}
    arrays |= {f"grid_{f.name}": np.asarray(getattr(grid, f.name)) for f in fields(LaneGrid)}
    buffer = io.BytesIO()
    np.savez(buffer, city=np.array(city_map.city), path=np.array(str(city_map.path)), **arrays)
    return buffer.getvalue()


def _map_from_bytes(data: bytes) -> CityMap:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        grid = LaneGrid(float(z["grid_cell"]), float(z["grid_x0"]), float(z["grid_y0"]), int(z["grid_nx"]),
                        int(z["grid_ny"]), z["grid_keys"], z["grid_lanes"])
        arrays = {f.name: z[f.name] for f in fields(CityMap) if f.name not in ("city", "path", "grid")}
        return CityMap(city=str(z["city"]), path=Path(str(z["path"])), grid=grid, **arrays)


def _parse_in_child(path: Path, city: str, conn) -> None:
    """Child side of `preload_city_maps`: parse one file and send it back (b"E" + message for a format error)."""
    try:
        conn.send_bytes(b"M" + _map_to_bytes(parse_city_map(path, city)))
    except MapFormatError as exc:
        conn.send_bytes(b"E" + str(exc).encode())
    finally:
        conn.close()


def _city_of(path: Path) -> str:
    return path.name.split("_")[2]  # pruned_argoverse_<CITY>_<id>_vector_map.xml


def preload_city_maps(map_dir: Path) -> None:
    """Fill the per-process cache with every city map in `map_dir` (errors are cached too and raised per scenario).

    Called in the parent before the workers fork. The files are parsed in parallel, one forked process per city
    beyond the first, because this parse is the serial part of a run that Amdahl's law charges to every worker
    count. The forked parsers return their map as .npz bytes over a pipe. Where fork is unsafe (polars is loaded
    here: its thread pool does not survive a fork) or unavailable, the files are parsed one after another.
    """
    paths = [p for p in sorted(Path(map_dir).glob(MAP_GLOB)) if _CACHE.get(_cache_key(p)) is None]
    children = []
    if len(paths) > 1 and "polars" not in sys.modules and "fork" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("fork")
        for path in paths[1:]:
            receive, send = context.Pipe(duplex=False)
            child = context.Process(target=_parse_in_child, args=(path, _city_of(path), send), daemon=True)
            child.start()
            send.close()
            children.append((path, child, receive))
        paths = paths[:1]
    for path in paths:
        try:
            load_city_map(map_dir, _city_of(path))
        except MapFormatError:
            pass
    for path, child, receive in children:
        try:
            message = receive.recv_bytes()
        except EOFError:  # the child died without an answer: parse here instead
            message = b""
        finally:
            receive.close()
            child.join()
        if message[:1] == b"M":
            _CACHE[_cache_key(path)] = _map_from_bytes(message[1:])
        elif message[:1] == b"E":
            _CACHE[_cache_key(path)] = MapFormatError(message[1:].decode())
        else:
            try:
                load_city_map(map_dir, _city_of(path))
            except MapFormatError:
                pass


def preload_for(config: ConvertConfig) -> None:
    """The plug-in's `prepare`: parse every city map of `--map-dir` once in the parent before workers fork."""
    map_dir = config.option("map_dir")
    if map_dir:
        preload_city_maps(Path(str(map_dir)))
