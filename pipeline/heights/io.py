"""Convenience: measure footprints straight from DSM/DTM files (windowed reads)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import rasterio
import shapely
from rasterio.windows import Window

from pipeline.errors import CRSError, InputDataError, InputIOError
from pipeline.grid import covering_window
from pipeline.heights.core import _geometries, measure_buildings
from pipeline.heights.params import HeightsParams
from pipeline.heights.quality import check_unmeasurable


def _open(path: str | Path):
    try:
        return rasterio.open(path)
    except rasterio.errors.RasterioIOError as exc:
        raise InputIOError(f"cannot open raster: {exc}", path=path) from exc


def _vertical(crs: rasterio.crs.CRS | None) -> str | None:
    """Name of the vertical CRS of a compound CRS, else None (unknown)."""
    if crs is None:
        return None
    try:
        import pyproj

        c = pyproj.CRS.from_wkt(crs.to_wkt())
    except Exception:
        return None
    subs = c.sub_crs_list
    return subs[1].name if len(subs) > 1 else None


def measure_from_rasters(
    footprints: object,
    dsm_path: str | Path,
    dtm_path: str | Path,
    *,
    params: HeightsParams | None = None,
    interpolated_path: str | Path | None = None,
    ids: list[str] | None = None,
    check: bool = True,
) -> pd.DataFrame:
    """:func:`measure_buildings` over the window of ``dsm_path`` covering all footprints.

    Reads only the footprints' bounding box plus the ground-ring margin. Footprints must be in
    the rasters' CRS. DSM and DTM must share the grid; when both declare a vertical CRS they
    must agree (else :class:`~pipeline.errors.CRSError`). With ``check`` (default), raises
    :class:`~pipeline.heights.quality.UnmeasurableBuildingsError` when more than
    ``params.max_unmeasurable_fraction`` of the buildings have no height.

    ``interpolated_path`` is an optional raster, non-zero where the DTM is interpolated.
    """
    params = params or HeightsParams()
    geoms, ids = _geometries(footprints, ids)
    with _open(dsm_path) as dsm_src, _open(dtm_path) as dtm_src:
        if (dsm_src.width, dsm_src.height, dsm_src.transform) != (
            dtm_src.width,
            dtm_src.height,
            dtm_src.transform,
        ):
            raise InputDataError(
                f"DTM grid {dtm_src.width}x{dtm_src.height} {tuple(dtm_src.transform)[:6]} differs"
                f" from the DSM grid {dsm_src.width}x{dsm_src.height} "
                f"{tuple(dsm_src.transform)[:6]}; resample both to the working grid",
                path=dtm_path,
            )
        v1, v2 = _vertical(dsm_src.crs), _vertical(dtm_src.crs)
        if v1 and v2 and v1 != v2:
            raise CRSError(
                f"DSM vertical datum {v1!r} differs from the DTM's {v2!r}", path=dtm_path
            )
        gsd = float(dsm_src.transform.a)
        margin = params.required_overlap_m(gsd)
        valid_geoms = geoms[~(shapely.is_missing(geoms) | shapely.is_empty(geoms))]
        if len(valid_geoms):
            x0, y0, x1, y1 = shapely.total_bounds(valid_geoms)
            win = covering_window((x0 - margin, y0 - margin, x1 + margin, y1 + margin),
                                  dsm_src.transform)  # fmt: skip
            c0, r0 = max(0, win.col_off), max(0, win.row_off)
            c1 = min(dsm_src.width, win.col_off + win.width)
            r1 = min(dsm_src.height, win.row_off + win.height)
            win = Window(c0, r0, max(1, c1 - c0), max(1, r1 - r0))
        else:
            win = Window(0, 0, 1, 1)
        win = Window(int(win.col_off), int(win.row_off), max(1, int(win.width)),
                     max(1, int(win.height)))  # fmt: skip
        dsm = dsm_src.read(1, window=win, masked=True).astype(np.float32).filled(np.nan)
        dtm = dtm_src.read(1, window=win, masked=True).astype(np.float32).filled(np.nan)
        transform = dsm_src.window_transform(win)
    interp = None
    if interpolated_path is not None:
        with _open(interpolated_path) as src:
            interp = src.read(1, window=win) != 0
    table = measure_buildings(
        geoms, dsm, dtm, transform, params=params, ids=ids, ground_interpolated=interp,
        nodata=None,
    )  # fmt: skip
    if check:
        check_unmeasurable(table, params, source=str(dsm_path))
    return table
