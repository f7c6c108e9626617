"""Public entry point: heights, ground levels, roof shapes and quality of buildings.

``measure_buildings`` works on one in-memory window (a tile's padded window, or a whole small
raster); every statistic comes from label rasters and one sort per raster (``zonal.py``);
only the roof-plane fit loops over buildings.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
import shapely
from affine import Affine

from pipeline.constants import ELEVATION_NODATA
from pipeline.heights.ground import erode_labels, ring_labels
from pipeline.heights.params import HeightsParams
from pipeline.heights.parts import roof_parts
from pipeline.heights.quality import flag, height_uncertainty_m
from pipeline.heights.roof import RoofShape, classify_roof, fit_planes
from pipeline.heights.zonal import ZonalStats, group_pixels, rasterize_labels, zonal_stats

#: Output columns, in order (see ``BuildingHeights`` in ``models.py``).
COLUMNS = (
    "id", "ground_z", "ground_z_min", "ground_z_max",
    "roof_z_p50", "roof_z_p70", "roof_z_p90", "roof_z_max", "roof_z_min",
    "height", "eave_height", "ridge_height", "roof_type", "roof_planes", "roof_parts",
    "valid_fraction", "ground_interpolated_fraction", "height_spread", "height_uncertainty_m",
    "roof_pixel_count", "ground_pixel_count", "flags",
)  # fmt: skip


def _polygonal(geoms: np.ndarray) -> tuple[np.ndarray, list[list[dict[str, str]]]]:
    """Valid polygonal geometries (invalid ones repaired) and the flags this raised."""
    flags: list[list[dict[str, str]]] = [[] for _ in range(len(geoms))]
    out = geoms.copy()
    missing = shapely.is_missing(out)
    out[missing] = shapely.Polygon()
    invalid = np.flatnonzero(~shapely.is_valid(out))
    for i in invalid:  # few; make_valid is per geometry anyway
        reason = shapely.is_valid_reason(out[i])
        fixed = shapely.make_valid(out[i])
        polys = [p for p in shapely.get_parts(fixed) if p.geom_type in ("Polygon", "MultiPolygon")]
        out[i] = shapely.union_all(polys) if polys else shapely.Polygon()
        flags[i].append(flag("invalid_geometry", reason))
    area = shapely.area(out)
    for i in np.flatnonzero(~(area > 0)):
        out[i] = shapely.Polygon()
        flags[i].append(
            flag(
                "not_polygonal",
                f"geometry type {geoms[i].geom_type}" if geoms[i] is not None else "missing",
            )
        )
    return out, flags


def _seed(building_id: str, seed: int) -> int:
    # From the id, not the row: a building gets the same RANSAC draws in every tiling.
    return (zlib.crc32(str(building_id).encode()) + 7919 * seed) % (2**31)


def measure_buildings(
    footprints: object,
    dsm: np.ndarray,
    dtm: np.ndarray,
    transform: Affine,
    *,
    params: HeightsParams | None = None,
    ids: Sequence[str] | None = None,
    ground_interpolated: np.ndarray | None = None,
    other_footprints: object | None = None,
    nodata: float | None = ELEVATION_NODATA,
    roof_points: ZonalStats | None = None,
) -> pd.DataFrame:
    """Heights, ground, roof shape and quality of every footprint over one raster window.

    Parameters
    ----------
    footprints:
        GeoDataFrame with an ``id`` column (or a GeoSeries / array of shapely polygons, with
        ``ids``), in the rasters' CRS (projected, metres). Polygons with holes and
        MultiPolygons are fine; invalid ones are repaired and flagged.
    dsm, dtm:
        Surface and terrain elevations (metres, same vertical datum), same shape, north-up.
    transform:
        Affine pixel -> CRS transform of the window (``transform.a`` = pixel size, metres).
    params:
        :class:`HeightsParams` (defaults if None).
    ids:
        Building ids when ``footprints`` has no ``id`` column.
    ground_interpolated:
        Optional boolean raster, True where the DTM is interpolated (no ground observation).
    other_footprints:
        Footprints not measured here whose pixels must never count as ground (neighbours of
        the tile's buildings that belong to another tile).
    nodata:
        Nodata value of ``dsm``/``dtm`` (NaN is always nodata).
    roof_points:
        Per-footprint statistics of the cloud's roof points (same order as ``footprints``,
        :func:`pipeline.heights.points.roof_point_stats`, with the percentiles 50, 70, 90 and
        ``height_percentile``). Where a footprint has ``min_roof_points`` of them, the
        ``roof_z_*`` columns and ``height`` come from the points; else from the DSM, with
        flag ``roof_from_dsm``. Planes and roof type always use the DSM.

    Returns
    -------
    pandas.DataFrame
        One row per footprint, same order and ids, columns :data:`COLUMNS`; elevations
        (``*_z*``) absolute in the rasters' datum, heights above ``ground_z``, metres. A
        building that cannot be measured keeps its row with nulls and a flag saying why.
    """
    params = params or HeightsParams()
    geoms, ids = _geometries(footprints, ids)
    n = len(geoms)
    gsd = _check_window(dsm, dtm, transform)
    shape = dsm.shape
    dsm = _as_nan(dsm, nodata)
    dtm = _as_nan(dtm, nodata)
    geoms, flags = _polygonal(geoms)

    labels = rasterize_labels(geoms, transform, shape)
    exclude = None
    if other_footprints is not None:
        other, _ = _geometries(other_footprints, ["x"] * _len(other_footprints))
        exclude = rasterize_labels(other, transform, shape) > 0
    erosion_px = params.roof_erosion_px(gsd)
    eroded = erode_labels(labels, erosion_px)
    rings = ring_labels(
        labels, gsd_m=gsd, inner_m=params.ground_ring_inner_m, outer_m=params.ground_ring_outer_m,
        exclude=exclude,
    )  # fmt: skip

    full = zonal_stats(labels, dsm, n, percentiles=(50.0,))
    roof = _Roof.of(labels, eroded, dsm, n, params, roof_points)
    ground = _ground(labels, rings, dsm, dtm, n, params, ground_interpolated)
    valid_fraction = _valid_fraction(geoms, full, transform, shape)
    spread = roof.stats.percentiles[90.0] - roof.stats.percentiles[50.0]
    height = roof.stats.percentiles[float(params.height_percentile)] - ground.z
    shapes = _Shapes.empty(n)
    pixels = _RoofPixels.of(labels, n, eroded, erosion_px, dsm, gsd)
    for i in range(n):
        fl = flags[i]
        if any(f["code"] == "not_polygonal" for f in fl):
            height[i] = np.nan
            continue
        if full.total[i] == 0:
            fl.append(flag("outside_raster"))
            height[i] = np.nan
            continue
        if not _quality(
            fl, float(height[i]), float(valid_fraction[i]), int(roof.stats.count[i]),
            bool(roof.small[i]), roof.points_count(i), ground, i, params,
        ):  # fmt: skip
            height[i] = np.nan
            continue
        shape_i = _roof_shape(pixels, i, bool(roof.small[i]), transform, ids[i], params)
        if shape_i.roof.inlier_fraction < params.vegetation_inlier_fraction:
            fl.append(
                flag(
                    "possible_vegetation",
                    f"{shape_i.roof.inlier_fraction:.0%} of roof cells on planes",
                )
            )
        shapes.put(i, shape_i, float(ground.z[i]))
        if shape_i.roof.roof_type == "multi-level" and len(shape_i.roof.levels) > 1:
            r0, r1, c0, c1 = pixels.box(i)
            shapes.parts[i] = roof_parts(
                labels[r0:r1, c0:c1] == i + 1, dsm[r0:r1, c0:c1], shape_i.roof.levels,
                min_area_m2=shape_i.roof.level_min_area_m2,
                transform=transform * Affine.translation(c0, r0), footprint=geoms[i],
                ground_z=float(ground.z[i]), params=params,
            )  # fmt: skip
    unc = height_uncertainty_m(
        height_spread=spread, roof_count=roof.stats.count, ground_mad_m=ground.mad,
        ground_count=ground.count, ground_range_m=ground.maximum - ground.minimum,
        interpolated_fraction=ground.interpolated, valid_fraction=valid_fraction,
        from_footprint=~ground.from_ring, params=params,
    )  # fmt: skip
    return _table(ids, flags, ground, roof.stats, height, shapes, valid_fraction, spread, unc)


def _check_window(dsm: np.ndarray, dtm: np.ndarray, transform: Affine) -> float:
    """The window's pixel size (m), after checking the rasters agree and are north-up."""
    if dsm.shape != dtm.shape or dsm.ndim != 2:
        raise ValueError(f"dsm {dsm.shape} and dtm {dtm.shape} must be 2-D of the same shape")
    if (
        abs(transform.b) > 0
        or abs(transform.d) > 0
        or abs(abs(transform.e) - transform.a) > 1e-9 * transform.a
    ):
        raise ValueError("transform must be north-up with square pixels")
    return float(transform.a)


