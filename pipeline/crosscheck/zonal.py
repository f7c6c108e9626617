"""Heights of footprint parts from the nDSM (m above ground), for the records of the cross-check.

When the segmentation merges terraced houses into one detection, that detection's single
height says nothing about each record under it; the part of the detection inside each
record is measured instead: a percentile of the valid nDSM pixels whose centres fall in it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rasterio
import shapely
from rasterio import features
from rasterio.windows import Window

from pipeline.errors import InputIOError
from pipeline.grid import covering_window

#: Parts with fewer valid pixels than this get no height (NaN).
MIN_PIXELS = 4


#: Parts are measured in chunks of about this many pixels a side (grouped by their upper-left
#: corner), so memory is bounded by the chunk and the largest part, not by the survey.
CHUNK_PX = 1024


def part_heights(parts: np.ndarray, ndsm: str | Path, percentile: float = 70.0) -> np.ndarray:
    """``percentile`` of the nDSM inside each part, metres (NaN: empty or too few pixels).

    Parameters
    ----------
    parts:
        Polygons in the raster's CRS (the working CRS), metres; may be empty or None.
    ndsm:
        Path of the nDSM raster (float metres above ground, nodata masked).
    percentile:
        0-100; 70 like the heights stage's LoD1.2 default.
    """
    parts = np.asarray(parts, dtype=object)
    out = np.full(len(parts), np.nan)
    ok = ~shapely.is_missing(parts) & ~shapely.is_empty(parts)
    if not ok.any():
        return out
    idx = np.flatnonzero(ok)
    try:
        with rasterio.open(ndsm) as src:
            t = src.transform
            b = shapely.bounds(parts[idx])
            col = np.floor((b[:, 0] - t.c) / t.a / CHUNK_PX)
            row = np.floor((b[:, 3] - t.f) / t.e / CHUNK_PX)
            order = np.lexsort((col, row))
            key = np.stack([row[order], col[order]], axis=1)
            cuts = np.flatnonzero((key[1:] != key[:-1]).any(axis=1)) + 1
            for sub in np.split(idx[order], cuts):
                win = covering_window(tuple(shapely.total_bounds(parts[sub])), t)
                try:
                    win = win.intersection(Window(0, 0, src.width, src.height))
                except rasterio.errors.WindowError:
                    continue  # these parts lie outside the raster
                band = src.read(1, window=win, masked=True)
                values = np.ma.filled(band.astype(float), np.nan)
                _measure(parts, sub, values, src.window_transform(win), percentile, out)
    except rasterio.errors.RasterioIOError as exc:
        raise InputIOError(f"cannot read the nDSM: {exc}", path=ndsm) from exc
    return out


def _measure(
    parts: np.ndarray,
    idx: np.ndarray,
    values: np.ndarray,
    transform: rasterio.Affine,
    percentile: float,
    out: np.ndarray,
) -> None:
    """Write the percentile of ``values`` inside each of ``parts[idx]`` into ``out``."""
    # parts of one group do not overlap (a record's share of one detection), but parts of
    # different groups may (split records): burn them in passes of non-overlapping parts
    remaining = idx
    while len(remaining):
        tree = shapely.STRtree(parts[remaining])
        a, b = tree.query(parts[remaining], predicate="intersects")
        clash = np.zeros(len(remaining), bool)
        clash[np.maximum(a, b)[a != b]] = True  # keep the first of each clashing pair
        now, remaining = remaining[~clash], remaining[clash]
        labels = features.rasterize(
            ((parts[i], k + 1) for k, i in enumerate(now)),
            out_shape=values.shape,
            transform=transform,
            fill=0,
            dtype="int32",
        )
        lab = labels.ravel()
        v = values.ravel()
        sel = (lab > 0) & np.isfinite(v)
        lab, v = lab[sel], v[sel]
        order = np.lexsort((v, lab))
        lab, v = lab[order], v[order]
        keys = np.arange(1, len(now) + 1)
        start = np.searchsorted(lab, keys)
        count = np.searchsorted(lab, keys, side="right") - start
        has = count >= MIN_PIXELS
        pos = start + np.floor(percentile / 100.0 * (count - 1)).astype(int)
        out[now[has]] = v[pos[has]]
