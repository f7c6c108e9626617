"""Roof colour of instances (``rgb``: (3, H, W), 0-255, NaN = nodata).

Chromaticity edges and the cut of instances along them (:func:`split_on_colour_edges`: a
terraced neighbour of another material at the same height), each part's sunlit
chromaticity (:func:`sunlit_chroma`, nearly invariant to shading) and the survey's
cast-shadow tint (:func:`shadow_tint`).
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from pipeline.segmentation.cleanup import remove_small
from pipeline.segmentation.labels import (
    components,
    grow_labels,
    label_quantile,
    part_interior,
)


def chroma_edges(rgb: np.ndarray, chroma_step: float, min_brightness: float = 90.0) -> np.ndarray:
    """Pixels next to a chromaticity change of more than ``chroma_step`` (3x3 range, 0..1).

    The range is the Euclidean norm of the per-channel 3x3 ranges of ``(r, g, b) / (r + g +
    b)`` on the 3x3-smoothed image (pixel noise). Shadows change brightness, and chromaticity
    only by the sky tint (about 0.04); pixels darker than ``min_brightness`` (r + g + b) or
    NaN are never edges (their chromaticity is noise).
    """
    img = np.nan_to_num(np.asarray(rgb, np.float32), nan=0.0)
    img = np.stack([cv2.blur(c, (3, 3)) for c in img])
    bright = img.sum(0)
    chroma = img / np.maximum(bright, 1e-6)
    k = np.ones((3, 3), np.uint8)
    rng2 = sum((cv2.dilate(c, k) - cv2.erode(c, k)) ** 2 for c in chroma)
    dark = cv2.erode(bright, k) < min_brightness
    return (rng2 > chroma_step * chroma_step) & ~dark


def split_on_colour_edges(
    labels: np.ndarray, rgb: np.ndarray, gsd_m: float, chroma_step: float, min_area_m2: float
) -> np.ndarray:
    """Cut instances along roof-colour edges (:func:`chroma_edges`); never join two labels.

    Seeds are each label's pixels off colour edges and off the label's own border; seeds below
    a quarter of ``min_area_m2`` are ignored; seeds grow back inside their own label; parts
    below ``min_area_m2`` (rooftop units, a chimney) rejoin the adjacent parts of their label
    by regrowth. A label that cannot be covered that way stays whole (never disconnected
    pieces under one label: the vectoriser keeps one polygon per label).
    """
    if int(labels.max()) < 1:
        return labels
    px_m2 = gsd_m * gsd_m
    mask = labels > 0
    lab_f = labels.astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    border = cv2.dilate(lab_f, k) != cv2.erode(lab_f, k)
    seeds = mask & ~border & ~chroma_edges(rgb, chroma_step)
    seeds = remove_small(seeds, max(1, int(round(0.25 * min_area_m2 / px_m2))))
    n_s, seed_lab, _ = components(seeds, 4)
    if n_s <= 2:
        return labels
    # each seed belongs to the label under it (seeds avoid label borders: one label each)
    owner = np.zeros(n_s, np.int64)
    owner[seed_lab[seeds]] = labels[seeds]
    n_seeds = np.bincount(owner[1:], minlength=int(labels.max()) + 1)
    out = np.where(mask, labels + n_s, 0).astype(np.int32)  # unsplit: own id past seed ids
    boxes = ndimage.find_objects(labels)
    min_px = min_area_m2 / px_m2
    for lab_id in np.flatnonzero(n_seeds >= 2):  # the few labels a colour edge cuts
        sl = boxes[lab_id - 1]
        own = labels[sl] == lab_id
        sub = np.where(own & (owner[seed_lab[sl]] == lab_id), seed_lab[sl], 0)
        parts = grow_labels(sub, own, 12)
        # small parts and unreached pixels join the adjacent parts of this label (regrown)
        sizes = np.bincount(parts.ravel(), minlength=n_s)
        small = sizes < min_px
        small[0] = True
        parts = grow_labels(np.where(small[parts], 0, parts), own, 64)
        if (parts[own] == 0).any() or len(np.unique(parts[own])) < 2:
            continue  # stays whole: never pieces out of reach under one label
        out[sl][own] = parts[own]
    # relabel compactly (touching_pairs / merges index by label): each value's rank among the
    # values present, as np.unique(return_inverse=True) gives, by a lookup (no sort: 10x faster)
    present = np.zeros(int(out.max()) + 1, bool)
    present[out.ravel()] = True
    rank = (np.cumsum(present) - 1).astype(np.int32)
    return rank[out]


def sunlit_chroma(
    labels: np.ndarray, rgb: np.ndarray, units: tuple[np.ndarray, float] | None = None
) -> np.ndarray:
    """(n, 3) chromaticity per label: the per-channel median over its pixels at least as
    bright as its mean, normalised to sum 1. With ``units`` ``(ndsm, step_m)``, pixels more
    than ``step_m`` above their label's median nDSM (structures on the roof) are left out.

    Cast shadows are darker and tinted by the sky; the brighter half of a part is sunlit. The
    median, not the mean: rooftop units, skylights and stair houses (often white, or of
    another material) are a minority of a roof's sunlit pixels and would pull a mean away
    from the roof's own material. (Capping the brightness for the threshold's mean, so that
    such units cannot raise it, was tried and dropped: it let partly shadowed pixels in and
    split more buildings on validation seeds 1903 and 2000-2004.)
    """
    n = int(labels.max()) + 1
    # building pixels only (a fraction of the window); label 0 gets chroma 0 as before
    idx = np.flatnonzero(labels)
    flat = labels.ravel()[idx]
    if units is not None:
        ndsm, step_m = units
        z = np.nan_to_num(np.asarray(ndsm, np.float64).ravel()[idx], nan=0.0)
        roof = z <= label_quantile(flat, z, 0.5, fill=0.0, n=n)[flat] + step_m
        idx, flat = idx[roof], flat[roof]
    rgb = np.nan_to_num(np.asarray(rgb).reshape(3, -1)[:, idx].astype(np.float32), nan=0.0)
    bright = rgb.sum(0)
    counts = np.maximum(np.bincount(flat, minlength=n), 1)
    mean_b = np.bincount(flat, weights=bright, minlength=n) / counts
    lit = bright >= mean_b[flat]
    chroma = rgb[:, lit] / np.maximum(bright[lit], 1e-6)
    out = np.stack([label_quantile(flat[lit], c, 0.5, fill=0.0, n=n) for c in chroma], 1)
    total = out.sum(1, keepdims=True)
    return np.divide(out, total, out=np.zeros_like(out), where=total > 0)


SHADOW_BAND = (0.2, 0.42)  # deep-shadow pixels: brightness / the part's 90th percentile
SHADOW_MIN_PX = 30  # per part, in the shadow band and in the sunlit set (>= 0.8)
SHADOW_MIN_PARTS = 3  # flat parts with both, for a tint estimate


def shadow_tint(
    labels: np.ndarray,
    rgb: np.ndarray,
    pitched: np.ndarray,
    *,
    interior: np.ndarray | None = None,
) -> tuple[np.ndarray | None, np.ndarray]:
    """The survey's cast-shadow tint, estimated from its flat roof parts, and per label the
    90th percentile of the brightness ``r + g + b`` (n,).

    A flat part's interior pixels (2 px in from its outline) at least 0.8 of its 90th
    percentile brightness are sunlit; those at ``SHADOW_BAND`` of it are in deep cast shadow
    (a chimney, tree, parapet or higher level shading the roof). Lambert shading is the same
    over a flat part, so the shadowed pixels differ from the sunlit ones by the sky's colour
    only: the tint is the median over the flat parts with ``SHADOW_MIN_PX`` pixels in both
    sets of the difference of their mean log-chromaticities ``(ln r/g, ln b/g)``, a (2,)
    vector, or None with fewer than ``SHADOW_MIN_PARTS`` such parts. A per-channel gain (the
    sky's colour) is a shift in log-chromaticity whatever the roof material. Band and counts
    chosen on validation seeds 501-505, where the per-part estimate matches the shift between
    sunlit and shadowed levels of one building. ``interior``: :func:`part_interior` of
    ``labels`` when the caller has it.
    """
    n = int(labels.max()) + 1
    img = np.nan_to_num(np.asarray(rgb, np.float32), nan=0.0)
    bright = img.sum(0)
    b90 = label_quantile(labels, bright, 0.9, fill=0.0, n=n)
    if int((pitched[:n] == 0).sum()) < SHADOW_MIN_PARTS:
        return None, b90
    if interior is None:
        interior = part_interior(labels)
    idx = np.flatnonzero(interior)
    flat = labels.ravel()[idx]
    px = img.reshape(3, -1)[:, idx]
    rel = bright.ravel()[idx] / np.maximum(b90[flat], 1e-6)
    g = np.maximum(px[1], 1.0)
    lr, lb = np.log(np.maximum(px[0], 1.0) / g), np.log(np.maximum(px[2], 1.0) / g)
    means = []
    for sel in ((rel > SHADOW_BAND[0]) & (rel < SHADOW_BAND[1]), rel >= 0.8):
        c = np.bincount(flat[sel], minlength=n)
        m = [np.bincount(flat[sel], weights=v[sel], minlength=n) for v in (lr, lb)]
        m = [v / np.maximum(c, 1) for v in m]
        means.append((c, np.stack(m, 1)))
    (c_dark, m_dark), (c_lit, m_lit) = means
    use = (pitched[:n] == 0) & (c_dark >= SHADOW_MIN_PX) & (c_lit >= SHADOW_MIN_PX)
    if int(use.sum()) < SHADOW_MIN_PARTS:
        return None, b90
    return np.median(m_dark[use] - m_lit[use], axis=0), b90
