"""Atomic file output: write to a temporary path in the same folder, then rename.

A reader (or a resumed run) never sees a half-written file at a final path: either the old
content, the new content, or nothing. Temporary names start with ``.`` and contain ``.tmp-``
so that :func:`remove_stale_temporaries` can clean what a killed run left behind.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from pipeline.errors import OutputPathError, OutputSpaceError, PipelineError

TMP_MARKER = ".tmp-"
#: A writer failing with less than this free beside its file ran out of space. GDAL reports a
#: full disk only as "Write failed" (rasterio) or "Failed to commit transaction" (pyogrio's
#: GeoPackage; the ENOSPC goes to GDAL's log), so the space left decides.
LOW_SPACE_BYTES = 64 * 2**20


def temporary_sibling(path: Path) -> Path:
    """A unique temporary path beside ``path`` that keeps its suffix (GDAL picks drivers by it)."""
    return path.with_name(f".{path.stem}{TMP_MARKER}{uuid.uuid4().hex[:12]}{path.suffix}")


def make_folder(path: str | Path, *, field: str | None = None) -> Path:
    """``mkdir -p path``; returns it.

    Raises
    ------
    OutputPathError
        The folder cannot be made (a file of that name, a parent that is a file, no
        permission); the message names the path and ``field`` (the option that gave it).
    """
    folder = Path(path)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        why = "a file of that name exists" if folder.is_file() else exc.strerror or str(exc)
        raise OutputPathError(
            f"cannot create the folder: {why}", path=folder, field=field
        ) from None
    return folder


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path to write; on success rename it to ``path``, on error delete it."""
    final = Path(path)
    make_folder(final.parent)
    tmp = temporary_sibling(final)
    try:
        yield tmp
        os.replace(tmp, final)
    except BaseException as exc:
        free = _free_bytes(final.parent)  # before the temporaries go: they hold the space
        # Some writers (GDAL) leave side files such as .aux.xml or .ovr next to the temporary.
        for leftover in final.parent.glob(tmp.name + "*"):
            leftover.unlink(missing_ok=True)
        if _out_of_space(exc, free):
            raise OutputSpaceError(
                f"{final}: cannot write: no space left on its file system "
                f"({(free or 0) / 2**20:.1f} MiB free); free space and rerun (finished "
                f"tasks are not redone), or write the run elsewhere (--out) ({exc})"
            ) from exc
        raise


def _out_of_space(exc: BaseException, free: int | None) -> bool:
    if isinstance(exc, PipelineError):  # ours name their cause already
        return False
    if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
        return True
    # rasterio raises OSError subclasses, pyogrio and fiona RuntimeError subclasses
    return isinstance(exc, OSError | RuntimeError) and free is not None and free < LOW_SPACE_BYTES


def _free_bytes(folder: Path) -> int | None:
    try:
        return shutil.disk_usage(folder).free
    except OSError:
        return None


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented, key-sorted JSON (stable bytes for stable content)."""
    text = json.dumps(obj, indent=2, sort_keys=True, ensure_ascii=False, allow_nan=False) + "\n"
    write_bytes_atomic(path, text.encode("utf-8"))


def remove_stale_temporaries(root: str | Path) -> int:
    """Delete temporaries left by a killed run under ``root``; returns how many were removed.

    Only call while holding the run lock of ``root``: a live run's temporaries look the same.
    """
    n = 0
    for p in Path(root).rglob(f".*{TMP_MARKER}*"):
        if p.is_file():
            p.unlink(missing_ok=True)
            n += 1
    return n
