"""Footprint repair before export: valid, polygonal, no repeated points, no slivers.

Degenerate input never crashes the export nor reaches a GLB: invalid footprints are repaired
with ``shapely.make_valid(method="structure")`` (flag ``geometry_repaired``); empty, zero-area
or non-polygonal ones are skipped (flag ``geometry_skipped``) and exported to GeoJSON only when
a polygonal part remains.
"""

from __future__ import annotations

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry

# Vertices closer than this (m) are merged: below the 1 cm export precision, above float noise.
REPEAT_TOLERANCE_M = 1e-3


def polygons_of(geom: BaseGeometry | None, min_area_m2: float) -> list[Polygon]:
    """Polygon parts of a (repaired) geometry with area >= ``min_area_m2``, oriented.

    Exteriors counter-clockwise, holes clockwise (seen from above, x east, y north).
    """
    if geom is None or geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        parts = [geom]
    elif isinstance(geom, MultiPolygon):
        parts = list(geom.geoms)
    elif hasattr(geom, "geoms"):
        parts = [p for g in geom.geoms for p in polygons_of(g, 0.0)]
    else:
        return []
    out = []
    for p in parts:
        p = shapely.remove_repeated_points(p, REPEAT_TOLERANCE_M)
        if p.is_empty or not p.is_valid:
            # Removing points can fold a sliver; repair once more and keep polygon parts.
            p = shapely.make_valid(p, method="structure")
            out.extend(q for q in polygons_of_simple(p) if q.area >= max(min_area_m2, 1e-9))
            continue
        if p.area >= max(min_area_m2, 1e-9):
            out.append(shapely.orient_polygons(p, exterior_cw=False))
    return out


def polygons_of_simple(geom: BaseGeometry) -> list[Polygon]:
    """Polygon parts without further repair, oriented (helper of :func:`polygons_of`)."""
    if isinstance(geom, Polygon):
        return [] if geom.is_empty else [shapely.orient_polygons(geom, exterior_cw=False)]
    if hasattr(geom, "geoms"):
        return [p for g in geom.geoms for p in polygons_of_simple(g)]
    return []


def repair_footprints(
    geoms: NDArray, min_area_m2: float
) -> tuple[list[list[Polygon]], NDArray[np.bool_], NDArray[np.bool_]]:
    """Repair footprints (working CRS): polygon parts, repaired mask, skipped mask.

    A skipped footprint has no polygonal part of at least ``min_area_m2``.
    """
    g = np.asarray(geoms, dtype=object)
    missing = shapely.is_missing(g)
    valid = np.zeros(len(g), dtype=bool)
    valid[~missing] = shapely.is_valid(g[~missing])
    repaired = ~missing & ~valid
    fixed = g.copy()
    if repaired.any():
        fixed[repaired] = shapely.make_valid(g[repaired], method="structure")
    # 3D input: the export takes heights from attributes, never from z coordinates.
    has_z = ~missing & shapely.has_z(np.where(missing, None, fixed))
    if has_z.any():
        fixed[has_z] = shapely.force_2d(fixed[has_z])
    parts = [polygons_of(x, min_area_m2) if x is not None else [] for x in fixed]
    skipped = np.array([len(p) == 0 for p in parts], dtype=bool)
    return parts, repaired, skipped
