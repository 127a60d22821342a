"""`sp-shards mirror` and what is already in the destination, and what the manifest's paths say: a stray file in a
set's folder is refused by name (never reported complete, never deleted), shard paths in sub-folders are mirrored,
paths that lead out of the folder are refused (`..`, a symlink on the way), and a byte changed in a shard's tar
padding, outside every member, is caught by the whole-shard sha256."""

from __future__ import annotations

import contextlib
import hashlib
import json
import shutil
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from smartpretrain.schema.serve import make_server
from synthetic_shards import write_synthetic_set


@contextlib.contextmanager
def serving(root: Path) -> Iterator[str]:
    server = make_server(root)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()


def files(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> Path:
    """A root of two sets: a/ (synthetic/train) and b/ (other/val), 3 shards each."""
    root = tmp_path_factory.mktemp("mirror-layout")
    write_synthetic_set(root / "a", 6, 2)
    write_synthetic_set(root / "b", 6, 2, dataset="other", split="val", first=50)
    return root


def test_a_stray_file_in_the_destination_is_named_and_the_set_not_called_complete(served, tmp_path, sp_shards):
    dest = tmp_path / "copy"
    stray_folder = dest / "synthetic" / "train"
    stray_folder.mkdir(parents=True)
    (stray_folder / "shard-000099.tar").write_bytes(b"someone else's shard")
    (stray_folder / "notes.txt").write_text("mine")
    with serving(served) as url:
        result = sp_shards("mirror", url + "a/", dest, "-q")
        other = sp_shards("mirror", url + "b/", dest, "-q")
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    assert (f"FAIL {stray_folder} holds 2 file(s) the manifest of {url}a/manifest.json does not list "
            f"(notes.txt, shard-000099.tar)") in result.stderr
    assert "synthetic/train: 0 shard(s) fetched, 0 kept" in result.stdout and "[NOT MIRRORED" in result.stdout
    assert "[complete]" not in result.stdout
    assert sorted(p.name for p in stray_folder.iterdir()) == ["notes.txt", "shard-000099.tar"]  # nothing deleted
    assert other.exit_code == 0 and "other/val: 3 shard(s) fetched, 0 kept" in other.stdout, other.output
    (stray_folder / "notes.txt").unlink()
    (stray_folder / "shard-000099.tar").unlink()
    with serving(served) as url:
        assert sp_shards("mirror", url + "a/", dest, "-q").exit_code == 0
        (stray_folder / "shard-000007.tar").write_bytes(b"added after a complete mirror")
        again = sp_shards("mirror", url + "a/", dest, "-q")
    assert again.exit_code == 1 and "does not list (shard-000007.tar)" in again.stderr, again.output


def test_a_stray_in_one_set_of_a_root_does_not_stop_the_others(served, tmp_path, sp_shards):
    root = Path(shutil.copytree(served, tmp_path / "root"))
    assert sp_shards("index", root).exit_code == 0
    dest = tmp_path / "copy"
    (dest / "b").mkdir(parents=True)  # other/val: the first set in the index's order
    (dest / "b" / "shard-000003.tar").write_bytes(b"stray")
    with serving(root) as url:
        result = sp_shards("mirror", url, dest, "-q")
    assert result.exit_code == 1 and "does not list (shard-000003.tar)" in result.stderr, result.output
    assert result.stdout.index("other/val") < result.stdout.index("synthetic/train")
    assert "synthetic/train: 3 shard(s) fetched, 0 kept" in result.stdout and "[complete]" in result.stdout
    assert files(dest / "a") == files(root / "a")


def in_subfolder(source: Path, dest: Path, folder: str = "parts") -> Path:
    """A copy of a set whose shards and records live in `folder/` (the manifest's paths say so)."""
    shutil.copytree(source, dest)
    manifest = json.loads((dest / "manifest.json").read_text())
    (dest / folder).mkdir()
    for entry in manifest["shards"]:
        for key in ("path", "index"):
            (dest / entry[key]).rename(dest / folder / entry[key])
            entry[key] = f"{folder}/{entry[key]}"
    (dest / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return dest


def test_a_manifest_with_sub_folder_shard_paths_is_mirrored(served, tmp_path, sp_shards):
    root = tmp_path / "root"
    in_subfolder(served / "a", root / "a")
    dest = tmp_path / "copy"
    with serving(root) as url:
        result = sp_shards("mirror", url + "a/", dest, "-q")
        assert result.exit_code == 0, result.output
        assert "synthetic/train: 3 shard(s) fetched, 0 kept" in result.stdout and "[complete]" in result.stdout
        rerun = sp_shards("mirror", url + "a/", dest, "-q")  # the copies in the sub-folder are found and kept
    assert rerun.exit_code == 0 and "0 shard(s) fetched, 3 kept" in rerun.stdout, rerun.output
    assert files(dest / "synthetic" / "train") == files(root / "a")
    checked = sp_shards("validate", dest)
    assert checked.exit_code == 0 and "6 scenarios in 1 shard set(s) checked, 0 failure(s)" in checked.stdout


def test_paths_that_lead_out_of_the_folder_are_refused(served, tmp_path, sp_shards):
    root = tmp_path / "root"
    evil = Path(shutil.copytree(served / "a", root / "evil"))
    manifest = json.loads((evil / "manifest.json").read_text())
    manifest["shards"][0]["path"] = "../../outside.tar"
    (evil / "manifest.json").write_text(json.dumps(manifest))
    in_subfolder(served / "a", root / "sub")
    dest, outside = tmp_path / "copy", tmp_path / "outside"
    outside.mkdir()
    (dest / "synthetic" / "train").mkdir(parents=True)
    (dest / "synthetic" / "train" / "parts").symlink_to(outside)  # a symlink on the way out of the set's folder
    with serving(root) as url:
        traversal = sp_shards("mirror", url + "evil/", tmp_path / "copy2", "-q")
        through_link = sp_shards("mirror", url + "sub/", dest, "-q")
    assert traversal.exit_code == 1 and "path '../../outside.tar' leaves its folder" in traversal.stderr
    assert not (tmp_path / "outside.tar").exists() and "Traceback" not in traversal.output
    assert through_link.exit_code == 1 and "leads out of" in through_link.stderr, through_link.output
    assert list(outside.iterdir()) == [] and "Traceback" not in through_link.output


def padding_offset(folder: Path, shard: int) -> int:
    """An offset in shard `shard`'s tar that lies in no member: the zero padding after a member's data (or the
    end-of-archive blocks)."""
    manifest = json.loads((folder / "manifest.json").read_text())
    record = json.loads((folder / manifest["shards"][shard]["index"]).read_text())
    for _, offset, size in record["members"]:
        if size % 512:
            return offset + size + 3
    return manifest["shards"][shard]["bytes"] - 1


def test_a_byte_changed_in_tar_padding_is_refused_by_the_whole_shard_sha256(served, tmp_path, sp_shards):
    folder = Path(shutil.copytree(served / "a", tmp_path / "root" / "a"))
    tar = folder / "shard-000001.tar"
    data = bytearray(tar.read_bytes())
    at = padding_offset(folder, 1)
    assert data[at] == 0
    data[at] = 0x55
    tar.write_bytes(bytes(data))  # same size; every member (and so every member_sha256) unchanged
    record = json.loads((folder / "shard-000001.json").read_text())
    for (_, offset, size), digest in zip(record["members"], record["member_sha256"]):
        assert hashlib.sha256(data[offset:offset + size]).hexdigest() == digest
    with serving(folder.parent) as url:
        result = sp_shards("mirror", url + "a/", tmp_path / "copy", "-q")
    assert result.exit_code == 1, result.output
    assert "shard-000001.tar: sha256" in result.stderr and "does not match the manifest's" in result.stderr
    assert "INCOMPLETE (1 shard(s) failed; rerun)" in result.stdout
    got = tmp_path / "copy" / "synthetic" / "train"
    assert not (got / "shard-000001.tar").exists() and not (got / "manifest.json").exists()
