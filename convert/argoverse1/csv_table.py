"""Read one AV1 sequence CSV with polars, turning every way it can be broken into a skip reason.

Its own module so that polars is imported only where CSVs are read: a process that has used polars must not fork
(its thread pool does not survive), and the converter's parent process, which only plans and forks, never needs it.
"""

from __future__ import annotations

from pathlib import Path

import polars as pl
from smartpretrain.convert.errors import SkipScenario

COLUMNS = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME")
NUMERIC = ("TIMESTAMP", "X", "Y")
_SCHEMA = {"TIMESTAMP": pl.Float64, "TRACK_ID": pl.String, "OBJECT_TYPE": pl.String, "X": pl.Float64,
           "Y": pl.Float64, "CITY_NAME": pl.String}


def _first_non_numeric(path: Path) -> str:
    """Re-read as text and name the first value of a numeric column that is not a number."""
    frame = pl.read_csv(path, infer_schema=False)
    for name in NUMERIC:
        if name not in frame.columns:
            continue
        text = frame[name]
        bad = text.cast(pl.Float64, strict=False).is_null() & text.is_not_null()
        if bad.any():
            row = int(bad.arg_max())
            return f"{path}: {name}={text[row]!r} on data row {row + 1}"
    return f"{path}: a numeric column has an unparseable value"


def read_csv_table(path: Path) -> pl.DataFrame:
    if not path.is_file():
        raise SkipScenario("missing csv", str(path))
    try:
        frame = pl.read_csv(path, schema_overrides=_SCHEMA)
    except pl.exceptions.NoDataError as exc:
        raise SkipScenario("empty scenario", f"{path}: {exc}") from exc
    except pl.exceptions.PolarsError as exc:
        try:  # a well-formed table whose numbers do not parse, or a broken file?
            detail = _first_non_numeric(path)
        except pl.exceptions.PolarsError:
            raise SkipScenario("corrupt csv", f"{path}: {type(exc).__name__}: {str(exc).splitlines()[0]}") from exc
        raise SkipScenario("non-numeric values", detail) from exc
    missing = [c for c in COLUMNS if c not in frame.columns]
    if missing:
        raise SkipScenario("csv missing columns", f"{path}: {', '.join(missing)}")
    wrong = [c for c in NUMERIC if frame.schema[c] != pl.Float64]
    if wrong:  # schema_overrides are not applied to a header-only file, say
        raise SkipScenario("non-numeric values", f"{path}: columns {', '.join(wrong)} are not numbers")
    if frame.height == 0:
        raise SkipScenario("empty scenario", f"{path} has no rows")
    return frame
