"""Multi-return share per cell: the lidar cue that separates tree crowns from roofs.

A laser pulse hitting a roof returns once; a pulse entering a crown is split by leaves and
branches into several returns (LAS ``number_of_returns > 1``). The share of split pulses per
cell is therefore high in vegetation and near zero on roofs (except roof edges, where the
footprint straddles roof and ground, and the odd antenna or overhanging tree).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np

from pipeline.pointcloud.binning import FLAG_WITHHELD
from pipeline.pointcloud.cells import cell_index
from pipeline.pointcloud.params import NOISE_CLASSES

ReturnsMode = Literal["first", "all"]


def counted_points(
    records: np.ndarray,
    shape: tuple[int, int],
    *,
    returns: ReturnsMode = "first",
    exclude_classes: Sequence[int] = NOISE_CLASSES,
) -> tuple[np.ndarray, np.ndarray]:
    """Flat cell index of spill ``records`` in a window of ``shape`` and the mask of the points
    the lidar cues count: inside the window, not withheld, class not in ``exclude_classes``,
    and with ``returns="first"`` first (or only) returns only (return number 0, malformed or
    photogrammetric, counts as first)."""
    idx, keep = cell_index(records, shape)
    keep &= (np.asarray(records["flags"]) & FLAG_WITHHELD) == 0
    if len(exclude_classes):
        keep &= ~np.isin(records["classification"], np.asarray(exclude_classes))
    if returns == "first":
        keep &= np.asarray(records["return_number"]) <= 1
    elif returns != "all":
        raise ValueError(f"returns must be 'first' or 'all', not {returns!r}")
    return idx, keep


def multi_return_counts(
    records: np.ndarray,
    shape: tuple[int, int],
    *,
    returns: ReturnsMode = "first",
    exclude_classes: Sequence[int] = NOISE_CLASSES,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-cell counts of multi-return points and of all counted points.

    Parameters
    ----------
    records:
        Spill records (:data:`~pipeline.pointcloud.binning.SPILL_DTYPE`) of one window; ``col``
        and ``row`` are cells of that window (records outside it are ignored).
    shape:
        ``(height, width)`` of the window, cells.
    returns:
        ``"first"``: count first (or only) returns, i.e. pulses, each in the cell where it first
        hit something; ``"all"``: count every return (a pulse split in k counts k times).
        Return number 0 (malformed, photogrammetric clouds) counts as a first return.
    exclude_classes:
        Classes never counted (noise 7 and 18 by default). Withheld points are never counted.

    Returns
    -------
    multi, total:
        int64 arrays of ``shape``: points with ``number_of_returns > 1``, and all points.
    """
    idx, keep = counted_points(records, shape, returns=returns, exclude_classes=exclude_classes)
    n = shape[0] * shape[1]
    idx = idx[keep]
    split = np.asarray(records["number_of_returns"])[keep] > 1
    total = np.bincount(idx, minlength=n).reshape(shape)
    multi = np.bincount(idx[split], minlength=n).reshape(shape)
    return multi, total


def multi_return_share(
    records: np.ndarray,
    shape: tuple[int, int],
    *,
    returns: ReturnsMode = "first",
    exclude_classes: Sequence[int] = NOISE_CLASSES,
) -> np.ndarray:
    """Share (0-1) of a cell's points whose pulse had more than one return.

    See :func:`multi_return_counts` for the parameters. With ``returns="first"`` this is the
    share of the pulses first hitting the cell that were split (pulse level); with ``"all"``
    the share of all returns in the cell that come from split pulses (weights a pulse by its
    number of returns, so it reads higher).

    Returns
    -------
    numpy.ndarray
        float32 of ``shape``; NaN where the cell has no counted point.
    """
    multi, total = multi_return_counts(
        records, shape, returns=returns, exclude_classes=exclude_classes
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(total > 0, multi / np.maximum(total, 1), np.nan)
    return share.astype(np.float32)
