"""Tiny GeoTIFF surveys written into a temporary folder (like rasterio's conftest fixtures)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rasterio
import yaml
from affine import Affine

CRS = "EPSG:32633"
ORIGIN = (500000.0, 5000000.0)


def write_raster(
    path: Path,
    data: np.ndarray,
    *,
    crs: str | None = CRS,
    transform: Affine | None = None,
    nodata: float | None = None,
    photometric: str | None = None,
) -> Path:
    if data.ndim == 2:
        data = data[None]
    profile = dict(
        driver="GTiff",
        width=data.shape[2],
        height=data.shape[1],
        count=data.shape[0],
        dtype=data.dtype.name,
        crs=crs,
        nodata=nodata,
        tiled=True,
        blockxsize=64,
        blockysize=64,
        transform=transform or Affine(0.5, 0, ORIGIN[0], 0, -0.5, ORIGIN[1]),
    )
    if photometric:
        profile["photometric"] = photometric
    if data.shape[0] == 4 and data.dtype == np.uint8:
        profile["alpha"] = "YES"
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(data)
    return path


def make_survey(
    root: Path,
    *,
    width: int = 240,
    height: int = 200,
    res: float = 0.5,
    seed: int = 0,
    tile_size_m: float = 40.0,
    chunk_size_px: int = 64,
    **workflow_extra: object,
) -> Path:
    """Write ortho (RGBA), dsm, dtm and workflow.yaml; returns the workflow path."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    yy, xx = np.mgrid[0:height, 0:width]
    terrain = (50 + 0.02 * xx + 0.01 * yy).astype("float32")
    dsm = terrain.copy()
    dsm[40:90, 50:120] += 9.0
    dsm[120:170, 150:210] += 15.0
    dsm += rng.normal(0, 0.03, dsm.shape).astype("float32")
    dsm[:5, :5] = -9999.0
    transform = Affine(res, 0, ORIGIN[0], 0, -res, ORIGIN[1])
    write_raster(root / "dsm.tif", dsm, transform=transform, nodata=-9999.0)
    write_raster(root / "dtm.tif", terrain, transform=transform, nodata=-9999.0)
    rgba = np.zeros((4, height * 2, width * 2), dtype="uint8")
    rgba[:3] = rng.integers(0, 255, (3, height * 2, width * 2), dtype="uint8")
    rgba[3] = 255
    rgba[3, :10, :10] = 0
    write_raster(
        root / "odm_orthophoto.tif",
        rgba,
        transform=Affine(res / 2, 0, ORIGIN[0], 0, -res / 2, ORIGIN[1]),
    )
    wf = {
        "name": "tiny",
        "inputs": {"orthophoto": "odm_orthophoto.tif", "dsm": "dsm.tif", "dtm": "dtm.tif"},
        "grid": {"resolution_m": res},
        "tiling": {"tile_size_m": tile_size_m, "overlap_m": 4.0},
        "stages": {
            "ingest": {"chunk_size_px": chunk_size_px},
            "export": {"geoid_grid": "egm96_15.gtx"},
        },
        "output": "out",
    }
    wf.update(workflow_extra)
    path = root / "workflow.yaml"
    path.write_text(yaml.safe_dump(wf, sort_keys=False))
    return path
