"""`sp-shards stats`: what is in a shard tree, per dataset and split, so a consuming team can trust it before use.

Two sources, kept apart on purpose: the manifest and `skipped.jsonl` say what the converter saw *before* the track
policy (all tracks, complete vs incomplete, skip reasons); the decoded samples say what was *kept* (agents by type
and category, valid lengths, map polylines). Markdown for people, JSON for machines, PNGs for a glance.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from smartpretrain.schema.codec import decode
from smartpretrain.schema.enums import AgentType, PolylineType, TrackCategory
from smartpretrain.schema.manifest import SKIPPED_NAME, ManifestError
from smartpretrain.schema.progress import progress_bar
from smartpretrain.schema.shardset import ShardSet


def _enum_name(enum: type, value: int) -> str:
    try:
        return enum(value).name.lower()
    except ValueError:
        return f"unknown_{value}"


@dataclass
class SetStats:
    """Counts of one shard set (or, summed with `add`, of a dataset)."""

    scenarios: int = 0
    found: int = 0
    skipped: int = 0
    shards: int = 0
    bytes: int = 0
    tracks_total: int = 0  # before the track policy, from the manifest
    tracks_complete: int = 0
    tracks_kept: int = 0
    agents: int = 0  # stored rows
    ego: int = 0
    focal: int = 0
    cities: Counter = field(default_factory=Counter)
    agents_by_type: Counter = field(default_factory=Counter)
    agents_by_category: Counter = field(default_factory=Counter)
    valid_steps_before_filtering: Counter = field(default_factory=Counter)  # from the manifest
    valid_steps_kept: Counter = field(default_factory=Counter)  # from the stored rows
    agents_per_scenario: Counter = field(default_factory=Counter)
    polylines: int = 0
    polylines_by_type: Counter = field(default_factory=Counter)
    points_per_polyline: Counter = field(default_factory=Counter)
    skip_reasons: Counter = field(default_factory=Counter)  # from skipped.jsonl
    warnings: list[str] = field(default_factory=list)

    def add(self, other: SetStats) -> None:
        for name, value in vars(other).items():
            mine = getattr(self, name)
            if isinstance(value, Counter):
                mine.update(value)
            elif isinstance(value, list):
                mine.extend(value)
            else:
                setattr(self, name, mine + value)

    def add_manifest(self, manifest: dict) -> None:
        counts, tracks = manifest["counts"], manifest.get("tracks") or {}
        self.found += int(counts.get("found", counts.get("written", 0)))
        self.skipped += int(counts.get("skipped", 0))
        self.shards += len(manifest["shards"])
        self.bytes += sum(int(s["bytes"]) for s in manifest["shards"])
        self.tracks_total += int(tracks.get("tracks_total", 0))
        self.tracks_complete += int(tracks.get("tracks_complete", 0))
        self.tracks_kept += int(tracks.get("tracks_kept", 0))
        self.valid_steps_before_filtering.update(
            {int(k): int(v) for k, v in (tracks.get("valid_steps_histogram") or {}).items()})

    def add_scenario(self, sc: object) -> None:
        self.scenarios += 1
        self.cities[sc.city or "(none)"] += 1
        self.agents += sc.num_agents
        self.agents_per_scenario[sc.num_agents] += 1
        self.ego += int(np.count_nonzero(sc.is_ego))
        self.focal += int(np.count_nonzero(sc.is_focal))
        self.agents_by_type.update(_enum_name(AgentType, int(t)) for t in sc.agent_type.tolist())
        self.agents_by_category.update(_enum_name(TrackCategory, int(c)) for c in sc.category.tolist())
        self.valid_steps_kept.update(sc.valid.sum(axis=1).tolist())
        self.polylines += sc.num_polylines
        self.polylines_by_type.update(_enum_name(PolylineType, int(t)) for t in sc.polyline_type.tolist())
        self.points_per_polyline.update(np.diff(sc.polyline_offsets).tolist())

    def as_dict(self) -> dict:
        def hist(counter: Counter) -> dict[str, int]:
            return {str(k): int(v) for k, v in sorted(counter.items())}

        def named(counter: Counter) -> dict[str, int]:
            return {k: int(v) for k, v in sorted(counter.items())}

        return {
            "scenarios": self.scenarios, "found": self.found, "skipped": self.skipped, "shards": self.shards,
            "bytes": self.bytes, "cities": named(self.cities),
            "tracks_before_filtering": {
                "total": self.tracks_total, "complete": self.tracks_complete,
                "incomplete": self.tracks_total - self.tracks_complete, "kept": self.tracks_kept,
                "retention": round(self.tracks_kept / self.tracks_total, 4) if self.tracks_total else None,
                "valid_steps_histogram": hist(self.valid_steps_before_filtering)},
            "agents": self.agents, "ego": self.ego, "focal": self.focal,
            "agents_by_type": named(self.agents_by_type), "agents_by_category": named(self.agents_by_category),
            "agents_per_scenario": _summary(self.agents_per_scenario),
            "valid_steps_kept_histogram": hist(self.valid_steps_kept),
            "polylines": self.polylines, "polylines_by_type": named(self.polylines_by_type),
            "points_per_polyline": {**_summary(self.points_per_polyline), "histogram": hist(self.points_per_polyline)},
            "skip_reasons": named(self.skip_reasons), "warnings": list(self.warnings),
        }


def _summary(counter: Counter) -> dict:
    """min / median / mean / max of a value -> count histogram."""
    if not counter:
        return {"min": None, "median": None, "mean": None, "max": None}
    values = np.array(sorted(counter), dtype=np.float64)
    weights = np.array([counter[int(v)] for v in values], dtype=np.float64)
    cumulative = np.cumsum(weights)
    median = float(values[np.searchsorted(cumulative, cumulative[-1] / 2)])
    return {"min": int(values[0]), "median": median, "mean": round(float((values * weights).sum() / weights.sum()), 3),
            "max": int(values[-1])}


def _skip_reasons(shard_set: ShardSet, stats: SetStats) -> None:
    manifest, path = shard_set.manifest, shard_set.where(SKIPPED_NAME)
    raw = shard_set.read_optional(SKIPPED_NAME)
    if raw is None:
        if manifest["counts"].get("skipped"):
            stats.warnings.append(f"{path}: missing, manifest says {manifest['counts']['skipped']} skipped")
        return
    for number, line in enumerate(raw.decode().splitlines(), 1):
        if line.strip():
            try:
                stats.skip_reasons[json.loads(line)["reason"]] += 1
            except (ValueError, KeyError, TypeError) as exc:
                raise ManifestError(f"{path}:{number}: not a skip record ({exc})") from exc
    expected = Counter({k: int(v) for k, v in (manifest.get("skip_reasons") or {}).items()})
    if expected != stats.skip_reasons:
        stats.warnings.append(f"{path}: reasons {dict(stats.skip_reasons)} differ from the manifest's {dict(expected)}")


def collect(paths: list[str | Path], progress: bool = True) -> dict[str, dict[str, SetStats]]:
    """dataset -> split -> stats, every shard sha256-checked and every sample decoded."""
    loaded = [ShardSet.open(location) for location in ShardSet.locate_all(paths)]
    out: dict[str, dict[str, SetStats]] = {}
    bar = progress_bar(total=sum(len(s.entries) for s in loaded), unit="shard", desc="stats", disable=not progress)
    with bar:
        for shard_set in loaded:
            manifest, path = shard_set.manifest, shard_set.source
            stats = SetStats()
            stats.add_manifest(manifest)
            _skip_reasons(shard_set, stats)
            shard, ticks = None, 0
            for sample in shard_set.iter_raw():
                if sample.shard != shard:
                    ticks += shard is not None
                    bar.update(shard is not None)
                    shard = sample.shard
                stats.add_scenario(decode(sample.blob))
            bar.update(len(manifest["shards"]) - ticks)
            if stats.scenarios != stats.found - stats.skipped:
                stats.warnings.append(f"{path}: {stats.scenarios} samples stored, manifest counts "
                                      f"{stats.found} found - {stats.skipped} skipped")
            out.setdefault(manifest["dataset"], {}).setdefault(manifest["split"], SetStats()).add(stats)
    return out


def report(collected: dict[str, dict[str, SetStats]]) -> dict:
    """The JSON report: per dataset its total and its splits."""
    datasets = {}
    for dataset, splits in sorted(collected.items()):
        total = SetStats()
        for stats in splits.values():
            total.add(stats)
        datasets[dataset] = {"total": total.as_dict(),
                             "splits": {name: s.as_dict() for name, s in sorted(splits.items())}}
    return {"format": "smartpretrain.stats", "datasets": datasets}


def _table(rows: list[list[object]], header: list[str]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines + [""]


def _by_name_table(title: str, key: str, columns: dict[str, dict]) -> list[str]:
    names = sorted({n for c in columns.values() for n in c[key]})
    if not names:
        return []
    rows = [[n, *(c[key].get(n, 0) for c in columns.values())] for n in names]
    return [f"### {title}", "", *_table(rows, [key.split("_by_")[-1], *columns])]


def _binned(histogram: dict[str, int], bins: int = 10) -> list[tuple[str, int]]:
    if not histogram:
        return []
    items = sorted((int(k), v) for k, v in histogram.items())
    top = items[-1][0]
    width = max(1, -(-top // bins))
    out: Counter = Counter()
    for value, count in items:
        out[max(0, value - 1) // width] += count
    return [(f"{b * width + 1}-{min(top, (b + 1) * width)}", out[b]) for b in sorted(out)]


def markdown(rep: dict) -> str:
    """The report for people: one section per dataset, a column per split plus the total."""
    lines = ["# Shard statistics", ""]
    for dataset, entry in rep["datasets"].items():
        columns = {**entry["splits"], "total": entry["total"]}
        lines += [f"## {dataset}", ""]
        rows = []
        for name, s in columns.items():
            t = s["tracks_before_filtering"]
            rows.append([name, s["scenarios"], s["found"], s["skipped"], s["shards"], f"{s['bytes'] / 2**20:.2f}",
                         t["total"], t["complete"], t["incomplete"], t["kept"],
                         "" if t["retention"] is None else f"{100 * t['retention']:.1f}%", s["agents"],
                         s["agents_per_scenario"]["mean"], s["polylines"]])
        lines += _table(rows, ["split", "scenarios", "found", "skipped", "shards", "MiB", "tracks (before filter)",
                               "complete", "incomplete", "kept", "retention", "agents stored", "agents/scenario",
                               "polylines"])
        lines += _by_name_table("Agents by type (stored)", "agents_by_type", columns)
        lines += _by_name_table("Agents by category (stored)", "agents_by_category", columns)
        lines += _by_name_table("Map polylines by type", "polylines_by_type", columns)
        lines += _by_name_table("Cities (scenarios)", "cities", columns)
        rows = [[n, *(c["points_per_polyline"][k] for k in ("min", "median", "mean", "max"))]
                for n, c in columns.items()]
        lines += ["### Points per polyline", "", *_table(rows, ["split", "min", "median", "mean", "max"])]
        rows = [[b, n] for b, n in _binned(entry["total"]["tracks_before_filtering"]["valid_steps_histogram"])]
        if rows:
            lines += ["### Valid steps per track, before filtering (all splits)", "",
                      *_table(rows, ["valid steps", "tracks"])]
        reasons = {r for c in columns.values() for r in c["skip_reasons"]}
        if reasons:
            lines += _by_name_table("Skip reasons (skipped.jsonl)", "skip_reasons", columns)
        warnings = entry["total"]["warnings"]
        if warnings:
            lines += ["### Warnings", "", *(f"- {w}" for w in warnings), ""]
    return "\n".join(lines).rstrip() + "\n"


def write_pngs(rep: dict, folder: Path, size: tuple[int, int] = (1200, 900), dpi: int = 100) -> list[Path]:
    """One PNG per dataset: valid steps (before filtering), points per polyline, agents and polylines by type."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for dataset, entry in rep["datasets"].items():
        total = entry["total"]
        fig, axes = plt.subplots(2, 2, figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
        for ax, (title, hist) in zip(axes[0], [
                ("valid steps per track (before filtering)", total["tracks_before_filtering"]["valid_steps_histogram"]),
                ("points per polyline", total["points_per_polyline"]["histogram"])]):
            xs = [int(k) for k in hist]
            ax.bar(xs, list(hist.values()), width=1.0, color="tab:blue")
            ax.set_title(title)
            ax.set_ylabel("count")
        for ax, (title, named) in zip(axes[1], [("agents by type (stored)", total["agents_by_type"]),
                                                ("polylines by type", total["polylines_by_type"])]):
            ax.barh(list(named), list(named.values()), color="tab:orange")
            ax.set_title(title)
        fig.suptitle(f"{dataset}: {total['scenarios']} scenarios ({', '.join(entry['splits'])})")
        fig.tight_layout()
        path = folder / f"{dataset}.png"
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        written.append(path)
    return written
