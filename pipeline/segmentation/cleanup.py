"""Clean-up of building masks and separation of touching buildings (any grid, pixel ``gsd_m``).

Order: opening (removes thin false positives: fences, wires, tree fringes), holes smaller than
``max_hole_m2`` filled (larger holes that do not touch the window border are courtyards and
stay), components below ``min_area_m2`` dropped. Touching buildings are split on seeds: the
mask minus the model's edge class (``interior``) and minus nDSM steps (``split_step``); every
mask pixel then joins the seed that reaches it first by 3x3 growth inside the mask. The step
split also cuts multi-level roofs at their level changes, so touching parts of one roof
material (same sunlit chromaticity, :func:`merge_same_material`) merge again, unless one is
pitched and the other flat, or both flat but tilted differently (a shed against a flat level;
:func:`roof_forms`: one roof, one form). With imagery,
instances are first cut along roof-colour edges too (:func:`split_on_colour_edges`: a terraced
neighbour of another material at the same height).
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
from scipy import ndimage

from pipeline.segmentation.params import SegmentParams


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
    """Pixels whose 3x3 nDSM range exceeds ``step_m`` metres: steps, and steep slopes."""
    z = np.where(np.isfinite(ndsm), ndsm, 0.0).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    rng = cv2.dilate(z, k) - cv2.erode(z, k)
    return rng > step_m


def wall_edges(ndsm: np.ndarray, step_m: float) -> np.ndarray:
    """Pixels on either side of an nDSM jump of more than ``step_m`` metres between two
    4-neighbours: walls between roof levels. Unlike :func:`step_edges`, a roof slope never
    qualifies (at 0.25 m pixels it would take a slope of 2 m/m to drop 0.5 m)."""
    z = np.where(np.isfinite(ndsm), ndsm, 0.0).astype(np.float32)
    out = np.zeros(z.shape, bool)
    jump = np.abs(np.diff(z, axis=1)) > step_m
    out[:, 1:] |= jump
    out[:, :-1] |= jump
    jump = np.abs(np.diff(z, axis=0)) > step_m
    out[1:, :] |= jump
    out[:-1, :] |= jump
    return out


def label_instances(
    mask: np.ndarray,
    gsd_m: float,
    *,
    interior: np.ndarray | None = None,
    ndsm: np.ndarray | None = None,
    step_m: float | None = None,
    min_area_m2: float = 15.0,
) -> tuple[np.ndarray, np.ndarray | None]:
    """int32 instance labels (0 = none) of the building ``mask``, and the bool mask of the
    roof levels that no seed reached within them, that became parts of their own, and that
    seeds grown across walls (as before 2026-12-21) gave to one seed (reached from it alone,
    the rest below ``min_area_m2``; None: there is no such level part), for
    :func:`merge_building_parts`'s ``levels``.

    Parameters
    ----------
    interior:
        Optional bool array: pixels that are building but not building edge (the model's edge
        class); seeds are ``mask & interior``.
    ndsm, step_m:
        Optional: also cut seeds where the nDSM steps by more than ``step_m`` metres; seeds
        grow within their roof level first, and a level (or the part of one) that no seed
        reaches becomes a part of its own (:func:`_level_parts`).
    min_area_m2:
        Seeds smaller than a quarter of this are ignored (no over-splitting on noise); parts
        smaller than this after the split join their neighbour.
    """
    n_cc, cc, _ = _components(mask, 8)
    if n_cc <= 1:
        return np.zeros(mask.shape, np.int32), None
    seeds = mask.copy()
    if interior is not None:
        seeds &= interior
    steps = ndsm is not None and step_m is not None
    if steps:
        seeds &= ~step_edges(ndsm, step_m)
    px_m2 = gsd_m * gsd_m
    seed_min_px = max(1, int(round(0.25 * min_area_m2 / px_m2)))
    seeds = remove_small(seeds, seed_min_px)
    n_s, seed_lab, _ = _components(seeds, 4)
    if n_s <= 1:
        return cc.astype(np.int32), None
    min_px = min_area_m2 / px_m2
    if not steps:
        return _settle(seed_lab, mask, cc, min_px), None
    level_lab, boxes = _level_parts(seed_lab, mask & ~wall_edges(ndsm, step_m), seed_min_px)
    out = _settle(level_lab, mask, cc, min_px)
    held = _held_levels(seed_lab, mask, level_lab, boxes, min_px)
    if not held:
        return out, None
    lut = np.zeros(max(int(out.max()), max(held)) + 1, bool)  # a part may have joined another
    lut[held] = True
    return out, lut[out]


def _settle(seed_lab: np.ndarray, mask: np.ndarray, cc: np.ndarray, min_px: float) -> np.ndarray:
    """Seeds grown into ``mask``, unreached parts labelled by their component ``cc``, parts
    below ``min_px`` pixels joined to their nearest neighbour (:func:`label_instances`)."""
    # grow seeds into the mask by 3x3 dilations (a few px: the edge band is ~0.5 m wide);
    # where two seeds meet the larger label wins, which moves a shared wall by <= 1 px
    out = grow_labels(seed_lab, mask, 12)
    # mask parts no seed reached keep their component as label, after the seed labels
    rest = mask & (out == 0)
    out[rest] = cc[rest] + int(seed_lab.max())
    # tiny split-off parts join the nearest other label of their component
    counts = np.bincount(out.ravel())  # a lookup table per label, not a sort (np.unique)
    tiny = (counts > 0) & (counts < min_px)
    tiny[0] = False
    if tiny.any():
        is_tiny = tiny[out]
        joined = grow_labels(np.where(is_tiny, 0, out), mask, 24)
        out = np.where(is_tiny & (joined > 0), joined, out).astype(np.int32)
    return out


def _level_parts(
    seed_lab: np.ndarray, level: np.ndarray, min_px: int
) -> tuple[np.ndarray, list[tuple[int, int, int, int, int]]]:
    """Seed labels grown within their roof level (``level``: the building mask without its
    walls, :func:`wall_edges`), plus a label after theirs for every part of a level that
    none of them reaches (at least ``min_px`` pixels); and ``(label, x, y, width, height)``
    of those parts (pixels).

    Seeds grown across walls hand a level whose own seed is too small (a tower or a stair
    house: the model's interior class holds only its rooftop box) to the seeds around it,
    cut where their fronts meet, and its height goes to the wrong building; as a part of its
    own it is re-merged by material like any other level (:func:`merge_building_parts`)."""
    grown = grow_labels(seed_lab, level, 12)
    n, rest_lab, stats = _components(level & (grown == 0), 4)
    own = stats[:, cv2.CC_STAT_AREA] >= min_px
    own[0] = False
    if not own.any():
        return grown, []
    top = int(grown.max())
    boxes = [(int(i) + top, *(int(v) for v in stats[i, :4])) for i in np.flatnonzero(own)]
    return np.where(own[rest_lab], rest_lab + top, grown).astype(np.int32), boxes


def _held_levels(
    seed_lab: np.ndarray,
    mask: np.ndarray,
    level_lab: np.ndarray,
    boxes: list[tuple[int, int, int, int, int]],
    min_px: float,
) -> list[int]:
    """Labels of the level parts (``boxes`` from :func:`_level_parts`) that the seeds grown
    across walls, as before levels became parts, gave to one seed: it reaches them, no other
    does, and what it leaves unreached is below ``min_px`` (joined to it as a tiny part).
    Growth is local: a window 13 px around a part gives its pixels the labels of the whole
    mask."""
    held = []
    for lid, x, y, bw, bh in boxes:  # a few per window
        win = np.s_[max(y - 13, 0) : y + bh + 13, max(x - 13, 0) : x + bw + 13]
        reach = grow_labels(seed_lab[win], mask[win], 12)[level_lab[win] == lid]
        if np.unique(reach[reach > 0]).size == 1 and (reach == 0).sum() < min_px:
            held.append(lid)
    return held


def drop_nonplanar(
    labels: np.ndarray,
    residual: np.ndarray,
    seed_max_m: float,
    min_share: float,
    *,
    min_cells: int = 10,
) -> np.ndarray:
    """``labels`` without the instances that hold no planar roof.

    ``residual`` (same grid as ``labels``): RMS residual of a plane fitted to the lidar first
    returns around each cell, metres, NaN = unknown (the ingest's ``plane_residual``). A cell at
    or below ``seed_max_m`` is a roof seed. Every roof, pitched or flat, has such cells in its
    interior (edges, ridges and rooftop clutter read 0.2-1 m); a dense tree crown has almost
    none. An instance with at least ``min_cells`` known cells and a seed share below
    ``min_share`` is removed (set to 0); instances with fewer known cells are kept.
    """
    n = int(labels.max()) + 1
    if n < 2:
        return labels
    known = np.isfinite(residual)
    seed = known & (residual <= seed_max_m)
    lab = labels.ravel()
    n_known = np.bincount(lab, weights=known.ravel(), minlength=n)
    n_seed = np.bincount(lab, weights=seed.ravel(), minlength=n)
    drop = (n_known >= min_cells) & (n_seed < min_share * n_known)
    drop[0] = False
    if not drop.any():
        return labels
    return np.where(drop[labels], 0, labels).astype(labels.dtype, copy=False)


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


def touching_pairs(labels: np.ndarray) -> np.ndarray:
    """(k, 2) int array of unique 4-adjacent label pairs (a < b, both > 0), sorted."""
    a, b, _, _ = boundary_edges(labels)
    keep = (a > 0) & (a < b)
    return np.stack([a[keep], b[keep]], 1)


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


def merge_wrapped(labels: np.ndarray, share_min: float) -> np.ndarray:
    """Merge every part with the neighbour that holds at least ``share_min`` of its outline.

    A part wrapped on three sides or more by one other part lies on that building's roof (a
    stair house, lift room or penthouse level, whatever its material) or is an inner wing of
    it: a separate building shares at most a wall or two with a neighbour. Outline lengths
    count pixel edges; the window's border counts as background.
    """
    if int(labels.max()) < 2:
        return labels
    a, b, count, _ = boundary_edges(labels)
    outline = np.bincount(a, weights=count, minlength=int(labels.max()) + 1)
    wrapped = (a > 0) & (b > 0) & (count >= share_min * outline[a])
    if not wrapped.any():
        return labels
    return merge_pairs(labels, np.stack([a[wrapped], b[wrapped]], 1))


def merge_lone_levels(labels: np.ndarray, levels: np.ndarray) -> np.ndarray:
    """Merge every part made of ``levels`` pixels only that touches exactly one other part
    into it.

    ``levels`` (:func:`label_instances`): roof levels that no seed reached within
    them and that seeds growing across their walls gave to one seed. A level the
    material re-merge left on its own (in the shade of a tree or of its higher level, its
    colours say little) and that stands against one part only goes back to that part, as it
    did before levels became parts of their own."""
    n = int(labels.max()) + 1
    if n < 3:
        return labels
    total = np.bincount(labels.ravel(), minlength=n)
    inside = np.bincount(labels[levels], minlength=n)
    lone = (inside == total) & (total > 0)
    lone[0] = False
    if not lone.any():
        return labels
    a, b, _, _ = boundary_edges(labels)
    keep = lone[a] & (b > 0)
    a, b = a[keep], b[keep]
    one = np.bincount(a, minlength=n) == 1  # (a, b) pairs are unique: one neighbour
    pick = one[a]
    if not pick.any():
        return labels
    return merge_pairs(labels, np.stack([a[pick], b[pick]], 1))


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
    median = _label_quantile(group + 1, z, 0.5, n=len(side) + 1)[1:]

    def lookup(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        key = a.astype(np.int64) * n + b
        pos = np.minimum(np.searchsorted(side, key), len(side) - 1)
        return np.where(side[pos] == key, median[pos], np.nan)

    a, b = pairs[:, 0], pairs[:, 1]
    return np.abs(lookup(a, b) - lookup(b, a))


def _mean_colours(labels: np.ndarray, colour: np.ndarray) -> np.ndarray:
    """(n, C) mean colour per label (NaN counted as 0: nodata pixels are not building)."""
    n = int(labels.max()) + 1
    flat = labels.ravel()
    counts = np.bincount(flat, minlength=n).astype(np.float64)
    means = [
        np.bincount(flat, weights=np.nan_to_num(b, nan=0.0).ravel(), minlength=n)
        / np.maximum(counts, 1)
        for b in colour
    ]
    return np.stack(means, 1)


def merge_similar_neighbours(
    labels: np.ndarray, colour: np.ndarray, max_distance: float
) -> np.ndarray:
    """Merge touching instances whose mean colours differ by less than ``max_distance``.

    ``colour`` is (C, H, W) (e.g. red, green, blue 0-255, NaN = nodata). Adjacency is
    4-neighbour; merging is transitive (union-find on the label pairs).
    """
    return _merge_close(labels, lambda lab: _mean_colours(lab, colour), max_distance)


def merge_same_material(
    labels: np.ndarray,
    rgb: np.ndarray,
    chroma_max: float,
    pitched: np.ndarray | None = None,
    tilt: np.ndarray | None = None,
    tilt_max: float | None = None,
    shadow: tuple[np.ndarray, np.ndarray, np.ndarray, float] | None = None,
    ridge: tuple[np.ndarray, float, float, float] | None = None,
    units: tuple[np.ndarray, float] | None = None,
    rims: tuple[Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], float, float] | None = None,
    pitched_step: tuple[np.ndarray, float] | None = None,
) -> np.ndarray:
    """Merge touching instances whose roofs have the same chromaticity.

    The level parts of one multi-level building share the roof material but differ in
    brightness (lower levels lie in the shadow of higher ones, and shading changes with
    slope); terraced neighbours are separate roofs, usually of another material. The mean
    chromaticity ``(r, g, b) / (r + g + b)`` is nearly invariant to shading, so parts whose
    chromaticities differ by less than ``chroma_max`` (Euclidean, 0..1 units; 0.02 chosen on
    validation seeds 1902-1903) are one building. ``rgb`` is (3, H, W), 0-255, NaN = nodata.

    ``pitched``: optional (n,) per label, the form from :func:`roof_forms`; a pitched part never
    merges with a flat one (one roof, one form: a flat block against a gable is another
    building), unknown (-1) merges with either.

    ``tilt``, ``tilt_max``: optional (n, 2) tilts from :func:`roof_forms` (needs ``pitched``)
    and a length, m/m; two flat (not pitched) parts merge only when their tilts differ by less
    than ``tilt_max``: a shed (one plane of 6-15 degrees) against a flat level is another
    building, the levels of one multi-level building are parallel. The terrain slope under
    both parts (in the nDSM) cancels in the difference.

    ``shadow``: optional ``(tint, bright, z, ratio_max)`` (needs ``pitched``): ``tint`` the
    (2,) log-chromaticity shift of deep shadow in this survey (:func:`shadow_tint`), ``bright``
    and ``z`` (n,) per label (90th percentile brightness, mean nDSM height, m). Of two flat
    parts, the darker one lies in the cast shadow of the other when its ``bright`` is less than
    ``ratio_max`` times the other's and it is lower: the lower level of a multi-level building
    behind a higher one, lit by the sky only. Its chromaticity is compared after removing the
    shadow's tint (the smaller of the two distances counts).

    ``ridge``: optional ``(ndsm, slope_min, cos_max, step_m)`` (needs ``pitched`` and
    ``tilt``): two planes of one gable or hip roof (:func:`ridge_pairs`) merge whatever their
    colours.

    ``units``: optional ``(ndsm, step_m)``: pixels more than ``step_m`` above their part's
    median nDSM stand on the roof (rooftop units, stair houses, often white) and are left out
    of its chromaticity.

    ``rims``: optional ``(measure, rim_min, step_m)`` (needs ``pitched``): ``measure(keep)``
    gives per label the parapet ring's height and the roof height (:func:`parapet_rims`, m),
    for the labels flagged in the bool (n,) ``keep`` (only flat parts about to merge are
    measured). Two flat parts at levels ``step_m`` or more apart, one of them ringed by a
    parapet of ``rim_min`` or more, are two buildings of one material: a parapet marks the
    edge of a whole roof, and the levels of one multi-level building have none.

    ``pitched_step``: optional ``(ndsm, step_m)`` (needs ``pitched``): two pitched parts whose
    roofs step by ``step_m`` (m) or more across their shared edge (:func:`edge_steps`) are two
    buildings of one material: one pitched roof (its planes, its wings) is continuous, with no
    wall inside it. Ridge pairs keep their own step test.
    """
    if int(labels.max()) < 2:
        return labels
    pairs = touching_pairs(labels)
    if not len(pairs):
        return labels
    f = _sunlit_chroma(labels, rgb, units)
    a, b = pairs[:, 0], pairs[:, 1]
    dist = np.linalg.norm(f[a] - f[b], axis=1)
    if shadow is not None and pitched is not None:
        tint, bright, z, ratio_max = shadow
        a_dark = bright[a] < bright[b]
        lo, hi = np.where(a_dark, a, b), np.where(a_dark, b, a)
        cast = (pitched[lo] == 0) & (pitched[hi] == 0)
        cast &= (bright[lo] < ratio_max * bright[hi]) & (z[lo] < z[hi])
        if cast.any():
            lit = f[lo[cast]] * np.exp(-np.array([tint[0], 0.0, tint[1]]))
            lit /= np.maximum(lit.sum(1, keepdims=True), 1e-9)
            d_lit = np.linalg.norm(lit - f[hi[cast]], axis=1)
            dist[cast] = np.minimum(dist[cast], d_lit)
    same = dist < chroma_max
    if pitched is not None:
        same &= (pitched[a] == pitched[b]) | (pitched[a] < 0) | (pitched[b] < 0)
        if tilt is not None and tilt_max is not None:
            flat = (pitched[a] == 0) & (pitched[b] == 0)
            # NaN tilt (no interior) compares False: never splits a pair
            same &= ~(flat & (np.linalg.norm(tilt[a] - tilt[b], axis=1) >= tilt_max))
        if pitched_step is not None:
            ndsm, step_m = pitched_step
            check = same & (pitched[a] == 1) & (pitched[b] == 1)
            if check.any():
                step = np.zeros(len(pairs))
                step[check] = edge_steps(labels, ndsm, pairs[check])
                same &= ~(step >= step_m)  # NaN: no band to compare, merge as before
        if ridge is not None and tilt is not None:
            ndsm, slope_min, cos_max, step_m = ridge
            same |= ridge_pairs(
                labels,
                pairs,
                ndsm,
                pitched,
                tilt,
                slope_min=slope_min,
                cos_max=cos_max,
                step_m=step_m,
            )
        if rims is not None:
            measure, rim_min, step_m = rims
            check = same & (pitched[a] == 0) & (pitched[b] == 0)
            if check.any():
                keep = np.zeros(len(f), bool)
                keep[a[check]] = keep[b[check]] = True
                rim, roof = measure(keep)
                ringed = (rim[a] >= rim_min) | (rim[b] >= rim_min)  # NaN: no ring, no parapet
                same &= ~(check & (np.abs(roof[a] - roof[b]) >= step_m) & ringed)
    return merge_pairs(labels, pairs[same])


def _label_quantile(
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
    far = cv2.dilate((lab > 0).view(np.uint8), _disc(clear_px)) == 0
    tall = (far & (z >= RIM_GROUND_MAX_M)).view(np.uint8)
    ring &= cv2.dilate(tall, _disc(reach_px)) == 0
    measured = lab if keep is None else np.where(keep[lab], lab, 0)
    roof_lab = np.where(interior[r0:r1, c0:c1], measured, 0)
    ring_lab = np.where(ring, measured, 0)
    plane = None
    if tilt is not None:  # each part's plane through the box's corner, m
        gx, gy = (np.nan_to_num(tilt[:n, i]) * gsd_m for i in (0, 1))
        rr, cc = np.indices(lab.shape)
        plane = gx[lab] * cc + gy[lab] * rr
        z = z - plane
    roof = _label_quantile(roof_lab, z, 0.5, n=n)
    rim = _label_quantile(ring_lab, z, 0.5, n=n) - roof
    if plane is not None:  # the roof's height at its interior's centroid
        counts = np.maximum(np.bincount(roof_lab.ravel(), minlength=n), 1)
        roof += np.bincount(roof_lab.ravel(), weights=plane.ravel(), minlength=n) / counts
    return rim, roof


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
    q25 = _label_quantile(inner, slope, 0.25, n=n)
    counts = np.bincount(inner.ravel(), minlength=q25.size)
    form = np.where(q25 >= slope_min, 1, 0)
    form[(counts < 20) | ~np.isfinite(q25)] = -1
    if not tilt:
        return form, None
    med = [_label_quantile(inner, g, 0.5, n=n) for g in (gx, gy)]
    return form, np.stack(med, 1)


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
    n_s, seed_lab, _ = _components(seeds, 4)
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


def _merge_close(
    labels: np.ndarray, features: Callable[[np.ndarray], np.ndarray], max_distance: float
) -> np.ndarray:
    """Merge touching instances whose per-label feature vectors (``features(labels)``, one row
    per label) are closer than ``max_distance`` (Euclidean)."""
    if int(labels.max()) < 2:
        return labels
    pairs = touching_pairs(labels)
    if not len(pairs):
        return labels
    f = features(labels)
    d = np.linalg.norm(f[pairs[:, 0]] - f[pairs[:, 1]], axis=1)
    return merge_pairs(labels, pairs[d < max_distance])


def _sunlit_chroma(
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
        roof = z <= _label_quantile(flat, z, 0.5, fill=0.0, n=n)[flat] + step_m
        idx, flat = idx[roof], flat[roof]
    rgb = np.nan_to_num(np.asarray(rgb).reshape(3, -1)[:, idx].astype(np.float32), nan=0.0)
    bright = rgb.sum(0)
    counts = np.maximum(np.bincount(flat, minlength=n), 1)
    mean_b = np.bincount(flat, weights=bright, minlength=n) / counts
    lit = bright >= mean_b[flat]
    chroma = rgb[:, lit] / np.maximum(bright[lit], 1e-6)
    out = np.stack([_label_quantile(flat[lit], c, 0.5, fill=0.0, n=n) for c in chroma], 1)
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
    b90 = _label_quantile(labels, bright, 0.9, fill=0.0, n=n)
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


def merge_building_parts(
    labels: np.ndarray,
    layers: dict[str, np.ndarray],
    params: SegmentParams,
    gsd_m: float | None = None,
    levels: np.ndarray | None = None,
    native_ndsm: np.ndarray | None = None,
) -> np.ndarray:
    """Cut instances on roof-colour edges, then re-merge split parts of one building by roof
    material (needs red, green, blue).

    ``split_chroma_step`` (:func:`split_on_colour_edges`, needs ``gsd_m``: metres per pixel of
    ``labels``) first, then ``merge_chroma_max`` with ``merge_pitch_slope``,
    ``merge_tilt_max``, ``merge_shadow_ratio`` and ``merge_pitched_step_m``
    (:func:`merge_same_material`, :func:`roof_forms`, :func:`shadow_tint`, :func:`edge_steps`;
    need ``layers["ndsm"]`` and ``gsd_m``), then
    ``merge_wrapped_share`` (:func:`merge_wrapped`), then ``merge_colour_max``
    (:func:`merge_similar_neighbours`), then, with ``levels`` (from
    :func:`label_instances`), :func:`merge_lone_levels`; without imagery the labels
    are returned unchanged. ``native_ndsm``: the nDSM on the (finer) grid ``labels`` were
    resampled from, for ``merge_parapet_m`` (:func:`parapet_rims`).
    """
    if not all(c in layers for c in ("red", "green", "blue")):
        return labels
    rgb = np.stack([layers[c] for c in ("red", "green", "blue")])
    if params.split_chroma_step is not None and gsd_m is not None:
        labels = split_on_colour_edges(
            labels, rgb, gsd_m, params.split_chroma_step, params.min_area_m2
        )
    if params.merge_chroma_max is not None:
        pitched = tilt = None
        if params.merge_pitch_slope is not None and gsd_m is not None and "ndsm" in layers:
            interior = part_interior(labels)  # both tests read the parts' interiors
            pitched, tilt = roof_forms(
                labels,
                layers["ndsm"],
                gsd_m,
                params.merge_pitch_slope,
                tilt=params.merge_tilt_max is not None,
                interior=interior,
            )
        shadow = None
        if params.merge_shadow_ratio is not None and pitched is not None:
            tint, b90 = shadow_tint(labels, rgb, pitched, interior=interior)
            if tint is not None:
                z_mean = _mean_colours(labels, np.asarray(layers["ndsm"])[None])[:, 0]
                shadow = (tint, b90, z_mean, params.merge_shadow_ratio)
        units = None  # rooftop structures are not the roof's material
        if "ndsm" in layers and params.split_step_m is not None:
            units = (layers["ndsm"], params.split_step_m)
        ridge = None
        if pitched is not None and None not in (params.merge_ridge_cos, params.split_step_m):
            slope = params.merge_pitch_slope
            ridge = (layers["ndsm"], slope, params.merge_ridge_cos, params.split_step_m)
        rims = None
        if pitched is not None and params.merge_parapet_m is not None and gsd_m is not None:
            z_native = layers["ndsm"] if native_ndsm is None else native_ndsm

            def measure(keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                return parapet_rims(labels, z_native, interior, gsd_m, tilt, keep=keep)

            rims = (measure, params.merge_parapet_m, params.merge_parapet_step_m)
        pitched_step = None
        if pitched is not None and params.merge_pitched_step_m is not None:
            pitched_step = (layers["ndsm"], params.merge_pitched_step_m)
        labels = merge_same_material(
            labels,
            rgb,
            params.merge_chroma_max,
            pitched,
            tilt,
            params.merge_tilt_max,
            shadow,
            ridge,
            units,
            rims,
            pitched_step,
        )
    if params.merge_wrapped_share is not None:
        labels = merge_wrapped(labels, params.merge_wrapped_share)
    if params.merge_colour_max is not None:
        labels = merge_similar_neighbours(labels, rgb, params.merge_colour_max)
    if levels is not None:
        labels = merge_lone_levels(labels, levels)
    return labels


def split_step(params: SegmentParams, layers: dict[str, np.ndarray], *, rule: bool) -> float | None:
    """nDSM step (m) at which touching buildings are split in this window, or None.

    The rule uses ``split_step_rule_m``. A model uses ``split_step_m`` only with imagery:
    without colour nothing re-merges the level parts of one multi-level roof.
    """
    if rule:
        return params.split_step_rule_m
    if not all(c in layers for c in ("red", "green", "blue")):
        return None
    return params.split_step_m
