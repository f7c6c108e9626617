"""Roof geometry of instances, read from the nDSM (m above the DTM; any grid).

A part's form (pitched, flat or unknown) and tilt (:func:`roof_forms`), the two planes of
one gable or hip roof (:func:`ridge_pairs`), the step across a shared edge
(:func:`edge_steps`) and a flat roof's parapet ring (:func:`parapet_rims`): the geometric
tests of the re-merge (:mod:`pipeline.segmentation.remerge`).
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from pipeline.segmentation.labels import (
    boundary_edges,
    disc,
    label_quantile,
    part_interior,
)


def roof_forms(
    labels: np.ndarray,
    ndsm: np.ndarray,
    gsd_m: float,
    slope_min: float,
    *,
    tilt: bool = True,
    interior: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Per label: its form, an int (1 pitched, 0 flat, -1 unknown: too small to tell), and its
    tilt, a (n, 2) float vector (None unless ``tilt``).

    A part is pitched when at least three quarters of its interior (2 px in from its outline,
    away from the blur of steps and walls) slope by ``slope_min`` (m/m) or more: the lower
    quartile of the slope, so a tree crown or rooftop unit over a flat part stays flat.

    The tilt is the per-axis median of the nDSM gradient (x east, y down the rows; m/m) over
    the part's interior (2 px in from its outline): one tilted plane (a shed) has its downslope
    vector there, a flat part ~0 plus the slope of the terrain under it (the nDSM is the DSM
    minus the DTM), as the signed gradients of noise, rooftop units and step blur cancel in
    the median. NaN for labels without interior pixels. ``interior``: :func:`part_interior`
    of ``labels`` when the caller has it.
    """
    z = np.nan_to_num(np.asarray(ndsm, np.float32), nan=0.0)
    gy, gx = np.gradient(z, gsd_m)
    slope = np.hypot(gx, gy)
    if interior is None:
        interior = part_interior(labels)
    inner = np.where(interior, labels, 0)
    n = int(labels.max()) + 1
    q25 = label_quantile(inner, slope, 0.25, n=n)
    counts = np.bincount(inner.ravel(), minlength=q25.size)
    form = np.where(q25 >= slope_min, 1, 0)
    form[(counts < 20) | ~np.isfinite(q25)] = -1
    if not tilt:
        return form, None
    med = [label_quantile(inner, g, 0.5, n=n) for g in (gx, gy)]
    return form, np.stack(med, 1)


