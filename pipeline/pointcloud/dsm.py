"""DSM from point records: a percentile of (first or all) returns sampled near cell centres."""

from __future__ import annotations

import numpy as np

from pipeline.pointcloud.binning import FLAG_WITHHELD
from pipeline.pointcloud.cells import cell_index, cell_percentile
from pipeline.pointcloud.fill import fill_small_gaps
from pipeline.pointcloud.params import PointCloudParams


def dsm_point_mask(records: np.ndarray, params: PointCloudParams) -> np.ndarray:
    """Points that may shape the DSM: not withheld, not noise, first/only returns if asked."""
    keep = (records["flags"] & FLAG_WITHHELD) == 0
    keep &= ~np.isin(records["classification"], params.dsm_exclude_classes)
    if params.dsm_returns == "first":
        # Return number 0 is malformed but common in photogrammetric clouds: treat as only.
        keep &= records["return_number"] <= 1
    return keep


def dsm_from_records(
    records: np.ndarray,
    shape: tuple[int, int],
    resolution_m: float,
    params: PointCloudParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Rasterise a DSM for one window.

    Parameters
    ----------
    records:
        :data:`~pipeline.pointcloud.binning.SPILL_DTYPE` points of the window (cell, position
        in the cell, heights in metres).
    shape:
        (height, width) of the window, pixels.
    resolution_m:
        Pixel size, metres.
    params:
        ``dsm_returns``, ``dsm_percentile``, ``dsm_sample_radius_m``, ``dsm_exclude_classes``,
        ``max_fill_gap_m``.

    Returns
    -------
    (dsm, filled)
        float32 heights (metres, NaN = nodata) and the mask of cells filled from neighbours.
    """
    keep = dsm_point_mask(records, params)
    idx, inside = cell_index(records, shape)
    keep &= inside
    if params.dsm_sample_radius_m is not None:
        # Offset from the cell centre, metres: sample the surface at the centre like a TIN.
        ox = np.asarray(records["fx"], dtype=np.float64) - 0.5
        oy = np.asarray(records["fy"], dtype=np.float64) - 0.5
        radius = min(params.dsm_sample_radius_m, resolution_m / 2)
        keep &= np.hypot(ox, oy) * resolution_m <= radius
    z = np.asarray(records["z"], dtype=np.float64)
    dsm = cell_percentile(idx[keep], z[keep], shape, params.dsm_percentile).astype(np.float32)
    return fill_small_gaps(dsm, params.max_fill_gap_m / resolution_m)
