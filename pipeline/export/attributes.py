"""Attribute columns of the input frame, as the export reads them, and file references."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.export.index import FileRef


def upstream_flags(v: Any) -> list[dict[str, str]]:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return []
    if isinstance(v, str):
        try:
            v = json.loads(v)
        except ValueError:
            return [{"code": c.strip(), "reason": ""} for c in v.split(",") if c.strip()]
    out = []
    for f in list(v):
        if hasattr(f, "model_dump"):
            f = f.model_dump()
        if isinstance(f, dict):
            out.append({"code": str(f.get("code", "")), "reason": str(f.get("reason", ""))})
        else:
            out.append({"code": str(f), "reason": ""})
    return out


def parts(v: Any) -> list[dict[str, Any]]:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return []
    if isinstance(v, str):
        v = json.loads(v)
    return [p.model_dump() if hasattr(p, "model_dump") else dict(p) for p in v]


def column(frame: pd.DataFrame, name: str) -> np.ndarray:
    if name not in frame.columns:
        return np.full(len(frame), np.nan)
    return pd.to_numeric(frame[name], errors="coerce").to_numpy(dtype=float)


def text(frame: pd.DataFrame, name: str) -> list[str]:
    if name not in frame.columns:
        return [""] * len(frame)
    return [
        "" if v is None or v is pd.NA or (isinstance(v, float) and np.isnan(v)) else str(v)
        for v in frame[name].tolist()
    ]


def fileref(twin: Path, path: Path, data: bytes) -> FileRef:
    return FileRef(
        path=path.relative_to(twin).as_posix(),
        sha256=hashlib.sha256(data).hexdigest(),
        bytes=len(data),
    )


def table(rows, frame, ground, height, roof, roof_type, lod, match, record, flags) -> dict:
    return {
        "id": [str(frame["id"].iloc[i]) for i in rows],
        "height": height[rows],
        "ground_z": ground[rows],
        "roof_z": roof[rows],
        "roof_type": [roof_type[i] for i in rows],
        "lod": [str(lod[i]) for i in rows],
        "match": [match[i] for i in rows],
        "record_id": [record[i] for i in rows],
        "flags": [",".join(dict.fromkeys(f["code"] for f in flags[i])) for i in rows],
    }
