"""Scenario <-> bytes: a msgpack envelope of metadata plus one separately compressed buffer per array.

Per-array compression lets a reader in any language decode one field without touching the others, and lets the
byte-shuffle filter see each array's own element size. msgpack carries no code (unlike pickle), so reading a shard
never executes anything.
"""

from __future__ import annotations

import functools
from typing import Any

import msgpack
import numpy as np
from smartpretrain.schema.scenario import ARRAY_FIELDS, META_FIELDS, SCHEMA_VERSION, Scenario
from smartpretrain.schema.versioning import check_compatible

FORMAT_NAME = "smartpretrain.scenario"
DEFAULT_CODEC = "blosc2-zstd"
CODECS = ("blosc2-zstd", "blosc2-lz4", "zstd", "none")
# blosc2-lz4 (schema 1.1) decodes and encodes faster than blosc2-zstd for a few percent more bytes, mostly on the
# map points. Not the default: it would push AV2 `--tracks all` shards over the 0.5x-of-raw size target, and shards
# are what other teams store and serve; a training cache decoded every epoch can choose it. Figures for these
# choices and the levels: bench/README.md, "Figures behind the code".
_BLOSC2_CLEVEL = {"blosc2-lz4": 5, "blosc2-zstd": 1}
# Arrays smaller than this are stored uncompressed (their entry says "codec": "none"): a blosc2 call has a fixed
# cost whatever the size, which for the ~20 tiny per-agent and per-polyline arrays dominated decoding.
RAW_BELOW_BYTES = 512


class DecodeError(ValueError):
    """A sample's bytes are not a valid schema record."""


_blosc2 = None


def _blosc2_single_threaded():
    """blosc2, set to one thread: our arrays are small (tens of KB), so its default of one thread per core made
    decoding slower (thread hand-off costs more than it saves) and oversubscribes DataLoader and converter workers
    (bench/README.md, "Figures behind the code")."""
    global _blosc2
    if _blosc2 is None:
        import blosc2

        blosc2.set_nthreads(1)
        _blosc2 = blosc2
    return _blosc2


def _compress(data: bytes, codec: str, typesize: int) -> bytes:
    if codec == "none":
        return data
    if codec == "zstd":
        import zstandard

        return zstandard.ZstdCompressor(level=3).compress(data)
    if codec in _BLOSC2_CLEVEL:
        blosc2 = _blosc2_single_threaded()
        inner = blosc2.Codec.LZ4 if codec == "blosc2-lz4" else blosc2.Codec.ZSTD
        return blosc2.compress(data, typesize=typesize, clevel=_BLOSC2_CLEVEL[codec], filter=blosc2.Filter.SHUFFLE,
                               codec=inner)
    raise ValueError(f"unknown codec {codec!r}; known: {', '.join(CODECS)}")


def _decompress(data: bytes, codec: str, writable: bool = False) -> bytes | bytearray:
    """The raw array bytes; `writable`: a bytearray, so arrays over it can be written (torch takes them without a
    copy or a warning), at the cost of one copy (a writable decode puts blosc2 arrays straight into numpy's:
    `_blosc2_into_new_array`)."""
    if codec == "none":
        return bytearray(data) if writable else data
    if codec == "zstd":
        import zstandard

        raw = zstandard.ZstdDecompressor().decompress(data)
        return bytearray(raw) if writable else raw
    if codec in _BLOSC2_CLEVEL:  # a blosc2 chunk names its own inner codec
        return _blosc2_single_threaded().decompress(data, as_bytearray=writable)
    raise DecodeError(f"unknown codec {codec!r}; this reader (schema {SCHEMA_VERSION}) knows {', '.join(CODECS)}: "
                      "data from a newer smartpretrain needs a newer reader")


def _blosc2_into_new_array(entry: dict) -> np.ndarray:
    """A blosc2 array decompressed straight into a new, writable numpy array of its shape: no bytearray made and
    viewed (a few percent of a writable decode). The chunk's own size must be the array's, as frombuffer checks."""
    value = np.empty(entry["shape"], dtype=_dtype(entry["dtype"]))
    data = entry["data"]
    # The chunk header's nbytes (Blosc2 chunk format, bytes 4-8): a fraction of get_cbuffer_sizes' cost.
    size = int.from_bytes(data[4:8], "little") if len(data) >= 16 else -1
    if size != value.nbytes:
        raise ValueError(f"{size} bytes decompressed for a {value.dtype} array of shape {list(value.shape)}")
    if size:
        _blosc2_single_threaded().decompress(data, dst=value)
    return value


