"""Input names a manifest can hold. A file system allows any bytes in a name, but manifests, records and
skipped.jsonl are UTF-8 JSON, so an item whose name is not UTF-8 is not converted: it is counted, shown with
`\\x` escapes, and reported as skipped with that name, while the rest of the run goes on."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

NON_UTF8_REASON = "non-UTF-8 file name"
NON_UTF8_DETAIL = "the name is not valid UTF-8 (shown with \\x escapes); rename the file to convert it"


def is_utf8(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:  # undecodable bytes of a name arrive as lone surrogates (PEP 383)
        return False
    return True


def escaped(text: str) -> str:
    """The name with its non-UTF-8 bytes written as `\\xNN`."""
    return os.fsencode(text).decode("utf-8", "backslashreplace")


def printable_items(items: Iterable[str | Path]) -> tuple[list[str], frozenset[str]]:
    """(every item as text, non-UTF-8 ones escaped; the escaped ones, which are reported instead of read)."""
    texts: list[str] = []
    unreadable: set[str] = set()
    for item in items:
        text = str(item)
        if not is_utf8(text):
            text = escaped(text)
            unreadable.add(text)
        texts.append(text)
    return texts, frozenset(unreadable)
