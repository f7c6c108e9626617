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
    a = b = np.zeros(0, np.int64)
    if len(p) and len(t):
        a, b = shapely.STRtree(t).query(p, predicate="intersects")
    inter = shapely.area(shapely.intersection(p[a], t[b])) if len(a) else np.zeros(0)
    sides = (
        ("truth", TRUTH_ERRORS, b, a, at, ap, np.setdiff1d(np.arange(len(t)), it)),
        ("predicted", PREDICTED_ERRORS, a, b, ap, at, np.setdiff1d(np.arange(len(p)), ip)),
    )
    for side, names, own, other, own_area, other_area, unmatched in sides:
        cat = _categories(own, other, inter, own_area, other_area, share)[unmatched]
        for k, name in enumerate(names):
            areas = np.sort(own_area[unmatched][cat == k])[::-1]
            out[side][name] = [round(float(x), 1) for x in areas]
    return out


def _categories(
    own: np.ndarray,
    other: np.ndarray,
    inter: np.ndarray,
    own_area: np.ndarray,
    other_area: np.ndarray,
    share: float,
) -> np.ndarray:
    """Per footprint of one side (overlap pairs ``own``-``other`` with areas ``inter``): 0 less
    than half covered, 1 two or more partners over ``share``, 2 its largest-overlap partner is
    larger, 3 other."""
    n = len(own_area)
    cover = np.bincount(own, weights=inter, minlength=n)
    partners = np.bincount(own[inter > share * own_area[own]], minlength=n)
    largest = np.zeros(n)
    if len(own):
        order = np.lexsort((inter, own))  # per footprint, its largest overlap comes last
        last = np.r_[own[order][1:] != own[order][:-1], True]
        largest[own[order][last]] = other_area[other[order][last]]
    return np.select(
        [cover < 0.5 * own_area, partners >= 2, largest > own_area], [0, 1, 2], default=3
    )
