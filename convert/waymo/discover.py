"""Find WOMD scenario records: SRC is a TFRecord file, a folder of them, a glob, or a folder of split folders.

An item is one record, named `<path>#<index:06d>@<offset>+<length>`: the zero-padded index makes the writer's
lexicographic sort follow the file order (so shard contents are deterministic), and the byte offset and length
let a worker read its record without rescanning the file. A framing problem found while scanning (a corrupt length
CRC, a truncated tail) becomes an item `<path>#<index:06d>!<kind>@<offset>`, so the reader raises SkipScenario
for it and it is counted and reported in skipped.jsonl with file, record index and byte offset like any other bad
scenario; the records before it are still converted (those after a corrupt length cannot be found at all).

A file whose first record is a `tf.train.Example` (WOMD's other release format) is refused here with an error,
since none of its records can be converted.
"""

from __future__ import annotations

import glob
from pathlib import Path

from smartpretrain.convert.inputs import InputRef
from smartpretrain.convert.waymo.tfrecord import (
    FOOTER_BYTES,
    HEADER_BYTES,
    TF_EXAMPLE_PREFIX_BYTES,
    looks_like_tf_example,
    read_prefix,
    scan,
)

PATTERN = "*.tfrecord*"
EMPTY_FILE = "empty file"
_GLOB_CHARS = set("*?[")


def record_item(path: Path | str, index: int, offset: int, length: int) -> str:
    return f"{path}#{index:06d}@{offset}+{length}"


def problem_item(path: Path | str, index: int, kind: str, offset: int) -> str:
    return f"{path}#{index:06d}!{kind.replace(' ', '-')}@{offset}"


def parse_item(item: str) -> tuple[str, int, int | None, int | None, str | None]:
    """(path, index, offset, length, problem) of an item; offset/length are None for problem items."""
    path, _, rest = str(item).rpartition("#")
    if not path:
        raise ValueError(f"not a WOMD record item (expected <path>#<index>@<offset>+<length>): {item!r}")
    if "!" in rest:
        index, _, problem = rest.partition("!")
        return path, int(index), None, None, problem
    index, _, span = rest.partition("@")
    offset, _, length = span.partition("+")
    return path, int(index), int(offset), int(length), None


def item_inputs(item: str) -> list[InputRef]:
    """What one item reads: its record's bytes (header, data, CRC), or the whole file for a problem item."""
    path, _, offset, length, problem = parse_item(item)
    if problem is not None or offset is None or length is None:
        return [InputRef(Path(path).name, path)]
    return [InputRef(Path(path).name, path, ((offset, HEADER_BYTES + length + FOOTER_BYTES),))]


def file_items(path: Path) -> list[str]:
    """The items of one TFRecord file (records, then the framing problem that ended the scan, if any).

    An empty file is one problem item, so it is reported and counted instead of adding nothing without a word.
    """
    if Path(path).stat().st_size == 0:
        return [problem_item(path, 0, EMPTY_FILE, 0)]
    refs, problems = scan(path)
    if refs and looks_like_tf_example(read_prefix(path, refs[0]), complete=refs[0].length <= TF_EXAMPLE_PREFIX_BYTES):
        raise ValueError(f"{path} is a tf.Example file (WOMD's tf_example format): this converter needs Scenario "
                         f"protos, so convert the scenario/ TFRecords (uncompressed/scenario/<split>/*.tfrecord-*) "
                         f"instead")
    items = [record_item(path, r.index, r.offset, r.length) for r in refs]
    items += [problem_item(path, p.index, p.kind, p.offset) for p in problems]
    return items


def _files_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.glob(PATTERN) if p.is_file() and not p.name.startswith("."))


def discover(src: Path | str, split: str | None = None) -> dict[str, list[str]]:
    """Split name -> items. A file's or split folder's split is its folder's name unless `split` is given."""
    text = str(src)
    src = Path(src)
    if not src.exists() and _GLOB_CHARS & set(text):
        files = sorted(Path(p) for p in glob.glob(text) if Path(p).is_file())
        if not files:
            raise FileNotFoundError(f"no files match {text}")
        return {split or files[0].parent.name: [i for f in files for i in file_items(f)]}
    if src.is_file():
        return {split or src.parent.name: file_items(src)}
    if not src.is_dir():
        raise FileNotFoundError(f"{src} does not exist")
    direct = _files_in(src)
    if direct:
        return {split or src.name: [i for f in direct for i in file_items(f)]}
    splits = {c.name: _files_in(c) for c in sorted(src.iterdir()) if c.is_dir()}
    splits = {name: files for name, files in splits.items() if files}
    if not splits:
        raise FileNotFoundError(f"no WOMD TFRecord files ({PATTERN}) under {src}, directly or one level down "
                                f"(one folder per split)")
    if split is not None:
        raise ValueError(f"--split {split!r} applies to a single split folder, but {src} holds splits "
                         f"{', '.join(splits)}")
    return {name: [i for f in files for i in file_items(f)] for name, files in splits.items()}
