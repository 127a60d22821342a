"""Semantic versioning rules of the shard format: same major reads, another major is refused."""

from __future__ import annotations


class SchemaVersionError(ValueError):
    """A record or manifest was written with a schema major version this reader does not speak."""


def parse_version(version: str) -> tuple[int, int, int]:
    parts = version.strip().split(".")
    if len(parts) != 3 or not all(p.isdigit() for p in parts):
        raise SchemaVersionError(f"schema version {version!r} is not MAJOR.MINOR.PATCH")
    major, minor, patch = (int(p) for p in parts)
    return major, minor, patch


def check_compatible(found: str, reader: str) -> None:
    """Raise unless `found` has the reader's major version (minor versions only add optional fields)."""
    if parse_version(found)[0] != parse_version(reader)[0]:
        raise SchemaVersionError(
            f"data has schema version {found}, this reader speaks {reader}: major versions differ "
            f"(use a smartpretrain release for schema {parse_version(found)[0]}.x, or convert the data again)"
        )