def encode(scenario: Scenario, codec: str = DEFAULT_CODEC) -> bytes:
    """Serialize a scenario. Arrays are stored little-endian, C order, in the dtype ARRAY_FIELDS names."""
    arrays: dict[str, Any] = {}
    for name, (dtype, _shape) in ARRAY_FIELDS.items():
        value = np.ascontiguousarray(getattr(scenario, name), dtype=np.dtype(dtype).newbyteorder("<"))
        entry = {"dtype": value.dtype.str, "shape": list(value.shape)}
        if value.nbytes < RAW_BELOW_BYTES and codec != "none":
            entry["codec"] = "none"  # tiny arrays: a decompress call costs more than the bytes it saves
            entry["data"] = value.tobytes()
        else:
            entry["data"] = _compress(value.tobytes(), codec, value.dtype.itemsize)
        arrays[name] = entry
    envelope = {
        "format": FORMAT_NAME,
        "schema_version": scenario.schema_version,
        "codec": codec,
        "meta": scenario.meta(),
        "track_id": list(scenario.track_id),
        "arrays": arrays,
    }
    return msgpack.packb(envelope, use_bin_type=True)


_TARGET_DTYPES = [(name, np.dtype(dtype)) for name, (dtype, _shape) in ARRAY_FIELDS.items()]
_compatible_versions: set[str] = set()


@functools.lru_cache(maxsize=64)
def _dtype(text: str) -> np.dtype:
    return np.dtype(text)


def decode(data: bytes | memoryview, writable: bool = False) -> Scenario:
    """Parse bytes written by `encode`; refuses another major schema version. Arrays are read-only views of the
    decompressed bytes unless `writable` (what torch.from_numpy needs to share them without a warning).

    Per-array work is kept to a few C calls (a decoded scenario has ~30 arrays, so ~1 us of Python per array is
    a visible share of decoding).
    """
    try:
        envelope = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise DecodeError(f"not a msgpack record: {exc}") from exc
    if not isinstance(envelope, dict) or envelope.get("format") != FORMAT_NAME:
        raise DecodeError(f"not a {FORMAT_NAME} record")
    version = str(envelope.get("schema_version"))
    if version not in _compatible_versions:
        check_compatible(version, SCHEMA_VERSION)
        _compatible_versions.add(version)
    codec = envelope["codec"]
    meta = envelope["meta"]
    kwargs: dict[str, Any] = {name: meta[name] for name in META_FIELDS if name in meta}
    kwargs["schema_version"] = version  # the envelope's version is authoritative
    kwargs["origin"] = np.asarray(meta["origin"], dtype=np.float64)
    kwargs["track_id"] = list(envelope["track_id"])
    arrays = envelope["arrays"]
    for name, dtype in _TARGET_DTYPES:
        entry = arrays.get(name)
        if entry is None:  # a field added in a later minor version that this record predates
            continue
        try:
            array_codec = entry.get("codec", codec)
            if writable and array_codec in _BLOSC2_CLEVEL:
                value = _blosc2_into_new_array(entry)
            else:
                raw = entry["data"] if array_codec == "none" and not writable else \
                    _decompress(entry["data"], array_codec, writable)
                value = np.frombuffer(raw, dtype=_dtype(entry["dtype"])).reshape(entry["shape"])
            kwargs[name] = value if value.dtype == dtype else value.astype(dtype)
        except DecodeError:
            raise
        except Exception as exc:
            raise DecodeError(f"array {name!r} is corrupt: {exc}") from exc
    return Scenario(**kwargs)


def sample_meta(blob: bytes | memoryview) -> dict:
    """A sample's metadata without decompressing its arrays (cheap: msgpack only)."""
    return msgpack.unpackb(blob, raw=False)["meta"]
