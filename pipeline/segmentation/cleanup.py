"""Clean-up of building masks (any grid, pixel ``gsd_m``).

Order (:func:`clean_mask`): opening (removes thin false positives: fences, wires, tree
fringes), holes smaller than ``max_hole_m2`` filled (larger holes that do not touch the window
border are courtyards and stay), components below ``min_area_m2`` dropped. With lidar,
:func:`drop_nonplanar` then removes instances that hold no planar roof (tree crowns).
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.segmentation.labels import components, disc


def fill_small_holes(mask: np.ndarray, max_hole_px: int) -> np.ndarray:
    """Fill background components of fewer than ``max_hole_px`` not touching the border."""
    n, lab, stats = components(~mask, 4)
    if n <= 1:
        return mask
    h, w = mask.shape
    x, y, bw, bh, area = (stats[:, i] for i in range(5))
    border = (x == 0) | (y == 0) | (x + bw == w) | (y + bh == h)
    small = (area < max_hole_px) & ~border
    small[0] = False  # label 0 is the mask itself
    return mask | small[lab]


def remove_small(mask: np.ndarray, min_px: int) -> np.ndarray:
    """Drop 8-connected components of fewer than ``min_px`` pixels."""
    n, lab, stats = components(mask, 8)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_px
    keep[0] = False
    return keep[lab]


def clean_mask(
    mask: np.ndarray,
    gsd_m: float,
    *,
    open_radius_m: float,
    min_area_m2: float,
    max_hole_m2: float,
) -> np.ndarray:
    """Opening, small holes filled, small parts dropped (see the module docstring)."""
    px_m2 = gsd_m * gsd_m
    out = mask.astype(bool)
    r = int(round(open_radius_m / gsd_m))
    if r > 0:
        out = cv2.morphologyEx(out.astype(np.uint8), cv2.MORPH_OPEN, disc(r)).astype(bool)
    out = fill_small_holes(out, int(round(max_hole_m2 / px_m2)))
    return remove_small(out, max(1, int(round(min_area_m2 / px_m2))))


def drop_nonplanar(
    labels: np.ndarray,
    residual: np.ndarray,
    seed_max_m: float,
    min_share: float,
    *,
    min_cells: int = 10,
) -> np.ndarray:
    """``labels`` without the instances that hold no planar roof.

    ``residual`` (same grid as ``labels``): RMS residual of a plane fitted to the lidar first
    returns around each cell, metres, NaN = unknown (the ingest's ``plane_residual``). A cell at
    or below ``seed_max_m`` is a roof seed. Every roof, pitched or flat, has such cells in its
    interior (edges, ridges and rooftop clutter read 0.2-1 m); a dense tree crown has almost
    none. An instance with at least ``min_cells`` known cells and a seed share below
    ``min_share`` is removed (set to 0); instances with fewer known cells are kept.
    """
    n = int(labels.max()) + 1
    if n < 2:
        return labels
    known = np.isfinite(residual)
    seed = known & (residual <= seed_max_m)
    lab = labels.ravel()
    n_known = np.bincount(lab, weights=known.ravel(), minlength=n)
    n_seed = np.bincount(lab, weights=seed.ravel(), minlength=n)
    drop = (n_known >= min_cells) & (n_seed < min_share * n_known)
    drop[0] = False
    if not drop.any():
        return labels
    return np.where(drop[labels], 0, labels).astype(labels.dtype, copy=False)
