"""SHA-256 checksums of files, remembered by (size, mtime) so unchanged files are read once."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from pipeline.io.atomic import write_json_atomic

_BLOCK = 1 << 20


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of the file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(_BLOCK):
            h.update(chunk)
    return h.hexdigest()


def file_stamp(path: str | Path) -> tuple[int, int]:
    st = os.stat(path)
    return st.st_size, st.st_mtime_ns


class ChecksumMemo:
    """Checksums keyed by absolute path and (size, mtime_ns), persisted as JSON.

    A file whose size or modification time changed is hashed again; the memo is only a speed-up
    and never trusted over a changed stamp.
    """

    def __init__(self, memo_path: Path | None = None) -> None:
        self._path = memo_path
        self._entries: dict[str, dict[str, object]] = {}
        if memo_path is not None and memo_path.is_file():
            try:
                self._entries = json.loads(memo_path.read_text())
            except (OSError, ValueError):
                self._entries = {}  # a damaged memo only costs re-hashing
        self._dirty = False

    def sha256(self, path: str | Path) -> str:
        key = str(Path(path).resolve())
        size, mtime = file_stamp(key)
        entry = self._entries.get(key)
        if entry and entry.get("size") == size and entry.get("mtime_ns") == mtime:
            return str(entry["sha256"])
        digest = sha256_file(key)
        self.remember(key, digest)
        return digest

    def remember(self, path: str | Path, digest: str) -> None:
        key = str(Path(path).resolve())
        size, mtime = file_stamp(key)
        self._entries[key] = {"size": size, "mtime_ns": mtime, "sha256": digest}
        self._dirty = True

    def save(self) -> None:
        if self._path is not None and self._dirty:
            write_json_atomic(self._path, self._entries)
            self._dirty = False
