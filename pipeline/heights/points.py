"""Roof statistics straight from point-cloud points, per footprint (point-cloud surveys).

A DSM cell is already a statistic of the points near its centre (``docs/pointcloud.md``), so a
percentile of DSM cells is not a percentile of roof points: every cell weighs the same however
many points it holds, and the cell value mixes classes (trees over a roof, walls at the edge).
When the survey is a point cloud the roof percentiles are therefore taken over the points
themselves, as 3dfier / 3DBAG do: points of the roof classes (ASPRS 6 = building by default)
whose position lies inside the footprint (boundary included), optionally also those within
``vertex_radius_m`` of one of its vertices (3dfier's ``building_radius_vertex_elevation``).

Memory: points are streamed chunk by chunk; only the assigned roof points are kept, as
(int32 footprint, float32 z) = 8 bytes each.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
import shapely

from pipeline.heights.zonal import ZonalStats, zone_stats

#: ASPRS class of building points.
BUILDING_CLASS = 6


class RoofPointAccumulator:
    """Collect the roof points of many footprints from a stream of point chunks.

    Parameters
    ----------
    footprints:
        Polygons in the points' CRS (projected, metres); index ``i`` is zone ``i``.
    classes:
        ASPRS classes that count as roof points (empty = every class).
    vertex_radius_m:
        Points this close (metres) to a footprint vertex count too (0 = inside only).
    """

    def __init__(
        self,
        footprints: Sequence[shapely.Geometry] | np.ndarray,
        *,
        classes: Sequence[int] = (BUILDING_CLASS,),
        vertex_radius_m: float = 0.0,
    ) -> None:
        geoms = np.asarray(footprints, dtype=object)
        geoms = np.where(shapely.is_missing(geoms), shapely.Polygon(), geoms)
        self._geoms = geoms
        self._n = len(geoms)
        self._classes = np.asarray(sorted(set(classes)), dtype=np.int64)
        self._radius = float(vertex_radius_m)
        self._tree = shapely.STRtree(geoms)
        self._vertex_tree = (
            shapely.STRtree(shapely.extract_unique_points(geoms)) if self._radius > 0 else None
        )
        ok = ~shapely.is_empty(geoms)
        if ok.any():
            b = shapely.bounds(geoms[ok])
            r = self._radius
            self._bbox = (
                b[:, 0].min() - r,
                b[:, 1].min() - r,
                b[:, 2].max() + r,
                b[:, 3].max() + r,
            )
        else:
            self._bbox = None
        self._zones: list[np.ndarray] = []
        self._z: list[np.ndarray] = []

    @property
    def bbox(self) -> tuple[float, float, float, float] | None:
        """(xmin, ymin, xmax, ymax) a point must fall in to count, metres."""
        return self._bbox

    def add(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, classification: np.ndarray) -> None:
        """Add one chunk of points (same CRS as the footprints; ``z`` metres)."""
        if self._bbox is None or len(x) == 0:
            return
        x0, y0, x1, y1 = self._bbox
        sel = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
        if self._classes.size:
            sel &= np.isin(classification, self._classes)
        idx = np.flatnonzero(sel)
        if idx.size == 0:
            return
        pts = shapely.points(x[idx], y[idx])
        p_in, zone = self._tree.query(pts, predicate="intersects")
        if self._vertex_tree is not None:
            p_v, zone_v = self._vertex_tree.query(pts, predicate="dwithin", distance=self._radius)
            # A point inside a footprint and near its vertex counts once.
            key = np.unique(
                np.concatenate([zone, zone_v]).astype(np.int64) * idx.size
                + np.concatenate([p_in, p_v])
            )
            zone, p_in = key // idx.size, key % idx.size
        self._zones.append(zone.astype(np.int32))
        self._z.append(np.asarray(z, dtype=np.float32)[idx[p_in]])

    def stats(self, percentiles: Sequence[float] = (50.0,)) -> ZonalStats:
        """Per-footprint count, min, max, mean and percentiles (numpy ``linear``) of roof z."""
        zone = np.concatenate(self._zones) if self._zones else np.empty(0, np.int32)
        z = np.concatenate(self._z) if self._z else np.empty(0, np.float32)
        ok = np.isfinite(z)
        return zone_stats(zone[ok], z[ok], self._n, percentiles=percentiles)


def roof_point_stats(
    footprints: Sequence[shapely.Geometry] | np.ndarray,
    chunks: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    *,
    classes: Sequence[int] = (BUILDING_CLASS,),
    vertex_radius_m: float = 0.0,
    percentiles: Sequence[float] = (50.0, 70.0, 90.0),
) -> ZonalStats:
    """Roof-point statistics of every footprint from ``(x, y, z, classification)`` chunks.

    Coordinates in the footprints' CRS (metres), ``z`` in the cloud's vertical datum (metres).
    Index ``i`` of the result is footprint ``i``; zones without points have NaN statistics.
    """
    acc = RoofPointAccumulator(footprints, classes=classes, vertex_radius_m=vertex_radius_m)
    for x, y, z, cls in chunks:
        acc.add(x, y, z, cls)
    return acc.stats(percentiles)
