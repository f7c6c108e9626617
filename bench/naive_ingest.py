"""The alternative to windowed ingest: whole rasters in memory, then COGs. For bench/run.py.

Reads the workflow's DSM, DTM and orthophoto whole, warps them onto the pipeline's working grid
with ``rasterio.warp.reproject`` in memory, computes nDSM and writes four COGs from memory.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import rasterio
import rasterio.shutil
from rasterio.enums import Resampling
from rasterio.io import MemoryFile
from rasterio.warp import reproject

from pipeline.config import load_workflow
from pipeline.stages.survey import prepare_survey


def _warp(path: Path, grid, bands: list[int], resampling: Resampling) -> np.ndarray:
    with rasterio.open(path) as src:
        data = src.read(bands)
        fill = -9999 if data.dtype.kind == "f" else 0
        out = np.full((len(bands), grid.height, grid.width), fill, dtype=data.dtype)
        reproject(
            data,
            out,
            src_transform=src.transform,
            src_crs=src.crs,
            src_nodata=src.nodata,
            dst_transform=grid.transform,
            dst_crs=grid.crs,
            dst_nodata=-9999 if data.dtype.kind == "f" else 0,
            resampling=resampling,
        )
    return out


def _write_cog(path: Path, data: np.ndarray, grid, nodata) -> None:
    profile = dict(
        driver="GTiff",
        width=grid.width,
        height=grid.height,
        count=data.shape[0],
        dtype=data.dtype.name,
        crs=grid.crs,
        transform=grid.transform,
        nodata=nodata,
    )
    with MemoryFile() as mem:
        with mem.open(**profile) as tmp:
            tmp.write(data)
        with mem.open() as tmp:
            rasterio.shutil.copy(tmp, path, driver="COG", COMPRESS="DEFLATE")


def main(workflow: str, out: str) -> None:
    survey = prepare_survey(load_workflow(workflow))
    grid = survey.grid
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    dsm = _warp(survey.rasters["dsm"].path, grid, [1], Resampling.bilinear)
    dtm = _warp(survey.rasters["dtm"].path, grid, [1], Resampling.bilinear)
    ndsm = np.where((dsm != -9999) & (dtm != -9999), dsm - dtm, -9999).astype("float32")
    for name, arr in (("dsm", dsm), ("dtm", dtm), ("ndsm", ndsm)):
        _write_cog(out_dir / f"{name}.tif", arr, grid, -9999)
    del dsm, dtm, ndsm
    if "orthophoto" in survey.rasters:
        ortho = _warp(survey.rasters["orthophoto"].path, grid, [1, 2, 3, 4], Resampling.nearest)
        _write_cog(out_dir / "ortho.tif", ortho, grid, None)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
