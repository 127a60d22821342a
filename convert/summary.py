"""The human-readable conversion summary: counts, what the track policy kept, why scenarios were skipped."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from smartpretrain.convert.writer import ConversionResult


STALE_SHOWN = 3  # stale shards named in the summary (each is also printed when the run starts)


def _bytes(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{n} B"
        n /= 1024
    return f"{n} B"


def valid_length_buckets(histogram: dict[str, int], buckets: int = 5) -> list[tuple[str, int]]:
    """Coarse view of the valid-steps histogram: equal-width ranges up to the longest length seen."""
    if not histogram:
        return []
    lengths = {int(k): v for k, v in histogram.items()}
    top = max(lengths)
    width = max(1, -(-top // buckets))
    out = []
    for lo in range(1, top + 1, width):
        hi = min(top, lo + width - 1)
        out.append((f"{lo}-{hi}" if lo != hi else f"{lo}", sum(v for k, v in lengths.items() if lo <= k <= hi)))
    return out


def format_summary(result: ConversionResult) -> str:
    m = result.manifest
    counts, tracks = m["counts"], m["tracks"]
    total_bytes = sum(s["bytes"] for s in m["shards"])
    lines = [
        f"{m['dataset']}/{m['split']} -> {result.out_dir}"
        + ("" if m["complete"] else f"  (part run: {len(m['shards'])}/{m['shards_planned']} shards present)"),
        f"  scenarios: {counts['found']} found = {counts['written']} written + {counts['skipped']} skipped"
        f"   shards: {len(m['shards'])} ({_bytes(total_bytes)}; {result.newly_written} new, {result.reused} reused)",
    ]
    if result.stale:
        shown = "; ".join(result.stale[:STALE_SHOWN]) + ("; ..." if len(result.stale) > STALE_SHOWN else "")
        lines.append(f"  rewritten: {len(result.stale)} stale shard(s) of an earlier run ({shown})")
    if tracks["tracks_total"]:
        lines.append(
            f"  tracks (--tracks {m['converter']['track_filter']}): kept {tracks['tracks_kept']} of "
            f"{tracks['tracks_total']} ({100 * tracks['tracks_kept'] / tracks['tracks_total']:.1f}%); "
            f"{tracks['tracks_complete']} valid on every native step")
        lines.append("  valid steps per track, before filtering: " + ", ".join(
            f"{label}: {n}" for label, n in valid_length_buckets(tracks["valid_steps_histogram"])))
    for reason, n in m["skip_reasons"].items():
        lines.append(f"  skipped {n} x {reason}")
    if counts["skipped"]:
        lines.append(f"  details: {result.out_dir / 'skipped.jsonl'}")
    return "\n".join(lines)
