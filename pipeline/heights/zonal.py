"""Vectorised zonal statistics: pixel-centre inclusion, short row sorts for every zone.

Pixel-inclusion rule (as rasterstats' default, ``all_touched=False``): a pixel belongs to a
polygon when its centre lies inside the polygon (GDAL's rasteriser rule; holes excluded).
Percentiles use numpy's default ``linear`` method (as ``np.percentile``, which rasterstats
calls), so medians agree with rasterstats exactly under the same inclusion rule.

Two ways in: :func:`zonal_stats` over a label raster (:func:`rasterize_labels`; overlapping
polygons: the later wins the pixel), and the fast path :func:`polygon_zonal_stats`, which
lists each polygon's pixels with a vectorised scanline (:func:`polygon_pixels`, GDAL's rule
reproduced, every polygon gets all its pixels) and never builds a label raster. Both put
each zone's values in one row of a padded 2-D block (zones of similar size share a block) and
sort the rows (numpy's SIMD sort on short, cache-sized rows: ~ n log(zone size) instead of one
n log n sort); order statistics are read by index arithmetic, with no per-zone Python loop.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import rasterio.features
import shapely
from affine import Affine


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

    The shared core of the raster, polygon and point paths (see :func:`_segment_stats`).
    ``values`` must be finite; ``total`` (pixels per zone, valid or not) defaults to the counts.
    """
    zone = np.asarray(zone)
    values = np.asarray(values, dtype=np.float32)
    if zone.size > 1 and not bool(np.all(zone[1:] >= zone[:-1])):
        order = np.argsort(zone, kind="stable")
        zone, values = zone[order], values[order]
    size = np.bincount(zone, minlength=n_zones).astype(np.int64)
    return _segment_stats(values, size, percentiles=percentiles, total=total)


@dataclass(frozen=True, slots=True)
class _Layout:
    """Padded 2-D blocks of zone rows: zones of similar size share a block of equal rows."""

    row_base: np.ndarray  # int64 per zone: first slot of its row (0 for empty zones)
    width: np.ndarray  # int64 per zone: row length (0 for empty zones)
    blocks: list[tuple[int, int, int, np.ndarray]]  # (first slot, rows, width, zones)
    n_slots: int


def _layout(size: np.ndarray) -> _Layout:
    # Size classes a factor 2**0.25 wide: padding adds < 19 % slots; few blocks (Python loop).
    n_zones = size.size
    cls = np.where(size > 0, np.floor(4.0 * np.log2(np.maximum(size, 1))).astype(np.int64), -1)
    by_cls = np.argsort(cls, kind="stable")
    groups = np.split(by_cls, np.flatnonzero(np.diff(cls[by_cls])) + 1)
    row_base = np.zeros(n_zones, np.int64)
    row_width = np.zeros(n_zones, np.int64)
    blocks: list[tuple[int, int, int, np.ndarray]] = []
    offset = 0
    for g in groups:
        if g.size == 0 or cls[g[0]] < 0:
            continue
        width = int(size[g].max())
        row_base[g] = offset + np.arange(g.size, dtype=np.int64) * width
        row_width[g] = width
        blocks.append((offset, g.size, width, g))
        offset += g.size * width
    return _Layout(row_base, row_width, blocks, offset)


def _segment_stats(
    values: np.ndarray,
    size: np.ndarray,
    *,
    percentiles: Sequence[float],
    total: np.ndarray | None = None,
) -> ZonalStats:
    """Statistics of zone-contiguous finite ``values``: zone ``i`` is the next ``size[i]``."""
    lay = _layout(size)
    buf = np.full(lay.n_slots, np.inf, np.float32)
    if values.size:
        start = np.cumsum(size) - size
        itype = np.int32 if lay.n_slots < 2**31 else np.int64
        dest = np.repeat((lay.row_base - start).astype(itype), size)
        dest += np.arange(values.size, dtype=itype)
        buf[dest] = values
        del dest
    return _padded_stats(buf, lay, size, percentiles=percentiles, total=total)


