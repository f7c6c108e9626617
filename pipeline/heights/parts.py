"""Roof parts of multi-level roofs: one polygon per level, the basis for LoD1.3 blocks."""

from __future__ import annotations

import numpy as np
import rasterio.features
import shapely
from affine import Affine
from scipy import ndimage

from pipeline.heights.params import HeightsParams


def roof_parts(
    inside: np.ndarray,
    dsm: np.ndarray,
    levels: list[float],
    *,
    min_area_m2: list[float] | None = None,
    transform: Affine,
    footprint: shapely.Geometry,
    ground_z: float,
    params: HeightsParams,
) -> list[dict[str, object]]:
    """Split a footprint into parts by roof level.

    Parameters
    ----------
    inside:
        Boolean window of the footprint's pixels (pixel centre inside).
    dsm:
        DSM window (metres, NaN = nodata), same shape.
    levels:
        Absolute z (metres) of the roof levels, ascending.
    min_area_m2:
        Per level, the smallest piece (m2) kept (``RoofShape.level_min_area_m2``); default
        ``params.min_level_area_m2`` for every level.
    transform:
        Affine of the window (working CRS).
    footprint:
        The footprint polygon; parts are clipped to it.
    ground_z:
        Ground elevation (metres) the part heights are measured from.

    Returns
    -------
    list of dict
        ``{"level": i, "roof_z": m, "height": m, "area_m2": m2, "wkt": polygon WKT}``, ascending
        by level; each cell of the footprint is in exactly one part (pixel-exact, then clipped).
    """
    gsd = abs(transform.a)
    valid = inside & np.isfinite(dsm)
    lv = np.asarray(levels, dtype=np.float64)
    nearest = np.argmin(np.abs(np.where(valid, dsm, 0.0)[..., None] - lv), axis=-1) + 1
    assign = np.where(valid, nearest, 0).astype(np.int32)
    # Drop specks (rooftop units, noise) smaller than their level counts with, then give every
    # footprint cell the label of its nearest kept cell.
    if min_area_m2 is None:
        min_area_m2 = [params.min_level_area_m2] * len(lv)
    for k in range(1, len(lv) + 1):
        min_px = max(1, int(round(min_area_m2[k - 1] / (gsd * gsd))))
        comp, n = ndimage.label(assign == k)
        if n:
            sizes = np.bincount(comp.ravel())
            small = sizes < min_px
            small[0] = False
            assign[small[comp]] = 0
    if not (assign > 0).any():
        return []
    _, (ri, ci) = ndimage.distance_transform_edt(assign == 0, return_indices=True)
    assign = np.where(inside, assign[ri, ci], 0).astype(np.int32)
    parts = []
    for k in np.unique(assign[assign > 0]):
        shapes = [
            shapely.geometry.shape(g)
            for g, v in rasterio.features.shapes(assign, mask=assign == k, transform=transform)
            if v == k
        ]
        geom = shapely.intersection(shapely.union_all(shapes), footprint)
        geom = shapely.simplify(geom, 0.5 * gsd)
        if geom.is_empty or geom.area <= 0:
            continue
        z = dsm[(assign == k) & np.isfinite(dsm)]
        roof_z = float(np.percentile(z, params.height_percentile)) if z.size else float(lv[k - 1])
        parts.append(
            {
                "level": int(k - 1),
                "roof_z": round(roof_z, 3),
                "height": round(roof_z - ground_z, 3),
                "area_m2": round(float(geom.area), 2),
                "wkt": shapely.to_wkt(geom, rounding_precision=3),
            }
        )
    return parts