def _valid_fraction(
    geoms: np.ndarray, full: ZonalStats, transform: Affine, shape: tuple[int, ...]
) -> np.ndarray:
    """Share of each footprint with valid DSM cells, over the whole footprint: the part
    outside the window counts as missing."""
    gsd = float(transform.a)
    left, top = transform.c, transform.f
    box = shapely.box(left, top - shape[0] * gsd, left + shape[1] * gsd, top)
    area = shapely.area(geoms)
    with np.errstate(invalid="ignore", divide="ignore"):
        in_window = np.where(area > 0, shapely.area(shapely.intersection(geoms, box)) / area, 0.0)
        return np.where(full.total > 0, full.count / full.total, 0.0) * in_window


@dataclass(frozen=True)
class _Roof:
    """Per footprint: the roof's elevation statistics, from the eroded roof (all its cells
    for ``small`` footprints), their elevations from the cloud's roof points where it has
    ``min_roof_points`` of them (``from_points``)."""

    stats: ZonalStats
    small: np.ndarray  # bool
    from_points: np.ndarray  # bool
    point_counts: np.ndarray | None  # the cloud's roof points per footprint, if a cloud

    @classmethod
    def of(
        cls,
        labels: np.ndarray,
        eroded: np.ndarray,
        dsm: np.ndarray,
        n: int,
        params: HeightsParams,
        roof_points: ZonalStats | None,
    ) -> _Roof:
        qs = sorted({50.0, 70.0, 90.0, float(params.height_percentile)})
        roof_e = zonal_stats(eroded, dsm, n, percentiles=qs)
        roof_f = zonal_stats(labels, dsm, n, percentiles=qs)
        small = roof_e.count < params.min_roof_pixels
        roof = _choose(small, roof_f, roof_e)
        if roof_points is None:
            return cls(roof, small, np.zeros(n, bool), None)
        from_points = roof_points.count >= params.min_roof_points
        picked = _choose(from_points, roof_points, roof)
        # Counts stay the DSM's (coverage, uncertainty); the elevations come from the points.
        roof = ZonalStats(roof.count, roof.total, picked.minimum, picked.maximum, picked.mean,
                          picked.percentiles)  # fmt: skip
        return cls(roof, small, from_points, roof_points.count)

    def points_count(self, i: int) -> int | None:
        """Footprint ``i``'s roof points where the cloud had too few (the roof then comes
        from the DSM); None without a cloud or when the points were used."""
        if self.point_counts is None or self.from_points[i]:
            return None
        return self.point_counts[i]


