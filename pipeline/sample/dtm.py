"""DTM under buildings as photogrammetric pipelines make it: a smooth fill from the ground around.

Ground filters drop the points on and next to buildings; the DTM then interpolates across the
gap. Here each group of touching buildings (footprints grown by ``DILATE_M``) is filled by a
thin-plate spline through the true terrain sampled along the group's outline (and courtyard
rings), evaluated on a 1 m lattice and resampled bilinearly to the pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from rasterio import features
from scipy.interpolate import RBFInterpolator
from scipy.ndimage import map_coordinates
from shapely.geometry import Polygon

from pipeline.sample.grid import Grid
from pipeline.sample.terrain import Terrain

DILATE_M = 1.0
SAMPLE_STEP_M = 2.0
LATTICE_M = 1.0


@dataclass(frozen=True)
class FillGroup:
    """Interpolated ground over one gap: outline (CRS m) and a lattice of z (m)."""

    polygon: Polygon
    x0: float  # lattice origin (centre of its first column), CRS m
    y0: float  # lattice origin (centre of its first row, the northernmost), CRS m
    z: np.ndarray  # (rows, cols) float64, m


def make_fill_groups(footprints: list[Polygon], terrain: Terrain) -> list[FillGroup]:
    """Fill surfaces for every group of (grown) building footprints."""
    if not footprints:
        return []
    grown = shapely.union_all([f.buffer(DILATE_M, join_style="mitre") for f in footprints])
    groups: list[FillGroup] = []
    for poly in shapely.get_parts(grown):
        rings = [poly.exterior, *poly.interiors]
        pts = []
        for ring in rings:
            n = max(8, int(ring.length / SAMPLE_STEP_M))
            d = np.linspace(0.0, ring.length, n, endpoint=False)
            pts.append(shapely.get_coordinates(shapely.line_interpolate_point(ring, d)))
        xy = np.concatenate(pts)
        z = terrain.elevation(xy[:, 0], xy[:, 1])
        centre = xy.mean(axis=0)
        rbf = RBFInterpolator(xy - centre, z, kernel="thin_plate_spline", smoothing=1e-3, degree=1)
        minx, miny, maxx, maxy = poly.bounds
        gx = np.arange(minx - LATTICE_M, maxx + 2 * LATTICE_M, LATTICE_M)
        gy = np.arange(maxy + LATTICE_M, miny - 2 * LATTICE_M, -LATTICE_M)
        mx, my = np.meshgrid(gx, gy)
        zz = rbf(np.column_stack([mx.ravel(), my.ravel()]) - centre).reshape(mx.shape)
        groups.append(FillGroup(poly, float(gx[0]), float(gy[0]), zz))
    return groups


def apply_fill(dtm: np.ndarray, grid: Grid, row0: int, groups: list[FillGroup]) -> np.ndarray:
    """Overwrite ``dtm`` (rows ``row0:``, all columns) inside the groups with their fill (m).

    Returns the boolean mask of filled pixels.
    """
    h, w = dtm.shape
    y_top = grid.y0 - row0 * grid.gsd_m
    y_bottom = y_top - h * grid.gsd_m
    hits = [
        (i, g)
        for i, g in enumerate(groups)
        if g.polygon.bounds[1] < y_top and g.polygon.bounds[3] > y_bottom
    ]
    if not hits:
        return np.zeros(dtm.shape, bool)
    label = features.rasterize(
        [(g.polygon, i + 1) for i, g in hits],
        out_shape=(h, w),
        transform=grid.window_transform(row0),
        fill=0,
        dtype="int32",
    )
    xs = grid.col_x(0, w)
    ys = grid.row_y(row0, row0 + h)
    rr, cc = np.nonzero(label)
    lab = label[rr, cc]
    order = np.argsort(lab, kind="stable")
    rr, cc, lab = rr[order], cc[order], lab[order]
    bounds = np.searchsorted(lab, np.arange(1, len(groups) + 2))
    for i, g in hits:
        a, b = bounds[i], bounds[i + 1]
        if a == b:
            continue
        fr = (g.y0 - ys[rr[a:b]]) / LATTICE_M
        fc = (xs[cc[a:b]] - g.x0) / LATTICE_M
        dtm[rr[a:b], cc[a:b]] = map_coordinates(g.z, [fr, fc], order=1, mode="nearest")
    return label > 0
