"""Vectorised zonal statistics over a label raster: one rasterisation, one sort.

Pixel-inclusion rule (as rasterstats' default, ``all_touched=False``): a pixel belongs to a
polygon when its centre lies inside the polygon (GDAL's rasteriser; holes excluded). Where
polygons overlap, the later polygon wins the pixel. Percentiles use numpy's default
``linear`` method (as ``np.percentile``, which rasterstats calls), so medians agree with
rasterstats exactly under the same inclusion rule.

The statistics of every zone come from a single ``np.sort`` of 64-bit keys
``label << 32 | orderable_bits(value)``: sorting the keys groups the pixels by label and
orders each group by value, with no per-zone Python loop.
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
    """float32 -> uint32 with the same order (IEEE trick: flip all bits of negatives)."""
    bits = np.ascontiguousarray(values, dtype=np.float32).view(np.uint32)
    return np.where(bits & _SIGN32, ~bits, bits | _SIGN32)


def _from_orderable(bits: np.ndarray) -> np.ndarray:
    raw = np.where(bits & _SIGN32, bits & ~_SIGN32, ~bits).astype(np.uint32)
    return raw.view(np.float32)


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
    lab = labels.ravel()
    val = values.ravel()
    inside = lab > 0
    total = np.bincount(lab[inside], minlength=n_zones + 1)[1:].astype(np.int64)
    ok = inside & (np.isfinite(val) if valid is None else valid.ravel() & np.isfinite(val))
    zl = lab[ok].astype(np.uint64)
    keys = (zl << np.uint64(32)) | _orderable(val[ok]).astype(np.uint64)
    keys.sort()
    sorted_vals = _from_orderable((keys & np.uint64(0xFFFFFFFF)).astype(np.uint32))
    count = np.bincount(zl.astype(np.intp), minlength=n_zones + 1)[1:].astype(np.int64)
    del zl, keys
    end = np.cumsum(count)
    start = end - count
    has = count > 0
    nan = np.full(n_zones, np.nan)
    first = np.where(has, start, 0)
    last = np.where(has, end - 1, 0)
    if sorted_vals.size:
        minimum = np.where(has, sorted_vals[first].astype(np.float64), nan)
        maximum = np.where(has, sorted_vals[last].astype(np.float64), nan)
        csum = np.concatenate([[0.0], np.cumsum(sorted_vals, dtype=np.float64)])
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(has, (csum[end] - csum[start]) / np.maximum(count, 1), nan)
    else:
        minimum = maximum = mean = nan.copy()
    pct: dict[float, np.ndarray] = {}
    for q in percentiles:
        # numpy 'linear' (H&F 7), computed exactly as np.percentile does on a float32 array
        # (rasterstats' path): virtual index n*q + (1 - q) - 1, weights rounded to float32.
        qf = float(q) / 100.0
        pos = np.maximum(count * qf + (1.0 - qf) - 1.0, 0.0)
        lo = np.minimum(np.floor(pos), (count - 1).clip(min=0)).astype(np.int64)
        gamma = pos - lo
        hi = np.minimum(lo + 1, (count - 1).clip(min=0))
        if sorted_vals.size:
            a = sorted_vals[np.where(has, start + lo, 0)]
            b = sorted_vals[np.where(has, start + hi, 0)]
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
