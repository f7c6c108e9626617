"""Why objects do not match: each unmatched footprint put in one error category.

Used by ``bench/segment_accuracy.py real`` to explain low object F1 (which structures are
false positives, whether truths are missed or only split/merged differently). Geometry in one
projected CRS (metres).
"""

from __future__ import annotations

import numpy as np
import shapely

from pipeline.evaluation.metrics import match_footprints

#: Unmatched truth categories, in the order they are tested.
TRUTH_ERRORS = ("missed", "split", "merged", "other")
#: Unmatched prediction categories, in the order they are tested.
PREDICTED_ERRORS = ("off_truth", "spans_truths", "fragment", "other")


def object_errors(
    predicted: np.ndarray,
    truth: np.ndarray,
    *,
    iou_threshold: float = 0.5,
    min_area_m2: float = 0.0,
    share: float = 0.1,
) -> dict[str, dict[str, list[float]]]:
    """Areas (m2) of the unmatched footprints, by error category.

    Parameters
    ----------
    predicted, truth:
        Arrays of shapely polygons in one projected CRS (metres).
    iou_threshold:
        Matching IoU (one-to-one, greedy, as :func:`~pipeline.evaluation.match_footprints`).
    min_area_m2:
        Footprints smaller than this are left out on both sides (as ``evaluate``'s).
    share:
        A partner "takes part" in an error when its overlap exceeds this fraction of the
        footprint's area.

    Returns
    -------
    dict
        ``{"truth": {category: [areas]}, "predicted": {category: [areas]}}``. Truth categories:
        ``missed`` (less than half covered by predictions), ``split`` (covered, by two or more
        predictions), ``merged`` (covered by one larger prediction), ``other``. Prediction
        categories: ``off_truth`` (less than half on truth), ``spans_truths`` (on two or more
        truths), ``fragment`` (on one larger truth), ``other``.
    """
    p = np.asarray(predicted, dtype=object)
    t = np.asarray(truth, dtype=object)
    if min_area_m2 > 0:
        p = p[shapely.area(p) >= min_area_m2] if len(p) else p
        t = t[shapely.area(t) >= min_area_m2] if len(t) else t
    out: dict[str, dict[str, list[float]]] = {
        "truth": {k: [] for k in TRUTH_ERRORS},
        "predicted": {k: [] for k in PREDICTED_ERRORS},
    }
    ip, it, _ = match_footprints(p, t, iou_threshold=iou_threshold)
    ap = shapely.area(p) if len(p) else np.zeros(0)
    at = shapely.area(t) if len(t) else np.zeros(0)
    inter = np.zeros((len(p), len(t)))
    if len(p) and len(t):
        a, b = shapely.STRtree(t).query(p, predicate="intersects")
        inter[a, b] = shapely.area(shapely.intersection(p[a], t[b]))
    for j in np.setdiff1d(np.arange(len(t)), it):
        col = inter[:, j]
        if col.sum() < 0.5 * at[j]:
            cat = "missed"
        elif (col > share * at[j]).sum() >= 2:
            cat = "split"
        elif ap[int(col.argmax())] > at[j]:
            cat = "merged"
        else:
            cat = "other"
        out["truth"][cat].append(round(float(at[j]), 1))
    for i in np.setdiff1d(np.arange(len(p)), ip):
        row = inter[i]
        if row.sum() < 0.5 * ap[i]:
            cat = "off_truth"
        elif (row > share * ap[i]).sum() >= 2:
            cat = "spans_truths"
        elif at[int(row.argmax())] > ap[i]:
            cat = "fragment"
        else:
            cat = "other"
        out["predicted"][cat].append(round(float(ap[i]), 1))
    for side in out.values():
        for areas in side.values():
            areas.sort(reverse=True)
    return out
