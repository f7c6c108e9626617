"""Height agreement: measured height (m above ground) against the record's height."""

from __future__ import annotations

import numpy as np

from pipeline.crosscheck.params import CrosscheckParams


def height_tolerance(
    record_height: np.ndarray, levels: np.ndarray, from_levels: np.ndarray, params: CrosscheckParams
) -> np.ndarray:
    """Allowed |measured - record| per record, metres.

    ``max(height_tolerance_m, height_tolerance_ratio x record height)``, and for heights
    derived from storeys at least ``levels_tolerance_storeys`` storeys (storey height =
    record height / levels), because a storey count says nothing about the roof.
    """
    rh = np.asarray(record_height, float)
    tol = np.maximum(params.height_tolerance_m, params.height_tolerance_ratio * rh)
    with np.errstate(invalid="ignore", divide="ignore"):
        storey_m = np.where(from_levels & (levels > 0), rh / levels, 0.0)
    storey_tol = np.nan_to_num(params.levels_tolerance_storeys * storey_m)
    return np.where(from_levels, np.maximum(tol, storey_tol), tol)


def compare_heights(
    measured: np.ndarray, record_height: np.ndarray, tolerance: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(delta, mismatch)``: delta = measured - record (m, NaN if either is unknown).

    ``mismatch`` is True only where both heights are known and |delta| > tolerance; an
    unknown height is never a mismatch (and shows as a NaN delta).
    """
    delta = np.asarray(measured, float) - np.asarray(record_height, float)
    mismatch = np.isfinite(delta) & (np.abs(delta) > tolerance)
    return delta, mismatch


def weighted_mean_by(
    group: np.ndarray, values: np.ndarray, weights: np.ndarray, n_groups: int
) -> np.ndarray:
    """Per group, the weighted mean of the finite ``values`` (NaN when none)."""
    ok = np.isfinite(values)
    w = np.where(ok, weights, 0.0)
    num = np.bincount(group, weights=np.where(ok, values, 0.0) * w, minlength=n_groups)
    den = np.bincount(group, weights=w, minlength=n_groups)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)
