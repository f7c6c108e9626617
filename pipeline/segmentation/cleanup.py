"""Clean-up of building masks and separation of touching buildings (any grid, pixel ``gsd_m``).

Order: opening (removes thin false positives: fences, wires, tree fringes), holes smaller than
``max_hole_m2`` filled (larger holes that do not touch the window border are courtyards and
stay), components below ``min_area_m2`` dropped. Touching buildings are split on seeds: the
mask minus the model's edge class (``interior``) and, optionally, minus nDSM steps; every mask
pixel then joins the seed that reaches it first by 3x3 growth inside the mask.
"""

from __future__ import annotations

import cv2
import numpy as np


def _disc(radius_px: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))


def _components(mask: np.ndarray, connectivity: int = 8) -> tuple[int, np.ndarray, np.ndarray]:
    n, lab, stats, _ = cv2.connectedComponentsWithStats(
        mask.astype(np.uint8), connectivity=connectivity, ltype=cv2.CV_32S
    )
    return n, lab, stats


def fill_small_holes(mask: np.ndarray, max_hole_px: int) -> np.ndarray:
    """Fill background components of fewer than ``max_hole_px`` not touching the border."""
    n, lab, stats = _components(~mask, 4)
    if n <= 1:
        return mask
    h, w = mask.shape
    x, y, bw, bh, area = (stats[:, i] for i in range(5))
    border = (x == 0) | (y == 0) | (x + bw == w) | (y + bh == h)
    small = (area < max_hole_px) & ~border
    small[0] = False  # label 0 is the mask itself
    return mask | small[lab]


def remove_small(mask: np.ndarray, min_px: int) -> np.ndarray:
    """Drop 8-connected components of fewer than ``min_px`` pixels."""
    n, lab, stats = _components(mask, 8)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_px
    keep[0] = False
    return keep[lab]


def clean_mask(
    mask: np.ndarray,
    gsd_m: float,
    *,
    open_radius_m: float,
    min_area_m2: float,
    max_hole_m2: float,
) -> np.ndarray:
    """Opening, small holes filled, small parts dropped (see the module docstring)."""
    px_m2 = gsd_m * gsd_m
    out = mask.astype(bool)
    r = int(round(open_radius_m / gsd_m))
    if r > 0:
        out = cv2.morphologyEx(out.astype(np.uint8), cv2.MORPH_OPEN, _disc(r)).astype(bool)
    out = fill_small_holes(out, int(round(max_hole_m2 / px_m2)))
    return remove_small(out, max(1, int(round(min_area_m2 / px_m2))))


def step_edges(ndsm: np.ndarray, step_m: float) -> np.ndarray:
    """Pixels next to an nDSM jump of more than ``step_m`` metres (4-neighbours)."""
    z = np.where(np.isfinite(ndsm), ndsm, 0.0).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    rng = cv2.dilate(z, k) - cv2.erode(z, k)
    return rng > step_m


def label_instances(
    mask: np.ndarray,
    gsd_m: float,
    *,
    interior: np.ndarray | None = None,
    ndsm: np.ndarray | None = None,
    step_m: float | None = None,
    min_area_m2: float = 15.0,
) -> np.ndarray:
    """int32 instance labels (0 = none) of the building ``mask``.

    Parameters
    ----------
    interior:
        Optional bool array: pixels that are building but not building edge (the model's edge
        class); seeds are ``mask & interior``.
    ndsm, step_m:
        Optional: also cut seeds where the nDSM steps by more than ``step_m`` metres.
    min_area_m2:
        Seeds smaller than a quarter of this are ignored (no over-splitting on noise); parts
        smaller than this after the split join their neighbour.
    """
    n_cc, cc, _ = _components(mask, 8)
    if n_cc <= 1:
        return np.zeros(mask.shape, np.int32)
    seeds = mask.copy()
    if interior is not None:
        seeds &= interior
    if ndsm is not None and step_m is not None:
        seeds &= ~step_edges(ndsm, step_m)
    px_m2 = gsd_m * gsd_m
    seeds = remove_small(seeds, max(1, int(round(0.25 * min_area_m2 / px_m2))))
    n_s, seed_lab, _ = _components(seeds, 4)
    if n_s <= 1:
        return cc.astype(np.int32)
    # grow seeds into the mask by 3x3 dilations (a few px: the edge band is ~0.5 m wide);
    # where two seeds meet the larger label wins, which moves a shared wall by <= 1 px
    out = grow_labels(seed_lab, mask, 12)
    # mask parts no seed reached keep their component as label, after the seed labels
    rest = mask & (out == 0)
    out[rest] = cc[rest] + n_s
    # tiny split-off parts join the nearest other label of their component
    labels, counts = np.unique(out[out > 0], return_counts=True)
    tiny = labels[counts < min_area_m2 / px_m2]
    if tiny.size:
        is_tiny = np.isin(out, tiny)
        joined = grow_labels(np.where(is_tiny, 0, out), mask, 24)
        out = np.where(is_tiny & (joined > 0), joined, out).astype(np.int32)
    return out


def grow_labels(labels: np.ndarray, mask: np.ndarray, iterations: int) -> np.ndarray:
    """Grow int labels into unlabelled ``mask`` pixels by up to ``iterations`` 3x3 dilations.

    Where two labels meet the larger wins (a shared wall moves by at most one pixel).
    """
    grown = labels.astype(np.float32)
    maskf = mask.astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    for _ in range(iterations):
        nxt = np.where(grown > 0, grown, cv2.dilate(grown, k) * maskf)
        if np.array_equal(nxt, grown):
            break
        grown = nxt
    return grown.astype(np.int32)


def merge_similar_neighbours(
    labels: np.ndarray, colour: np.ndarray, max_distance: float
) -> np.ndarray:
    """Merge touching instances whose mean colours differ by less than ``max_distance``.

    ``colour`` is (C, H, W) (e.g. red, green, blue 0-255, NaN = nodata). A shared wall between
    terraced buildings usually separates two roofs of different colour; the level steps of one
    multi-level building do not. Adjacency is 4-neighbour; merging is transitive (union-find on
    the label pairs).
    """
    n = int(labels.max()) + 1
    if n <= 2:
        return labels
    pairs = []
    for a, b in ((labels[:, :-1], labels[:, 1:]), (labels[:-1], labels[1:])):
        touch = (a != b) & (a > 0) & (b > 0)
        if touch.any():
            pairs.append(np.stack([a[touch], b[touch]], 1))
    if not pairs:
        return labels
    pairs = np.unique(np.sort(np.concatenate(pairs), axis=1), axis=0)
    flat = labels.ravel()
    counts = np.bincount(flat, minlength=n).astype(np.float64)
    means = []
    for band in colour:
        v = np.nan_to_num(band, nan=0.0).ravel()
        means.append(np.bincount(flat, weights=v, minlength=n) / np.maximum(counts, 1))
    means = np.stack(means, 1)
    d = np.linalg.norm(means[pairs[:, 0]] - means[pairs[:, 1]], axis=1)
    parent = np.arange(n)

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in pairs[d < max_distance]:  # few pairs per window
        ri, rj = find(int(i)), find(int(j))
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    roots = np.array([find(i) for i in range(n)])
    return roots[labels].astype(np.int32)
