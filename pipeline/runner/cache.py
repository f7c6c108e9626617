"""Cache keys and cache records.

Key of a task = SHA-256 of (pipeline version, a fingerprint of the installed pipeline code and
bundled models, stage, task name, the stage's parameters, the task's own parameters, the SHA-256
of every input file). The code fingerprint makes a changed checkout (same version string) rerun
its tasks instead of reusing outputs made by other code. A record ``OUT/.cache/STAGE/NAME.json``
holds the key and the checksums of the outputs; the task is a hit when the key matches and every
output still has its checksum. Records are written only after the outputs are in place.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path
from typing import Any

from pipeline.constants import CACHE_DIR
from pipeline.io.atomic import write_json_atomic
from pipeline.io.checksum import file_stamp, sha256_file
from pipeline.runner.tasks import TaskResult


@lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """SHA-256 over the pipeline package's source files and bundled models (path and bytes).

    Computed once per process (about 200 small files, a few milliseconds).
    """
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    files = sorted(
        p for p in root.rglob("*") if p.is_file() and p.suffix in {".py", ".onnx", ".yaml"}
    )
    for path in files:
        h.update(path.relative_to(root).as_posix().encode())
        h.update(b"\0")
        h.update(sha256_file(path).encode())
    return h.hexdigest()


def cache_key(
    *,
    version: str,
    stage: str,
    task: str,
    stage_params: Mapping[str, Any],
    task_params: Mapping[str, Any],
    input_sums: Mapping[str, str],
) -> str:
    doc = {
        "version": version,
        "code": code_fingerprint(),
        "stage": stage,
        "task": task,
        "stage_params": stage_params,
        "task_params": task_params,
        "inputs": dict(sorted(input_sums.items())),
    }
    blob = json.dumps(doc, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


class CacheStore:
    """Cache records of one output folder."""

    def __init__(self, out_dir: Path) -> None:
        self.out_dir = out_dir
        self.root = out_dir / CACHE_DIR

    def _record_path(self, stage: str, task: str) -> Path:
        return self.root / stage / f"{task}.json"

    def lookup(self, stage: str, task: str, key: str) -> TaskResult | None:
        """The cached result, or None when the key differs or an output changed or vanished."""
        path = self._record_path(stage, task)
        try:
            rec = json.loads(path.read_text())
        except (OSError, ValueError):
            return None
        if rec.get("key") != key:
            return None
        for rel, info in rec["outputs"].items():
            out = self.out_dir / rel
            if not out.is_file():
                return None
            changed = tuple(file_stamp(out)) != (info["size"], info["mtime_ns"])
            if changed and sha256_file(out) != info["sha256"]:
                return None
        return TaskResult(
            name=task,
            outputs={rel: info["sha256"] for rel, info in rec["outputs"].items()},
            payload=rec.get("payload", {}),
            cached=True,
        )

    def store(self, stage: str, task: str, key: str, result: TaskResult) -> None:
        outputs = {}
        for rel, digest in result.outputs.items():
            size, mtime = file_stamp(self.out_dir / rel)
            outputs[rel] = {"sha256": digest, "size": size, "mtime_ns": mtime}
        write_json_atomic(
            self._record_path(stage, task),
            {"key": key, "outputs": outputs, "payload": result.payload},
        )
