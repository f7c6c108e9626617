"""Global drift of the records against the survey: a robust median translation.

Each sample is one *group*: a connected component of the significant detection-record
overlaps (1:1 pairs, a detection covering several records, a record covered by several
detections, or a row of terraced houses the segmentation merged into fewer blobs than the
register has records). Its displacement is the centroid of the records' union minus the
centroid of the detections' union, used when the two unions agree (IoU >= ``drift_min_iou``).
Footprints on one side are taken as disjoint (a register's footprints and a segmentation's
instances do not overlap), so a union's centroid is the area-weighted mean of its members'.

Convention: the drift is *record minus detection* in metres east/north of the working CRS, so
records shifted by (+1.2, -0.7) m give a drift of (+1.2, -0.7). Removing it means translating
the records by minus the drift.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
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


def group_displacements(
    ov: Overlaps,
    det_c: np.ndarray,
    rec_c: np.ndarray,
    det_area: np.ndarray,
    rec_area: np.ndarray,
    params: CrosscheckParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Record-minus-detection union-centroid displacements (m) of overlap groups.

    Groups are the connected components of the significant overlaps; only groups whose
    unions agree (IoU >= ``drift_min_iou``) are returned. Also returns each kept group's
    size (detections + records), 2 for a clean 1:1 pair.
    """
    sig = ov.subset(significant(ov, params.min_overlap_ratio))
    n_det, n_rec = len(det_c), len(rec_c)
    if len(sig) == 0:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    # nodes: detections 0..n_det-1, records n_det..; only nodes with an overlap matter
    graph = coo_matrix((np.ones(len(sig)), (sig.det, sig.rec + n_det)), shape=(n_det + n_rec,) * 2)
    _, label = connected_components(graph, directed=False)
    d_used = np.unique(sig.det)
    r_used = np.unique(sig.rec)
    n_lab = int(label.max()) + 1
    d_lab, r_lab = label[d_used], label[n_det + r_used]

    def _union_stats(lab, area, cent):
        a = np.bincount(lab, weights=area, minlength=n_lab)
        cx = np.bincount(lab, weights=area * cent[:, 0], minlength=n_lab)
        cy = np.bincount(lab, weights=area * cent[:, 1], minlength=n_lab)
        return a, cx, cy, np.bincount(lab, minlength=n_lab)

    a_d, dx, dy, n_d = _union_stats(d_lab, det_area[d_used], det_c[d_used])
    a_r, rx, ry, n_r = _union_stats(r_lab, rec_area[r_used], rec_c[r_used])
    # intersection of the unions: all overlaps between the group's members (significant or
    # not) minus nothing, since members on one side are disjoint
    same = label[ov.det] == label[n_det + ov.rec]
    inter = np.bincount(label[ov.det[same]], weights=ov.inter_m2[same], minlength=n_lab)
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = inter / (a_d + a_r - inter)
        disp = np.column_stack((rx / a_r - dx / a_d, ry / a_r - dy / a_d))
    keep = (n_d > 0) & (n_r > 0) & (iou >= params.drift_min_iou) & np.isfinite(disp).all(axis=1)
    return disp[keep], (n_d + n_r)[keep]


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
    """Median translation between detections and records over agreeing overlap groups.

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
    det_a = shapely.area(detections)
    rec_a = shapely.area(records)
    shift = np.zeros(2)
    disp = np.zeros((0, 2))
    estimated = False
    for _ in range(params.drift_iterations):
        moved = shapely.transform(records, lambda xy, s=shift: xy - s)
        ov = overlaps(detections, moved)
        # centroids of the unmoved records: the displacement includes the drift
        d, _ = group_displacements(ov, det_c, rec_c, det_a, rec_a, params)
        if len(d) < params.min_drift_pairs:
            break
        disp = d
        shift = np.median(disp, axis=0)
        estimated = True
    method = (
        "median of record-minus-detection union-centroid displacements over overlap groups "
        "(connected detection-record overlaps whose unions agree)"
    )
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
