"""Label-array primitives shared by the clean-up steps (any grid).

Labels are int arrays, 0 = background. Connected components, growth of labels into a mask,
adjacency (the pixel edges between labels), union-find merging of label pairs, per-label
quantiles and means: each vectorised over the pixels, with no Python loop over labels.
"""

from __future__ import annotations

import cv2
import numpy as np


def disc(radius_px: int) -> np.ndarray:
    """uint8 disc structuring element of radius ``radius_px`` pixels (for OpenCV morphology)."""
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))


def components(mask: np.ndarray, connectivity: int = 8) -> tuple[int, np.ndarray, np.ndarray]:
    """Connected components of ``mask`` (4- or 8-connected): their count with the
    background (label 0), the int32 labels and OpenCV's per-label stats (x, y, width,
    height, area in pixels)."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(
        mask.astype(np.uint8), connectivity=connectivity, ltype=cv2.CV_32S
    )
    return n, lab, stats


def grow_labels(labels: np.ndarray, mask: np.ndarray, iterations: int) -> np.ndarray:
    """Grow int labels into unlabelled ``mask`` pixels by up to ``iterations`` 3x3 dilations.

    Where two labels meet the larger wins (a shared wall moves by at most one pixel).
    """
    grown = labels.astype(np.float32)
    maskf = mask.astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    for _ in range(iterations):
        # = np.where(grown > 0, grown, dilate(grown) * mask), without the temporaries
        nxt = cv2.dilate(grown, k)
        nxt *= maskf
        np.copyto(nxt, grown, where=grown > 0)
        if np.array_equal(nxt, grown):
            break
        grown = nxt
    return grown.astype(np.int32)


def boundary_edges(
    labels: np.ndarray, values: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Pixel edges between different labels, 4-adjacent: ``(a, b, count, diff)`` for every
    ordered pair of labels ``a != b`` that touch, sorted by ``(a, b)`` (``count`` edges; label
    0 = background, and the window's border counts as background). With ``values`` (same
    shape as ``labels``), ``diff`` is the sum over each pair's edges of the absolute value
    difference across the edge; else None."""
    lab = np.pad(labels, 1)
    val = None if values is None else np.pad(values, 1)
    n = int(lab.max()) + 1
    codes, diffs = [], []
    for x, y in ((np.s_[:, :-1], np.s_[:, 1:]), (np.s_[:-1], np.s_[1:])):
        cut = lab[x] != lab[y]
        a, b = lab[x][cut].astype(np.int64), lab[y][cut].astype(np.int64)
        codes += [a * n + b, b * n + a]
        if val is not None:
            d = np.abs(val[x][cut] - val[y][cut])
            diffs += [d, d]
    if val is None:
        code, count = np.unique(np.concatenate(codes), return_counts=True)
        return code // n, code % n, count, None
    code, inverse, count = np.unique(np.concatenate(codes), return_inverse=True, return_counts=True)
    diff = np.bincount(inverse, weights=np.concatenate(diffs), minlength=len(code))
    return code // n, code % n, count, diff


def touching_pairs(labels: np.ndarray) -> np.ndarray:
    """(k, 2) int array of unique 4-adjacent label pairs (a < b, both > 0), sorted."""
    a, b, _, _ = boundary_edges(labels)
    keep = (a > 0) & (a < b)
    return np.stack([a[keep], b[keep]], 1)


def merge_pairs(labels: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Relabel so that every pair in ``pairs`` shares a label (transitive, union-find)."""
    n = int(labels.max()) + 1
    parent = np.arange(n)

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in pairs:  # few pairs per window
        ri, rj = find(int(i)), find(int(j))
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    roots = np.array([find(i) for i in range(n)])
    return roots[labels].astype(np.int32)


def label_quantile(
    labels: np.ndarray,
    values: np.ndarray,
    q: float | tuple[float, ...],
    fill: float = np.nan,
    n: int = 0,
) -> np.ndarray:
    """``q`` quantile (the lower of two neighbours) of the finite ``values`` over each label's
    pixels (``labels > 0``), vectorised by one sort: shape (max(n, labels.max() + 1),), or
    (len(q), that) for a tuple ``q``; ``fill`` for labels without pixels (and 0)."""
    qs = np.atleast_1d(np.asarray(q, np.float64))
    n = max(n, int(labels.max()) + 1)
    idx = np.flatnonzero(labels)
    out = np.full((len(qs), n), fill, np.float64)
    if idx.size:
        lab = labels.ravel()[idx]
        v = np.asarray(values, np.float64).ravel()[idx]
        # one float sort of the key label * span + value orders by label, then value (3x
        # faster than lexsort); the value comes back to ~1e-10 of itself
        lo = float(v.min())
        span = float(v.max()) - lo + 1.0
        key = lab * span + (v - lo)
        key.sort()
        counts = np.bincount(lab, minlength=n)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        has = np.flatnonzero(counts)
        for k, qk in enumerate(qs):
            pick = starts[has] + np.floor(qk * (counts[has] - 1)).astype(np.int64)
            out[k, has] = key[pick] - has * span + lo
    return out if isinstance(q, tuple) else out[0]


def part_interior(labels: np.ndarray) -> np.ndarray:
    """bool: pixels 2 px or more inside their instance's outline (no other label, background
    included, within the 5x5 neighbourhood), away from the blur of walls and steps."""
    lab_f = labels.astype(np.float32)
    k = np.ones((5, 5), np.uint8)
    return (cv2.dilate(lab_f, k) == cv2.erode(lab_f, k)) & (labels > 0)


def mean_by_label(labels: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(n, C) mean per label of each of the C bands of ``values`` (C, H, W) (NaN counted as 0:
    nodata pixels are not building)."""
    n = int(labels.max()) + 1
    flat = labels.ravel()
    counts = np.bincount(flat, minlength=n).astype(np.float64)
    means = [
        np.bincount(flat, weights=np.nan_to_num(b, nan=0.0).ravel(), minlength=n)
        / np.maximum(counts, 1)
        for b in values
    ]
    return np.stack(means, 1)
