"""Point-cloud parts of ingest: per-file binning tasks and per-window rasterisation.

LAS/LAZ files carry no spatial index, so each file is streamed once (one dask task per file)
into spill files, one per padded chunk window (:func:`pipeline.pointcloud.bin_points`). A chunk
task then rasterises only its window's points, from every file, with enough overlap
(:meth:`PointCloudParams.required_overlap_m`) that its core does not depend on the chunking.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from rasterio.windows import Window

from pipeline.constants import WORK_DIR
from pipeline.grid import Tile, WorkingGrid, window_tuple
from pipeline.pointcloud import (
    SPILL_DTYPE,
    PointCloudParams,
    PointCloudSurvey,
    bin_points,
    rasterise_records,
)


def bin_folder(path: str | Path) -> str:
    """Spill folder (relative to OUT) of one LAS/LAZ file: stable across runs and file order."""
    path = Path(path)
    digest = hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:10]
    return f"{WORK_DIR}/ingest/points/{path.stem}-{digest}"


def spill_name(index: int, count: int) -> str:
    """File name :func:`bin_points` gives the spill of window ``index`` of ``count``."""
    width = max(4, len(str(max(count, 1))))
    return f"points_{index:0{width}d}.npy"


def single_file(survey: PointCloudSurvey, index: int) -> PointCloudSurvey:
    return dataclasses.replace(survey, files=(survey.files[index],))


def bin_point_cloud(
    *,
    survey: PointCloudSurvey,
    grid: Mapping[str, Any],
    windows: Sequence[tuple[int, int, int, int]],
    work_dir: str,
) -> dict[str, Any]:
    """Task: stream one file's points into a spill file per padded window."""
    bins = bin_points(
        survey, WorkingGrid.from_dict(dict(grid)), [Window(*w) for w in windows], work_dir
    )
    return {"points": int(sum(bins.counts))}


def rasterise_point_cloud(
    *,
    survey: PointCloudSurvey,
    params: PointCloudParams,
    spills: Sequence[str],
    padded: tuple[int, int, int, int],
    core_in_padded: tuple[int, int, int, int],
    resolution_m: float,
) -> dict[str, np.ndarray | None]:
    """Rasters of one chunk core from its window's spill files (one per LAS/LAZ file).

    Returns float32 ``dsm``/``dtm`` (NaN = nodata), bool ``dtm_interpolated``, uint8
    ``classes``, float32 ``multi_return`` (share of split pulses, NaN = no pulse), float32
    ``plane_residual`` (m, NaN = undefined) and, for coloured clouds, a (4, h, w) uint8 RGBA
    ``ortho``.
    """
    parts = [np.load(p, mmap_mode="r") for p in spills]
    records = np.concatenate(parts) if parts else np.empty(0, dtype=SPILL_DTYPE)
    col, row, width, height = padded
    r = rasterise_records(
        records,
        (height, width),
        resolution_m,
        survey=survey,
        params=params,
        origin_px=(col, row),
    )
    c0, r0, w, h = core_in_padded
    core = (slice(r0, r0 + h), slice(c0, c0 + w))
    out: dict[str, np.ndarray | None] = {
        "dsm": r.dsm[core],
        "dtm": r.dtm[core],
        "dtm_interpolated": r.dtm_interpolated[core],
        "classes": r.classes[core],
        "multi_return": r.multi_return_share[core] if r.multi_return_share is not None else None,
        "plane_residual": r.plane_residual[core] if r.plane_residual is not None else None,
        "ortho": None,
    }
    if r.ortho is not None and r.ortho_valid is not None:
        valid = r.ortho_valid[core]
        rgba = np.zeros((4, h, w), dtype=np.uint8)
        rgba[:3] = np.where(valid, r.ortho[:, core[0], core[1]], 0)
        rgba[3] = np.where(valid, 255, 0)
        out["ortho"] = rgba
    return out


def chunk_point_cloud_args(
    survey: PointCloudSurvey,
    params: PointCloudParams,
    chunk: Tile,
    index: int,
    count: int,
    out_dir: Path,
) -> tuple[dict[str, Any], list[Path]]:
    """Keyword arguments of :func:`rasterise_point_cloud` for a chunk, and its spill files."""
    spills = [out_dir / bin_folder(f.path) / spill_name(index, count) for f in survey.files]
    args = {
        "survey": survey,
        "params": params,
        "spills": [str(p) for p in spills],
        "padded": window_tuple(chunk.padded),
        "core_in_padded": window_tuple(chunk.core_in_padded),
        "resolution_m": params.resolution_m,
    }
    return args, spills