@dataclass(frozen=True)
class _Shapes:
    """The roof-shape columns, filled building by building."""

    types: list[str | None]
    planes: list[list[dict[str, float]] | None]
    parts: list[list[dict[str, object]] | None]
    eave: np.ndarray  # m above ground
    ridge: np.ndarray

    @classmethod
    def empty(cls, n: int) -> _Shapes:
        return cls([None] * n, [None] * n, [None] * n, np.full(n, np.nan), np.full(n, np.nan))

    def put(self, i: int, shape: _Shape, ground_z: float) -> None:
        self.types[i], self.planes[i] = shape.roof.roof_type, shape.planes
        self.eave[i] = shape.roof.eave_z - ground_z
        self.ridge[i] = shape.roof.ridge_z - ground_z


def _table(
    ids: Sequence[str],
    flags: list[list[dict[str, str]]],
    ground: _Ground,
    roof: ZonalStats,
    height: np.ndarray,
    shapes: _Shapes,
    valid_fraction: np.ndarray,
    spread: np.ndarray,
    unc: np.ndarray,
) -> pd.DataFrame:
    """The output table, :data:`COLUMNS`: each group of columns nulled where its part of
    the measurement failed (flags)."""
    m = np.where(np.isfinite(height), 1.0, np.nan)
    has_ground = np.isfinite(ground.z) & np.array(
        [not _null(f) or _only(f, "negative_height") for f in flags], dtype=bool
    )
    g = np.where(has_ground, 1.0, np.nan)
    has_roof = np.array([not any(x["code"] in _NO_ROOF for x in f) for f in flags], dtype=bool)
    r = np.where(has_roof, 1.0, np.nan)
    return pd.DataFrame(
        {
            "id": list(ids),
            "ground_z": ground.z * g,
            "ground_z_min": ground.minimum * g,
            "ground_z_max": ground.maximum * g,
            "roof_z_p50": roof.percentiles[50.0] * r,
            "roof_z_p70": roof.percentiles[70.0] * r,
            "roof_z_p90": roof.percentiles[90.0] * r,
            "roof_z_max": roof.maximum * r,
            "roof_z_min": roof.minimum * r,
            "height": height * m,
            "eave_height": shapes.eave * m,
            "ridge_height": shapes.ridge * m,
            "roof_type": shapes.types,
            "roof_planes": shapes.planes,
            "roof_parts": shapes.parts,
            "valid_fraction": valid_fraction,
            "ground_interpolated_fraction": ground.interpolated * g,
            "height_spread": spread * r,
            "height_uncertainty_m": unc * m,
            "roof_pixel_count": roof.count,
            "ground_pixel_count": ground.count,
            "flags": flags,
        },
        columns=list(COLUMNS),
    )


