"""Height agreement: measured height (m above ground) against the record's height."""

from __future__ import annotations

import json
from collections.abc import Sequence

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


def separate_records(
    link_det: np.ndarray,
    link_rec: np.ndarray,
    record_height: np.ndarray,
    tolerance: np.ndarray,
    storeys: np.ndarray | None = None,
) -> np.ndarray:
    """Per record, whether the register itself says it is a building of its own inside a
    merged detection.

    ``link_det``/``link_rec``: the links of the ``merged`` groups (one detection, >= 2
    records, each record in one group); ``record_height`` and ``tolerance``
    (:func:`height_tolerance`) per record, metres. A record is separate when its height
    differs by more than the larger tolerance from every other record's height in its group:
    a register that splits one building gives its pieces one height, so a record of another
    height is another building, which the segmentation merged with its neighbours. Records
    of equal (or unknown) heights stay unconfirmed: they look exactly like a split register.

    ``storeys``: optional per record, the storey count its height was derived from (NaN when
    the record gives a height). Two records that both give storeys are apart when the counts
    differ: a storey count is too vague to compare with a measured height (hence the
    one-storey tolerance), but two counts of one register compare exactly.
    """
    out = np.zeros(len(record_height), bool)
    if not len(link_det):
        return out
    order = np.argsort(link_det, kind="stable")
    d, r = link_det[order], link_rec[order]
    start = np.searchsorted(d, d)
    size = np.searchsorted(d, d, side="right") - start
    # every ordered pair (i, j) of links within a group, i == j included
    i = np.repeat(np.arange(len(d)), size)
    j = start[i] + np.arange(len(i)) - np.repeat(np.cumsum(size) - size, size)
    hi, hj = record_height[r[i]], record_height[r[j]]
    with np.errstate(invalid="ignore"):
        apart = np.abs(hi - hj) > np.maximum(tolerance[r[i]], tolerance[r[j]])  # NaN: False
        if storeys is not None:
            si, sj = storeys[r[i]], storeys[r[j]]
            both = np.isfinite(si) & np.isfinite(sj)
            apart = np.where(both, si != sj, apart)
    clash = (i != j) & ~apart
    ok = np.isfinite(record_height[r]) & (np.bincount(i[clash], minlength=len(d)) == 0)
    out[r[ok]] = True
    return out


#: A height within this of a roof level lies on that level (roof-plane noise), metres.
ON_LEVEL_M = 0.5


def level_range(height: np.ndarray, roof_parts: Sequence[object]) -> tuple[np.ndarray, np.ndarray]:
    """Per detection, the heights its survey supports: ``(low, high)``, metres above ground.

    A multi-level roof (``roof_parts``: the heights stage's list of parts, or its JSON text,
    each with a ``height``) whose LoD1.2 height (the 70th percentile of the roof) falls
    between two of its levels, further than :data:`ON_LEVEL_M` from both, has no single
    height: the percentile sits on the wall between the levels, and a few percent of area
    more or less on either level moves it to one or the other. Either of those two levels
    then agrees with the survey (:func:`closest_supported`). Everywhere else
    ``low = high = height``.
    """
    h = np.asarray(height, float)
    low, high = h.copy(), h.copy()
    for i, parts in enumerate(roof_parts):  # only multi-level roofs carry parts
        if isinstance(parts, str):  # JSON text, as stored in the GeoPackage
            parts = json.loads(parts)
        if not isinstance(parts, list) or not parts or not np.isfinite(h[i]):
            continue
        levels = np.sort([float(p["height"]) for p in parts])
        below, above = levels[levels <= h[i]], levels[levels > h[i]]
        if not len(below) or not len(above):
            continue
        lo, hi = below[-1], above[0]
        if min(h[i] - lo, hi - h[i]) > ON_LEVEL_M:
            low[i], high[i] = lo, hi
    return low, high


def closest_supported(
    height: np.ndarray, low: np.ndarray, high: np.ndarray, record_height: np.ndarray
) -> np.ndarray:
    """Of the LoD1.2 ``height`` and the two levels around it (``low``, ``high``), the reading
    closest to each record's height; ``height`` where the record has none. Only heights a
    roof surface has count: a record between the two levels is compared with the nearer one.
    """
    rh = np.asarray(record_height, float)
    readings = np.stack([np.asarray(height, float), low, high])
    with np.errstate(invalid="ignore"):
        dist = np.abs(readings - rh)
    best = np.argmin(np.where(np.isfinite(dist), dist, np.inf), axis=0)
    picked = np.take_along_axis(readings, best[None], axis=0)[0]
    return np.where(np.isfinite(rh), picked, height)


def closest_supported_mean(
    group: np.ndarray,
    height: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    weights: np.ndarray,
    record_height: np.ndarray,
    n_groups: int,
    *,
    max_varying: int = 8,
) -> np.ndarray:
    """Per group (a split record's detections), of the weighted means of heights its
    members' roofs support, the one closest to the group's ``record_height``.

    A member whose roof supports either level around its LoD1.2 height (``low`` < ``high``,
    :func:`level_range`) reads as any of the three; the others as ``height``. Where the
    record height is unknown, no member has a choice, or more than ``max_varying`` members
    do (3 ** 8 combinations), the plain weighted mean of ``height``
    (:func:`weighted_mean_by`). Metres above ground.
    """
    out = weighted_mean_by(group, height, weights, n_groups)
    h, lo, hi = (np.asarray(a, float) for a in (height, low, high))
    varies = np.isfinite(h) & np.isfinite(lo) & np.isfinite(hi) & (lo < hi)
    for g in np.unique(group[varies]):
        target = record_height[g]
        members = (group == g) & np.isfinite(h)
        if not np.isfinite(target) or varies[members].sum() > max_varying:
            continue
        rows = np.flatnonzero(members)
        means = np.zeros(1)  # every combination of the members' readings, weighted
        for k, wk in zip(rows, weights[rows] / weights[rows].sum(), strict=True):
            readings = np.array([h[k], lo[k], hi[k]]) if varies[k] else h[k : k + 1]
            means = (means[:, None] + wk * readings[None, :]).ravel()
        out[g] = means[np.argmin(np.abs(means - target))]
    return out
