"""A set's dataset card (manifest key `card`, since schema 1.3) in words, for `sp-shards ls`.

The converter writes the card (convert/card.py); the card is optional on read: sets made before it still list,
with what their converter config says (track policy, map spacing) and no licence line.
"""

from __future__ import annotations

from smartpretrain.schema.mixing import map_spacing, track_policy

NO_CARD = "no dataset card (set written before schema 1.3): see the source dataset's own terms"


def license_name(manifest: dict) -> str:
    """The source's licence as the card names it, or "-" for a set without a card."""
    return str(((manifest.get("card") or {}).get("source") or {}).get("license") or "-")


def card_lines(manifest: dict) -> list[str]:
    """The card as a few `key: value` lines (source, terms, citation, converter, tracks, map)."""
    card = manifest.get("card")
    policy, spacing = track_policy(manifest), map_spacing(manifest)
    tracks = f"tracks: {policy or 'unknown'}" + (f" ({card['track_policy_meaning']})"
                                                  if card and card.get("track_policy_meaning") else "")
    geometry = f"map spacing: {spacing:g} m" if spacing is not None else "map spacing: unknown"
    if not card:
        return [NO_CARD, tracks, geometry]
    source, converter = card.get("source") or {}, card.get("converter") or {}
    options = ", ".join(f"{k}={v}" for k, v in sorted((converter.get("options") or {}).items())
                        if k not in ("converter_version", "schema_version"))
    return [
        f"source: {source.get('name', '?')} ({source.get('release', '?')}) {source.get('homepage', '')}".rstrip(),
        f"license: {source.get('license', '?')} {source.get('license_url', '')}".rstrip(),
        f"terms: {card.get('terms', '')}",
        f"cite: {source.get('citation', '')}",
        f"converter: {converter.get('name', '?')} {converter.get('version', '?')} "
        f"(config {converter.get('config_hash', '?')}): {options}",
        tracks,
        geometry,
    ]
