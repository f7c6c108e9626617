"""Vectorised zonal statistics: pixel-centre inclusion, one sort for every zone.

Pixel-inclusion rule (as rasterstats' default, ``all_touched=False``): a pixel belongs to a
polygon when its centre lies inside the polygon (GDAL's rasteriser rule; holes excluded).
Percentiles use numpy's default ``linear`` method (as ``np.percentile``, which rasterstats
calls), so medians agree with rasterstats exactly under the same inclusion rule.

Two ways in: :func:`zonal_stats` over a label raster (:func:`rasterize_labels`; overlapping
polygons: the later wins the pixel), and the fast path :func:`polygon_zonal_stats`, which
lists each polygon's pixels with a vectorised scanline (:func:`polygon_pixels`, GDAL's rule
reproduced, every polygon gets all its pixels) and never builds a label raster. Both end in
:func:`zone_stats`: a single ``np.sort`` of 64-bit keys ``zone << 32 | orderable(value)``
groups the pixels by zone and orders each group, with no per-zone Python loop.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import rasterio.features
import shapely
from affine import Affine

_SIGN32 = np.uint32(0x80000000)


def rasterize_labels(
    geometries: Sequence[shapely.Geometry] | np.ndarray,
    transform: Affine,
    shape: tuple[int, int],
) -> np.ndarray:
    """Burn geometry ``i`` as label ``i + 1`` (int32; 0 = no geometry), pixel centre inside.

    Parameters
    ----------
    geometries:
        Polygons in the raster's CRS (metres); empty or missing geometries burn nothing.
    transform:
        Affine pixel -> CRS transform of the raster.
    shape:
        (rows, cols) of the raster.
    """
    geoms = np.asarray(geometries, dtype=object)
    keep = ~(shapely.is_missing(geoms) | shapely.is_empty(geoms))
    labels = np.flatnonzero(keep) + 1
    if labels.size == 0:
        return np.zeros(shape, np.int32)
    return rasterio.features.rasterize(
        zip(geoms[keep], labels.tolist(), strict=True),
        out_shape=shape,
        transform=transform,
        fill=0,
        dtype="int32",
        all_touched=False,
    )


def _orderable(values: np.ndarray) -> np.ndarray:
    """float32 -> uint32 with the same order (IEEE trick: flip all bits of negatives, else
    the sign bit)."""
    bits = np.ascontiguousarray(values, dtype=np.float32).view(np.uint32)
    # Arithmetic shift: all ones for negatives, zero otherwise.
    mask = (bits.view(np.int32) >> 31).view(np.uint32)
    mask |= _SIGN32
    return bits ^ mask


def _from_orderable(bits: np.ndarray) -> np.ndarray:
    bits = np.ascontiguousarray(bits, dtype=np.uint32)
    # Keys with the sign bit set came from non-negative values.
    mask = (~bits).view(np.int32) >> 31
    mask = mask.view(np.uint32) | _SIGN32
    return (bits ^ mask).view(np.float32)


@dataclass(frozen=True, slots=True)
class ZonalStats:
    """Per-zone statistics; index ``i`` is label ``i + 1``. NaN where ``count == 0``.

    Attributes
    ----------
    count:
        Valid pixels in the zone (int64).
    total:
        All pixels of the zone in the raster, valid or not (int64).
    minimum, maximum, mean:
        float64, in the units of the values.
    percentiles:
        ``{q: array}`` for each requested percentile ``q`` (0-100), numpy ``linear`` method.
    """

    count: np.ndarray
    total: np.ndarray
    minimum: np.ndarray
    maximum: np.ndarray
    mean: np.ndarray
    percentiles: dict[float, np.ndarray]


def zonal_stats(
    labels: np.ndarray,
    values: np.ndarray,
    n_zones: int,
    *,
    percentiles: Sequence[float] = (50.0,),
    valid: np.ndarray | None = None,
) -> ZonalStats:
    """Count, min, max, mean and percentiles of ``values`` in every zone of ``labels``.

    Parameters
    ----------
    labels:
        int raster, zone ``k`` = label ``k`` (1..``n_zones``); 0 = outside every zone.
    values:
        float raster of the same shape (e.g. DSM in metres); cast to float32 for the sort.
    n_zones:
        Number of zones (largest label).
    percentiles:
        Percentiles in 0-100.
    valid:
        Boolean mask of usable pixels (default: finite values).
    """
    if labels.shape != values.shape:
        raise ValueError(f"labels {labels.shape} and values {values.shape} differ in shape")
    # Gather the labelled pixels once; every later pass runs on them only.
    idx = np.flatnonzero(labels.ravel())
    zone = labels.ravel()[idx]
    val = np.asarray(values).ravel()[idx]
    total = np.bincount(zone, minlength=n_zones + 1)[1:].astype(np.int64)
    ok = np.isfinite(val)
    if valid is not None:
        ok &= valid.ravel()[idx]
    return zone_stats(zone[ok] - 1, val[ok], n_zones, percentiles=percentiles, total=total)


def zone_stats(
    zone: np.ndarray,
    values: np.ndarray,
    n_zones: int,
    *,
    percentiles: Sequence[float] = (50.0,),
    total: np.ndarray | None = None,
) -> ZonalStats:
    """Statistics of ``values`` grouped by ``zone`` (0-based, ``0 <= zone < n_zones``).

    The shared core of the raster, polygon and point paths: one sort of 64-bit keys
    ``zone << 32 | orderable(float32 value)``. ``values`` must be finite; ``total`` (pixels
    per zone, valid or not) defaults to the counts.
    """
    zone = np.asarray(zone)
    values = np.ascontiguousarray(values, dtype=np.float32)
    # Key = zone in the high word, orderable value bits in the low word, written in place
    # through a uint32 view (no 64-bit temporaries); after the sort only the few order
    # statistics needed are read back from the low words.
    keys = np.empty(zone.size, dtype=np.uint64)
    w_lo, w_hi = (0, 1) if np.little_endian else (1, 0)
    words = keys.view(np.uint32).reshape(-1, 2)
    words[:, w_lo] = _orderable(values)
    words[:, w_hi] = zone
    del words
    keys.sort()
    low = keys.view(np.uint32)[w_lo::2]
    # Zone boundaries from the sorted keys (no bincount over every pixel).
    bounds = np.searchsorted(keys, np.arange(n_zones + 1, dtype=np.uint64) << np.uint64(32))
    count = np.diff(bounds).astype(np.int64)

    def at(index: np.ndarray) -> np.ndarray:
        return _from_orderable(low[index])

    has = count > 0
    start = bounds[:-1]
    end = bounds[1:]
    # Sums in float64 over each zone's values; the polygon path hands zones in order already.
    in_order = zone.size < 2 or bool(np.all(zone[1:] >= zone[:-1]))
    ordered = values if in_order else _from_orderable(low)
    sums = np.zeros(n_zones)
    if has.any():
        sums[has] = np.add.reduceat(ordered, start[has], dtype=np.float64)
    del ordered
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = sums / count
    if total is None:
        total = count.copy()
    nan = np.full(n_zones, np.nan)
    mean = np.where(has, mean, nan)
    if keys.size:
        minimum = np.where(has, at(np.where(has, start, 0)).astype(np.float64), nan)
        maximum = np.where(has, at(np.where(has, end - 1, 0)).astype(np.float64), nan)
    else:
        minimum, maximum = nan.copy(), nan.copy()
    pct: dict[float, np.ndarray] = {}
    for q in percentiles:
        # numpy 'linear' (H&F 7), computed exactly as np.percentile does on a float32 array
        # (rasterstats' path): virtual index n*q + (1 - q) - 1, weights rounded to float32.
        qf = float(q) / 100.0
        pos = np.maximum(count * qf + (1.0 - qf) - 1.0, 0.0)
        lo = np.minimum(np.floor(pos), (count - 1).clip(min=0)).astype(np.int64)
        gamma = pos - lo
        hi = np.minimum(lo + 1, (count - 1).clip(min=0))
        if keys.size:
            a = at(np.where(has, start + lo, 0))
            b = at(np.where(has, start + hi, 0))
            d = b - a
            p = np.where(
                gamma >= 0.5,
                b - d * (1.0 - gamma).astype(np.float32),
                a + d * gamma.astype(np.float32),
            )
            pct[float(q)] = np.where(has, p.astype(np.float64), nan)
        else:
            pct[float(q)] = nan.copy()
    return ZonalStats(count, total, minimum, maximum, mean, pct)


def group_pixels(labels: np.ndarray, n_zones: int, valid: np.ndarray | None = None):
    """Flat pixel indices of every zone: ``(order, start, count)``.

    ``order[start[i]:start[i] + count[i]]`` are the flat indices (row-major) of zone ``i + 1``'s
    pixels (restricted to ``valid`` when given), in increasing index order. One stable sort.
    """
    lab = labels.ravel()
    sel = lab > 0 if valid is None else (lab > 0) & valid.ravel()
    idx = np.flatnonzero(sel)
    zl = lab[idx]
    order = idx[np.argsort(zl, kind="stable")]
    count = np.bincount(zl, minlength=n_zones + 1)[1:].astype(np.int64)
    start = np.cumsum(count) - count
    return order, start, count


def polygon_pixels(
    geometries: Sequence[shapely.Geometry] | np.ndarray,
    transform: Affine,
    shape: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels whose centre lies inside each polygon: ``(zone, flat_index)``, no label raster.

    A vectorised scanline fill with GDAL's rule (``llrasterize.cpp``): on the centre line
    ``y + 0.5`` of each row, an edge crosses when ``y_low <= y + 0.5 < y_high``; crossings are
    paired even-odd per polygon (holes and MultiPolygon parts included) and columns
    ``floor(x0 + 0.5) .. floor(x1 + 0.5) - 1`` are inside. Unlike a label raster, every
    polygon gets all its pixels, also where polygons overlap (as rasterstats and exactextract
    treat each feature on its own).

    Parameters
    ----------
    geometries:
        Polygons / MultiPolygons in the raster's CRS (metres); empty or missing ones get none.
    transform:
        Affine pixel -> CRS transform of the raster.
    shape:
        (rows, cols) of the raster.

    Returns
    -------
    (zone, flat_index)
        0-based geometry index (int32) and row-major pixel index (int32, int64 for rasters
        of 2**31 pixels or more), sorted by zone.
    """
    height, width = shape
    geoms = np.asarray(geometries, dtype=object)
    keep = np.flatnonzero(~(shapely.is_missing(geoms) | shapely.is_empty(geoms)))
    empty = (np.empty(0, np.int64), np.empty(0, np.int64))
    if keep.size == 0:
        return empty
    parts, part_of = shapely.get_parts(geoms[keep], return_index=True)
    polys = shapely.get_type_id(parts) == 3
    parts, part_of = parts[polys], part_of[polys]
    rings, ring_of = shapely.get_rings(parts, return_index=True)
    xy, vertex_of = shapely.get_coordinates(rings, return_index=True)
    if xy.shape[0] < 2:
        return empty
    inv = ~transform
    px = inv.a * xy[:, 0] + inv.b * xy[:, 1] + inv.c
    py = inv.d * xy[:, 0] + inv.e * xy[:, 1] + inv.f
    same = vertex_of[:-1] == vertex_of[1:]  # consecutive vertices of one (closed) ring
    e0 = np.flatnonzero(same)
    e1 = e0 + 1
    zone_e = keep[part_of[ring_of[vertex_of[e0]]]]
    lo_is_0 = py[e0] <= py[e1]
    xl, yl = np.where(lo_is_0, px[e0], px[e1]), np.where(lo_is_0, py[e0], py[e1])
    xh, yh = np.where(lo_is_0, px[e1], px[e0]), np.where(lo_is_0, py[e1], py[e0])
    # Rows whose centre line r + 0.5 lies in [yl, yh): horizontal edges cross none.
    r0 = np.clip(np.ceil(yl - 0.5), 0, height).astype(np.int64)
    r1 = np.clip(np.ceil(yh - 0.5), 0, height).astype(np.int64)
    n_cross = np.maximum(r1 - r0, 0)
    edge = np.repeat(np.arange(e0.size), n_cross)
    row = np.repeat(r0 - (np.cumsum(n_cross) - n_cross), n_cross) + np.arange(edge.size)
    dy = row + 0.5
    x = (dy - yl[edge]) * (xh[edge] - xl[edge]) / (yh[edge] - yl[edge]) + xl[edge]
    zr = zone_e[edge] * np.int64(height) + row
    order = np.lexsort((x, zr))
    zr, x = zr[order], x[order]
    # Each (polygon, row) holds an even number of crossings (closed rings): pair them.
    c0 = np.clip(np.floor(x[0::2] + 0.5), 0, width).astype(np.int64)
    c1 = np.clip(np.floor(x[1::2] + 0.5), 0, width).astype(np.int64)
    zr = zr[0::2]
    # GDAL also burns a horizontal edge lying exactly on a row's centre line (a tie the
    # half-open rule above leaves out, e.g. the bottom edge of a box through pixel centres).
    flat_y = yl == yh
    tie = flat_y & (yl - 0.5 == np.floor(yl - 0.5)) & (yl - 0.5 >= 0) & (yl - 0.5 < height)
    if tie.any():
        xa = np.minimum(xl[tie], xh[tie])
        xb = np.maximum(xl[tie], xh[tie])
        c0 = np.concatenate([c0, np.clip(np.floor(xa + 0.5), 0, width).astype(np.int64)])
        c1 = np.concatenate([c1, np.clip(np.floor(xb + 0.5), 0, width).astype(np.int64)])
        zr = np.concatenate([zr, zone_e[tie] * np.int64(height) + (yl[tie] - 0.5).astype(np.int64)])
    span = np.maximum(c1 - c0, 0)
    base = (zr % height) * width + c0
    n_px = int(span.sum())
    # int32 indices where they fit: half the memory traffic of the per-pixel arrays.
    itype = np.int32 if height * width < 2**31 else np.int64
    offset = (base - (np.cumsum(span) - span)).astype(itype)
    flat = np.repeat(offset, span)
    flat += np.arange(n_px, dtype=itype)
    zone = np.repeat((zr // height).astype(np.int32), span)
    if tie.any():  # tie spans may repeat pixels already inside: keep each pixel once
        key = np.unique(zone.astype(np.int64) * (height * width) + flat)
        zone, flat = (key // (height * width)).astype(np.int32), key % (height * width)
    return zone, flat


def polygon_zonal_stats(
    geometries: Sequence[shapely.Geometry] | np.ndarray,
    values: np.ndarray,
    transform: Affine,
    *,
    percentiles: Sequence[float] = (50.0,),
    nodata: float | None = None,
) -> ZonalStats:
    """Zonal statistics of ``values`` for each polygon, pixel centre inside (fast path).

    Same statistics and percentile definition as :func:`zonal_stats`, without a label raster:
    :func:`polygon_pixels` lists each polygon's pixels (overlapping polygons each get theirs),
    one gather reads their values, one sort orders them. Index ``i`` is geometry ``i``.

    Parameters
    ----------
    geometries:
        Polygons in the raster's CRS (metres).
    values:
        2-D raster (e.g. a DSM in metres), any float or int dtype; read as float32.
    transform:
        Affine pixel -> CRS transform of ``values``.
    percentiles:
        Percentiles in 0-100 (numpy ``linear``).
    nodata:
        Value marking missing pixels (NaN always does).
    """
    n = len(geometries)
    zone, flat = polygon_pixels(geometries, transform, values.shape)
    val = np.asarray(values).ravel()[flat]
    total = np.bincount(zone, minlength=n).astype(np.int64)
    ok = np.isfinite(val)
    if nodata is not None and np.isfinite(nodata):
        ok &= val != np.asarray(nodata, dtype=val.dtype)
    return zone_stats(zone[ok], val[ok], n, percentiles=percentiles, total=total)
