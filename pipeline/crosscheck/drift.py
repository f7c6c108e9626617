"""Global drift of the records against the survey: a robust median translation.

Convention: the drift is *record minus detection* in metres east/north of the working CRS, so
records shifted by (+1.2, -0.7) m give a drift of (+1.2, -0.7). Removing it means translating
the records by minus the drift.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from scipy.stats import binom

from pipeline.crosscheck.matching import Overlaps, overlaps
from pipeline.crosscheck.params import CrosscheckParams
from pipeline.crosscheck.report import DriftEstimate


@dataclass(frozen=True)
class DriftResult:
    """The estimate and the pair displacements it came from (record minus detection, m)."""

    estimate: DriftEstimate
    shift_m: tuple[float, float]
    displacements_m: np.ndarray


def centroids(geoms: np.ndarray) -> np.ndarray:
    """(n, 2) centroid x, y of each geometry, metres; NaN rows for empty/None ones."""
    c = shapely.centroid(geoms)
    return np.column_stack((shapely.get_x(c), shapely.get_y(c))).astype(float)


def significant(ov: Overlaps, min_overlap_ratio: float) -> np.ndarray:
    """Mask of overlaps covering at least ``min_overlap_ratio`` of either footprint."""
    return np.maximum(ov.det_ratio, ov.rec_ratio) >= min_overlap_ratio


def clean_pairs(ov: Overlaps, n_det: int, n_rec: int, params: CrosscheckParams) -> Overlaps:
    """Overlaps that are the only significant one of both their detection and their record."""
    sig = ov.subset(significant(ov, params.min_overlap_ratio))
    deg_d = np.bincount(sig.det, minlength=n_det)
    deg_r = np.bincount(sig.rec, minlength=n_rec)
    keep = (deg_d[sig.det] == 1) & (deg_r[sig.rec] == 1) & (sig.iou >= params.drift_min_iou)
    return sig.subset(keep)


def median_ci(values: np.ndarray, confidence: float) -> tuple[float, float]:
    """Distribution-free confidence interval of the median from order statistics.

    The ranks come from Binomial(n, 1/2); with few values the interval is the full range
    (its true coverage is then below ``confidence``).
    """
    x = np.sort(np.asarray(values, float))
    n = len(x)
    alpha = 1.0 - confidence
    k = int(binom.ppf(alpha / 2, n, 0.5))
    if binom.cdf(k, n, 0.5) > alpha / 2:
        k -= 1
    lo = max(k, 0)
    return float(x[lo]), float(x[n - 1 - lo])


def estimate_drift(
    detections: np.ndarray, records: np.ndarray, params: CrosscheckParams
) -> DriftResult:
    """Median translation between detections and records over clean 1:1 pairs.

    Iterates ``params.drift_iterations`` times: remove the current estimate from the records,
    re-match, and re-estimate, so drifts too large for the first matching are still found
    as long as most buildings still overlap their record.

    Parameters
    ----------
    detections, records:
        Footprint arrays in the working CRS (metres).

    Returns
    -------
    DriftResult
        ``shift_m`` is the estimate (0, 0 when not estimated); the interval is per axis.
    """
    det_c = centroids(detections)
    rec_c = centroids(records)
    shift = np.zeros(2)
    disp = np.zeros((0, 2))
    estimated = False
    for _ in range(params.drift_iterations):
        moved = shapely.transform(records, lambda xy, s=shift: xy - s)
        pairs = clean_pairs(overlaps(detections, moved), len(detections), len(records), params)
        if len(pairs) < params.min_drift_pairs:
            break
        disp = rec_c[pairs.rec] - det_c[pairs.det]
        shift = np.median(disp, axis=0)
        estimated = True
    method = "median of record-minus-detection centroid displacements over clean 1:1 pairs"
    if not estimated:
        est = DriftEstimate(
            estimated=False,
            applied=False,
            east_m=None,
            north_m=None,
            east_ci_m=None,
            north_ci_m=None,
            confidence=params.drift_confidence,
            pairs=len(disp),
            spread_m=None,
            method=method,
        )
        return DriftResult(est, (0.0, 0.0), disp)
    spread = float(np.median(np.hypot(*(disp - shift).T)))
    est = DriftEstimate(
        estimated=True,
        applied=params.apply_drift,
        east_m=float(shift[0]),
        north_m=float(shift[1]),
        east_ci_m=median_ci(disp[:, 0], params.drift_confidence),
        north_ci_m=median_ci(disp[:, 1], params.drift_confidence),
        confidence=params.drift_confidence,
        pairs=len(disp),
        spread_m=spread,
        method=method + "; order-statistic CI",
    )
    return DriftResult(est, (float(shift[0]), float(shift[1])), disp)
