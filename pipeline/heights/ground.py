"""Label rasters for the ground ring and the eroded roof, all vectorised over the tile.

Ring rule: a pixel outside every footprint belongs to the ring of the footprint whose nearest
pixel centre is closest (exact Euclidean distance transform), when its distance to that
footprint's outline is in ``(inner_m, outer_m]``. The outline is taken half a pixel beyond the
nearest footprint pixel centre. Pixels of other buildings (``exclude``) never join a ring, and
the space between two close buildings is split between their rings (nearest wins), so no
pixel is counted twice. ``outer_m`` is widened to ``inner_m + 2 px`` on coarse grids so a
ring is never empty by construction.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def ring_labels(
    labels: np.ndarray,
    *,
    gsd_m: float,
    inner_m: float,
    outer_m: float,
    exclude: np.ndarray | None = None,
) -> np.ndarray:
    """Ground-ring label raster (int32; 0 = in no ring).

    Parameters
    ----------
    labels:
        Footprint labels (int, 0 = no footprint), pixel centre inside.
    gsd_m:
        Pixel size, metres.
    inner_m, outer_m:
        Ring distance from the footprint outline, metres.
    exclude:
        Boolean mask of other buildings' pixels (not measured, but never ground).
    """
    building = labels > 0
    if exclude is not None:
        building = building | exclude
    if not building.any():
        return np.zeros(labels.shape, np.int32)
    outer = max(outer_m, inner_m + 2.0 * gsd_m)
    dist, (ri, ci) = ndimage.distance_transform_edt(~building, sampling=gsd_m, return_indices=True)
    to_outline = dist - 0.5 * gsd_m
    nearest = labels[ri, ci]
    del ri, ci
    ring = (~building) & (to_outline > inner_m) & (to_outline <= outer)
    return np.where(ring, nearest, 0).astype(np.int32)


def erode_labels(labels: np.ndarray, pixels: int) -> np.ndarray:
    """Keep a labelled pixel only if every pixel within ``pixels`` (square) has its label.

    Erodes each footprint separately, also along walls shared with a neighbour.
    """
    if pixels <= 0:
        return labels.copy()
    size = 2 * pixels + 1
    lo = ndimage.minimum_filter(labels, size=size, mode="constant", cval=0)
    hi = ndimage.maximum_filter(labels, size=size, mode="constant", cval=0)
    return np.where((lo == labels) & (hi == labels), labels, 0).astype(np.int32)
