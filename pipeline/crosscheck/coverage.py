"""Survey coverage (valid DSM area) as one polygon in the working CRS."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rasterio
import shapely
from pyproj import CRS, Transformer
from rasterio import features
from rasterio.enums import Resampling
from shapely.geometry import shape

from pipeline.errors import CRSError, InputIOError

#: Largest side (pixels) of the decimated mask traced into a polygon.
_MAX_MASK_PX = 2048


def coverage_from_raster(
    path: str | Path, working_crs: str, *, simplify_m: float = 1.0
) -> shapely.Geometry:
    """Polygon of the valid (not nodata) pixels of a raster, in ``working_crs``.

    The mask is read decimated to at most 2048 px a side (any valid sub-pixel keeps the
    cell: nearest resampling of the dataset mask), traced, unioned, and simplified by
    ``simplify_m`` metres.

    Raises
    ------
    InputIOError
        The raster cannot be opened.
    CRSError
        The raster has no CRS.
    """
    path = Path(path)
    try:
        with rasterio.open(path) as src:
            scale = max(1.0, max(src.width, src.height) / _MAX_MASK_PX)
            shape_out = (max(1, round(src.height / scale)), max(1, round(src.width / scale)))
            mask = src.dataset_mask(out_shape=shape_out, resampling=Resampling.nearest)
            transform = src.transform * src.transform.scale(
                src.width / shape_out[1], src.height / shape_out[0]
            )
            crs = src.crs
    except rasterio.errors.RasterioIOError as exc:
        raise InputIOError(f"cannot open coverage raster: {exc}", path=path) from exc
    if crs is None:
        raise CRSError("coverage raster has no CRS", path=path)
    polys = [
        shape(geom)
        for geom, value in features.shapes(
            (mask > 0).astype(np.uint8), mask=mask > 0, transform=transform
        )
        if value
    ]
    poly = shapely.union_all(polys) if polys else shapely.Polygon()
    target = CRS.from_user_input(working_crs)
    if CRS.from_user_input(crs) != target:
        tr = Transformer.from_crs(crs, target, always_xy=True)
        poly = shapely.transform(poly, lambda xy: np.column_stack(tr.transform(*xy.T)))
    if simplify_m > 0:
        poly = shapely.simplify(poly, simplify_m)
    return shapely.make_valid(poly)


def covered_ratio(footprints: np.ndarray, coverage: shapely.Geometry | None) -> np.ndarray:
    """Share of each footprint's area inside ``coverage`` (1.0 everywhere when None)."""
    n = len(footprints)
    if coverage is None:
        return np.ones(n)
    ratio = np.zeros(n)
    if n == 0 or coverage.is_empty:
        return ratio
    shapely.prepare(coverage)
    inside = shapely.contains_properly(coverage, footprints)
    ratio[inside] = 1.0
    # only footprints that touch the edge need an intersection
    edge = ~inside & shapely.intersects(coverage, footprints)
    if edge.any():
        area = shapely.area(footprints[edge])
        inter = shapely.area(shapely.intersection(footprints[edge], coverage))
        ratio[edge] = np.where(area > 0, inter / area, 0.0)
    return ratio