@dataclass(frozen=True)
class _Ground:
    """Per footprint: the ground level (m, the DTM's datum) from the DTM in its ring, or
    under it where the ring has fewer than ``min_ground_pixels`` cells."""

    z: np.ndarray  # the ``ground_percentile`` of the DTM
    minimum: np.ndarray
    maximum: np.ndarray
    count: np.ndarray  # DTM cells used
    mad: np.ndarray  # median absolute deviation of the ring's DTM (NaN without a ring)
    interpolated: np.ndarray  # share of interpolated DTM cells used (NaN: not known)
    from_ring: np.ndarray  # bool
    ring_count: np.ndarray
    offset: np.ndarray  # 10th percentile of DSM - DTM in the ring


def _ground(
    labels: np.ndarray,
    rings: np.ndarray,
    dsm: np.ndarray,
    dtm: np.ndarray,
    n: int,
    params: HeightsParams,
    ground_interpolated: np.ndarray | None,
) -> _Ground:
    pg = float(params.ground_percentile)
    ring = zonal_stats(rings, dtm, n, percentiles=(pg, 50.0))
    under = zonal_stats(labels, dtm, n, percentiles=(pg, 50.0))
    with np.errstate(invalid="ignore"):
        # Low percentile: cars, trees and unlisted sheds in the ring only raise DSM - DTM.
        offset = zonal_stats(rings, dsm - dtm, n, percentiles=(10.0,)).percentiles[10.0]
    use_ring = ring.count >= params.min_ground_pixels
    # Robust scatter of the ring's DTM: median absolute deviation from the ring median.
    ring_med = np.concatenate([[np.nan], ring.percentiles[50.0]])[rings]
    with np.errstate(invalid="ignore"):
        mad = zonal_stats(rings, np.abs(dtm - ring_med), n).percentiles[50.0]
    del ring_med
    interp = np.full(n, np.nan)
    if ground_interpolated is not None:
        gi = np.asarray(ground_interpolated, dtype=np.float32)
        ok = np.isfinite(dtm)
        f_ring = zonal_stats(rings, gi, n, valid=ok).mean
        f_under = zonal_stats(labels, gi, n, valid=ok).mean
        interp = np.where(use_ring, f_ring, f_under)
    return _Ground(
        z=np.where(use_ring, ring.percentiles[pg], under.percentiles[pg]),
        minimum=np.where(use_ring, ring.minimum, under.minimum),
        maximum=np.where(use_ring, ring.maximum, under.maximum),
        count=np.where(use_ring, ring.count, under.count),
        mad=np.where(use_ring, mad, np.nan),
        interpolated=interp,
        from_ring=use_ring,
        ring_count=ring.count,
        offset=offset,
    )


