"""`sp-shards filter` and `sp-shards split`: derive new shard sets by scenario id, city or agent count.

A derived set is a first-class set: same tar layout, per-shard records with member offsets, a manifest that
`sp-shards validate` accepts, written shard by shard with temp + rename and the manifest last, so an interrupted run
never leaves something that looks complete. A sample keeps its exact bytes unless its split is renamed (then it is
re-encoded with the new split in its metadata, since readers check that samples and manifest agree).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from smartpretrain.schema.codec import CODECS, decode, encode
from smartpretrain.schema.manifest import MANIFEST_NAME
from smartpretrain.schema.scenario import SCHEMA_VERSION, Scenario
from smartpretrain.schema.setio import SetWriter, agent_type_counts, sample_key, track_block
from smartpretrain.schema.shardset import ShardSet
from smartpretrain.schema.storage import is_url


class SelectError(ValueError):
    """A selection that cannot be written (bad criteria, an output that already exists, an empty id list)."""


@dataclass(frozen=True)
class Criteria:
    """What a scenario must satisfy to be selected; empty fields do not constrain."""

    ids: frozenset[str] = frozenset()
    cities: frozenset[str] = frozenset()
    min_agents: int | None = None
    max_agents: int | None = None
    exclude_ids: frozenset[str] = field(default_factory=frozenset)

    def matches(self, sc: Scenario) -> bool:
        if self.ids and sc.scenario_id not in self.ids:
            return False
        if sc.scenario_id in self.exclude_ids:
            return False
        if self.cities and sc.city not in self.cities:
            return False
        if self.min_agents is not None and sc.num_agents < self.min_agents:
            return False
        return self.max_agents is None or sc.num_agents <= self.max_agents

    def as_dict(self) -> dict:
        return {"ids": len(self.ids), "exclude_ids": len(self.exclude_ids), "cities": sorted(self.cities),
                "min_agents": self.min_agents, "max_agents": self.max_agents}


def read_ids(path: Path) -> frozenset[str]:
    """Scenario ids, one per line (blank lines and `#` comments ignored)."""
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as exc:
        raise SelectError(f"{path}: cannot read the id list ({exc})") from exc
    ids = frozenset(s for s in (line.split("#", 1)[0].strip() for line in lines) if s)
    if not ids:
        raise SelectError(f"{path}: no scenario ids in it")
    return ids


@dataclass
class _Output:
    name: str  # output split name
    writer: SetWriter
    scenarios: list[Scenario] = field(default_factory=list)  # kept for the manifest's counts (metadata + rows)


def _route(sources: list[str], out_root: Path, choose: Callable[[Scenario, str], str | None],
           shard_size: int | None, selection: dict, codec: str | None = None) -> list[tuple[Path, dict]]:
    """Send each scenario of each source set to the output split `choose` names (None: drop it).

    `codec`: re-encode every sample with it (e.g. a blosc2-lz4 training cache of blosc2-zstd shards); by default
    the source's bytes are kept."""
    if codec is not None and codec not in CODECS:
        raise SelectError(f"--codec must be one of {', '.join(CODECS)}, got {codec!r}")
    written: list[tuple[Path, dict]] = []
    for manifest_path in sources:
        shard_set = ShardSet.open(manifest_path)
        manifest = shard_set.manifest
        size = shard_size or int((manifest.get("converter") or {}).get("shard_size", 256))
        outputs: dict[str, _Output] = {}
        out_codec = codec or manifest["codec"]
        for raw in shard_set.iter_raw():
            sc = decode(raw.blob)
            target = choose(sc, manifest["split"])
            if target is None:
                continue
            if target not in outputs:
                folder = out_root / manifest["dataset"] / target
                if not is_url(manifest_path) and folder.resolve() == Path(manifest_path).parent.resolve():
                    raise SelectError(f"{folder}: output would overwrite its own source")
                try:
                    outputs[target] = _Output(target, SetWriter(folder, size))
                except FileExistsError as exc:
                    raise SelectError(str(exc)) from exc
            blob = raw.blob
            recoded = out_codec != manifest["codec"]
            if recoded or target != sc.split:  # a new codec may postdate the source's version: then say ours
                sc = sc.replace(split=target, schema_version=SCHEMA_VERSION if recoded else sc.schema_version)
                blob = encode(sc, out_codec)
            outputs[target].writer.add(sample_key(sc.dataset, target, sc.scenario_id), blob)
            outputs[target].scenarios.append(_light(sc))
        for target, output in outputs.items():
            version = manifest["schema_version"] if out_codec == manifest["codec"] else SCHEMA_VERSION
            new = {"format": manifest["format"], "schema_version": version,
                   "codec": out_codec, "dataset": manifest["dataset"], "split": target,
                   "converter": manifest.get("converter", {}),
                   **({"card": manifest["card"]} if manifest.get("card") else {}),
                   "derived_from": {"manifest": manifest_path, "split": manifest["split"],
                                    "counts": manifest["counts"], "tracks": manifest.get("tracks"),
                                    "selection": selection},
                   "tracks": track_block(output.scenarios),
                   "agents_by_type": agent_type_counts(output.scenarios)}
            written.append((output.writer.folder / MANIFEST_NAME, output.writer.finish(new)))
    return written


