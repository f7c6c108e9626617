"""Checksums of a run's artefacts, for comparing two runs."""

from __future__ import annotations

import hashlib
from pathlib import Path


def artefact_sums(out: Path) -> dict[str, str]:
    """sha256 of every file under OUT except the manifest and cache records (they hold times)."""
    sums = {}
    for p in sorted(out.rglob("*")):
        rel = p.relative_to(out).as_posix()
        if p.is_file() and rel != "manifest.json" and not rel.startswith(".cache/"):
            sums[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return sums