def _quality(
    fl: list[dict[str, str]],
    height: float,
    valid_fraction: float,
    roof_count: int,
    small: bool,
    points_count: int | None,
    ground: _Ground,
    i: int,
    params: HeightsParams,
) -> bool:
    """Append footprint ``i``'s quality flags to ``fl``; False when it cannot be measured
    (too little coverage, no ground, a height below ``min_height_m``). ``points_count``: its
    roof points where the cloud had too few of them (the roof then comes from the DSM)."""
    if valid_fraction < params.min_valid_fraction or roof_count < params.min_roof_pixels:
        fl.append(
            flag("low_coverage", f"valid_fraction {valid_fraction:.2f}, {roof_count} roof cells")
        )
        return False
    if valid_fraction < params.truncated_below_fraction:
        fl.append(flag("truncated_by_nodata", f"valid_fraction {valid_fraction:.2f}"))
    if small:
        fl.append(flag("small_footprint"))
    if points_count is not None:
        fl.append(flag("roof_from_dsm", f"{points_count} roof points"))
    if not ground.from_ring[i]:
        if not np.isfinite(ground.z[i]):
            fl.append(flag("no_ground"))
            return False
        fl.append(flag("ground_from_footprint", f"{ground.ring_count[i]} ring cells"))
    interp, offset = ground.interpolated[i], ground.offset[i]
    if np.isfinite(interp) and interp > 0.5:
        fl.append(flag("ground_mostly_interpolated", f"{interp:.0%} of ground cells"))
    if np.isfinite(offset) and abs(offset) > params.max_ground_offset_m:
        fl.append(flag("ground_offset", f"10th percentile of DSM-DTM in the ring {offset:+.2f} m"))
    if height < params.min_height_m:
        fl.append(flag("negative_height", f"{height:.2f} m"))
        return False
    if height < params.low_height_m:
        fl.append(flag("low_height", f"{height:.2f} m"))
    return True


@dataclass(frozen=True)
class _RoofPixels:
    """The valid DSM cells of every footprint, grouped by footprint (one sort), with the
    masks the roof-plane fit reads."""

    order: np.ndarray  # flat cell indices, grouped by label
    start: np.ndarray
    count: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    z: np.ndarray  # the DSM, flat
    eroded: np.ndarray  # flat bool: inside the plane fit's erosion
    core: np.ndarray  # flat bool: 0.5 m further in (outside it: the roof's outline band)

    @classmethod
    def of(
        cls,
        labels: np.ndarray,
        n: int,
        eroded: np.ndarray,
        erosion_px: int,
        dsm: np.ndarray,
        gsd: float,
    ) -> _RoofPixels:
        # Planes always skip the outermost pixel ring (walls and blur confuse RANSAC), even
        # where the percentiles keep it (coarse grids).
        plane_px = max(1, erosion_px)
        eroded_planes = eroded if plane_px == erosion_px else erode_labels(labels, plane_px)
        band_px = max(1, int(round(0.5 / gsd)))
        core = erode_labels(labels, plane_px + band_px)
        order, start, count = group_pixels(labels, n, valid=np.isfinite(dsm))
        return cls(
            order, start, count, order // labels.shape[1], order % labels.shape[1], dsm.ravel(),
            eroded_planes.ravel() > 0, core.ravel() > 0,
        )  # fmt: skip

    def box(self, i: int) -> tuple[int, int, int, int]:
        """Rows and columns ``(r0, r1, c0, c1)`` (end exclusive) of footprint ``i``'s cells."""
        sl = slice(self.start[i], self.start[i] + self.count[i])
        rows, cols = self.rows[sl], self.cols[sl]
        return int(rows.min()), int(rows.max()) + 1, int(cols.min()), int(cols.max()) + 1


@dataclass(frozen=True)
class _Shape:
    roof: RoofShape
    planes: list[dict[str, float]]  # the ``roof_planes`` column's records


