"""Ground filter for unclassified clouds: progressive morphological filter (Zhang et al. 2003).

The lowest point per cell forms a surface; grey openings with growing square windows remove
objects narrower than the window (trees, then buildings) while the height threshold grows
with the window so that sloped terrain survives. Cells never flagged are ground; the ground
surface under flagged cells is Laplace-filled, and points within ``ground_tolerance_m`` above
that surface are ground points.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from pipeline.pointcloud.binning import FLAG_WITHHELD
from pipeline.pointcloud.cells import cell_index, cell_percentile
from pipeline.pointcloud.fill import laplace_fill
from pipeline.pointcloud.params import NOISE_CLASSES, PointCloudParams


def _window_sizes_px(max_window_px: int) -> list[int]:
    """Odd window sizes growing exponentially (3, 5, 9, 17, ...) up to ``max_window_px``."""
    sizes, k = [], 1
    while True:
        w = 2 * (2**k // 2) + 1
        if w > max_window_px:
            break
        sizes.append(w)
        k += 1
    if not sizes or sizes[-1] < max_window_px:
        sizes.append(max_window_px | 1)
    return sizes


def pmf_ground_surface(
    zmin: np.ndarray, resolution_m: float, params: PointCloudParams
) -> np.ndarray:
    """Ground surface (metres) of a lowest-point grid; NaN cells are filled first.

    Returns the grid with non-ground cells replaced by the harmonic fill of ground cells.
    """
    empty = ~np.isfinite(zmin)
    if empty.all():
        return zmin.astype(np.float32)
    # Nearest-neighbour fill of empty cells so that openings see a complete surface.
    near = ndimage.distance_transform_edt(empty, return_distances=False, return_indices=True)
    surface = zmin[tuple(near)].astype(np.float64)
    ground = ~empty
    previous_w = 1
    max_px = max(3, int(round(params.ground_filter_max_window_m / resolution_m)))
    for w in _window_sizes_px(max_px):
        opened = ndimage.grey_opening(surface, size=(w, w), mode="nearest")
        dh = min(
            params.ground_filter_initial_dh_m
            + params.ground_filter_slope * (w - previous_w) * resolution_m,
            params.ground_filter_max_dh_m,
        )
        ground &= (surface - opened) <= dh
        surface = opened
        previous_w = w
    values = np.where(ground, zmin, np.nan)
    return laplace_fill(values, ~ground)


def ground_points_by_filter(
    records: np.ndarray, shape: tuple[int, int], resolution_m: float, params: PointCloudParams
) -> np.ndarray:
    """Boolean mask of records the morphological filter takes as ground (for one window)."""
    z = np.asarray(records["z"], dtype=np.float64)
    idx, inside = cell_index(records, shape)
    usable = inside & ((records["flags"] & FLAG_WITHHELD) == 0)
    usable &= ~np.isin(records["classification"], NOISE_CLASSES)
    # Ground is the last return of a pulse (and the only one in photogrammetric clouds).
    last = records["return_number"] >= records["number_of_returns"]
    cand = usable & last
    zmin = cell_percentile(idx[cand], z[cand], shape, 0.0)
    surface = pmf_ground_surface(zmin, resolution_m, params)
    flat = surface.ravel()
    out = np.zeros(records.shape[0], dtype=bool)
    ref = flat[idx[cand]]
    out[np.nonzero(cand)[0]] = np.isfinite(ref) & (
        np.abs(z[cand] - ref) <= params.ground_tolerance_m
    )
    return out