def _padded_stats(
    buf: np.ndarray,
    lay: _Layout,
    size: np.ndarray,
    *,
    percentiles: Sequence[float],
    nodata: float | None = None,
    total: np.ndarray | None = None,
) -> ZonalStats:
    """Statistics from zone rows in padded blocks; ``buf`` (float32) is overwritten.

    Row ``z`` holds zone ``z``'s ``size[z]`` values, then padding (any value). Each block:
    padding, non-finite and ``nodata`` values become +inf, the rows are sorted (numpy's SIMD
    sort on short, cache-sized rows: ~ n log(zone size) instead of one n log n sort of
    64-bit keys), so each row starts with its ``count`` valid values in order and the order
    statistics are read by index arithmetic.
    """
    n_zones = size.size
    count = np.zeros(n_zones, np.int64)
    sums = np.zeros(n_zones)
    nd = None if nodata is None or not np.isfinite(nodata) else np.float32(nodata)
    for off, rows, width, g in lay.blocks:
        block = buf[off : off + rows * width].reshape(rows, width)
        drop = ~np.isfinite(block)
        if nd is not None:
            drop |= block == nd
        drop |= np.arange(width) >= size[g][:, None]
        np.copyto(block, np.float32(np.inf), where=drop)
        count[g] = width - np.count_nonzero(drop, axis=1)
        block.sort(axis=1)
        # float64 sums of the valid values, block by block (no full-size float64 temporary).
        sums[g] = block.sum(axis=1, dtype=np.float64, where=block < np.inf)
    has = count > 0

    def at(k: np.ndarray) -> np.ndarray:
        """k-th smallest valid value of each zone (float32; garbage where ``count == 0``)."""
        if not buf.size:
            return np.zeros(n_zones, np.float32)
        return buf[np.where(has, lay.row_base + k, 0)]

    nan = np.full(n_zones, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(has, sums / np.maximum(count, 1), nan)
    last = (count - 1).clip(min=0)
    minimum = np.where(has, at(np.zeros(n_zones, np.int64)).astype(np.float64), nan)
    maximum = np.where(has, at(last).astype(np.float64), nan)
    pct: dict[float, np.ndarray] = {}
    for q in percentiles:
        # numpy 'linear' (H&F 7), computed exactly as np.percentile does on a float32 array
        # (rasterstats' path): virtual index n*q + (1 - q) - 1, weights rounded to float32.
        qf = float(q) / 100.0
        pos = np.maximum(count * qf + (1.0 - qf) - 1.0, 0.0)
        lo = np.minimum(np.floor(pos), last).astype(np.int64)
        gamma = pos - lo
        hi = np.minimum(lo + 1, last)
        a = at(lo)
        b = at(hi)
        with np.errstate(invalid="ignore", over="ignore"):
            d = b - a
            p = np.where(
                gamma >= 0.5,
                b - d * (1.0 - gamma).astype(np.float32),
                a + d * gamma.astype(np.float32),
            )
        pct[float(q)] = np.where(has, p.astype(np.float64), nan)
    if total is None:
        total = count.copy()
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


@dataclass(frozen=True, slots=True)
class _PixelEdges:
    """Ring edges of the polygons in pixel coordinates (column, row; fractional).

    Each edge runs from its low end ``(xl, yl)`` to its high end ``(xh, yh)``, ``yl <= yh``
    (low and high in row numbers, which grow downwards on a north-up raster).
    """

    zone: np.ndarray  # int64: index of the geometry the edge belongs to
    xl: np.ndarray
    yl: np.ndarray
    xh: np.ndarray
    yh: np.ndarray


def _polygon_runs(
    geometries: Sequence[shapely.Geometry] | np.ndarray,
    transform: Affine,
    shape: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scanline runs ``(zone, first flat index, length)`` (int64, sorted by zone); see
    :func:`polygon_pixels` for the rule."""
    height, width = shape
    edges = _pixel_edges(geometries, transform)
    if edges is None:
        return (np.empty(0, np.int64),) * 3
    zr, x0, x1 = _paired_crossings(edges, height)
    c0, c1 = _centre_columns(x0, width), _centre_columns(x1, width)
    # GDAL also burns a horizontal edge lying exactly on a row's centre line (a tie the
    # half-open rule above leaves out, e.g. the bottom edge of a box through pixel centres).
    tie = _on_centre_line(edges, height)
    if tie.any():
        xa = np.minimum(edges.xl[tie], edges.xh[tie])
        xb = np.maximum(edges.xl[tie], edges.xh[tie])
        c0 = np.concatenate([c0, _centre_columns(xa, width)])
        c1 = np.concatenate([c1, _centre_columns(xb, width)])
        tie_row = (edges.yl[tie] - 0.5).astype(np.int64)
        zr = np.concatenate([zr, edges.zone[tie] * np.int64(height) + tie_row])
    span = np.maximum(c1 - c0, 0)
    base = (zr % height) * width + c0
    run_zone = zr // height
    if tie.any():  # tie spans may repeat pixels already inside: keep each pixel once
        run_zone, base, span = _single_pixel_runs(run_zone, base, span, height * width)
    return run_zone, base, span


def _pixel_edges(
    geometries: Sequence[shapely.Geometry] | np.ndarray, transform: Affine
) -> _PixelEdges | None:
    """The edges of every ring of every polygon part (None: no polygon vertex at all).

    Missing and empty geometries, and the non-polygon parts of collections, have no edges.
    """
    geoms = np.asarray(geometries, dtype=object)
    keep = np.flatnonzero(~(shapely.is_missing(geoms) | shapely.is_empty(geoms)))
    if keep.size == 0:
        return None
    parts, part_of = shapely.get_parts(geoms[keep], return_index=True)
    polys = shapely.get_type_id(parts) == 3
    parts, part_of = parts[polys], part_of[polys]
    rings, ring_of = shapely.get_rings(parts, return_index=True)
    xy, vertex_of = shapely.get_coordinates(rings, return_index=True)
    if xy.shape[0] < 2:
        return None
    inv = ~transform
    px = inv.a * xy[:, 0] + inv.b * xy[:, 1] + inv.c
    py = inv.d * xy[:, 0] + inv.e * xy[:, 1] + inv.f
    same = vertex_of[:-1] == vertex_of[1:]  # consecutive vertices of one (closed) ring
    e0 = np.flatnonzero(same)
    e1 = e0 + 1
    zone = keep[part_of[ring_of[vertex_of[e0]]]]
    lo_is_0 = py[e0] <= py[e1]
    xl, yl = np.where(lo_is_0, px[e0], px[e1]), np.where(lo_is_0, py[e0], py[e1])
    xh, yh = np.where(lo_is_0, px[e1], px[e0]), np.where(lo_is_0, py[e1], py[e0])
    return _PixelEdges(zone, xl, yl, xh, yh)


def _paired_crossings(edges: _PixelEdges, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inside intervals on the row centre lines: ``(zone * height + row, x0, x1)`` per run.

    ``x0 <= x1`` in fractional columns; runs sorted by (zone, row), then by x.
    """
    zr, x = _row_crossings(edges, height)
    # Each (polygon, row) holds an even number of crossings (closed rings): pair them in x
    # order. Each edge's rows ascend, so a stable sort on (polygon, row) alone is fast
    # (timsort merges the runs); when every (polygon, row) has exactly two crossings (convex
    # outlines) min/max orders each pair, else a full lexsort orders x within each group.
    order = np.argsort(zr, kind="stable")
    zr, x = zr[order], x[order]
    pairs = zr.size % 2 == 0 and bool(
        np.all(zr[0::2] == zr[1::2]) and np.all(zr[2::2] > zr[1:-1:2])
    )
    if pairs:
        xa, xb = x[0::2], x[1::2]
        x0, x1 = np.minimum(xa, xb), np.maximum(xa, xb)
    else:
        order = np.lexsort((x, zr))
        x = x[order]
        x0, x1 = x[0::2], x[1::2]
        zr = zr[order]
    return zr[0::2], x0, x1


def _row_crossings(edges: _PixelEdges, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Every edge's crossing of a row centre line: ``(zone * height + row, x)``, edge by edge.

    An edge crosses the rows whose centre line ``r + 0.5`` lies in ``[yl, yh)`` (GDAL's
    half-open rule: horizontal edges cross none); ``x`` is the fractional column there.
    """
    xl, yl, xh, yh = edges.xl, edges.yl, edges.xh, edges.yh
    r0 = np.clip(np.ceil(yl - 0.5), 0, height).astype(np.int64)
    r1 = np.clip(np.ceil(yh - 0.5), 0, height).astype(np.int64)
    n_cross = np.maximum(r1 - r0, 0)
    edge = np.repeat(np.arange(edges.zone.size), n_cross)
    row = np.repeat(r0 - (np.cumsum(n_cross) - n_cross), n_cross) + np.arange(edge.size)
    dy = row + 0.5
    x = (dy - yl[edge]) * (xh[edge] - xl[edge]) / (yh[edge] - yl[edge]) + xl[edge]
    return edges.zone[edge] * np.int64(height) + row, x


def _centre_columns(x: np.ndarray, width: int) -> np.ndarray:
    """First column whose centre ``c + 0.5`` lies strictly right of ``x``, clipped to
    ``0..width``: the columns ``c(x0) .. c(x1) - 1`` have their centres in ``(x0, x1]``."""
    return np.clip(np.floor(x + 0.5), 0, width).astype(np.int64)


def _on_centre_line(edges: _PixelEdges, height: int) -> np.ndarray:
    """Horizontal edges lying exactly on the centre line of a row of the grid (bool)."""
    flat_y = edges.yl == edges.yh
    centre = edges.yl - 0.5
    return flat_y & (centre == np.floor(centre)) & (centre >= 0) & (centre < height)


def _single_pixel_runs(
    run_zone: np.ndarray, base: np.ndarray, span: np.ndarray, n_pixels: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The runs' pixels once each per zone, as runs of one pixel (sorted by zone, pixel)."""
    zone, flat = _runs_to_pixels(run_zone, base, span, n_pixels)
    key = np.unique(zone.astype(np.int64) * n_pixels + flat)
    return key // n_pixels, key % n_pixels, np.ones(key.size, np.int64)


def _runs_to_pixels(
    run_zone: np.ndarray, base: np.ndarray, span: np.ndarray, n_pixels: int
) -> tuple[np.ndarray, np.ndarray]:
    # int32 indices where they fit: half the memory traffic of the per-pixel arrays.
    itype = np.int32 if n_pixels < 2**31 else np.int64
    n_px = int(span.sum())
    offset = (base - (np.cumsum(span) - span)).astype(itype)
    flat = np.repeat(offset, span)
    flat += np.arange(n_px, dtype=itype)
    zone = np.repeat(run_zone.astype(np.int32), span)
    return zone, flat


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
    run_zone, base, span = _polygon_runs(geometries, transform, shape)
    return _runs_to_pixels(run_zone, base, span, shape[0] * shape[1])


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
    one gather reads their values, short row sorts order them (:func:`_segment_stats`).
    Index ``i`` is geometry ``i``.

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
    run_zone, base, span = _polygon_runs(geometries, transform, values.shape)
    size = np.bincount(run_zone, weights=span, minlength=n).astype(np.int64)
    lay = _layout(size)
    pidx = _padded_pixel_index(run_zone, base, span, size, lay, values.size)
    flat_values = np.asarray(values).ravel()
    if flat_values.dtype == np.float32 and pidx.dtype == np.int32:
        # Gather in place over the index array: one padded array is the only per-pixel
        # allocation (fresh pages are a large share of the time here).
        buf = np.take(flat_values, pidx, out=pidx.view(np.float32), mode="clip")
        return _padded_stats(buf, lay, size, percentiles=percentiles, nodata=nodata, total=size)
    raw = flat_values[pidx]
    del pidx
    buf = raw.astype(np.float32)
    if nodata is not None and np.isfinite(nodata):
        # nodata compared in the raster's own dtype, then marked NaN (dropped like NaN).
        buf[raw == np.asarray(nodata, dtype=raw.dtype)] = np.nan
    del raw
    return _padded_stats(buf, lay, size, percentiles=percentiles, total=size)


def _padded_pixel_index(
    run_zone: np.ndarray,
    base: np.ndarray,
    span: np.ndarray,
    size: np.ndarray,
    lay: _Layout,
    n_pixels: int,
) -> np.ndarray:
    """Flat pixel index of every slot of the padded layout (padding reads pixel 0, 1, ...).

    Runs (sorted by zone) are placed zone by zone in the layout's row order, each zone's row
    ending with a padding segment; the index is a running sum of +1 steps with a jump at each
    segment start (one array, no per-pixel ``repeat`` + ``arange``).
    """
    itype = np.int32 if n_pixels < 2**31 and lay.n_slots < 2**31 else np.int64
    pidx = np.ones(lay.n_slots, itype)
    if lay.n_slots == 0:
        return pidx
    runs_per_zone = np.bincount(run_zone, minlength=size.size)
    first_run = np.cumsum(runs_per_zone) - runs_per_zone
    zo = np.concatenate([g for _, _, _, g in lay.blocks])  # zones in slot order
    nr = runs_per_zone[zo]
    n_runs = int(nr.sum())
    cum = np.cumsum(nr)
    run_perm = np.repeat(first_run[zo] - (cum - nr), nr) + np.arange(n_runs)
    run_seg = np.arange(n_runs) + np.repeat(np.arange(zo.size), nr)
    pad_seg = cum + np.arange(zo.size)
    seg_len = np.empty(n_runs + zo.size, np.int64)
    seg_base = np.zeros(n_runs + zo.size, np.int64)
    seg_len[run_seg] = span[run_perm]
    seg_base[run_seg] = base[run_perm]
    seg_len[pad_seg] = lay.width[zo] - size[zo]
    keep = seg_len > 0
    seg_len, seg_base = seg_len[keep], seg_base[keep]
    seg_start = np.cumsum(seg_len) - seg_len
    jump = seg_base.copy()
    jump[1:] -= seg_base[:-1] + seg_len[:-1] - 1  # from the previous segment's last index
    pidx[seg_start] = jump
    np.add.accumulate(pidx, out=pidx)
    return pidx
