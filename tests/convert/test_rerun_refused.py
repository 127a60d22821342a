"""A rerun into the same `--out` from other source scenarios (same options) is refused, naming the shard, and the
folder is left as it was: mixing two sources' shards under one manifest would be a set that is neither."""

from __future__ import annotations

import hashlib
from pathlib import Path


def digests(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_rerun_from_other_source_scenarios_is_refused(tmp_path, sp_convert):
    for seed in (1, 2):
        made = sp_convert("sample", "argoverse2", "--out", tmp_path / f"native-{seed}", "--scenarios", 4, "--seed",
                          seed, "--quiet")
        assert made.exit_code == 0, made.output
    first, second = (sorted(p.name for p in (tmp_path / f"native-{seed}" / "train").iterdir()) for seed in (1, 2))
    assert len(first) == len(second) == 4 and not set(first) & set(second)  # other scenarios, as many
    out = tmp_path / "shards"
    done = sp_convert("argoverse2", tmp_path / "native-1" / "train", "--out", out, "--shard-size", 2, "--quiet")
    assert done.exit_code == 0, done.output
    before = digests(out)
    rerun = sp_convert("argoverse2", tmp_path / "native-2" / "train", "--out", out, "--shard-size", 2, "--quiet")
    assert rerun.exit_code == 2 and "Traceback" not in rerun.output, rerun.output
    assert f"{out / 'argoverse2' / 'train' / 'shard-000000.tar'} was made from other source scenarios" in rerun.stderr
    assert digests(out) == before  # nothing rewritten, nothing mixed in
    again = sp_convert("argoverse2", tmp_path / "native-1" / "train", "--out", out, "--shard-size", 2, "--quiet")
    assert again.exit_code == 0 and "0 new, 2 reused" in again.output, again.output  # the same source still resumes
