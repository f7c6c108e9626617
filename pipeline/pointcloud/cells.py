"""Per-cell statistics of point records (vectorised: sort once, reduce by segments)."""

from __future__ import annotations

import numpy as np


def cell_index(records: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Flat cell index of spill records in a window and the mask of records inside it."""
    col = np.asarray(records["col"], dtype=np.int64)
    row = np.asarray(records["row"], dtype=np.int64)
    inside = (col >= 0) & (col < shape[1]) & (row >= 0) & (row < shape[0])
    return row * shape[1] + col, inside


def cell_count(idx: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    return np.bincount(idx, minlength=shape[0] * shape[1]).reshape(shape)


def cell_mean(idx: np.ndarray, values: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Mean of ``values`` per cell (float64); NaN where no point."""
    n = shape[0] * shape[1]
    total = np.bincount(idx, weights=values, minlength=n)
    count = np.bincount(idx, minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan).reshape(shape)


def cell_percentile(
    idx: np.ndarray, values: np.ndarray, shape: tuple[int, int], percentile: float
) -> np.ndarray:
    """Linear-interpolated percentile (0-100) of ``values`` per cell; NaN where no point.

    Same definition as ``numpy.percentile(method="linear")`` within each cell.
    """
    n = shape[0] * shape[1]
    out = np.full(n, np.nan)
    if idx.size == 0:
        return out.reshape(shape)
    if percentile >= 100:
        best = np.full(n, -np.inf)
        np.maximum.at(best, idx, values)
        out = np.where(np.isfinite(best), best, np.nan)
        return out.reshape(shape)
    order = np.lexsort((values, idx))
    v = np.asarray(values, dtype=np.float64)[order]
    count = np.bincount(idx, minlength=n)
    start = np.cumsum(count) - count
    has = count > 0
    pos = start[has] + (percentile / 100.0) * (count[has] - 1)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, start[has] + count[has] - 1)
    frac = pos - lo
    out[has] = v[lo] * (1 - frac) + v[hi] * frac
    return out.reshape(shape)


def cell_majority(idx: np.ndarray, classes: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Most frequent class per cell (ties: the lower class); 0 where no point."""
    n = shape[0] * shape[1]
    out = np.zeros(n, dtype=np.uint8)
    if idx.size == 0:
        return out.reshape(shape)
    key = idx * 256 + classes.astype(np.int64)
    uniq, counts = np.unique(key, return_counts=True)
    cell, cls = uniq // 256, uniq % 256
    # Sort by cell, then count descending, then class ascending; first per cell wins.
    order = np.lexsort((cls, -counts, cell))
    cell, cls = cell[order], cls[order]
    first = np.ones(cell.size, dtype=bool)
    first[1:] = cell[1:] != cell[:-1]
    out[cell[first]] = cls[first]
    return out.reshape(shape)