def ridge_pairs(
    labels: np.ndarray,
    pairs: np.ndarray,
    ndsm: np.ndarray,
    pitched: np.ndarray,
    tilt: np.ndarray,
    *,
    slope_min: float,
    cos_max: float,
    step_m: float,
) -> np.ndarray:
    """bool per touching pair (``pairs`` from :func:`touching_pairs`): the two planes of one
    gable or hip roof meeting at its ridge.

    Both are pitched (``pitched`` from :func:`roof_forms`) and single planes (their uphill
    tilts, ``tilt`` from the same, at least ``slope_min`` m/m long: a whole gable's median
    gradient is ~0), the tilts point in opposite directions (cosine at most ``cos_max``),
    each part rises toward the other's centroid, and the nDSM does not step across their
    shared edge (mean absolute difference of the pixel pairs across it below ``step_m``,
    metres). Two neighbours whose roofs slope toward each other meet in a valley, not a
    ridge; neighbours along a gable end have parallel tilts. The sunlit and the shaded plane
    of a gable differ in colour (the shaded one is lit by the sky alone), so the material
    test cannot join them.
    """
    a, b = pairs[:, 0], pairs[:, 1]
    ta, tb = tilt[a], tilt[b]
    la, lb = np.linalg.norm(ta, axis=1), np.linalg.norm(tb, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = (ta * tb).sum(1) / (la * lb)
    # NaN tilts and cosines compare False
    ridge = (pitched[a] == 1) & (pitched[b] == 1) & (la >= slope_min) & (lb >= slope_min)
    ridge &= cos <= cos_max
    if not ridge.any():
        return ridge
    n = int(labels.max()) + 1
    idx = np.flatnonzero(labels)
    flat = labels.ravel()[idx]
    rows, cols = np.divmod(idx, labels.shape[1])
    size = np.maximum(np.bincount(flat, minlength=n), 1)
    # (col, row) like the tilt's (x east, y down the rows)
    centre = np.stack([np.bincount(flat, weights=v, minlength=n) / size for v in (cols, rows)], 1)
    d = centre[b] - centre[a]
    ridge &= ((ta * d).sum(1) > 0) & ((tb * d).sum(1) < 0)
    if not ridge.any():
        return ridge
    z = np.nan_to_num(np.asarray(ndsm, np.float32), nan=0.0)
    ea, eb, count, dz = boundary_edges(labels, z)
    # each pair once (a < b), sorted like touching_pairs; find this function's pairs in it
    one = (ea > 0) & (ea < eb)
    pos = np.searchsorted(ea[one] * n + eb[one], a.astype(np.int64) * n + b)
    return ridge & (dz[one][pos] < step_m * count[one][pos])


def edge_steps(labels: np.ndarray, ndsm: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(k,) per touching pair (``pairs`` from :func:`touching_pairs`): the nDSM step across
    their shared edge, m: the absolute difference between the median height of ``a``'s pixels
    2 px from ``b`` (Chebyshev) and that of ``b``'s pixels 2 px from ``a``. The pixels next
    to the edge blend both sides and are left out. NaN where either side has no such pixel.
    """
    out = np.full(len(pairs), np.nan)
    if not len(pairs):
        return out
    n = int(labels.max()) + 1
    lab_f = labels.astype(np.float32)
    k = np.ones((5, 5), np.uint8)
    measured = np.zeros(n, bool)
    measured[pairs.ravel()] = True
    # pixels of the measured parts with anything else (background or a part) within 2 px
    rows, cols = np.nonzero(measured[labels] & (cv2.dilate(lab_f, k) != cv2.erode(lab_f, k)))
    wp = labels.shape[1] + 4
    flat = np.pad(labels, 2).ravel()
    at = (rows + 2) * wp + cols + 2
    src = flat[at].astype(np.int64)

    def near(radius: int) -> np.ndarray:
        """codes ``pixel * n + other`` for every other part at Chebyshev distance ``radius``."""
        codes = []
        for dy in range(-radius, radius + 1):
            for dx in range(-radius, radius + 1):
                if max(abs(dy), abs(dx)) == radius:
                    other = flat[at + dy * wp + dx].astype(np.int64)
                    hit = (other > 0) & (other != src)
                    codes.append(np.flatnonzero(hit) * n + other[hit])
        return np.unique(np.concatenate(codes))

    band = np.setdiff1d(near(2), near(1), assume_unique=True)
    if not band.size:
        return out
    pix, other = np.divmod(band, n)
    side, group = np.unique(src[pix] * n + other, return_inverse=True)  # (part, toward)
    z = np.nan_to_num(np.asarray(ndsm, np.float32), nan=0.0)[rows[pix], cols[pix]]
    median = label_quantile(group + 1, z, 0.5, n=len(side) + 1)[1:]

    def lookup(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        key = a.astype(np.int64) * n + b
        pos = np.minimum(np.searchsorted(side, key), len(side) - 1)
        return np.where(side[pos] == key, median[pos], np.nan)

    a, b = pairs[:, 0], pairs[:, 1]
    return np.abs(lookup(a, b) - lookup(b, a))


RIM_GROUND_MAX_M = 1.0  # background at least this high (nDSM, m) is not open ground
RIM_CLEAR_M = 0.75  # ... when at least this far from every part (clear of wall blur)
RIM_REACH_M = 1.25  # ring pixels this close to such background are left out


def cell_max(ndsm: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """float32 ``shape``: the maximum of the finer grid's ``ndsm`` (m, NaN = 0) over each
    pixel of the coarser grid ``shape`` (covering the same extent) and one fine pixel around."""
    z = np.nan_to_num(np.asarray(ndsm, np.float32), nan=0.0)
    k = 2 * (int(np.ceil(z.shape[0] / shape[0])) // 2) + 3  # odd: the cell's width + 2
    z = cv2.dilate(z, np.ones((k, k), np.uint8))
    return cv2.resize(z, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)


def parapet_rims(
    labels: np.ndarray,
    native_ndsm: np.ndarray,
    interior: np.ndarray,
    gsd_m: float,
    tilt: np.ndarray | None = None,
    *,
    keep: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(n,) per label: the median height (m) of its parapet ring above its roof, and the
    roof's height (m); NaN for labels without ring or interior pixels, or not in ``keep``.

    The ring is the second pixel in from the part's outline against the background (the
    outermost one blends roof and ground; outlines shared with another part are left out),
    where a flat roof's parapet stands. Heights are the nDSM's maximum over each pixel
    (:func:`cell_max` of ``native_ndsm``, the finer working grid of ``labels``' extent, so a
    0.3 m parapet is not averaged away); the roof is their median over the part's
    ``interior`` (:func:`part_interior`). ``gsd_m``: metres per pixel of ``labels``.
    ``tilt`` (n, 2), m/m (from :func:`roof_forms`): a flat roof over sloping ground slopes in
    the nDSM; each part's plane is taken out first, or the ring on its uphill side would
    read as a parapet.
    ``keep``: optional bool (n,), the labels to measure (the rest are NaN; cheaper). Ring
    pixels within ``RIM_REACH_M`` of background that stands ``RIM_GROUND_MAX_M`` or more
    above the ground (``RIM_CLEAR_M`` or more from every part: a crown, a car, a wall) are
    left out: there the ring shows that object, not a parapet.
    """
    n = int(labels.max()) + 1
    rim, roof = np.full(n, np.nan), np.full(n, np.nan)
    boxes = ndimage.find_objects(labels)
    kept = [b for i, b in enumerate(boxes, 1) if b is not None and (keep is None or keep[i])]
    if not kept:
        return rim, roof
    # the kept parts' bounding box with a margin for the tests below; its corner at a multiple
    # of ``step`` model pixels lies on a whole fine pixel when the ratio allows (2 for 2.5),
    # so the crop's maxima are the whole window's
    f = native_ndsm.shape[0] / labels.shape[0]
    step = next((s for s in range(1, 11) if abs(s * f - round(s * f)) < 1e-6), 1)
    clear_px, reach_px = (int(np.ceil(m / gsd_m)) for m in (RIM_CLEAR_M, RIM_REACH_M))
    margin = clear_px + reach_px + 2
    span = []
    for ax in (0, 1):
        start = max(min(b[ax].start for b in kept) - margin, 0) // step * step
        stop = max(b[ax].stop for b in kept) + margin
        span.append((start, min(start + -(-(stop - start) // step) * step, labels.shape[ax])))
    (r0, r1), (c0, c1) = span
    lab = labels[r0:r1, c0:c1]
    fine = native_ndsm[round(r0 * f) : round(r1 * f), round(c0 * f) : round(c1 * f)]
    z = cell_max(fine, lab.shape)
    lab_f = lab.astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    outer = (lab > 0) & (cv2.erode(lab_f, k) == 0)  # touches the background
    inner = np.where(outer, 0, lab).astype(np.float32)
    ring = (inner > 0) & (cv2.erode(inner, k) == 0) & (cv2.dilate(lab_f, k) == lab_f)
    ring &= cv2.erode(np.where(lab > 0, lab_f, np.float32(n)), k) == lab_f  # not shared
    # where a crown, a car or another unlabelled object stands beside the outline, the ring
    # reads it rather than a parapet: only the outline against open ground counts
    far = cv2.dilate((lab > 0).view(np.uint8), disc(clear_px)) == 0
    tall = (far & (z >= RIM_GROUND_MAX_M)).view(np.uint8)
    ring &= cv2.dilate(tall, disc(reach_px)) == 0
    measured = lab if keep is None else np.where(keep[lab], lab, 0)
    roof_lab = np.where(interior[r0:r1, c0:c1], measured, 0)
    ring_lab = np.where(ring, measured, 0)
    plane = None
    if tilt is not None:  # each part's plane through the box's corner, m
        gx, gy = (np.nan_to_num(tilt[:n, i]) * gsd_m for i in (0, 1))
        rr, cc = np.indices(lab.shape)
        plane = gx[lab] * cc + gy[lab] * rr
        z = z - plane
    roof = label_quantile(roof_lab, z, 0.5, n=n)
    rim = label_quantile(ring_lab, z, 0.5, n=n) - roof
    if plane is not None:  # the roof's height at its interior's centroid
        counts = np.maximum(np.bincount(roof_lab.ravel(), minlength=n), 1)
        roof += np.bincount(roof_lab.ravel(), weights=plane.ravel(), minlength=n) / counts
    return rim, roof
