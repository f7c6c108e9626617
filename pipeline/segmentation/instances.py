"""Separation of touching buildings into instances (any grid, pixel ``gsd_m``).

Touching buildings are split on seeds: the mask minus the model's edge class (``interior``)
and minus nDSM steps (:func:`split_step`); every mask pixel then joins the seed that reaches
it first by 3x3 growth inside the mask. The step split also cuts multi-level roofs at their
level changes; :mod:`pipeline.segmentation.remerge` joins the parts of one building again.
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.segmentation.cleanup import remove_small
from pipeline.segmentation.labels import components, grow_labels
from pipeline.segmentation.params import SegmentParams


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
    n_cc, cc, _ = components(mask, 8)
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
    n_s, seed_lab, _ = components(seeds, 4)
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
    n, rest_lab, stats = components(level & (grown == 0), 4)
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