def _roof_shape(
    pixels: _RoofPixels,
    i: int,
    small: bool,
    transform: Affine,
    building_id: str,
    params: HeightsParams,
) -> _Shape:
    """Roof planes (RANSAC) and roof type of footprint ``i``, on its eroded roof (all its
    cells for tiny footprints); plane points in metres around their centroid."""
    gsd = float(transform.a)
    sl = slice(pixels.start[i], pixels.start[i] + pixels.count[i])
    idx = pixels.order[sl]
    sel = pixels.eroded[idx]
    if small or sel.sum() < params.min_roof_pixels:
        sel = np.ones(len(idx), bool)
    rr, cc = pixels.rows[sl][sel], pixels.cols[sl][sel]
    z = pixels.z[idx[sel]].astype(np.float64)
    outline_z = pixels.z[idx[sel & ~pixels.core[idx]]].astype(np.float64)
    x = transform.c + (cc + 0.5) * gsd
    y = transform.f - (rr + 0.5) * gsd
    step = max(1, int(np.ceil(len(z) / params.max_plane_points)))
    z0 = float(np.median(z))
    pts = np.column_stack([x - x.mean(), y - y.mean(), z - z0])[::step]
    planes = fit_planes(
        pts, pixel_area_m2=gsd * gsd * step, params=params, seed=_seed(building_id, params.seed)
    )
    roof = classify_roof(planes, len(pts), outline_z, z, params=params, z_offset=z0)
    records = [
        {
            "slope_deg": round(p.slope_deg, 2),
            "azimuth_deg": (
                round(p.azimuth_deg, 1) if p.slope_deg >= params.flat_slope_deg else None
            ),
            "area_m2": round(p.area_m2, 2),
            "roof_z": round(p.z_median + z0, 3),
        }
        for p in planes
    ]
    return _Shape(roof, records)


_NO_ROOF = {"not_polygonal", "outside_raster", "low_coverage"}


def _null(fl: list[dict[str, str]]) -> bool:
    return any(f["code"] in _NO_ROOF | {"no_ground"} for f in fl)


def _only(fl: list[dict[str, str]], code: str) -> bool:
    return any(f["code"] == code for f in fl)


def _choose(use_first: np.ndarray, a, b):
    """Per-zone choice between two ZonalStats (first where ``use_first``)."""
    from pipeline.heights.zonal import ZonalStats

    def pick(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.where(use_first, x, y)

    return ZonalStats(
        pick(a.count, b.count), pick(a.total, b.total), pick(a.minimum, b.minimum),
        pick(a.maximum, b.maximum), pick(a.mean, b.mean),
        {q: pick(a.percentiles[q], b.percentiles[q]) for q in b.percentiles},
    )  # fmt: skip


def _as_nan(a: np.ndarray, nodata: float | None) -> np.ndarray:
    out = np.asarray(a, dtype=np.float32)
    bad = ~np.isfinite(out)
    if nodata is not None and np.isfinite(nodata):
        bad |= out == np.float32(nodata)
    if bad.any():
        out = np.where(bad, np.float32(np.nan), out)
    return out


def _len(obj: object) -> int:
    return len(obj)  # type: ignore[arg-type]


def _geometries(footprints: object, ids: Sequence[str] | None) -> tuple[np.ndarray, list[str]]:
    """Shapely geometry array and string ids from a GeoDataFrame, GeoSeries or array."""
    geom = getattr(footprints, "geometry", None)
    if geom is not None and hasattr(footprints, "columns"):
        arr = np.asarray(geom.values, dtype=object)
        if ids is None:
            if "id" not in footprints.columns:  # type: ignore[attr-defined]
                raise ValueError("footprints need an 'id' column (or pass ids=)")
            ids = footprints["id"].astype(str).tolist()  # type: ignore[index]
    else:
        arr = np.asarray(getattr(footprints, "values", footprints), dtype=object)
        if ids is None:
            ids = [str(i) for i in range(len(arr))]
    ids = [str(i) for i in ids]
    if len(ids) != len(arr):
        raise ValueError(f"{len(ids)} ids for {len(arr)} footprints")
    return arr, ids