def _light(sc: Scenario) -> Scenario:
    """Only what the manifest totals need (rows and validity), so large selections do not keep whole maps."""
    return Scenario(sc.dataset, sc.split, sc.scenario_id, sc.dt, sc.num_native_steps, sc.current_step, sc.horizon,
                    sc.origin, track_id=sc.track_id, agent_type=sc.agent_type, valid=sc.valid)


def _sources(paths: Iterable[str | Path]) -> list[str]:
    return ShardSet.locate_all(paths)


def filter_sets(paths: list[str | Path], out_root: Path, criteria: Criteria, *, shard_size: int | None = None,
                split_name: str | None = None, codec: str | None = None) -> list[tuple[Path, dict]]:
    """One new set per source set with the scenarios that match (under OUT/<dataset>/<split or split_name>)."""
    low, high = criteria.min_agents, criteria.max_agents
    if low is not None and high is not None and low > high:
        raise SelectError(f"--min-agents {criteria.min_agents} > --max-agents {criteria.max_agents}")
    return _route(_sources(paths), Path(out_root),
                  lambda sc, split: (split_name or split) if criteria.matches(sc) else None,
                  shard_size, {"mode": "filter", **criteria.as_dict()}, codec)


def split_sets(paths: list[str | Path], out_root: Path, into: dict[str, frozenset[str]], *, rest: str | None = None,
               by_city: bool = False, shard_size: int | None = None, codec: str | None = None
               ) -> list[tuple[Path, dict]]:
    """Partition: each named id list becomes its own split, the others go to `rest` (or are dropped); with
    `by_city`, one split `<split>-<city>` per city instead."""
    if by_city == bool(into):
        raise SelectError("give either --into NAME=IDS_FILE (one or more) or --by-city")
    owners: dict[str, str] = {}
    for name, ids in into.items():
        for sid in ids:
            if sid in owners and owners[sid] != name:
                raise SelectError(f"scenario {sid} is listed in both {owners[sid]!r} and {name!r}: that would leak")
            owners[sid] = name

    def choose(sc: Scenario, split: str) -> str | None:
        if by_city:
            return f"{split}-{re.sub(r'[^A-Za-z0-9_-]', '_', sc.city) or 'nocity'}"
        return owners.get(sc.scenario_id, rest)

    selection = {"mode": "split", "by_city": by_city, "into": {k: len(v) for k, v in into.items()}, "rest": rest}
    return _route(_sources(paths), Path(out_root), choose, shard_size, selection, codec)
